"""The episodes of ``benchmarks.evaluate`` as Ray tasks: ``--backend ray [--address ADDR]``.

One task per episode (``benchmarks.episodes.run_job``): a cluster of any size stays busy and a lost
worker costs one episode. The model files are read once by the driver and put in Ray's object store
once, so a worker on another machine needs only the installed package (``pip install -e ".[ray]"``);
each worker process loads them once (by their digest) and runs its episodes as a local worker does,
so a Ray run and a local run of one command log the same records. A task whose worker dies is
retried (``max_retries``); the driver writes each record once, when its task returns.
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from agents.ray_cluster import MAX_RETRIES, connect
from benchmarks.episodes import load_models, model_paths, run_job

MODEL_OPTIONS = ("prior", "sac", "world_model")
_LOADED: dict[str, dict] = {}  # per worker process: payload digest -> models keyed as the driver names them


def model_payload(args: argparse.Namespace) -> dict[str, dict[str, bytes]]:
    """``{path as given: {file name: bytes}}``: each model file of ``args`` with the records next to
    it (``<stem>.json``, the run's ``config.json``) that name its training family."""
    payload = {}
    for option in MODEL_OPTIONS:
        for path in model_paths(getattr(args, option, "")):
            file = Path(path)
            files = {file.name: file.read_bytes()}
            for record in (file.with_suffix(".json"), file.parent / "config.json"):
                if record.is_file() and record != file:
                    files[record.name] = record.read_bytes()
            payload[path] = files
    return payload


def payload_digest(payload: dict[str, dict[str, bytes]]) -> str:
    digest = hashlib.sha256()
    for path in sorted(payload):
        digest.update(path.encode())
        for name in sorted(payload[path]):
            digest.update(name.encode() + payload[path][name])
    return digest.hexdigest()


def worker_models(args: argparse.Namespace, payload: dict[str, dict[str, bytes]], key: str | None = None) -> dict:
    """``benchmarks.episodes.load_models(args)`` from the shipped files, keyed by the paths as the
    driver gave them (the records name those); loaded once per worker process, cached under ``key``
    (the payload's digest, computed here when not given)."""
    key = key or payload_digest(payload)
    if key not in _LOADED:
        root = Path(tempfile.mkdtemp(prefix="holo_models_"))
        local = {}  # path as given -> the copy in this worker's temporary folder
        for i, (path, files) in enumerate(payload.items()):
            folder = root / str(i)  # one folder per model: its records keep their names beside it
            folder.mkdir()
            for name, data in files.items():
                (folder / name).write_bytes(data)
            local[path] = str(folder / Path(path).name)
        shipped = argparse.Namespace(**vars(args))
        for option in MODEL_OPTIONS:
            value = getattr(args, option, "")
            paths = model_paths(value)
            setattr(shipped, option, [local[p] for p in paths] if isinstance(value, list) else
                    (local[paths[0]] if paths else value))
        models = load_models(shipped)
        given = {copy: path for path, copy in local.items()}
        for table in ("by_path", "family", "sha"):
            if table in models:
                models[table] = {given[copy]: value for copy, value in models[table].items()}
        if "world_model_path" in models:  # the path as the driver gave it: the records' settings name that
            models["world_model_path"] = args.world_model
        _LOADED[key] = models
    return _LOADED[key]


def _episode(job, args: argparse.Namespace, payload: dict[str, dict[str, bytes]], key: str,
             runner: Callable | None) -> dict:
    """The body of one task: ``runner(job, models)`` (default ``benchmarks.episodes.run_job``)."""
    return (runner or run_job)(job, worker_models(args, payload, key))


def run_on_ray(jobs: list, args: argparse.Namespace, runner: Callable | None = None) -> Iterator[dict]:
    """The record of every job, in the order they finish, each from one Ray task (retried on a
    worker's death). ``runner(job, models)`` replaces ``run_job`` (tests)."""
    import ray

    started = connect(getattr(args, "address", None), args.workers)
    try:
        files = model_payload(args)
        key, payload = payload_digest(files), ray.put(files)  # once: every task gets the reference
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_episode)
        pending = [task.remote(job, args, payload, key, runner) for job in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()
