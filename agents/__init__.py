"""Agents: what plans and what learns.

- ``agents.planning``: MPPI (``mppi``), the paper's driving cost (``driving_cost``) and the
  planners around any policy (``mppi_policy``);
- ``agents.networks``: the policy network (``policy``), the world model (``world_model``) and
  their traced forms (``inference``);
- ``agents.training``: the training, evaluation and shipping CLIs and the scripted experts;
- ``agents.holo_mppi``: Algorithm 1, where a learned prior meets the planner;
- ``agents.provenance``: the commit and machine every record names.

Layers: ``planning`` and ``networks`` import neither ``training`` nor each other;
``holo_mppi`` joins them. Modules are imported where used: this package only re-exports the
torch-free scripted policies.
"""

from agents.training.expert import TrafficAwareExpert
from agents.training.scripted import GoalSearchPolicy, route_cost_to_go

__all__ = ["GoalSearchPolicy", "TrafficAwareExpert", "route_cost_to_go"]
