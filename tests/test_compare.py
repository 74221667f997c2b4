import json
from math import comb

import pytest

from benchmarks.compare import comparison_table, main, mcnemar_p, method_difference, paired


def _record(method, scenario, episode, success, model="", sampler_seed=0):
    return {"method": method, "scenario": scenario, "episode": episode, "seed": 1000 * episode,
            "cost": "linear:1" if method in ("MPPI", "HOLO-MPPI") else "-", "model": model, "success": success,
            "effort": 1.0, "comfort": 0.5, "sampler_seed": sampler_seed}


def test_mcnemar_is_the_exact_binomial_test():
    assert mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(5, 0) == pytest.approx(2 / 32)
    assert mcnemar_p(2, 8) == pytest.approx(2 * sum(comb(10, k) for k in range(3)) / 2**10)
    assert mcnemar_p(3, 3) == 1.0


def test_pairs_only_the_common_episodes_and_counts_won_and_lost(tmp_path):
    a = [_record("MPPI", "merge", i, i < 5) for i in range(10)]
    b = [_record("MPPI", "merge", i, i >= 2) for i in range(12)]  # two more episodes: not paired
    pairs = paired(a, b)
    assert list(pairs) == [("MPPI", "")] and len(pairs[("MPPI", "")][0]) == 10
    table = comparison_table(a, b, ("5 Hz", "15 Hz"))
    # a solves 0-4, b solves 2-9: b won 5 (5-9), lost 2 (0, 1)
    assert "| MPPI | - | merge | 10 | 50.0 | 80.0 | +30.0 | 5 / 2 |" in table
    for run, records in (("a", a), ("b", b)):
        (tmp_path / run).mkdir()
        (tmp_path / run / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    main([str(tmp_path / "a"), str(tmp_path / "b"), "--report", str(tmp_path / "out.md")])
    assert "McNemar" in (tmp_path / "out.md").read_text()
    with pytest.raises(SystemExit):
        main([str(tmp_path / "a"), str(tmp_path / "missing")])
    with pytest.raises(SystemExit):  # a folder for the report's file
        main([str(tmp_path / "a"), str(tmp_path / "b"), "--report", str(tmp_path)])


def _two_methods(episodes=40):
    """MPPI over two sampler seeds solves episodes 0-19 on seed 0 and 0-23 on seed 1; HOLO-MPPI over two
    priors solves 0-29 with one and 0-31 with the other, in both scenarios; HOLO-MPPI has one more
    episode that MPPI never drove."""
    records = []
    for scenario in ("roundabout", "intersection"):
        records += [_record("MPPI", scenario, i, i < limit, sampler_seed=s)
                    for s, limit in ((0, 20), (1, 24)) for i in range(episodes)]
        records += [_record("HOLO-MPPI", scenario, i, i < limit, model=m)
                    for m, limit in (("p0.zip", 30), ("p1.zip", 32)) for i in range(episodes + 1)]
    return records


def test_two_methods_compare_on_the_episodes_every_run_drove():
    result = method_difference(_two_methods(), "MPPI", "HOLO-MPPI", draws=2000)
    assert list(result) == ["roundabout", "intersection", "overall"]
    d = result["intersection"]
    assert (d["episodes"], d["runs_a"], d["runs_b"]) == (40, 2, 2)  # episode 40: HOLO-MPPI only, not paired
    assert d["success_a"] == pytest.approx(100 * 44 / 80) and d["success_b"] == pytest.approx(100 * 62 / 80)
    assert d["difference"] == pytest.approx(100 * 18 / 80)
    assert (d["higher"], d["lower"]) == (12, 0)  # episodes 20-31; MPPI's share is never above HOLO-MPPI's
    for interval in (d["ci_episodes"], d["ci_episodes_and_runs"]):
        assert 0 < interval[0] < d["difference"] < interval[1]
    # the runs resampled as well can only widen the interval here: they disagree on episodes 20-23, 30, 31
    assert d["ci_episodes_and_runs"][1] - d["ci_episodes_and_runs"][0] >= d["ci_episodes"][1] - d["ci_episodes"][0]
    assert result["overall"]["episodes"] == 80
    same = method_difference(_two_methods(), "MPPI", "MPPI", draws=500)["overall"]
    assert same["difference"] == 0 and same["ci_episodes"] == (0, 0)
    with pytest.raises(ValueError, match="SAC"):
        method_difference(_two_methods(), "MPPI", "SAC")


def test_the_methods_cli_pools_runs_and_refuses_a_method_it_does_not_have(tmp_path):
    records = _two_methods()
    for run, method in (("holo", "HOLO-MPPI"), ("mppi", "MPPI")):
        (tmp_path / run).mkdir()
        (tmp_path / run / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in records if r["method"] == method))
    main([str(tmp_path / "holo"), str(tmp_path / "mppi"), "--methods", "MPPI", "HOLO-MPPI",
          "--report", str(tmp_path / "out.md")])
    report = (tmp_path / "out.md").read_text()
    assert "# HOLO-MPPI against MPPI" in report and "| intersection | 40 | 2 / 2 | 55.0 | 77.5 | +22.5 |" in report
    with pytest.raises(SystemExit):
        main([str(tmp_path / "holo"), str(tmp_path / "mppi"), "--methods", "MPPI", "SAC"])
    with pytest.raises(SystemExit):  # three runs and no --methods
        main([str(tmp_path / "holo"), str(tmp_path / "mppi"), str(tmp_path / "holo")])


def test_models_keeps_one_priors_records_of_a_folder_that_several_wrote_into(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in _two_methods()))
    main([str(tmp_path / "run"), "--methods", "MPPI", "HOLO-MPPI", "--models", "./p1.zip",
          "--report", str(tmp_path / "out.md")])
    # p1.zip alone solves 0-31 of 40: 80.0, against MPPI's two sampler seeds (kept: no model) 55.0
    assert "| intersection | 40 | 2 / 1 | 55.0 | 80.0 | +25.0 |" in (tmp_path / "out.md").read_text()


def test_runs_that_share_no_episode_are_an_error_not_an_empty_table(tmp_path, capsys):
    def write(run, records):
        (tmp_path / run).mkdir()
        (tmp_path / run / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    write("a", [_record("MPPI", "merge", i, True) for i in range(5)])
    write("b", [_record("MPPI", "merge", i, True) for i in range(5, 10)])
    write("both", [_record("MPPI", "merge", i, True) for i in range(5)]
          + [_record("HOLO-MPPI", "merge", i, True) for i in range(5, 10)])
    for argv in ([str(tmp_path / "a"), str(tmp_path / "b")], [str(tmp_path / "both"), "--methods", "MPPI", "HOLO-MPPI"]):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2 and "share no episode" in capsys.readouterr().err
