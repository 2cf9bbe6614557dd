"""Measured coating properties to fit: one ``Target`` per measurement, readable from CSV."""
from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

from coatjax import _validate, io
from coatjax.summary import FIGURES as QUANTITIES

TESTS = ("tension", "bending")
CSV_COLUMNS = ("test", "quantity", "value", "sigma", "source", "blend")
REQUIRED_COLUMNS = CSV_COLUMNS[:5]


@dataclasses.dataclass(frozen=True)
class Target:
    """One measured property of a coating.

    Attributes:
      test: "tension" or "bending".
      quantity: "modulus" (MPa), "max_stress" (MPa) or "strain_at_failure" (fraction).
      value: the measured value, in those units. sigma: its standard uncertainty (> 0), same units.
      source: where the number comes from (paper and table or figure); free text.
      blend: which binder blend the coating was made with (free text, e.g. ``"zhu-77"``); a fit
        over several blends gives each its own A and B and shares rn. Empty for a one-blend fit.
    """

    test: str
    quantity: str
    value: float
    sigma: float
    source: str = ""
    blend: str = ""

    def __post_init__(self):
        if self.test not in TESTS:
            raise ValueError(f"Target.test must be one of {TESTS}, got {self.test!r}")
        if self.quantity not in QUANTITIES:
            raise ValueError(f"Target.quantity must be one of {QUANTITIES}, got {self.quantity!r}")
        # Read from text, the numbers are kept as floats: a target compares equal to its copy.
        object.__setattr__(self, "value", _validate.number("Target.value", self.value))
        object.__setattr__(self, "sigma", _validate.number("Target.sigma", self.sigma))
        if not math.isfinite(self.value):
            raise ValueError(f"Target.value must be finite, got {self.value!r}")
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"Target.sigma must be finite and > 0, got {self.sigma!r}")


def read_targets(path: Path | str) -> list[Target]:
    """Targets from a CSV with columns ``test, quantity, value, sigma, source`` and optionally
    ``blend`` (one row per measurement; lines starting with ``#`` are comments)."""
    try:
        with open(path, newline="") as fh:
            # Line numbers as an editor shows them: comments and blank lines counted.
            lines = [(k, line) for k, line in enumerate(fh, start=1) if line.strip() and not line.startswith("#")]
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read targets file {path}: {err}") from None
    if not lines:
        raise ValueError(f"{path}: no header and no targets; expected columns {list(CSV_COLUMNS)} (blend optional)")
    reader = csv.DictReader(line for _, line in lines)
    header = reader.fieldnames or []
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; expected {list(CSV_COLUMNS)} (blend optional)")
    targets = []
    for (number, _), r in zip(lines[1:], reader):
        short = [c for c in REQUIRED_COLUMNS if r.get(c) is None]
        if short or None in r:
            raise ValueError(f"{path}, line {number}: {len(header) + len(r.get(None, [])) - len(short)} fields for "
                             f"the {len(header)} columns {header}")
        try:
            targets.append(Target(test=r["test"].strip(), quantity=r["quantity"].strip(), value=r["value"].strip(),
                                  sigma=r["sigma"].strip(), source=r["source"], blend=(r.get("blend") or "").strip()))
        except ValueError as err:
            raise ValueError(f"{path}, line {number}: {err}") from None
    if not targets:
        raise ValueError(f"{path}: a header and no targets; add one row per measured figure")
    return targets


def write_targets(targets, path: Path | str) -> None:
    """Write ``targets`` in the format ``read_targets`` reads."""
    with io.atomic(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for t in targets:
            writer.writerow({c: getattr(t, c) for c in CSV_COLUMNS})
