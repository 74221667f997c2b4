"""Named planner setups: everything the MPPI planners plan with, in one frozen value.

A ``PlannerSetup`` holds the solver's settings (``MPPIConfig``), the driving cost
(``DrivingCostConfig``) and the planner-side settings of the meta-action model ``g`` (what
HOLO-MPPI's prior roll-out and the held meta-action samples use; the env's own ``g``, which other
agents act through, is never changed by a planner setup). Two presets are defined once, here:

- ``"paper"``: the paper's algorithm and cost, exactly (every field at its default);
- ``"ours"``: our measured best, the paper plus the extensions that earned their place in the
  ablation (``benchmarks/results/ablation.md``; ``docs/planning.md`` says what each does and why).

``EXTENSIONS`` are every extension the ablation measures, ``ALL`` the paper with all of them (where
the ablation removes each from), ``OUR_EXTENSIONS`` the ones ``"ours"`` keeps.

Any field can be overridden by its dotted name, ``"mppi.rate_weight=0.3"``
(``PlannerSetup.with_overrides``, ``resolve_setup``, ``benchmarks.evaluate --set``). A setup's
``digest`` names its resolved settings: two setups with the same settings have the same digest
whatever they are called, and a field added later at the paper's value leaves every digest as it was.
"""

from __future__ import annotations

import hashlib
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace

from agents.cli import dotted_fields, to_text, value_at, with_text
from agents.planning.driving_cost import DrivingCostConfig
from agents.planning.mppi import MPPIConfig
from holo_env.meta_actions import MetaAction, MetaActionConfig
from holo_env.validation import check_real


@dataclass(frozen=True)
class PlannerSetup:
    """The settings of the MPPI planners (``MPPIRefiner``, ``MPPIPolicy``, ``HoloMPPI``, ``MPPIAction``);
    the defaults are the paper's. ``name`` labels it in reports and is not a setting."""

    mppi: MPPIConfig = MPPIConfig()
    cost: DrivingCostConfig = DrivingCostConfig()
    # [m/s^2] the planner's g bounds a > 0 by this (None: the env's g, the paper's a_max), braking still
    # at a_max: FASTER at a_max makes samples around it jerky; the env's g is left as the paper's
    g_max_speedup: float | None = None
    name: str = field(default="custom", compare=False)

    def __post_init__(self):
        if self.g_max_speedup is not None:
            check_real("PlannerSetup", "g_max_speedup", self.g_max_speedup, 0.0, low_open=True)
        check_numbers(self)

    def meta_action(self, env_config: MetaActionConfig) -> MetaActionConfig:
        """The planner's ``g``: the env's ``env_config`` with this setup's planner-side settings (the
        bound on acceleration only ever tightens the env's)."""
        if self.g_max_speedup is None:
            return env_config
        return replace(env_config, max_speedup=min(env_config.max_speedup, float(self.g_max_speedup)))

    @staticmethod
    def field_names() -> list[str]:
        """The dotted names an override can set, in field order."""
        return [key for key, _, f, _ in dotted_fields(PlannerSetup()) if f.compare and key not in NOT_SETTABLE]

    def overrides(self) -> list[str]:
        """``"field=value"`` overrides that give this setup from the paper's (``with_overrides``' inverse)."""
        return [f"{key}={to_text(value)}" for key, value in self.differences().items()]

    def differences(self) -> dict[str, object]:
        """``{dotted field: value}`` of every setting that differs from the paper's, in field order."""
        return dict(_differences(self, PlannerSetup(), ""))

    @property
    def digest(self) -> str:
        """12 hex digits naming the resolved settings (``settings_digest`` of ``differences``)."""
        return settings_digest(self.differences())

    def with_overrides(self, overrides: typing.Iterable[str] = (), name: str | None = None) -> PlannerSetup:
        """This setup with ``"section.field=value"`` overrides (``"mppi.rate_weight=0.3"``,
        ``"mppi.meta_action_samples=LANE_LEFT,LANE_RIGHT"``, ``"g_max_speedup=none"``), named ``name``
        (default: this name followed by the overrides). Each value is read as its field's type
        (``agents.cli.from_text``); a bad key or value raises ``ValueError`` naming the valid choices."""
        overrides = list(overrides)
        setup = self
        for text in overrides:
            key, sep, value = text.partition("=")
            if not sep:
                raise ValueError(f"a setup override is 'field=value' (e.g. mppi.rate_weight=0.3), got {text!r}")
            key, value = key.strip(), value.strip()
            if key in NOT_SETTABLE:
                raise ValueError(f"setup field {key!r} is not the planner's to set: it follows {NOT_SETTABLE[key]}")
            if key == "mppi.meta_action_samples":  # a meta-action by name or index
                value = _meta_action_indices(key, value)
            setup = with_text(setup, key, value, "setup")
        label = name if name is not None else ", ".join([self.name, *overrides]) if overrides else self.name
        return replace(setup, name=label)


