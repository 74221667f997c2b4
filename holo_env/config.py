"""Configuration of the driving env: one frozen dataclass, the paper's values as defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

from holo_env.limits import LIMITS
from holo_env.meta_actions import MetaActionConfig
from holo_env.traffic import BehaviourRanges, PaperTraffic
from holo_env.validation import check_int, check_real, is_real

SCENARIOS = ("straight", "merge", "roundabout", "intersection")
# Held-out scenario types: registered IDs of their own and ``holo/Unseen-v0``, never in
# ``SCENARIOS``, so the default draw (``holo/MultiScenario-v0``), training and the benchmarks never see them.
UNSEEN_SCENARIOS = ("tjunction", "exit", "lane_drop")
# [s] their time limits on both profiles (the same layouts and ego speeds on each): the T-junction
# the Intersection's (farthest goal ~110 m); the exit ~210 m at 6 m/s; the lane drop ~180 m behind the
# slowest leader (4 m/s, BehaviourRanges.target_speed), which one lane left after the drop cannot pass
UNSEEN_TIME_LIMITS = {"tjunction": 25.0, "exit": 35.0, "lane_drop": 45.0}
MAX_TRAFFIC_DENSITY = 10.0  # see EnvConfig.__post_init__
TRAFFIC_PROFILES = ("default", "paper")  # see EnvConfig.traffic_profile
# [s] the default profile's time limits (not given in the paper; ~30% spare at 9 m/s was the
# intent, but the Intersection's 25 s is ~130% spare over its farthest goal, ~97 m)
DEFAULT_TIME_LIMITS = {"straight": 20.0, "merge": 30.0, "roundabout": 35.0, "intersection": 25.0}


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

    def __post_init__(self):
        # The weights may take any sign (reward shaping is the user's call), but a NaN or an inf
        # would poison every return it touches.
        for name in ("arrival", "accident", "speed", "lane", "control"):
            check_real("RewardConfig", name, getattr(self, name))
        for name in ("speed_reference", "lane_scale"):  # divisors
            check_real("RewardConfig", name, getattr(self, name), 0.0, math.inf, low_open=True)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that shapes an episode. Unknown keys are rejected by ``EnvConfig.from_kwargs``.

    Scenario sampling: ``scenarios`` names the scenarios ``reset`` draws from, either a sequence
    (uniform) or a mapping name -> weight.

    Every field (and those of ``reward``, ``behaviour`` and ``meta_action``) is checked when the
    config is built, hence at ``gym.make``: a value out of its range, NaN or inf raises
    ``ValueError`` naming the field, the value and the valid range.
    """

    scenarios: tuple[str, ...] = SCENARIOS
    """Scenarios drawn at each reset (uniformly unless ``scenario_weights`` is given)."""
    scenario_weights: tuple[float, ...] | None = None
    """Relative probability of each entry of ``scenarios``; ``None`` is uniform."""
    policy_frequency: float = 1.0 / LIMITS.control_period
    """[Hz] control period 0.2 s (paper): one env step, one action. In [1, 200]."""
    simulation_frequency: float = 15.0
    """[Hz] integration rate of the ego and the traffic, a whole multiple of ``policy_frequency``
    (highway-env's default, which the paper builds on): the action is held over the substeps, and
    collisions, leaving the road and arrival are checked at every substep. The planner keeps the
    paper's ``f`` with dt = 0.2 s, which is then a model of the simulator, not the simulator
    itself; ``simulation_frequency=5`` makes them one (the setting before 2026-12). In [5, 200]."""
    traffic_profile: str = "default"
    """Which traffic the scenarios build (``holo_env.traffic``): ``"default"``, this project's
    since its start (every result before the paper profile is on it), or ``"paper"``, highway-env's envs
    at the paper's speeds: continuous inflow, an Intersection challenger, priority-only yielding,
    highway-env's IDM / MOBIL, its section lengths and time limits (``paper_traffic``)."""
    time_limit: Mapping[str, float] | None = None
    """[s] episode truncation per scenario; ``None`` (resolved at construction) is the profile's:
    ``DEFAULT_TIME_LIMITS`` (20 / 30 / 35 / 25 s) or ``PaperTraffic.time_limits``. At least one
    control step; a partial mapping overrides only the scenarios it names."""
    traffic_density: float = 1.0
    """Multiplies every scenario's random traffic count, in [0, 10]; 0 gives empty roads (the roads
    are full at about 3-10, above which reset only spends longer failing to place vehicles). On the
    paper profile it scales the initial count and the inflow rate."""
    behaviour: BehaviourRanges = BehaviourRanges()
    """Per-vehicle IDM / MOBIL parameter ranges of the default profile (the paper profile's are in
    ``paper_traffic``)."""
    paper_traffic: PaperTraffic = PaperTraffic()
    """The paper profile's values (used only with ``traffic_profile="paper"``)."""
    arrival_radius: float = LIMITS.arrival_radius  # [m] paper
    max_vehicles: int = 10
    """Rows of the kinematics observation, ego included (paper: 10)."""
    perception_range: float = 100.0  # [m] vehicles farther than this are absent
    position_scale: float = 100.0  # [m] kinematics x, y and the goal are divided by this
    speed_scale: float = 20.0  # [m/s] kinematics vx, vy are divided by this
    image_size: int = 80  # [px] paper: 80 x 80
    image_scale: float = 1.0  # [m/px] an 80 m x 80 m view, ego-centred, world-axis aligned
    max_accel: float = LIMITS.max_accel  # [m/s^2] |a| bound of the low-level action (paper's a_max)
    max_steer: float = LIMITS.max_steer  # [rad] |delta| bound (paper's delta_max)
    reward: RewardConfig = RewardConfig()
    meta_action: MetaActionConfig = MetaActionConfig()
    """Gains of the meta-action model ``g`` (``holo_env.meta_actions``)."""

    def __post_init__(self):
        # Every field is checked here, so a bad value fails at ``gym.make`` naming itself instead of
        # deep in a reset or a step (NaN counts, hanging spawn loops, truncation at step 1).
        if self.traffic_profile not in TRAFFIC_PROFILES:
            raise ValueError(f"EnvConfig.traffic_profile: unknown profile {self.traffic_profile!r}; "
                             f"valid names are {list(TRAFFIC_PROFILES)}")
        if not isinstance(self.paper_traffic, PaperTraffic):
            raise ValueError(f"EnvConfig.paper_traffic must be a PaperTraffic, got {self.paper_traffic!r}")
        if self.time_limit is None:  # the profile's limits (frozen: set once, here)
            object.__setattr__(self, "time_limit", self.profile_time_limits())
        unknown = [s for s in self.scenarios if s not in SCENARIOS + UNSEEN_SCENARIOS]
        if unknown or not self.scenarios:
            raise ValueError(f"EnvConfig.scenarios: unknown or empty {list(self.scenarios)}; "
                             f"valid names are {list(SCENARIOS + UNSEEN_SCENARIOS)}")
        # A held-out type's limit joins only the configs that draw it: those of the four keep their
        # mappings (and the records and tests that compare them) as they were.
        drawn_unseen = {s: UNSEEN_TIME_LIMITS[s] for s in self.scenarios
                        if s in UNSEEN_TIME_LIMITS and isinstance(self.time_limit, Mapping) and s not in self.time_limit}
        if drawn_unseen:
            object.__setattr__(self, "time_limit", {**self.time_limit, **drawn_unseen})
        if self.scenario_weights is not None:
            weights = self.scenario_weights
            if len(weights) != len(self.scenarios) or not all(is_real(w) and 0 <= w < math.inf for w in weights) \
                    or not 0 < sum(weights) < math.inf:
                raise ValueError(f"EnvConfig.scenario_weights: expected {len(self.scenarios)} finite "
                                 f"non-negative weights with a positive, finite sum, got {weights}")
        # [Hz] 1 <= policy_frequency <= simulation_frequency <= 200 keeps a step at <= 200 substeps
        # (~0.5 ms each); simulation_frequency >= 5 keeps the integration step <= 0.2 s (the paper's
        # dt), in which a vehicle at 10 m/s moves 2 m, less than a vehicle length, so the collision
        # test of each substep cannot step over another vehicle.
        check_real("EnvConfig", "policy_frequency", self.policy_frequency, 1.0, 200.0, unit="Hz")
        check_real("EnvConfig", "simulation_frequency", self.simulation_frequency, 5.0, 200.0, unit="Hz",
                   hint="simulation_frequency=5 makes the simulator the planner's 0.2 s model")
        ratio = self.simulation_frequency / self.policy_frequency
        if not (ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(f"EnvConfig.simulation_frequency must be a whole multiple (>= 1) of "
                             f"policy_frequency={self.policy_frequency}, got {self.simulation_frequency}")
        self._check_time_limit()
        # The builders ask for round(n * traffic_density) vehicles (n <= 12) and try each up to 10
        # times (holo_env.scenarios.base.spawn_traffic), so a reset costs O(traffic_density) even
        # once the roads are full (12 m min gap), which happens between 3 and 10: a density of 30
        # places no more vehicles than 10. At 10 a reset takes ~10 ms (max ~22 ms over 100 seeds
        # per scenario, vs ~1 ms at 1); at 1e6 it ran for minutes.
        check_real("EnvConfig", "traffic_density", self.traffic_density, 0.0, MAX_TRAFFIC_DENSITY,
                   hint="0 gives empty roads; the roads are full at about 3-10")
        for name in ("arrival_radius", "perception_range", "position_scale", "speed_scale", "max_accel"):
            check_real("EnvConfig", name, getattr(self, name), 0.0, math.inf, low_open=True)
        # The bicycle model takes tan(delta): past pi/2 the steering changes sign.
        check_real("EnvConfig", "max_steer", self.max_steer, 0.0, math.pi / 2, low_open=True, high_open=True,
                   unit="rad", high_label="pi/2")
        # [m/px] the static road layer is rasterised over the whole layout, (extent / scale)^2 pixels,
        # at the first reset on each new layout: at 0.25 (16x the pixels of the default 1 m/px) a
        # merge layout takes ~0.3 s, at 0.1 over 1 s. Above 10 m/px a vehicle is under a pixel.
        check_real("EnvConfig", "image_scale", self.image_scale, 0.25, 10.0, unit="m/px")
        # Rows beyond the ~30 vehicles the densest scenario holds (traffic_density=10) are always
        # zero; an image is image_size^2 bytes per observation (1 MiB at 1024).
        check_int("EnvConfig", "max_vehicles", self.max_vehicles, 1, 100)
        check_int("EnvConfig", "image_size", self.image_size, 8, 1024, unit="px")
        for name, expected in (("behaviour", BehaviourRanges), ("reward", RewardConfig),
                               ("meta_action", MetaActionConfig)):
            if not isinstance(getattr(self, name), expected):
                raise ValueError(f"EnvConfig.{name} must be a {expected.__name__} (or, through from_kwargs "
                                 f"and gym.make, a dict of its fields), got {getattr(self, name)!r}")

    def _check_time_limit(self) -> None:
        limits = self.time_limit
        if not isinstance(limits, Mapping):
            raise ValueError(f"EnvConfig.time_limit must be a mapping scenario -> seconds, e.g. "
                             f"{{'straight': 20.0}}, got {limits!r}")
        unknown = sorted(str(s) for s in limits if s not in SCENARIOS + UNSEEN_SCENARIOS)
        if unknown:
            raise ValueError(f"EnvConfig.time_limit: unknown scenario(s) {unknown}; valid names are "
                             f"{list(SCENARIOS + UNSEEN_SCENARIOS)}")
        missing = [s for s in self.scenarios if s not in limits]
        if missing:
            raise ValueError(f"EnvConfig.time_limit: no limit for {missing}")
        # max_steps = round(time_limit * policy_frequency): at least one control step, else every
        # episode is truncated at its first step.
        for name, seconds in limits.items():
            check_real("EnvConfig", f"time_limit[{name!r}]", seconds, 1.0 / self.policy_frequency, math.inf,
                       unit="s", low_label=f"1 / policy_frequency = {1.0 / self.policy_frequency:g}")

    def profile_time_limits(self) -> dict[str, float]:
        """[s] the time limits of this config's traffic profile (what ``time_limit=None`` gives)."""
        limits = self.paper_traffic.time_limits if self.traffic_profile == "paper" else dict(DEFAULT_TIME_LIMITS)
        # the held-out types this config draws (none for the four's configs: their limits as before)
        return {**limits, **{s: UNSEEN_TIME_LIMITS[s] for s in self.scenarios if s in UNSEEN_TIME_LIMITS}}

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
            # only numbers become floats: float("2") would let a string weight through
            kwargs["scenario_weights"] = tuple(float(w) if is_real(w) else w for w in scenarios.values())
        elif scenarios is not None:
            try:
                kwargs["scenarios"] = tuple(scenarios)
            except TypeError:
                raise ValueError(f"EnvConfig.scenarios must be a name, a list of names or a mapping name -> "
                                 f"weight (valid names {list(SCENARIOS + UNSEEN_SCENARIOS)}), got {scenarios!r}") from None
        for key, sub in (("reward", RewardConfig), ("behaviour", BehaviourRanges),
                         ("meta_action", MetaActionConfig)):
            if isinstance(kwargs.get(key), Mapping):
                sub_valid = {f.name for f in fields(sub)}
                bad = sorted(set(kwargs[key]) - sub_valid)
                if bad:
                    raise ValueError(f"Unknown {key} key(s) {bad}; valid keys are {sorted(sub_valid)}")
                kwargs[key] = sub(**kwargs[key])
        if isinstance(kwargs.get("paper_traffic"), Mapping):
            kwargs["paper_traffic"] = _paper_traffic_from_mapping(kwargs["paper_traffic"])
        base = base or cls()
        if "time_limit" not in kwargs or isinstance(kwargs["time_limit"], Mapping):
            # A base that kept its profile's limits takes the new profile's (a partial mapping
            # then overrides the scenarios it names); limits the user set are kept.
            profile_limits = base.time_limit == base.profile_time_limits()
            limits = dict(base.time_limit)
            if profile_limits and ("traffic_profile" in kwargs or "paper_traffic" in kwargs):
                limits = replace(base, time_limit=None, **{k: kwargs[k] for k in ("traffic_profile", "paper_traffic")
                                                           if k in kwargs}).time_limit
            kwargs["time_limit"] = {**limits, **(kwargs.get("time_limit") or {})}
        return replace(base, **kwargs)


def _paper_traffic_from_mapping(values: Mapping) -> PaperTraffic:
    """``PaperTraffic`` from a dict (``gym.make(..., paper_traffic={...})``); scenario entries may be dicts."""
    from holo_env.traffic import ScenarioTraffic

    valid = {f.name for f in fields(PaperTraffic)}
    bad = sorted(set(values) - valid)
    if bad:
        raise ValueError(f"Unknown paper_traffic key(s) {bad}; valid keys are {sorted(valid)}")
    values = dict(values)
    default = PaperTraffic()
    for name in ("straight", "merge", "roundabout", "intersection"):
        if isinstance(values.get(name), Mapping):
            sub_valid = {f.name for f in fields(ScenarioTraffic)}
            sub_bad = sorted(set(values[name]) - sub_valid)
            if sub_bad:
                raise ValueError(f"Unknown paper_traffic.{name} key(s) {sub_bad}; valid keys are {sorted(sub_valid)}")
            sub = dict(values[name])
            if isinstance(sub.get("behaviour"), Mapping):
                sub["behaviour"] = replace(getattr(default, name).behaviour, **sub["behaviour"])
            values[name] = replace(getattr(default, name), **sub)
    return replace(default, **values)
