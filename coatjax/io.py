"""Writing and reading run records: the stress-strain curve (CSV) and the summary (JSON)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

CURVE_COLUMNS = ("strain", "stress_MPa")


def write_curve_csv(result, path) -> Path:
    """Write the curve of ``result`` to ``path`` as CSV with columns ``strain, stress_MPa``.

    Strain is a fraction, stress in MPa; values are written with full float64 precision.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    strain = np.asarray(result.strain, dtype=float).ravel()
    stress = np.asarray(result.stress, dtype=float).ravel()
    if strain.shape != stress.shape:
        raise ValueError(f"strain and stress must have the same length, got {strain.size} and {stress.size}")
    with open(path, "w", newline="") as fh:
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
    path.parent.mkdir(parents=True, exist_ok=True)
    record = result.to_dict()
    if packing is not None:
        from coatjax.packing import packing_report

        rn = float(result.options.get("rn", 1.0)) if isinstance(result.options, dict) else 1.0
        record["packing"] = packing_report(packing, rn=rn)
    if extra:
        record.update(extra)
    with open(path, "w") as fh:
        json.dump(record, fh, indent=2, default=_jsonable, allow_nan=True)
        fh.write("\n")
    return path


def write_json(data, path) -> Path:
    """Write any JSON-able dict (NumPy scalars and arrays allowed) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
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
