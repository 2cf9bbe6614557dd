"""Writing and reading run records: the stress-strain curve (CSV) and the summary (JSON)."""
from __future__ import annotations

import contextlib
import csv
import json
import os
import tempfile
from pathlib import Path

import numpy as np

CURVE_COLUMNS = ("strain", "stress_MPa")


@contextlib.contextmanager
def atomic(path):
    """Write a file whole or not at all: yields a temporary path beside ``path`` (same suffix, so
    that writers which infer the format from it still can) and renames it onto ``path`` when the
    block ends without an error. A crash mid-write leaves the previous ``path`` untouched and no
    partial file under its name; a rename within one folder is atomic on POSIX and Windows."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


LOCK_NAME = ".coatjax.lock"


@contextlib.contextmanager
def claimed(folder):
    """Hold ``folder`` (created if missing) for one run: a second run into it while this one
    lives gets a ValueError naming the folder and the run that holds it, so two runs never
    interleave their files. The lock is ``folder/.coatjax.lock`` (``pid@host``), made with
    ``O_EXCL`` and removed at the end; one left by a run on this machine that no longer lives is
    taken over."""
    import socket

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--out {folder} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {folder}: cannot make the folder ({err.strerror})") from None
    lock, me = folder / LOCK_NAME, f"{os.getpid()}@{socket.gethostname()}"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                holder = lock.read_text().strip()
            except OSError:
                holder = "?"
            if _stale(holder, socket.gethostname()):
                with contextlib.suppress(FileNotFoundError):
                    os.remove(lock)
                continue
            raise ValueError(f"--out {folder} is in use by another coatjax run ({holder}); wait for it, choose "
                             f"another --out, or remove {lock} if no such run is alive") from None
        os.write(fd, me.encode())
        os.close(fd)
        break
    else:
        raise ValueError(f"--out {folder}: could not take its lock {lock}")
    try:
        yield folder
    finally:
        with contextlib.suppress(OSError):
            if lock.read_text().strip() == me:
                os.remove(lock)


def _stale(holder: str, host: str) -> bool:
    """Whether a lock's ``pid@host`` names a run of this machine that no longer lives."""
    pid, _, where = holder.partition("@")
    if where != host or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def read_saved_json(path, setup, what: str):
    """The JSON object a long run saved to ``path`` to be resumed, or None where there is nothing
    usable to resume (a RuntimeWarning names the file and why: unreadable or not an object); a
    file whose ``"setup"`` differs from ``setup`` is another problem's, a ValueError."""
    import warnings

    try:
        saved = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        warnings.warn(f"{path}: unreadable {what} ({type(err).__name__}: {err}); starting afresh", RuntimeWarning,
                      stacklevel=3)
        return None
    if not isinstance(saved, dict) or "setup" not in saved:
        warnings.warn(f"{path}: not a saved {what} (no setup); starting afresh", RuntimeWarning, stacklevel=3)
        return None
    if saved["setup"] != setup:
        raise ValueError(f"{path} holds a {what} of other targets or settings; pass resume=False or another file")
    return saved


def write_text(path, text: str) -> Path:
    """``Path(path).write_text(text)``, atomically (:func:`atomic`)."""
    with atomic(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_curve_csv(result, path) -> Path:
    """Write the curve of ``result`` to ``path`` as CSV with columns ``strain, stress_MPa``.

    Strain is a fraction, stress in MPa; values are written with full float64 precision.
    """
    path = Path(path)
    strain = np.asarray(result.strain, dtype=float).ravel()
    stress = np.asarray(result.stress, dtype=float).ravel()
    if strain.shape != stress.shape:
        raise ValueError(f"strain and stress must have the same length, got {strain.size} and {stress.size}")
    with atomic(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CURVE_COLUMNS)
        for e, s in zip(strain, stress):
            writer.writerow((repr(float(e)), repr(float(s))))
    return path


def read_curve_csv(path):
    """The curve written by :func:`write_curve_csv`: ``(strain, stress_MPa)`` as float arrays."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != CURVE_COLUMNS:
            raise ValueError(f"{path}: expected a header {','.join(CURVE_COLUMNS)}, got {header!r}")
        rows = [row for row in reader if row]
    data = np.array(rows, dtype=float).reshape(-1, 2)
    return data[:, 0].copy(), data[:, 1].copy()


def write_summary_json(result, path, packing=None, extra: dict | None = None) -> Path:
    """Write ``result.to_dict()`` to ``path`` as JSON.

    Args:
      result: a ``TestResult``.
      path: the file to write.
      packing: optionally the ``Packing`` the test ran on; its ``packing_report`` is stored
        under ``"packing"`` (n, box, volume fraction, bonds per particle, ...).
      extra: further JSON-able entries (e.g. the binder, the command line) merged in at top level.
    """
    path = Path(path)
    record = result.to_dict()
    if packing is not None:
        from coatjax.packing import packing_report

        rn = float(result.options.get("rn", 1.0)) if isinstance(result.options, dict) else 1.0
        record["packing"] = packing_report(packing, rn=rn)
    if extra:
        record.update(extra)
    with atomic(path) as tmp, open(tmp, "w") as fh:
        json.dump(record, fh, indent=2, default=_jsonable, allow_nan=True)
        fh.write("\n")
    return path


def write_rows_csv(rows, path, columns) -> Path:
    """Write ``rows`` (dicts) to ``path`` as CSV with the header ``columns``, atomically
    (:func:`atomic`); keys outside ``columns`` are left out, missing ones left empty."""
    path = Path(path)
    with atomic(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


def write_json(data, path) -> Path:
    """Write any JSON-able dict (NumPy scalars and arrays allowed) to ``path``."""
    path = Path(path)
    with atomic(path) as tmp, open(tmp, "w") as fh:
        json.dump(data, fh, indent=2, default=_jsonable)
        fh.write("\n")
    return path


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-able: {type(value).__name__}")
