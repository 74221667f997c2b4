"""No silent wrong results, every kill resumable, no NaN model used: the bad-inputs table
of ``studies.fault_injection``, torn logs, atomic state files, the claim on an ``--out``,
non-finite models and training, and a kill and resume of a small trainer."""

import json
import os
import signal
import subprocess
import sys
import time
from argparse import Namespace
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.model_files import ModelError, load_sb3_model, load_world_model
from agents.training.state_files import (FolderBusy, claim_folder, read_lines, repair_log, write_json_atomically,
                                         write_text_atomically)
from studies import fault_injection
from benchmarks.records import read_log

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bad_input_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_inputs")
    files = fault_injection.bad_input_files(folder)
    with claim_folder(Path(files["busy"])):
        yield folder, files


@pytest.mark.parametrize("module, arguments, names", fault_injection.BAD_INPUTS,
                         ids=[f"{m} {' '.join(a)}" for m, a, _ in fault_injection.BAD_INPUTS])
def test_a_bad_input_is_refused_at_once_naming_it(bad_input_files, module, arguments, names, monkeypatch):
    folder, files = bad_input_files
    monkeypatch.chdir(ROOT)  # the table names the shipped models by their paths in the repository
    row = fault_injection.run_bad_input(module, arguments, names, files, folder / f"out_{module}")
    assert row["ok"], row


def test_no_wrong_number_or_path_given_to_any_cli_ends_in_a_traceback(tmp_path):
    rows = fault_injection.run_generated_inputs(tmp_path)
    assert len(rows) > 400 and {r["input"].split()[0] for r in rows} == set(fault_injection.PARSERS)
    assert [r["input"] for r in rows if r["outcome"] == "traceback"] == []
    refused = {r["input"] for r in rows if r["outcome"] == "refused"}
    assert {"train_prior --replay-ratio nan", "evaluate --episodes -1", "train_bc --out-dir <file>"} <= refused


def test_a_torn_last_line_is_cut_off_with_a_warning_naming_file_and_line(tmp_path):
    log = tmp_path / "episodes.jsonl"
    records = [{"method": "MPPI", "scenario": "straight", "episode": i, "seed": i, "success": True} for i in range(3)]
    text = "".join(json.dumps(r) + "\n" for r in records)
    log.write_text(text[:-5])  # truncate -s -5: killed while the last record was written
    with pytest.warns(UserWarning, match=r"episodes\.jsonl: left out line 3 \(the last, torn"):
        assert [r["episode"] for r in read_log(log)] == [0, 1]
    with pytest.warns(UserWarning, match=r"episodes\.jsonl: repaired: removed line 3"):
        assert repair_log(log) == 1
    assert log.read_text() == text[:text.index('{"method": "MPPI", "scenario": "straight", "episode": 2')]
    assert repair_log(log) == 0  # whole now: left alone
    # a CSV row torn short still parses as numbers (0.5 of 0.55): a last line without newline never counts
    history = tmp_path / "eval.csv"
    history.write_text("timesteps,scenario,success_rate\n100,merge,0.55\n200,merge,0.5")
    with pytest.warns(UserWarning, match=r"eval\.csv: left out line 3"):
        assert read_lines(history, lambda line: line.split(","), skip=1, strict_tail=True) == [["100", "merge", "0.55"]]
    log.write_text(text[:-1])  # a JSON record without its newline is whole (it could not parse torn): kept
    assert len(read_log(log)) == 3 and repair_log(log) == 0 and log.read_text() == text


def test_a_status_write_killed_halfway_leaves_the_old_file(tmp_path, monkeypatch):
    status = tmp_path / "status.json"
    write_json_atomically(status, {"timesteps": 100})

    def killed(source, target):  # the process dies between writing the temporary file and the rename
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_json_atomically(status, {"timesteps": 200})
    assert json.loads(status.read_text()) == {"timesteps": 100}
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file removed
    monkeypatch.undo()
    with pytest.raises(ValueError):  # JSON has no NaN: refused, the old file kept
        write_json_atomically(status, {"gamma": float("nan")})
    assert json.loads(status.read_text()) == {"timesteps": 100}
    write_text_atomically(status, "{}")
    assert status.read_text() == "{}"


def test_a_model_with_a_non_finite_weight_is_refused(bad_input_files):
    _, files = bad_input_files
    with pytest.raises(ModelError, match=r"--prior .*nan_prior\.zip: 1 of its \d+ tensors hold NaN"):
        load_sb3_model("prior", files["nan_prior"])
    with pytest.raises(ModelError, match=r"--world-model .*nan_world_model\.pt: .*NaN or infinite"):
        load_world_model(files["nan_world_model"])


