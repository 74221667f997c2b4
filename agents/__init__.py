"""Agents: scripted meta-action policy (more to come: policy network, DQN prior, SAC, MPPI, world model)."""

from agents.scripted import GoalSearchPolicy, route_cost_to_go

__all__ = ["GoalSearchPolicy", "route_cost_to_go"]
