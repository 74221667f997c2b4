"""The named planner setups: the paper's settings field by field, ours as its extensions, overrides."""

from dataclasses import fields

import pytest

from agents.planning.driving_cost import DrivingCostConfig
from agents.planning.mppi import MPPIConfig
from agents.planning.setup import (ALL, EXTENSIONS, LEFT_OUT, OUR_EXTENSIONS, OURS, PAPER, SETUPS, PlannerSetup,
                                   resolve_setup, with_extension, without)
from holo_env.limits import LIMITS
from holo_env.meta_actions import MetaActionConfig


def test_paper_is_the_paper_s_algorithm_and_cost_field_by_field():
    mppi, cost = PAPER.mppi, PAPER.cost
    # Algorithm 1 and the experiments section: K = 1000, H = 8, Sigma = diag(0.8^2, 0.157^2), lambda = 0.01
    assert (mppi.samples, mppi.horizon, mppi.noise_std, mppi.temperature) == (1000, 8, (0.8, 0.157), 0.01)
    assert (mppi.control_low, mppi.control_high) == (LIMITS.control_low, LIMITS.control_high)
    # no extension: no fixed samples, no rate term, the closest lane for g
    assert (mppi.brake_levels, mppi.meta_action_samples, mppi.rate_weight, mppi.goal_branch_at_forks) == ((), (), 0.0,
                                                                                                          False)
    # the driving cost: w_v = w_a = w_delta = w_lat = 0.1, w_off = w_col = 100, v* = 9, linear terminal, weight 1
    assert (cost.w_speed, cost.w_accel, cost.w_steer, cost.w_lateral) == (0.1, 0.1, 0.1, 0.1)
    assert (cost.w_offroad, cost.w_collision, cost.target_speed) == (100.0, 100.0, 9.0)
    assert (cost.terminal, cost.w_terminal, cost.neighbour_prediction, cost.goal_distance, cost.w_goal_lane) == (
        "linear", 1.0, "constant_velocity", "euclidean", 0.0)
    # the planner's g is the env's: a_max both ways
    assert PAPER.g_max_speedup is None and PAPER.meta_action(MetaActionConfig()) == MetaActionConfig()
    # every field at its dataclass default, which are the paper's (one departure, documented in
    # agents/planning/mppi.py: the prior itself is one of the K samples)
    assert PAPER == PlannerSetup() and PAPER.mppi == MPPIConfig() and PAPER.cost == DrivingCostConfig()
    assert PAPER.differences() == {} and mppi.include_prior


def test_ours_is_the_paper_with_the_extensions_the_ablation_kept_and_nothing_else():
    assert set(OUR_EXTENSIONS) == set(EXTENSIONS) - set(LEFT_OUT) and set(LEFT_OUT) == {"goal branch at forks"}
    expected = {}
    for extension in OUR_EXTENSIONS:
        expected.update(PAPER.with_overrides(EXTENSIONS[extension]).differences())
    assert OURS.differences() == expected
    assert OURS == resolve_setup() == SETUPS["ours"]  # the default
    assert ALL == with_extension("goal branch at forks", OURS) and not OURS.mppi.goal_branch_at_forks
    for extension in EXTENSIONS:  # removing one and adding one are inverses around the presets
        keys = ALL.differences().keys()
        assert without(extension, ALL).differences().keys() == keys - with_extension(extension).differences().keys()
        assert with_extension(extension, without(extension, ALL)) == ALL
    assert OURS.meta_action(MetaActionConfig()).max_speedup == OURS.g_max_speedup == 2.0


def test_an_override_changes_exactly_the_field_it_names():
    for text, key, value in [("mppi.rate_weight=0.3", "rate_weight", 0.3), ("mppi.horizon=12", "horizon", 12),
                             ("mppi.meta_action_samples=LANE_LEFT,4", "meta_action_samples", (0, 4)),
                             ("mppi.goal_branch_at_forks=true", "goal_branch_at_forks", True)]:
        changed = PAPER.with_overrides([text])
        assert getattr(changed.mppi, key) == value
        assert [f.name for f in fields(MPPIConfig) if getattr(changed.mppi, f.name) != getattr(PAPER.mppi, f.name)] \
            == [key] and changed.cost == PAPER.cost and changed.name == f"paper, {text}"
    cost = OURS.with_overrides(["cost.w_goal_lane=2"])
    assert cost.cost.w_goal_lane == 2.0 and cost.mppi == OURS.mppi and cost.digest != OURS.digest
    assert OURS.with_overrides(["g_max_speedup=none"]).g_max_speedup is None


def test_the_digest_names_the_settings_not_the_name():
    assert PAPER.digest == PlannerSetup(name="other").digest
    assert ALL.digest == PAPER.with_overrides([f"{k}={v}" for k, v in [
        ("mppi.brake_levels", "1,0.5,0.25"), ("mppi.meta_action_samples", "LANE_LEFT,2,4"),
        ("mppi.meta_action_sites", "junctions"), ("mppi.goal_branch_at_forks", "yes"), ("mppi.rate_weight", "0.5"),
        ("cost.neighbour_prediction", "lanes"), ("cost.w_goal_lane", "1"), ("cost.goal_distance", "road_forks"),
        ("g_max_speedup", "2")]]).digest
    assert len({s.digest for s in (PAPER, OURS, without("bounded g"), with_extension("bounded g"))}) == 4


@pytest.mark.parametrize("bad, match", [("mppi.nope=1", "unknown setup field 'mppi.nope'"),
                                        ("rate_weight=1", "unknown setup field"),
                                        ("mppi=1", "is a section"),
                                        ("mppi.rate_weight", "field=value"),
                                        ("mppi.rate_weight=-1", "rate_weight"),
                                        ("mppi.horizon=1.5", "horizon"),
                                        ("mppi.meta_action_samples=LEFT", "not a meta-action"),
                                        ("mppi.goal_branch_at_forks=maybe", "true or false"),
                                        ("cost.terminal=cubic", "terminal"),
                                        ("g_max_speedup=0", "g_max_speedup")])
def test_a_bad_override_names_the_problem(bad, match):
    with pytest.raises(ValueError, match=match):
        PAPER.with_overrides([bad])


def test_an_unknown_preset_names_the_presets():
    with pytest.raises(ValueError, match="paper, ours"):
        resolve_setup("fast")
    with pytest.raises(TypeError):
        resolve_setup(3)


def test_the_ablation_report_lists_each_run_in_one_row(tmp_path):
    import json

    from benchmarks.ablation import render

    for suffix in ("all", "paper"):
        folder = tmp_path / f"mppi_{suffix}"
        folder.mkdir()
        records = [{"method": "MPPI", "scenario": s, "episode": i, "seed": i, "cost": "linear:1", "model": "",
                    "success": i % 2 == 0, "effort": 1.0, "comfort": 0.5, "sampler_seed": 0, "settings": suffix}
                   for s in ("straight", "merge", "roundabout", "intersection") for i in range(4)]
        (folder / "episodes.jsonl").write_text("\n".join(map(json.dumps, records)))
        sessions = [{"command": "c", "episodes_run": 8, "wall_time_s": 45, "commit": "abc", "cpu": "CPU", "workers": 1,
                     "finished": "t", "models": {}}] * 2
        (folder / "sessions.jsonl").write_text("\n".join(map(json.dumps, sessions)))
    report = render(tmp_path, ["MPPI"], 0.5, 0.1, "cmd")
    assert "| MPPI | all extensions |" in report and "| 16 | 1.5 | `abc` | CPU |" in report
    assert report.count("| MPPI | paper |") == 1 and "## The runs" in report  # one row per run
