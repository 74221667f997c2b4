"""Action interfaces over ``holo_env``: meta-actions, normalised low-level controls, MPPI-refined."""

from wrappers.actions import HighLevelAction, LowLevelAction
from wrappers.mppi import MPPIAction

__all__ = ["HighLevelAction", "LowLevelAction", "MPPIAction"]
