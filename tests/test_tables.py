import subprocess
import sys
from math import comb

import numpy as np
import pytest

import holo_env
from benchmarks.records import SWEEP
from benchmarks.tables import TABLE_I_NOTE, TABLE_II_NOTE, best_bias, summarise, sweep_table


def record(method, model, success, episode=0, cost="-", scenario="merge", effort=1.0, comfort=0.5):
    return {"method": method, "model": model, "scenario": scenario, "episode": episode, "cost": cost,
            "success": success, "effort": effort, "comfort": comfort, "step_ms": [1.0]}


def row(table: str, method: str) -> list[str]:
    """The cells of ``method``'s row of a markdown table."""
    line = next(line for line in table.splitlines() if line.startswith(f"| {method} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_table_one_success_spread_over_models_effort_and_comfort_over_episodes():
    # MPPI: one "model" (""), efforts 0.2 and 0.6 over its episodes
    records = [record("MPPI", "", True, 0, "linear:1", effort=0.2, comfort=0.1),
               record("MPPI", "", False, 1, "linear:1", effort=0.6, comfort=0.3)]
    # a prior with two models of the same mean effort: ± 0 over models, ± 1.15 over episodes
    records += [record("Prior", "a.zip", True, 0, effort=1.0, comfort=2.0),
                record("Prior", "a.zip", True, 1, effort=3.0, comfort=2.0),
                record("Prior", "b.zip", True, 0, effort=1.0, comfort=4.0),
                record("Prior", "b.zip", False, 1, effort=3.0, comfort=4.0)]
    table = summarise(records)
    # MPPI: no success ± (one model); effort 0.4 ± std(0.2, 0.6) = 0.28, comfort 0.2 ± 0.14
    assert "| overall | MPPI | 1 | 2 | 50.0 | 0.40 ± 0.28 | 0.20 ± 0.14 |" in table
    # Prior: success 100 % and 50 % per model: 75 ± 35.4 over models; effort 1, 3, 1, 3: 2 ± 1.15;
    # comfort 2, 2, 4, 4: 3 ± 1.15 (over the two models' means it would be 3 ± 1.41)
    assert "| overall | Prior | 2 | 4 | 75.0 ± 35.4 | 2.00 ± 1.15 | 3.00 ± 1.15 |" in table
    # one episode: no spread to give
    assert "| overall | MPPI | 1 | 1 | 100.0 | 0.20 | 0.10 |" in summarise(records[:1])
    assert TABLE_I_NOTE in table and "over the models" in TABLE_I_NOTE and "over the row's episodes" in TABLE_I_NOTE


def expected_max_excess(n: int, p: float, k: int) -> float:
    """``E[max of k Binomial(n, p) / n] - p`` in points, exactly."""
    cdf = np.cumsum([comb(n, x) * p**x * (1 - p) ** (n - x) for x in range(n + 1)])
    below = np.concatenate([[0.0], cdf[:-1]])
    return 100 * (float(np.sum((cdf**k - below**k) * np.arange(n + 1) / n)) - p)


def sweep_records(models: int, rates: list[float], episodes: int = 25, seed: int = 0) -> list[dict]:
    """HOLO-MPPI records of ``models`` models at the first ``len(rates)`` settings of ``SWEEP``,
    ``episodes`` per scenario, each success drawn independently at its setting's rate."""
    rng = np.random.default_rng(seed)
    return [record("HOLO-MPPI", f"m{m}", bool(rng.random() < rate), i, cost, scenario)
            for m in range(models) for scenario in holo_env.SCENARIOS for i in range(episodes)
            for cost, rate in zip(SWEEP, rates)]


def test_the_bias_of_best_of_six_equal_settings_is_the_max_of_six_binomials():
    n = 25 * len(holo_env.SCENARIOS)
    expected = expected_max_excess(n, 0.7, 6)
    assert expected == pytest.approx(5.73, abs=0.01)  # about 1.25 standard errors of 4.6 points
    table = sweep_table(sweep_records(16, [0.7] * 6))
    cells = row(table, "HOLO-MPPI")
    assert cells[:3] == ["HOLO-MPPI", "16", str(16 * n)]
    bias = float(cells[-1])
    # the estimate errs low by about 1 point at equal settings (best_bias's docstring: 4.7-4.9 for
    # 5.7), with a spread of ~0.3 (sd) left after averaging over 16 models: 4.2-5.1 over ten seeds
    # of these records
    assert expected - 2.0 < bias < expected + 0.5
    assert TABLE_II_NOTE in table and "best's bias" in table


def test_the_bias_of_best_with_one_setting_far_better_is_none():
    cells = row(sweep_table(sweep_records(2, [0.95, 0.4, 0.4, 0.4, 0.4, 0.4])), "HOLO-MPPI")
    assert float(cells[-1]) == pytest.approx(0.0, abs=0.2)


def test_best_bias_resamples_the_settings_paired():
    rng = np.random.default_rng(1)
    same = np.repeat(rng.random((100, 1)) < 0.6, 6, axis=1)  # every setting: the same outcome per episode
    assert best_bias(same) == pytest.approx(0.0, abs=1e-9)  # no setting can come out ahead of another by chance
    independent = rng.random((100, 6)) < 0.6
    strata = np.repeat(np.arange(4), 25)
    assert best_bias(independent, strata) == best_bias(independent, strata)  # fixed seed
    assert best_bias(independent, strata) > 0
    assert best_bias(independent[:, :1]) == 0.0 and best_bias(independent[:0]) == 0.0


def test_tables_does_not_import_evaluate():
    code = "import sys, benchmarks.tables, benchmarks.figures; print('benchmarks.evaluate' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def _record(method, model, family=None, success=True, scenario="straight", episode=0):
    record = {"method": method, "model": model, "scenario": scenario, "episode": episode, "success": success,
              "effort": 1.0, "comfort": 0.5}
    if family is not None:
        record["family"] = family
    return record


def test_rows_name_the_family_of_their_prior():
    from benchmarks.tables import labelled, present_rows

    records = [_record("Prior", "runs/d/final_model.zip", "DAgger"), _record("HOLO-MPPI", "runs/d/final_model.zip", "DAgger"),
               _record("Prior", "models/prior_bc_seed1001.zip"),  # logged before families: read off the name
               _record("HOLO-MPPI", "models/prior_bc.zip"), _record("Prior", "x.zip", ""),
               _record("MPPI", ""), _record("Expert", "")]
    rows = present_rows(labelled(records))
    assert rows == ["Expert", "MPPI", "Prior (BC)", "Prior (DAgger)", "Prior", "HOLO-MPPI (BC prior)",
                    "HOLO-MPPI (DAgger prior)"]
    assert "| overall | Prior (DAgger) |" in summarise(labelled(records))


def test_the_fhp_rule_compares_a_prior_with_its_own_family():
    from benchmarks.tables import collapsed_priors, labelled, row_name

    validation = ([_record("Prior", "bc1.zip", "BC", success=i < 4, episode=i) for i in range(10)]
                  + [_record("Prior", "bc2.zip", "BC", success=i < 1, episode=i) for i in range(10)]
                  + [_record("Prior", "dagger.zip", "DAgger", success=True, episode=i) for i in range(10)])
    # bc1 (40 %) is below half the DAgger prior's 100 %, but above half the best BC prior's: kept
    assert collapsed_priors(validation) == {"bc2.zip"}
    assert row_name(_record("HOLO-MPPI", "bc2.zip", "BC"), {"bc2.zip"}) == "FHP+MPPI (BC prior)"
    assert labelled([_record("Prior", "bc2.zip", "BC")], {"bc2.zip"})[0]["method"] == "FHP (BC)"


def test_model_family_reads_the_shipped_record_or_the_run_config(tmp_path):
    import json

    from agents.model_files import model_family
    from benchmarks.tables import row_order

    (tmp_path / "prior_x.json").write_text(json.dumps({"config": {"algorithm": "dagger"}}))
    assert model_family(str(tmp_path / "prior_x.zip")) == "DAgger"
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algorithm": "dqn", "init": str(tmp_path / "prior_x.zip")}))
    assert model_family(str(run / "final_model.zip")) == "DAgger+DQN"
    assert model_family(str(tmp_path / "nothing" / "m.zip")) == ""
    (tmp_path / "prior_p.json").write_text(json.dumps({"config": {"algorithm": "dagger", "extra_data": ["runs/a"]}}))
    assert model_family(str(tmp_path / "prior_p.zip")) == "DAgger pooled"  # fitted other runs' states too
    (run / "config.json").write_text(json.dumps({"algorithm": "dagger", "init": str(tmp_path / "prior_p.zip"),
                                                 "extra_data": ["runs/b"]}))
    assert model_family(str(run / "final_model.zip")) == "DAgger pooled+DAgger"  # DAgger continued from it
    second = tmp_path / "second"
    second.mkdir()
    (second / "config.json").write_text(json.dumps({"algorithm": "dagger", "init": str(run / "final_model.zip")}))
    assert model_family(str(second / "final_model.zip")) == "DAgger pooled+DAgger+DAgger"  # and once more
    assert row_order("Prior (DAgger)") < row_order("Prior (DAgger pooled)") < row_order("Prior (DAgger pooled+DAgger)") \
        < row_order("Prior (DAgger pooled+DAgger+DAgger)") < row_order("HOLO-MPPI (BC prior)")


def test_outcome_table_counts_how_episodes_ended():
    from benchmarks.tables import outcome_table

    records = [{**_record("MPPI", "", success=False, episode=i), "crashed": i == 0, "offroad": i == 1}
               for i in range(3)] + [_record("MPPI", "", episode=3)]
    assert "| MPPI | overall | 4 | 1 | 1 | 1 | 1 |" in outcome_table(records)
    assert "| MPPI | merge |" not in outcome_table(records)
