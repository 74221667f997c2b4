"""``benchmarks.evaluate`` checks every model in the parent: a bad one fails in seconds, not in a
pool that restarts its workers for ever."""

import os
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from benchmarks import evaluate
from benchmarks.episodes import Job, load_models
from benchmarks.evaluate import main

MODELS = Path(__file__).resolve().parents[1] / "models"


def given(path) -> str:
    """A path as the error names it: relative when inside the working directory (records carry no machine paths)."""
    return os.path.relpath(path) if Path(path).resolve().is_relative_to(Path.cwd().resolve()) else str(path)


def refused(capsys, tmp_path, *options) -> str:
    """The usage error of a two-worker run with ``options``; it must come before any worker starts."""
    start = time.perf_counter()
    with pytest.raises(SystemExit) as exit_info:
        main(["--methods", "Prior", "SAC", "--scenarios", "straight", "--episodes", "2", "--workers", "2",
              *options, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and time.perf_counter() - start < 30
    log = tmp_path / "out" / "episodes.jsonl"
    assert not log.exists() or not log.read_text()  # no episode ran
    return capsys.readouterr().err


def test_a_missing_model_fails_fast_naming_the_path_as_given(tmp_path, capsys):
    missing = str(tmp_path / "missing.zip")
    error = refused(capsys, tmp_path, "--prior", missing)
    assert f"--prior {missing}: no such file" in error and "missing.zip.zip" not in error
    assert "models/ folder" in error and "pip install -e ." in error  # where the shipped ones are
    # SB3 would load "prior_dqn" as "prior_dqn.zip" behind one's back: said, not done
    error = refused(capsys, tmp_path, "--prior", str(MODELS / "prior_dqn"))
    assert f"there is {given(MODELS / 'prior_dqn')}.zip" in error


def test_a_corrupt_model_fails_fast(tmp_path, capsys):
    corrupt = tmp_path / "corrupt.zip"
    corrupt.write_bytes((MODELS / "prior_dqn.zip").read_bytes()[:5000])  # truncated
    error = refused(capsys, tmp_path, "--prior", str(corrupt))
    assert f"--prior {corrupt}: not an SB3 model zip" in error
    error = refused(capsys, tmp_path, "--prior", str(MODELS / "prior_bc.zip"), "--world-model", str(corrupt))
    assert f"--world-model {corrupt}: not a torch state dict" in error


def test_a_model_of_the_wrong_kind_fails_fast(tmp_path, capsys):
    error = refused(capsys, tmp_path, "--prior", str(MODELS / "sac.zip"))
    assert f"--prior {given(MODELS / 'sac.zip')}: an SB3 SAC model; --prior takes a DQN" in error
    error = refused(capsys, tmp_path, "--sac", str(MODELS / "prior_bc.zip"))
    assert f"--sac {given(MODELS / 'prior_bc.zip')}: an SB3 DQN model; --sac takes a SAC" in error
    error = refused(capsys, tmp_path, "--prior", str(MODELS / "prior_bc.zip"), "--world-model",
                    str(MODELS / "prior_dqn.zip"))
    assert "an SB3 model zip (for --prior or --sac)" in error


def test_the_shipped_models_pass_the_check():
    args = SimpleNamespace(prior=[str(MODELS / "prior_bc.zip")], sac=[str(MODELS / "sac.zip")],
                           world_model=str(MODELS / "world_model.pt"))
    models = load_models(args)
    assert {"prior", "sac", "world_model"} <= set(models) and len(models["by_path"]) == 2


def test_a_worker_that_cannot_load_fails_its_jobs_instead_of_restarting(tmp_path, monkeypatch):
    # the pool's initializer: an exception there would kill the worker and the pool would start another
    monkeypatch.setattr(evaluate, "_MODELS", {})
    monkeypatch.setattr(evaluate, "_INIT_ERROR", "")
    evaluate._init_worker(SimpleNamespace(prior=[str(tmp_path / "missing.zip")], sac=[], world_model=""))
    with pytest.raises(RuntimeError, match="could not load the models: ModelError: --prior .*missing.zip: no such"):
        evaluate._worker_job(Job("Prior", "straight", 0, 0, "-", str(tmp_path / "missing.zip")))
