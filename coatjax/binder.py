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
    """A binder from the CLI's text: a Table 1 name ``SOURCE-LATEX`` (``"zhu-77"``,
    ``"Najafi-40"``; any case), or a film's own eq. (1) data ``"A=9.4,B=24,stf=2.0"`` (A in MPa,
    B dimensionless, stf a fraction; fields in any order, each once)."""
    spec = str(spec).strip()
    if "=" in spec:
        return _binder_fields(spec)
    source, _, latex = spec.lower().partition("-")
    try:
        value = float(latex)
    except ValueError:
        raise ValueError(f"binder must be a Table 1 name such as 'zhu-77' or 'najafi-40', or A=MPa,B=-,stf=fraction "
                         f"such as 'A=9.4,B=24,stf=2.0', got {spec!r}") from None
    return binder_from_table(source, value)


def _binder_fields(spec: str) -> Binder:
    """``"A=9.4,B=24,stf=2.0"`` as a ``Binder`` (``parse_binder``)."""
    fields = {}
    for part in spec.split(","):
        key, eq, text = (t.strip() for t in part.partition("="))
        if not eq or key not in BINDER_FIELDS:
            raise ValueError(f"binder fields are {', '.join(f'{k}=' for k in BINDER_FIELDS)} (A in MPa, B "
                             f"dimensionless, stf a fraction), e.g. 'A=9.4,B=24,stf=2.0'; got {part.strip()!r} in {spec!r}")
        if key in fields:
            raise ValueError(f"binder gives {key} twice in {spec!r}")
        try:
            fields[key] = float(text)
        except ValueError:
            raise ValueError(f"binder {key} must be a number, got {text!r} in {spec!r}") from None
    missing = [k for k in BINDER_FIELDS if k not in fields]
    if missing:
        raise ValueError(f"binder {spec!r} gives no {', '.join(missing)}: it needs A (MPa), B and stf (fraction)")
    return Binder(**fields)


# The fields of a binder given by its film data (``parse_binder``).
BINDER_FIELDS = ("A", "B", "stf")
