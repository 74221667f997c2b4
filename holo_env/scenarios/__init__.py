"""Scenario builders: ``build(rng, config) -> Scenario``, one module per scenario."""

from holo_env.scenarios import exit, intersection, lane_drop, merge, roundabout, straight, tjunction
from holo_env.scenarios.base import Scenario

BUILDERS = {
    "straight": straight.build,
    "merge": merge.build,
    "roundabout": roundabout.build,
    "intersection": intersection.build,
    # held out (holo_env.config.UNSEEN_SCENARIOS): never in the default draw
    "tjunction": tjunction.build,
    "exit": exit.build,
    "lane_drop": lane_drop.build,
}

__all__ = ["BUILDERS", "Scenario"]
