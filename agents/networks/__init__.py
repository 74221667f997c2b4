"""The learned networks: the paper's policy network for SB3 (``policy``), the hybrid world model
``F_phi`` (``world_model``) and their traced batch-1 forms for the planner (``inference``)."""

# SB3 zips pickle the features extractor by its module path: the shipped models (saved before
# agents had sub-packages) name ``agents.networks.HoloFeaturesExtractor``, so it stays importable here.
from agents.networks.policy import HoloFeaturesExtractor  # noqa: E402,F401

__all__ = ["HoloFeaturesExtractor"]