def test_one_run_at_a_time_holds_an_out_and_a_kill_releases_it(tmp_path):
    with claim_folder(tmp_path):
        with pytest.raises(FolderBusy, match=rf"--out {tmp_path} is in use by another run \(pid {os.getpid()}"):
            with claim_folder(tmp_path):
                pass
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from agents.training.state_files import claim_folder\n"
                               f"with claim_folder(Path({str(tmp_path)!r})):\n print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(FolderBusy, match=f"pid {holder.pid}"):
        with claim_folder(tmp_path):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with claim_folder(tmp_path):  # the kernel dropped the dead holder's lock
        pass


def test_a_killed_evaluation_is_recorded_by_the_next_and_a_new_seed_is_new_episodes(tmp_path, monkeypatch):
    from benchmarks import evaluate

    args = evaluate.checked_args(evaluate.build_parser(), ["--methods", "MPPI", "--scenarios", "straight",
                                                           "--episodes", "2", "--out", str(tmp_path)])
    models = {"setup": evaluate.resolve_setup(), "env_kwargs": {}}
    _, jobs = evaluate.planned_jobs(args, models)
    _, moved = evaluate.planned_jobs(replace_namespace(args, seed=300_000), models)
    assert {j.key for j in jobs}.isdisjoint(j.key for j in moved)  # another --seed: never skipped as done
    # a session killed after one of its two episodes: the next invocation records it, interrupted
    session = {**evaluate.session_record(args, models, 0, 0, 1.0, [], "abc"), "episodes_before": 0,
               "validation_before": 0}
    (tmp_path / evaluate.OPEN_SESSION).write_text(json.dumps(session))
    record = {"method": "MPPI", "scenario": "straight", "episode": 0, "cost": "linear:1", "model": "",
              "sampler_seed": 0, "settings": jobs[0].settings}
    (tmp_path / "episodes.jsonl").write_text(json.dumps(record) + "\n")
    evaluate.close_open_session(tmp_path)
    sessions = [json.loads(line) for line in (tmp_path / "sessions.jsonl").read_text().splitlines()]
    assert [(s["interrupted"], s["episodes_run"]) for s in sessions] == [(True, 1)]
    assert not (tmp_path / evaluate.OPEN_SESSION).exists()
    _, left = evaluate.planned_jobs(args, models)
    assert [j.episode for j in left] == [1]


def test_a_model_replaced_at_its_path_runs_again_and_is_tabled_apart(tmp_path):
    """The resume key names a model by its contents: another file copied over ``--prior``'s path runs
    every episode again, and the tables count the two files as two models, never one."""
    import shutil
    import warnings

    from benchmarks import evaluate
    from benchmarks.records import distinct_models, read_log

    prior = tmp_path / "w" / "p.zip"
    prior.parent.mkdir()
    shutil.copyfile(ROOT / "models" / "prior_dagger.zip", prior)
    out = tmp_path / "out"
    out.mkdir()
    argv = ["--methods", "Prior", "--scenarios", "straight", "--episodes", "2", "--prior", str(prior), "--out", str(out)]
    args = evaluate.checked_args(evaluate.build_parser(), argv)
    _, jobs = evaluate.planned_jobs(args, evaluate.load_models(args))
    assert len(jobs) == 2 and all(j.model_sha for j in jobs)
    (out / "episodes.jsonl").write_text("".join(json.dumps({**vars_of(j), "success": True}) + "\n" for j in jobs))
    assert evaluate.planned_jobs(args, evaluate.load_models(args))[1] == []  # the same file: done
    shutil.copyfile(ROOT / "models" / "prior_dagger_seed1.zip", prior)
    _, again = evaluate.planned_jobs(args, evaluate.load_models(args))
    assert [j.episode for j in again] == [0, 1] and {j.model_sha for j in again}.isdisjoint(j.model_sha for j in jobs)
    with (out / "episodes.jsonl").open("a") as f:
        f.write("".join(json.dumps({**vars_of(j), "success": False}) + "\n" for j in again))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tabled = distinct_models(read_log(out / "episodes.jsonl"))
    assert len({r["model"] for r in tabled}) == 2 and any("2 different files" in str(w.message) for w in caught)
    # a record from before contents were logged stands for the file now at its path, with a warning
    (out / "episodes.jsonl").write_text("".join(json.dumps({**vars_of(j), "model_sha": "", "success": True}) + "\n"
                                                for j in jobs))
    assert evaluate.planned_jobs(args, evaluate.load_models(args))[1] == []


def vars_of(job) -> dict:
    """A record of ``job``'s key fields, as ``run_job`` logs them."""
    return {"method": job.method, "scenario": job.scenario, "episode": job.episode, "seed": job.seed, "cost": job.cost,
            "model": job.model, "sampler_seed": job.sampler_seed, "settings": job.settings, "model_sha": job.model_sha}


@pytest.mark.slow
def test_a_killed_evaluation_worker_is_replaced_and_the_run_ends(tmp_path):
    check, held, seen = fault_injection.kill_one_worker(tmp_path / "out")
    assert held, seen


