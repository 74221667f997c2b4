"""Action interfaces over ``holo_env``: high-level meta-actions, normalised low-level controls."""

from wrappers.actions import HighLevelAction, LowLevelAction

__all__ = ["HighLevelAction", "LowLevelAction"]
