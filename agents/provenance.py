"""Provenance of every number we write: the commit, the machine, the versions; one-core pinning for timings.

Used by the training CLIs and `agents.training.ship` (model records) and by every benchmark report, so it
lives in the lowest layer that writes records (benchmarks build on agents, never the reverse)."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def _run_text(args: Sequence[str], cwd=REPO_ROOT) -> str:
    try:
        return subprocess.run(list(args), capture_output=True, text=True, check=True, cwd=cwd).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def relative_path(path) -> str:
    """``path`` as given, or relative to the working directory when it is an absolute path inside it
    (``--out=/…/runs/x`` too): what records and reports write, so they carry no machine's paths."""
    text = str(path)
    option, sep, value = text.partition("=")
    if sep and option.startswith("--"):
        return f"{option}={relative_path(value)}"
    if os.path.isabs(text):
        inside = os.path.relpath(os.path.abspath(text), os.getcwd())
        return text if inside.startswith("..") else inside
    return text


def command_line(module: str, argv) -> str:
    """``python -m module <argv>`` (default: this process's arguments), quoted for a POSIX shell, its
    paths inside the working directory relative."""
    words = sys.argv[1:] if argv is None else list(argv)
    return shlex.join(["python", "-m", module, *(relative_path(w) for w in words)])


def git_commit(tree=REPO_ROOT) -> str:
    """Short commit of the working tree (this repository's, or the checkout ``tree``), ``+dirty`` when
    its code (``*.py``, packaging) differs from it."""
    commit = _run_text(["git", "rev-parse", "--short", "HEAD"], tree)
    dirty = _run_text(["git", "status", "--porcelain", "--untracked-files=no", "--", "*.py", "setup.cfg",
                       "pyproject.toml"], tree)
    return commit + ("+dirty" if dirty and dirty != "unknown" else "")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def pin_to_one_core(cpu: int | None) -> int | None:
    """Pin this process to one core (the lowest allowed one by default); returns it."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0)) if cpu is None else cpu
    os.sched_setaffinity(0, {core})
    return core