def test_a_pool_that_breaks_twice_before_an_episode_ends_is_an_error(monkeypatch):
    """An episode that kills every worker it runs on: a one-line error naming it, not retries for ever."""
    from concurrent.futures.process import BrokenProcessPool

    from benchmarks import evaluate

    class Broken:
        def __init__(self, *args, **kwargs):
            pass

        def submit(self, fn, job):
            from concurrent.futures import Future

            future = Future()
            future.set_exception(BrokenProcessPool("a worker died"))
            return future

        def shutdown(self, **kwargs):
            pass

    monkeypatch.setattr("concurrent.futures.ProcessPoolExecutor", Broken)
    jobs = [evaluate.Job("MPPI", "straight", i, i, evaluate.DEFAULT_COST) for i in range(3)]
    with pytest.raises(evaluate.WorkersDied, match="straight episode 0"):
        list(evaluate.pool_records(jobs, Namespace(workers=2)))


def replace_namespace(args: Namespace, **changes) -> Namespace:
    return Namespace(**{**vars(args), **changes})


def test_workers_are_capped_by_the_jobs_and_the_cores(capsys):
    from benchmarks.evaluate import capped_workers

    assert capped_workers(Namespace(workers=1000, backend="local"), 2) <= 2
    assert "--workers 1000 capped to" in capsys.readouterr().err
    assert capped_workers(Namespace(workers=1, backend="local"), 50) == 1
    assert capped_workers(Namespace(workers=64, backend="ray"), 2) == 64  # a cluster's CPUs are not this machine's


def test_history_rows_after_the_checkpoint_go_on_resume(tmp_path):
    from agents.training.runs import trim_history

    history = tmp_path / "eval.csv"
    rows = [f"{steps},{name},0.5,1.0,1,2.0" for steps in (100, 200, 300) for name in ("straight", "merge")]
    history.write_text("timesteps,scenario,success_rate,mean_return,episodes,wall_time_s\n" + "\n".join(rows) + "\n3")
    with pytest.warns(UserWarning, match="eval.csv: repaired: removed line 8"):
        trim_history(history, 200)  # resumed from the checkpoint at 200: the rows of 300 are written again
    assert [line.split(",")[0] for line in history.read_text().splitlines()[1:]] == ["100", "100", "200", "200"]


def test_the_learning_curves_plot_a_history_whose_last_step_lacks_a_scenario(tmp_path):
    from agents.training.curves import plot_learning_curves

    rows = [f"{steps},{name},0.5,1.0,1,2.0" for steps in (100, 200) for name in ("straight", "merge")]
    rows.append("300,straight,0.75,1.0,1,2.0")  # the run stopped before the step's merge row
    (tmp_path / "eval.csv").write_text("timesteps,scenario,success_rate,mean_return,episodes,wall_time_s\n"
                                       + "\n".join(rows) + "\n")
    plot_learning_curves(tmp_path, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_training_that_diverges_stops_and_keeps_its_last_good_checkpoint(tmp_path):
    from agents.training.runs import NonFiniteTraining
    from agents.training.sb3_trainer import TrainConfig, latest_checkpoint, train

    config = TrainConfig(out_dir=str(tmp_path / "run"), total_steps=96, n_envs=2, buffer_size=500, batch_size=16,
                         learning_starts=32, checkpoint_every=32, eval_every=1000, eval_episodes=0,
                         learning_rate=1e30)  # Adam at 1e30: the Q-network overflows within a few steps
    with pytest.raises(NonFiniteTraining, match=r"not finite .*the last good checkpoint, .*checkpoint_32_steps"):
        train(config, progress_bar=False)
    assert not (tmp_path / "run" / "final_model.zip").exists()
    path, steps = latest_checkpoint(tmp_path / "run")
    assert steps == 32
    load_sb3_model("prior", str(path))  # finite: usable
    with pytest.raises(ValueError, match=r"TrainConfig\.gamma must be a finite number in \[0, 1\], got nan"):
        replace(config, gamma=float("nan"))


def test_a_killed_world_model_run_resumes_to_the_uninterrupted_count(tmp_path):
    out = tmp_path / "wm"
    command = [sys.executable, "-m", "agents.training.train_world_model", "--out-dir", str(out), "--episodes", "1",
               "--updates", "30", "--batch-size", "2", "--checkpoint-every", "5", "--resume"]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "checkpoint.pt").exists():
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # after its first checkpoint, mid-training
    process.wait()
    assert not (out / "world_model.pt").exists()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert torch.load(out / "checkpoint.pt")["updates"] == 30
    net = load_world_model(str(out / "world_model.pt"))
    assert all(np.isfinite(p.detach().numpy()).all() for p in net.parameters())
    assert not list(out.glob(".*.tmp"))
    assert [line.split(",")[1] for line in (out / "sessions.csv").read_text().splitlines()] == ["30"]
