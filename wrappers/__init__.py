"""Action interfaces over ``holo_env``: meta-actions, normalised low-level controls, MPPI-refined,
and the env driven by HOLO-MPPI."""

from wrappers.actions import HighLevelAction, LowLevelAction
from wrappers.mppi import HoloMPPIControl, MPPIAction

__all__ = ["HighLevelAction", "HoloMPPIControl", "LowLevelAction", "MPPIAction"]
