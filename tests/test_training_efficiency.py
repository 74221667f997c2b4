"""studies.training_efficiency reads runs on the wall-clock axis and cuts them at the budget."""

import json

import pytest

from studies import training_efficiency as te


def fake_run(directory, algorithm, evaluations, wall=True, batch=64, ratio=64.0):
    """``evaluations``: ``(timesteps, wall seconds, success)`` with one success for every scenario."""
    directory.mkdir(parents=True)
    (directory / "config.json").write_text(json.dumps({"algorithm": algorithm, "batch_size": batch,
                                                       "replay_ratio": ratio, "network": {"image_features": 0}}))
    header = "timesteps,scenario,success_rate,mean_return,episodes" + (",wall_time_s" if wall else "")
    lines = [header]
    for steps, seconds, success in evaluations:
        for scenario in te.SCENARIOS:
            lines.append(f"{steps},{scenario},{success},0.0,10" + (f",{seconds}" if wall else ""))
    (directory / "eval.csv").write_text("\n".join(lines) + "\n")
    return directory


def test_success_at_the_budget_is_the_last_two_evaluations_within_it(tmp_path):
    run = fake_run(tmp_path / "a", "sac", [(10_000, 600, 0.1), (20_000, 1200, 0.3), (30_000, 1800, 0.5),
                                          (40_000, 2400, 0.9)])
    curve = te.success_curve(run)
    assert [c[1] for c in curve] == [10_000, 20_000, 30_000, 40_000] and curve[1][0] == pytest.approx(1 / 3)
    steps, success = te.at_budget(curve, budget_h=0.5)  # 30 min: the 2400 s evaluation is past it
    assert steps == 30_000 and success == {s: pytest.approx(0.4) for s in te.SCENARIOS}
    assert te.at_budget(curve, budget_h=0.1) == (None, {})


def test_runs_without_wall_time_take_it_from_their_monitor(tmp_path):
    run = fake_run(tmp_path / "old", "dqn", [(100, None, 0.2), (300, None, 0.6)], wall=False, batch=1024, ratio=6.4)
    session = run / "monitor" / "session_1"
    session.mkdir(parents=True)
    for env, rows in enumerate([[(-1.0, 100, 50.0), (-1.0, 100, 150.0)], [(-1.0, 100, 100.0)]]):
        text = '#{"t_start": 0}\nr,l,t,is_success,scenario\n' + "".join(f"{r},{l},{t},False,straight\n"
                                                                        for r, l, t in rows)
        (session / f"{env}.monitor.csv").write_text(text)
    curve = te.success_curve(run)
    # 100 steps by t=50 s, 300 by t=150 s
    assert [(c[1], round(c[0] * 3600)) for c in curve] == [(100, 50), (300, 150)]


def test_report_names_every_run_and_its_schedule(tmp_path, monkeypatch):
    monkeypatch.setattr(te, "git_commit", lambda: "abc1234")
    runs = {"sac": fake_run(tmp_path / "s", "sac", [(10_000, 60, 0.5), (20_000, 120, 0.7)]),
            "dqn": fake_run(tmp_path / "d", "dqn", [(10_000, 60, 0.2)], batch=1024, ratio=6.4)}
    text = te.report(runs, budget_h=1.0, figure=tmp_path / "f.png", report_path=tmp_path / "r.md", argv=["--x"])
    assert (tmp_path / "f.png").exists() and "abc1234" in text
    assert "| sac | sac | 64 | 64 | 1 | no | 20,000 | 60% | 60% | 60% | 60% | **60.0%** |" in text
    assert "| dqn | dqn | 1024 | 6.4 | 0.00625 | no | 10,000 |" in text


def test_a_dagger_run_is_timed_by_its_iterations(tmp_path):
    run = tmp_path / "dagger"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algorithm": "dagger", "batch_size": 256, "network": {}}))
    history = [{"iteration": i, "timesteps": 3000 * (i + 1), "wall_time_s": 600.0,
                "eval_success": dict.fromkeys(te.SCENARIOS, 0.2 * i)} for i in range(3)]
    (run / "status.json").write_text(json.dumps({"history": history}))
    curve = te.success_curve(run)
    assert [(round(c[0] * 3600), c[1]) for c in curve] == [(600, 3000), (1200, 6000), (1800, 9000)]
    steps, success = te.at_budget(curve, budget_h=1 / 3)  # 20 min: iterations 0 and 1
    assert steps == 6000 and success == {s: pytest.approx(0.1) for s in te.SCENARIOS}
    text = te.report({"dagger": run}, budget_h=1 / 3, figure=tmp_path / "f.png", report_path=tmp_path / "r.md", argv=[])
    assert "| dagger | dagger | 256 | - | - | yes | 6,000 |" in text
