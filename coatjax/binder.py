"""The binder: eq. (1) parameters of a pure starch/latex film, and Table 1.

A binder bridge pulls with ``F = A (1 - exp(-B eps)) pi Rb^2`` (eq. 1 of the reference paper).
From a film's tensile test, ``A`` is its maximum stress and ``A*B`` its initial modulus.
"""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import jax

from coatjax import _validate

DATA_FILE = Path(__file__).resolve().parent.parent / "data" / "binder_films.csv"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Binder:
    """Pure binder film properties (a PyTree: every field is a leaf, so ``jax.grad`` reaches them).

    Attributes:
      A: the film's maximum stress, MPa (> 0).
      B: dimensionless shape parameter of eq. (1) (> 0); ``A*B`` is the film's modulus.
      stf: strain to failure of the film as a fraction (2.0 means 200 %), (0, 100].
    """

    A: float
    B: float
    stf: float

    def __post_init__(self):
        _validate.positive("Binder.A", self.A, upper=1e6)
        _validate.positive("Binder.B", self.B, upper=1e6)
        _validate.positive("Binder.stf", self.stf, upper=100.0)

    @property
    def E(self):
        """Initial modulus of the film, ``A*B`` in MPa (the slope of eq. (1) at eps = 0)."""
        return self.A * self.B


def binder_table(path: Path | str = DATA_FILE) -> list[dict]:
    """Rows of Table 1 (``data/binder_films.csv``) as dicts with float fields."""
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(line for line in fh if not line.startswith("#"))]
    for r in rows:
        for key in ("latex_wt_pct", "A_MPa", "B", "E_MPa", "stf_pct"):
            r[key] = float(r[key])
    return rows


def binder_from_table(source: str, latex: float, path: Path | str = DATA_FILE) -> Binder:
    """The Table 1 binder of ``source`` ("zhu" or "najafi") with ``latex`` weight % latex.

    >>> binder_from_table("zhu", latex=77)
    Binder(A=9.4, B=24.0, stf=2.0)
    """
    rows = binder_table(path)
    sources = {r["source"] for r in rows}
    _validate.choice("source", source, sources)
    available = sorted(r["latex_wt_pct"] for r in rows if r["source"] == source)
    for r in rows:
        if r["source"] == source and abs(r["latex_wt_pct"] - float(latex)) < 1e-9:
            return Binder(A=r["A_MPa"], B=r["B"], stf=r["stf_pct"] / 100.0)
    raise ValueError(f"latex must be one of {[int(a) for a in available]} for source {source!r}, got {latex!r}")


def parse_binder(spec: str) -> Binder:
    """A binder from a ``SOURCE-LATEX`` string such as ``"zhu-77"`` (as the CLI takes it)."""
    source, _, latex = spec.partition("-")
    try:
        value = float(latex)
    except ValueError:
        raise ValueError(f"binder must look like 'zhu-77' or 'najafi-40', got {spec!r}") from None
    return binder_from_table(source, value)