# The range of every number of a setup (beyond what MPPIConfig and DrivingCostConfig check
# themselves): finite, and within what a planner can mean. A weight above WEIGHT_MAX swamps every
# other term and overflows float32 costs (1e308 is inf there); NaN passes a bare `x < 0` test.
WEIGHT_MAX = 1e6
NUMBER_RANGES: dict[str, tuple[float, float, bool]] = {  # dotted field: (low, high, low open)
    "mppi.horizon": (1, 200, False), "mppi.samples": (1, 100_000, False), "mppi.noise_std": (0.0, 100.0, False),
    "mppi.temperature": (0.0, WEIGHT_MAX, True), "mppi.rate_weight": (0.0, WEIGHT_MAX, False),
    "mppi.brake_levels": (0.0, 1.0, True),
    "cost.w_speed": (0.0, WEIGHT_MAX, False), "cost.target_speed": (0.0, 50.0, False),
    "cost.w_accel": (0.0, WEIGHT_MAX, False), "cost.w_steer": (0.0, WEIGHT_MAX, False),
    "cost.w_lateral": (0.0, WEIGHT_MAX, False), "cost.w_offroad": (0.0, WEIGHT_MAX, False),
    "cost.w_collision": (0.0, WEIGHT_MAX, False), "cost.w_terminal": (0.0, WEIGHT_MAX, False),
    "cost.arrival_radius": (0.0, 1000.0, True), "cost.dt": (0.0, 10.0, True),
    "cost.neighbour_braking": (0.0, 50.0, False), "cost.w_goal_lane": (0.0, WEIGHT_MAX, False),
}


def check_numbers(setup: PlannerSetup) -> None:
    """``ValueError`` naming the field (``PlannerSetup.mppi.noise_std``), its range and the value unless
    every number of ``NUMBER_RANGES`` is finite and in its range (each element of a tuple)."""
    for key, (low, high, low_open) in NUMBER_RANGES.items():
        value = value_at(setup, key)
        for item in value if isinstance(value, tuple) else (value,):
            check_real("PlannerSetup", key, item, low, high, low_open=low_open)


def _differences(value, default, prefix: str):
    hints = typing.get_type_hints(type(value))
    for f in fields(value):
        if not f.compare:
            continue
        mine, theirs = getattr(value, f.name), getattr(default, f.name)
        if is_dataclass(mine):
            yield from _differences(mine, theirs, f"{prefix}{f.name}.")
        elif mine != theirs:
            yield prefix + f.name, _typed(hints[f.name], mine)


def _typed(hint, value):
    """``value`` as its field's type holds it: an int given to a float field is that float (``1`` and
    ``1.0`` are one setting, so one digest)."""
    floats = hint is float or float in typing.get_args(hint)
    if isinstance(value, (tuple, list)):
        return tuple(_typed(float if float in typing.get_args(hint) else None, v) for v in value)
    if floats and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


# fields a setup holds but does not decide: the env sets the model's step, the arrival radius and
# the control box (MPPIRefiner follows the env), --costs / a cost setting the terminal form and
# weight, and the device and dtype are the machine's
NOT_SETTABLE = {"cost.dt": "the env's control period", "cost.arrival_radius": "the env's arrival radius",
                "mppi.control_low": "the env's action space", "mppi.control_high": "the env's action space",
                "cost.terminal": "the cost setting (benchmarks.evaluate --costs form:w_term)",
                "cost.w_terminal": "the cost setting (benchmarks.evaluate --costs form:w_term)",
                "mppi.device": "benchmarks.evaluate --device", "mppi.dtype": "the solver's dtype"}


