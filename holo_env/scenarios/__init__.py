"""Scenario builders: ``build(rng, config) -> Scenario``, one module per scenario."""

from holo_env.scenarios import intersection, merge, roundabout, straight
from holo_env.scenarios.base import Scenario

BUILDERS = {
    "straight": straight.build,
    "merge": merge.build,
    "roundabout": roundabout.build,
    "intersection": intersection.build,
}

__all__ = ["BUILDERS", "Scenario"]
