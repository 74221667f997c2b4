"""benchmarks.evaluate --backend ray: the same records as the local backend, nothing lost or
duplicated when a worker dies (on a local Ray instance of 2 CPUs)."""

import argparse
import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from benchmarks import evaluate  # noqa: E402
from benchmarks.ray_backend import model_payload, run_on_ray, worker_models  # noqa: E402

MODELS = Path(__file__).parents[1] / "models"


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def records(out: Path) -> list[dict]:
    """The log's records in job order, without the step times (timings differ run to run)."""
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for row in rows:
        row.pop("step_ms")
    return sorted(rows, key=lambda r: (r["method"], r["scenario"], r["episode"], r["model"]))


def test_ray_and_local_runs_log_the_same_records(local_ray, tmp_path):
    command = ["--methods", "MPPI", "Prior", "--prior", str(MODELS / "prior_bc.zip"), "--scenarios", "merge",
               "--episodes", "2"]
    evaluate.main([*command, "--workers", "1", "--out", str(tmp_path / "local")])
    evaluate.main([*command, "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray")])
    local, on_ray = records(tmp_path / "local"), records(tmp_path / "ray")
    assert len(local) == 4 and on_ray == local
    assert {r["family"] for r in on_ray if r["method"] == "Prior"} == {"BC"}  # the record travelled with the model
    session = json.loads((tmp_path / "ray" / "sessions.jsonl").read_text().splitlines()[-1])
    assert session["backend"] == "ray"


def test_models_load_on_workers_under_the_drivers_paths(tmp_path):
    path = str(MODELS / "prior_bc.zip")
    args = argparse.Namespace(prior=[path], sac=[], world_model="", simulation_frequency=15.0)
    payload = model_payload(args)
    assert set(payload[path]) == {"prior_bc.zip", "prior_bc.json"}
    models = worker_models(args, payload)
    assert set(models["by_path"]) == {path} and models["family"] == {path: "BC"}
    assert worker_models(args, payload) is models  # once per worker process


def _dies_once(marker_dir: str):
    def run(job, models):
        marker = Path(marker_dir) / f"died_{job.episode}"
        if job.episode == 2 and not marker.exists():
            marker.touch()
            os._exit(1)  # the worker process dies mid-episode
        return {"episode": job.episode, "pid": os.getpid()}
    return run


def test_an_episode_whose_worker_dies_is_retried_once(local_ray, tmp_path):
    jobs = [evaluate.Job("MPPI", "straight", i, i, evaluate.DEFAULT_COST) for i in range(6)]
    args = argparse.Namespace(workers=2, address=None, prior=[], sac=[], world_model="")
    out = list(run_on_ray(jobs, args, runner=_dies_once(str(tmp_path))))
    assert (tmp_path / "died_2").exists()  # a worker did die
    assert sorted(r["episode"] for r in out) == list(range(6))  # none lost, none twice


def test_address_needs_the_ray_backend(capsys, tmp_path):
    with pytest.raises(SystemExit):
        evaluate.main(["--address", "auto", "--out", str(tmp_path / "unused")])
    assert "--address is for --backend ray" in capsys.readouterr().err
