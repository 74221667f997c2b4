"""The files a run keeps its state in, written so that a kill -9 at any moment leaves them usable.

- **State files** (``status.json``, ``config.json``, checkpoints, models): ``write_atomically``
  writes a temporary file next to the target and renames it over it, so a kill leaves the old
  file or the new one, never a truncated one; ``remove_stale_temporaries`` deletes what a kill
  left of the temporary.
- **Logs** (``episodes.jsonl``, ``sessions.jsonl``, ``eval.csv``): appended a line at a time; a kill
  mid-write leaves a torn last line. ``read_lines`` drops it with a warning naming the file and the
  line, and ``repair_log`` (run before appending again) cuts it off, so the next line is whole.
- **The claim on a folder** (``claim_folder``): one process at a time writes a run's folder;
  a second is refused at once, naming the holder's pid.

Torch-free and SB3-free: ``benchmarks`` and every training CLI import it.
"""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
import time
import warnings
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

LOCK_NAME = ".lock"


def write_atomically(path: Path, write: Callable) -> None:
    """``write(file)`` into a temporary file next to ``path`` (binary), then rename it to ``path``: a
    kill halfway leaves the previous ``path`` (or none), never a truncated one."""
    path = Path(path)
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename makes it the one to resume from
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_text_atomically(path: Path, text: str) -> None:
    write_atomically(path, lambda f: f.write(text.encode()))


def write_json_atomically(path: Path, data, **kwargs) -> None:
    """``data`` as JSON, atomically; a NaN or infinity is a ``ValueError`` (JSON has none: a bare
    ``NaN`` makes the file unreadable by every strict reader)."""
    write_text_atomically(path, json.dumps(data, indent=2, allow_nan=False, **kwargs) + "\n")


def remove_stale_temporaries(*folders: Path) -> None:
    """Delete the temporary files of ``write_atomically`` that a kill left in ``folders``."""
    for folder in folders:
        for stale in Path(folder).glob(".*.tmp"):
            stale.unlink(missing_ok=True)


def _lines(path: Path, parse: Callable[[str], object], skip: int, strict_tail: bool):
    """``(every line of path, [(number, why)] of the bad ones, {number: parsed} of the good ones)``;
    bad: a line that does not parse, and with ``strict_tail`` a last line without its newline
    (torn by a kill while it was written: a CSV row cut short, ``0.5`` of ``0.55``, still parses).
    Without it such a line counts if it parses: a JSON object is whole only when it ends."""
    *lines, tail = Path(path).read_bytes().decode("utf-8", errors="replace").split("\n")
    bad = [(len(lines) + 1, f"line {len(lines) + 1} (the last, torn: no newline)")] if tail and strict_tail else []
    parsed = {}
    for number, line in enumerate([*lines, tail] if tail else lines, start=1):
        if number > skip and line.strip() and not (strict_tail and number == len(lines) + 1):
            try:
                parsed[number] = parse(line)
            except (ValueError, TypeError, KeyError, IndexError) as error:
                torn = " the last, torn:" if number == len(lines) + 1 else ""
                bad.append((number, f"line {number} ({torn} does not parse: {type(error).__name__}: "
                                    f"{str(error)[:60]})".replace("( ", "(")))
    return [*lines, tail] if tail else lines, sorted(bad), parsed


def read_lines(path: Path, parse: Callable[[str], object] = json.loads, skip: int = 0,
               strict_tail: bool = False) -> list:
    """Every line of the log ``path`` after the first ``skip`` (a CSV header), parsed by ``parse``,
    blank lines left out; a bad line (``_lines``: one that does not parse, a torn last one) is left
    out with a warning naming the file and the line. ``[]`` if there is no file."""
    if not Path(path).exists():
        return []
    _, bad, parsed = _lines(path, parse, skip, strict_tail)
    for _, why in bad:
        warnings.warn(f"{path}: left out {why}, written when a run was killed?", stacklevel=2)
    return list(parsed.values())


def repair_log(path: Path, parse: Callable[[str], object] = json.loads, skip: int = 0,
               strict_tail: bool = False) -> int:
    """Before appending to the log ``path``: its bad lines (``_lines``: a torn last line, lines that
    do not parse) removed, atomically, with a warning naming the file and each line, and a whole
    last line given its newline; the number removed. The next line appended then starts a line."""
    if not Path(path).exists():
        return 0
    lines, bad, _ = _lines(path, parse, skip, strict_tail)
    if bad:
        warnings.warn(f"{path}: repaired: removed {'; '.join(why for _, why in bad)}, written when a run was killed",
                      stacklevel=2)
    text = Path(path).read_bytes()
    if bad or (text and not text.endswith(b"\n")):
        numbers = {n for n, _ in bad}
        write_text_atomically(path, "".join(line + "\n" for number, line in enumerate(lines, start=1)
                                            if number not in numbers and (line.strip() or number <= skip)))
    return len(bad)


def append_line(path: Path, line: str) -> None:
    """Append one line to a log in one write, flushed."""
    with Path(path).open("a") as f:
        f.write(line.rstrip("\n") + "\n")
        f.flush()


# what np.load raises on a missing, cut or garbled .npz (a zip: its directory or a member's CRC)
NPZ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


def first_line(error: BaseException) -> str:
    """``Type: message`` cut to its first sentence, for the one-line error naming a state file that
    cannot be read (torch's errors run to a paragraph)."""
    message = str(error).splitlines()[0].split(". ")[0] if str(error).strip() else ""
    return f"{type(error).__name__}: {message}" if message else type(error).__name__


class FolderBusy(RuntimeError):
    """Another process holds the folder (``claim_folder``)."""


@contextmanager
def claim_folder(folder: Path, option: str = "--out"):
    """Hold ``<folder>/.lock`` (``fcntl.flock``, exclusive, not waiting) while the body runs: a
    second run into the same folder raises ``FolderBusy`` naming the folder and the holder's pid.
    The kernel drops the lock with its holder, so a killed run never leaves the folder claimed."""
    folder = Path(folder)
    lock = folder / LOCK_NAME
    with lock.open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise FolderBusy(f"{option} {folder} is in use by another run ({holder}): wait for it to end, "
                             f"or give another {option}") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}, since {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