def _meta_action_indices(key: str, text: str) -> str:
    """``text``'s meta-actions, each by name (``LANE_LEFT``) or index, as indices."""
    try:
        return ",".join(str(int(MetaAction[w.upper()]) if not w.isdigit() else int(MetaAction(int(w))))
                        for w in text.replace(" ", ",").split(",") if w)
    except (KeyError, ValueError):
        raise ValueError(f"setup override {key}={text}: not a meta-action: {text!r} (one of "
                         f"{', '.join(a.name for a in MetaAction)})") from None


# The extensions, each a field of the paper's setup set to our value: the ablation (benchmarks.ablation)
# removes each alone from all of them and adds each alone to "paper".
EXTENSIONS: dict[str, tuple[str, ...]] = {
    "lane prediction": ("cost.neighbour_prediction=lanes",),
    "goal-lane term": ("cost.w_goal_lane=1.0",),
    "road distance": ("cost.goal_distance=road_forks",),
    "brake samples": ("mppi.brake_levels=1.0,0.5,0.25",),
    "meta-action samples": ("mppi.meta_action_samples=LANE_LEFT,LANE_RIGHT,SLOWER", "mppi.meta_action_sites=junctions"),
    "goal branch at forks": ("mppi.goal_branch_at_forks=true",),
    "control rate weight": ("mppi.rate_weight=0.5",),
    "bounded g": ("g_max_speedup=2.0",),
}

# What the ablation's rule took out of "ours" (an extension whose removal costs nothing measurable for
# both methods), and the measurement (benchmarks/results/ablation.md): the field stays, off.
LEFT_OUT = {"goal branch at forks": "removed from all extensions: MPPI +0.0 [-0.7, +0.7], HOLO-MPPI +0.7 [-0.7, +2.3] "
                                    "points of success, effort and comfort within 2%"}
OUR_EXTENSIONS = tuple(e for e in EXTENSIONS if e not in LEFT_OUT)

PAPER = PlannerSetup(name="paper")
ALL = PAPER.with_overrides([o for extension in EXTENSIONS.values() for o in extension], name="all extensions")
OURS = PAPER.with_overrides([o for extension in OUR_EXTENSIONS for o in EXTENSIONS[extension]], name="ours")
SETUPS: dict[str, PlannerSetup] = {"paper": PAPER, "ours": OURS}
DEFAULT_SETUP = "ours"


def settings_digest(settings: dict[str, object]) -> str:
    """12 hex digits naming ``{dotted name: value}`` settings, in any order; ``{}`` (the paper's) included."""
    text = ";".join(f"{key}={to_text(value)}" for key, value in sorted(settings.items()))
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def resolve_setup(setup: str | PlannerSetup = DEFAULT_SETUP, overrides: typing.Iterable[str] = ()) -> PlannerSetup:
    """A preset by name (``SETUPS``) or a ``PlannerSetup`` as given, with ``overrides`` applied."""
    if isinstance(setup, str):
        if setup not in SETUPS:
            raise ValueError(f"unknown planner setup {setup!r}; the presets are {', '.join(SETUPS)}")
        setup = SETUPS[setup]
    elif not isinstance(setup, PlannerSetup):
        raise TypeError(f"setup must be a preset name ({', '.join(SETUPS)}) or a PlannerSetup, got {setup!r}")
    return setup.with_overrides(overrides)


def without(extension: str, setup: PlannerSetup = OURS) -> PlannerSetup:
    """``setup`` with one of ``EXTENSIONS`` set back to the paper's values."""
    keys = [o.partition("=")[0] for o in EXTENSIONS[extension]]
    return setup.with_overrides([f"{key}={to_text(value_at(PAPER, key))}" for key in keys], name=f"{setup.name} without {extension}")


def with_extension(extension: str, setup: PlannerSetup = PAPER) -> PlannerSetup:
    """``setup`` with one of ``EXTENSIONS`` added."""
    return setup.with_overrides(EXTENSIONS[extension], name=f"{setup.name} + {extension}")
