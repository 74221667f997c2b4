"""Action interfaces over ``holo_env``: meta-actions, normalised low-level controls, MPPI-refined,
and the env driven by HOLO-MPPI; and ``MPPIWrapper``, our MPPI under any highway-env env."""

from wrappers.actions import HighLevelAction, LowLevelAction
from wrappers.mppi import HoloMPPIControl, MPPIAction
from wrappers.stock import MPPIWrapper

__all__ = ["HighLevelAction", "HoloMPPIControl", "LowLevelAction", "MPPIAction", "MPPIWrapper"]
