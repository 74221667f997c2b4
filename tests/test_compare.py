import json
from math import comb

import pytest

from benchmarks.compare import comparison_table, main, mcnemar_p, paired


def _record(method, scenario, episode, success, model=""):
    return {"method": method, "scenario": scenario, "episode": episode, "seed": 1000 * episode,
            "cost": "linear:1" if method == "MPPI" else "-", "model": model, "success": success,
            "effort": 1.0, "comfort": 0.5}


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
