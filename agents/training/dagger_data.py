"""DAgger's data: the labelled states of one iteration (``<run>/data/iteration_<i>.npz``: the
observation arrays of ``OBSERVATION_KEYS``, the expert's ``label`` and whether the expert drove),
written atomically, read whole or not at all, and named on the command line as ``RUN_DIR`` (all of
a run's iterations) or ``RUN_DIR:A-B``.

Its own module so that what reads DAgger data (``train_dagger``, ``keep_prior``'s demonstrations,
the label studies) imports no trainer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.training.state_files import NPZ_ERRORS, write_atomically


OBSERVATION_KEYS = ("kinematics", "image", "goal")



def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    write_atomically(path, lambda f: np.savez(f, **arrays))



def read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of ``path``, read now (``NPZ_ERRORS`` if it is not a whole file)."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}



def load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        return read_npz(path)
    except NPZ_ERRORS:  # a file a kill truncated
        return None



def data_files(spec: str) -> list[Path]:
    """A DAgger data set, ``RUN_DIR`` (all its ``data/iteration_*.npz``) or ``RUN_DIR:A-B``
    (iterations A to B; ``RUN_DIR:A`` one), as its files in order; SystemExit naming it if none."""
    run, _, span = spec.partition(":")
    files = sorted((p for p in (Path(run) / "data").glob("iteration_*.npz") if p.stem.rpartition("_")[2].isdigit()),
                   key=lambda p: int(p.stem.rpartition("_")[2]))  # (not an unfinished iteration's chunks)
    if span:
        first, _, last = span.partition("-")
        wanted = range(int(first), int(last or first) + 1)
        files = [f for f in files if int(f.stem.rpartition("_")[2]) in wanted]
    if not files:
        raise SystemExit(f"{spec}: no labelled states there ({Path(run) / 'data'}/iteration_*.npz)")
    return files



def teacher_labels(arrays: dict[str, np.ndarray], teacher: str, source) -> np.ndarray:
    """``(N,)`` the labels ``teacher`` gave the states of a data set: ``label`` if it was that set's
    teacher (``teacher`` key; a set without one is the privileged expert's, every set before the
    key), else ``label_<teacher>`` recorded beside it; ``SystemExit`` naming ``source`` if neither."""
    own = str(arrays["teacher"]) if "teacher" in arrays else "privileged"
    if own == teacher:
        return arrays["label"]
    if f"label_{teacher}" in arrays:
        return arrays[f"label_{teacher}"]
    raise SystemExit(f"{source}: its labels are the {own} teacher's, none of the {teacher} one's "
                     f"(a run with --also-label {teacher} records them)")


def fit_targets(arrays: dict[str, np.ndarray], teacher: str, source) -> np.ndarray:
    """What a fit on ``teacher`` learns of a data set: ``(N,)`` that teacher's labels
    (``teacher_labels``), or for ``"mixed"`` ``(N, 5)`` probabilities, half on the privileged expert's
    label and half on the observed-state one's (one label where they agree)."""
    if teacher != "mixed":
        return teacher_labels(arrays, teacher, source)
    rows = np.arange(len(arrays["label"]))
    mixed = np.zeros((len(rows), 5), np.float32)
    for one in ("privileged", "observed"):
        np.add.at(mixed, (rows, teacher_labels(arrays, one, source)), 0.5)
    return mixed


def labelled_states(file: Path, teacher: str = "privileged") -> dict[str, np.ndarray] | None:
    """The observations and ``teacher``'s labels (``fit_targets``) of one DAgger data file; None if it
    is not a whole one."""
    arrays = load_npz(file)
    if arrays is None or not {*OBSERVATION_KEYS, "label"} <= set(arrays):
        return None
    return {**{k: arrays[k] for k in OBSERVATION_KEYS}, "label": fit_targets(arrays, teacher, file)}



def load_data(specs, teacher: str = "privileged") -> list[dict[str, np.ndarray]]:
    """The observations and ``teacher``'s labels of the DAgger data sets ``specs`` (``data_files``),
    one dict per file."""
    data = []
    for spec in specs:
        for file in data_files(spec):
            arrays = labelled_states(file, teacher)
            if arrays is None:
                raise SystemExit(f"{file} is not a whole DAgger data file")
            data.append(arrays)
    return data



def load_extra_data(specs: tuple[str, ...], own: Path, teacher: str = "privileged") -> list[dict[str, np.ndarray]]:
    """The states of other DAgger runs (``--extra-data``: ``data_files`` specs) with ``teacher``'s labels.

    Why: the prior generalises poorly from one run's ~34k states (89% training against 79% held-out
    label accuracy); fitted to the four shipped runs' ~126k, held-out accuracy was 87%
    (docs/training.md#more-data-the-pooled-dagger-priors)."""
    for spec in specs:
        if Path(spec.partition(":")[0]).resolve() == own.resolve():
            raise SystemExit(f"--extra-data {spec}: that is this run's own out dir")
    return load_data(specs, teacher)
