"""Configuration of the driving env: one frozen dataclass, the paper's values as defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping

from holo_env.meta_actions import MetaActionConfig
from holo_env.traffic import BehaviourRanges

SCENARIOS = ("straight", "merge", "roundabout", "intersection")


@dataclass(frozen=True)
class RewardConfig:
    """``r = 10*1{arrived} - 5*1{accident} + 0.02*r_speed - 0.01*(r_lane + r_control)`` (paper)."""

    arrival: float = 10.0
    accident: float = -5.0
    speed: float = 0.02
    lane: float = -0.01
    control: float = -0.01
    speed_reference: float = 4.5  # [m/s] r_speed = clip((v - 4.5) / 4.5, -1, 1)
    lane_scale: float = 5.0  # [m^2] r_lane = min(d_lane^2 / 5, 1)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that shapes an episode. Unknown keys are rejected by ``EnvConfig.from_kwargs``.

    Scenario sampling: ``scenarios`` names the scenarios ``reset`` draws from, either a sequence
    (uniform) or a mapping name -> weight.
    """

    scenarios: tuple[str, ...] = SCENARIOS
    """Scenarios drawn at each reset (uniformly unless ``scenario_weights`` is given)."""
    scenario_weights: tuple[float, ...] | None = None
    """Relative probability of each entry of ``scenarios``; ``None`` is uniform."""
    policy_frequency: float = 5.0
    """[Hz] control period 0.2 s (paper): one env step, one action."""
    simulation_frequency: float = 15.0
    """[Hz] integration rate of the ego and the traffic, a whole multiple of ``policy_frequency``
    (highway-env's default, which the paper builds on): the action is held over the substeps, and
    collisions, leaving the road and arrival are checked at every substep. The planner keeps the
    paper's ``f`` with dt = 0.2 s, which is then a model of the simulator, not the simulator
    itself; ``simulation_frequency=5`` makes them one (the setting before 2026-12)."""
    time_limit: Mapping[str, float] = field(default_factory=lambda: {
        "straight": 20.0, "merge": 30.0, "roundabout": 35.0, "intersection": 25.0})
    """[s] episode truncation per scenario (not given in the paper; set so that a 9 m/s drive
    reaches the farthest goal with ~30% spare)."""
    traffic_density: float = 1.0
    """Multiplies every scenario's random traffic count; 0 gives empty roads."""
    behaviour: BehaviourRanges = BehaviourRanges()
    """Per-vehicle IDM / MOBIL parameter ranges."""
    arrival_radius: float = 1.5  # [m] paper
    max_vehicles: int = 10
    """Rows of the kinematics observation, ego included (paper: 10)."""
    perception_range: float = 100.0  # [m] vehicles farther than this are absent
    position_scale: float = 100.0  # [m] kinematics x, y and the goal are divided by this
    speed_scale: float = 20.0  # [m/s] kinematics vx, vy are divided by this
    image_size: int = 80  # [px] paper: 80 x 80
    image_scale: float = 1.0  # [m/px] an 80 m x 80 m view, ego-centred, world-axis aligned
    max_accel: float = 5.0  # [m/s^2] |a| bound of the low-level action (paper's a_max)
    max_steer: float = math.pi / 3  # [rad] |delta| bound (paper's delta_max)
    reward: RewardConfig = RewardConfig()
    meta_action: MetaActionConfig = MetaActionConfig()
    """Gains of the meta-action model ``g`` (``holo_env.meta_actions``)."""

    def __post_init__(self):
        unknown = [s for s in self.scenarios if s not in SCENARIOS]
        if unknown or not self.scenarios:
            raise ValueError(f"EnvConfig.scenarios: unknown or empty {list(self.scenarios)}; "
                             f"valid names are {list(SCENARIOS)}")
        if self.scenario_weights is not None:
            if len(self.scenario_weights) != len(self.scenarios) or min(self.scenario_weights) < 0 \
                    or sum(self.scenario_weights) <= 0:
                raise ValueError(f"EnvConfig.scenario_weights: expected {len(self.scenarios)} "
                                 f"non-negative weights with a positive sum, got {self.scenario_weights}")
        missing = [s for s in self.scenarios if s not in self.time_limit]
        if missing:
            raise ValueError(f"EnvConfig.time_limit: no limit for {missing}")
        for name in ("policy_frequency", "arrival_radius", "perception_range", "position_scale",
                     "speed_scale", "image_scale", "max_accel", "max_steer"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EnvConfig.{name} must be > 0, got {getattr(self, name)}")
        ratio = self.simulation_frequency / self.policy_frequency if self.policy_frequency > 0 else 0.0
        if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(f"EnvConfig.simulation_frequency must be a whole multiple (>= 1) of "
                             f"policy_frequency={self.policy_frequency}, got {self.simulation_frequency}")
        if self.traffic_density < 0:
            raise ValueError(f"EnvConfig.traffic_density must be >= 0, got {self.traffic_density}")
        if self.max_vehicles < 1 or self.image_size < 8:
            raise ValueError("EnvConfig: max_vehicles must be >= 1 and image_size >= 8")

    @property
    def dt(self) -> float:
        """[s] control period (the planner's model step)."""
        return 1.0 / self.policy_frequency

    @property
    def substeps(self) -> int:
        """Simulation steps per control step (3 at 15 Hz under 5 Hz control)."""
        return int(round(self.simulation_frequency / self.policy_frequency))

    @property
    def simulation_dt(self) -> float:
        """[s] integration step of the simulator."""
        return self.dt / self.substeps

    @classmethod
    def from_kwargs(cls, base: "EnvConfig | None" = None, **kwargs: Any) -> "EnvConfig":
        """Build a config from keyword overrides, naming any key that is not a field.

        ``scenarios`` may be a sequence of names or a mapping name -> weight.
        """
        valid = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - valid)
        if unknown:
            raise ValueError(f"Unknown config key(s) {unknown}; valid keys are {sorted(valid)}")
        scenarios = kwargs.get("scenarios")
        if isinstance(scenarios, str):
            kwargs["scenarios"] = (scenarios,)
        elif isinstance(scenarios, Mapping):
            kwargs["scenarios"] = tuple(scenarios)
            kwargs["scenario_weights"] = tuple(float(w) for w in scenarios.values())
        elif scenarios is not None:
            kwargs["scenarios"] = tuple(scenarios)
        for key, sub in (("reward", RewardConfig), ("behaviour", BehaviourRanges),
                         ("meta_action", MetaActionConfig)):
            if isinstance(kwargs.get(key), Mapping):
                sub_valid = {f.name for f in fields(sub)}
                bad = sorted(set(kwargs[key]) - sub_valid)
                if bad:
                    raise ValueError(f"Unknown {key} key(s) {bad}; valid keys are {sorted(sub_valid)}")
                kwargs[key] = sub(**kwargs[key])
        if isinstance(kwargs.get("time_limit"), Mapping):
            kwargs["time_limit"] = {**(base or cls()).time_limit, **kwargs["time_limit"]}
        return replace(base or cls(), **kwargs)
