"""Agents: the policy network and training CLIs, MPPI and its driving cost, the world model, HOLO-MPPI.

Modules are imported where used (``agents.mppi``, ``agents.holo_mppi``, ...): this package only
re-exports the torch-free scripted policy.
"""

from agents.scripted import GoalSearchPolicy, route_cost_to_go

__all__ = ["GoalSearchPolicy", "route_cost_to_go"]
