"""Particle size distributions of a pigment, by volume, as size instruments report them.

Laser diffraction and sedimentation (Sedigraph) give the cumulative *volume* (mass) fraction of
pigment finer than each diameter. A :class:`PSD` holds that curve as a table of diameters
``d_k`` (length, increasing) and fractions finer ``F_k`` (0 to 1), read between its points as
linear in ``log d`` (a log-uniform volume density inside each interval):

  - ``PSD.lognormal(d50, gsd)``: ``F(d) = Phi(ln(d / d50) / ln(gsd))``, the volume-weighted
    median ``d50`` and geometric standard deviation ``gsd``, tabulated between the volume
    quantiles ``tails`` and ``1 - tails`` (the finest and coarsest ``tails`` of the volume are
    left out: an untruncated lognormal has no smallest particle, and the fines' number grows
    as ``d^-3`` while they carry almost no volume);
  - ``PSD.from_table(diameters, percent_finer)``: a measured curve (``from_csv`` reads one).

A packing needs particle *numbers*: a particle of diameter ``d`` carries volume ``pi d^3 / 6``, so
the number density is the volume density over ``d^3``. ``draw`` takes particles in that
proportion until their total measure (volume in 3D, disc area in 2D: a monolayer of the
spheres) reaches the one asked for. In 2D the discs are the equatorial sections of the spheres
the curve describes, so their diameters follow the same number distribution.

``volume_stats(radii)`` gives the volume-weighted ``d50`` and ``gsd`` of a packing's radii (as an
instrument would report them) for ``packing_report``.
"""
from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
from scipy import special  # a dependency of jax

from coatjax import _validate

__all__ = ["PSD", "parse_psd", "volume_stats"]

# Points of the table a lognormal is tabulated on; the log-linear reading between them is then
# within 1e-4 of the exact lognormal cdf.
_LOGNORMAL_POINTS = 201


@dataclasses.dataclass(frozen=True)
class PSD:
    """A cumulative volume size distribution (see the module docstring).

    Attributes:
      diameters: (K,) increasing diameters > 0 (length: the unit of a packing's ``size``).
      finer: (K,) volume fraction finer than each diameter, non-decreasing from 0 at
        ``diameters[0]`` to 1 at ``diameters[-1]``.
      label: how the distribution was given (for reports and titles).
    """

    diameters: tuple
    finer: tuple
    label: str = "table"

    def __post_init__(self):
        d, f = _validate.float_array("diameters", self.diameters), _validate.float_array("finer", self.finer)
        if d.ndim != 1 or d.shape != f.shape or d.size < 2:
            raise ValueError(f"diameters and finer must be two 1D sequences of the same length >= 2, got shapes "
                             f"{d.shape} and {f.shape}")
        if not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise ValueError(f"diameters must be finite and > 0, got {d.tolist()}")
        if np.any(np.diff(d) <= 0):
            raise ValueError(f"diameters must increase strictly, got {d.tolist()}")
        if not np.all(np.isfinite(f)) or np.any(np.diff(f) < 0):
            raise ValueError(f"the fraction finer must not decrease with diameter, got {f.tolist()}")
        if abs(f[0]) > 1e-12 or abs(f[-1] - 1.0) > 1e-12:
            raise ValueError(f"the fraction finer must run from 0 at the smallest diameter to 1 at the largest, got "
                             f"{f[0]:g} to {f[-1]:g}")
        object.__setattr__(self, "diameters", tuple(float(x) for x in d))
        object.__setattr__(self, "finer", tuple(float(x) for x in f))

    # ---------------------------------------------------------------------------------------
    # Constructors
    # ---------------------------------------------------------------------------------------

    @classmethod
    def lognormal(cls, d50: float, gsd: float, tails: float = 0.01) -> "PSD":
        """The volume-weighted lognormal of median ``d50`` (length) and geometric standard
        deviation ``gsd`` (in (1, 4]), without its finest and coarsest ``tails`` of the volume
        (each in (0, 0.2]; default 1 %)."""
        d50 = _validate.scalar("d50", d50)
        gsd = _validate.scalar("gsd", gsd)
        tails = _validate.scalar("tails", tails)
        if not (d50 > 0 and math.isfinite(d50)):
            raise ValueError(f"d50 must be a finite number > 0 (a diameter), got {d50!r}")
        if not 1.0 < gsd <= 4.0:
            raise ValueError(f"gsd must be a number in (1, 4] (equal particles: psd=None), got {gsd!r}")
        if not 0.0 < tails <= 0.2:
            raise ValueError(f"tails must be a number in (0, 0.2], got {tails!r}")
        sigma = math.log(gsd)
        z = np.linspace(special.ndtri(tails), -special.ndtri(tails), _LOGNORMAL_POINTS)
        finer = (special.ndtr(z) - tails) / (1.0 - 2.0 * tails)
        finer[0], finer[-1] = 0.0, 1.0
        return cls(tuple(d50 * np.exp(sigma * z)), tuple(finer), label=f"lognormal d50={d50:g} gsd={gsd:g} tails={tails:g}")

    @classmethod
    def from_table(cls, diameters, percent_finer) -> "PSD":
        """A measured cumulative curve: ``percent_finer[k]`` per cent of the volume is finer than
        ``diameters[k]`` (length). Points are sorted by diameter; the curve is taken from its
        first point, where it must read 0 %, to its last, where it must read 100 % (a curve that
        does not reach them leaves the size range of the rest open: add the end points)."""
        d, p = _validate.float_array("diameters", diameters), _validate.float_array("percent_finer", percent_finer)
        if d.ndim != 1 or p.ndim != 1:
            raise ValueError(f"diameters and percent_finer must be 1D sequences, got shapes {d.shape} and {p.shape}")
        if d.shape != p.shape:
            raise ValueError(f"diameters and percent_finer must have the same length, got {d.size} and {p.size}")
        if np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 100)):
            raise ValueError(f"percent_finer must lie in [0, 100], got {p.tolist()}")
        if p.size and (p.min() != 0 or p.max() != 100):
            raise ValueError(f"percent_finer must run from 0 at the smallest diameter to 100 at the largest, got "
                             f"{p.min():g} to {p.max():g}")
        order = np.argsort(d, kind="stable")
        return cls(tuple(d[order]), tuple(p[order] / 100.0), label="table")

    @classmethod
    def from_csv(cls, path) -> "PSD":
        """A curve from a CSV file with a header row naming a ``diameter`` column and a
        ``percent_finer`` column (other columns are ignored), e.g. a Sedigraph export."""
        path = Path(path)
        try:
            with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: Excel's byte-order mark
                rows = list(csv.DictReader(fh))
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: cannot read a size distribution ({type(err).__name__}: {err})") from None
        if not rows or not {"diameter", "percent_finer"} <= set(rows[0]):
            raise ValueError(f"{path}: a size distribution needs the columns diameter and percent_finer, got "
                             f"{sorted(rows[0]) if rows else 'no rows'}")
        try:
            d = [float(r["diameter"]) for r in rows]
            p = [float(r["percent_finer"]) for r in rows]
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: every diameter and percent_finer must be a number ({err})") from None
        try:
            psd = cls.from_table(d, p)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        return dataclasses.replace(psd, label=path.name)

    # ---------------------------------------------------------------------------------------
    # What a packing needs
    # ---------------------------------------------------------------------------------------

    @property
    def d50(self) -> float:
        """Volume-weighted median diameter (length), read off the table."""
        return self.quantile(0.5)

    def quantile(self, q: float) -> float:
        """The diameter that ``q`` of the volume is finer than (log-linear between points)."""
        d, f = np.log(self.diameters), np.asarray(self.finer)
        return float(np.exp(np.interp(q, f, d)))

    def _intervals(self):
        """``(lo, hi, number weight)`` of each interval with volume: the number of particles per
        unit volume of pigment in it, ``dF * mean(d^-3)`` over a log-uniform ``d``."""
        lo, hi = np.asarray(self.diameters[:-1]), np.asarray(self.diameters[1:])
        dF = np.diff(self.finer)
        keep = dF > 0
        lo, hi, dF = lo[keep], hi[keep], dF[keep]
        mean_inv_cube = (lo**-3 - hi**-3) / (3.0 * np.log(hi / lo))
        return lo, hi, dF * mean_inv_cube

    def _mean_measure(self, dim: int) -> float:
        lo, hi, weight = self._intervals()
        p = weight / weight.sum()
        unit = math.pi / 6.0 if dim == 3 else math.pi / 4.0
        return unit * float(np.sum(p * _number_moment(lo, hi, dim)))

    def expected_count(self, measure: float, dim: int) -> float:
        """About how many particles ``draw`` takes to reach ``measure``."""
        return measure / self._mean_measure(dim)

    def draw(self, rng: np.random.Generator, measure: float, dim: int) -> np.ndarray:
        """Diameters of particles drawn from the number distribution until their total measure
        (3D: ``sum pi d^3 / 6``; 2D: ``sum pi d^2 / 4``) first reaches ``measure`` (length^dim).
        Deterministic for a given ``rng`` state."""
        lo, hi, weight = self._intervals()
        p = weight / weight.sum()
        unit = math.pi / 6.0 if dim == 3 else math.pi / 4.0
        mean_measure = self._mean_measure(dim)
        out, total = [], 0.0
        while total < measure:
            chunk = max(16, int(1.1 * (measure - total) / mean_measure) + 16)
            k = rng.choice(lo.size, size=chunk, p=p)
            # Inside an interval the number density per log d goes as d^-3: inverse cdf.
            a, b = lo[k] ** -3, hi[k] ** -3
            d = (a - rng.uniform(0.0, 1.0, size=chunk) * (a - b)) ** (-1.0 / 3.0)
            cum = total + np.cumsum(unit * d**dim)
            stop = int(np.searchsorted(cum, measure)) + 1  # the first particle reaching it
            out.append(d[:stop])
            total = float(cum[min(stop, chunk) - 1])
        return np.concatenate(out)


def _number_moment(lo, hi, power):
    """``E[d^power]`` over the particles of an interval ``[lo, hi]`` whose volume is log-uniform
    in ``d`` (number density per log d proportional to ``d^-3``); ``power`` is 2 or 3."""
    norm = (lo**-3.0 - hi**-3.0) / 3.0
    k = power - 3.0
    top = np.log(hi / lo) if k == 0 else (hi**k - lo**k) / k
    return top / norm


def volume_stats(radii) -> dict:
    """Volume-weighted statistics of particle diameters ``2 r`` (weights ``r^3``, as an
    instrument weighs spheres): ``d50`` (median, length), ``gsd`` (``exp`` of the weighted
    standard deviation of ``ln d``), ``d10`` and ``d90``, and ``size_ratio`` (largest over
    smallest diameter)."""
    d = 2.0 * np.asarray(radii, dtype=float)
    order = np.argsort(d)
    d = d[order]
    w = d**3 / np.sum(d**3)
    cum = np.cumsum(w) - 0.5 * w  # each particle's volume centred on its own step

    def q(p):
        return float(np.interp(p, cum, d))

    mean_log = float(np.sum(w * np.log(d)))
    sd_log = float(np.sqrt(np.sum(w * (np.log(d) - mean_log) ** 2)))
    return {"d10": q(0.1), "d50": q(0.5), "d90": q(0.9), "gsd": math.exp(sd_log),
            "size_ratio": float(d[-1] / d[0])}


def parse_psd(spec) -> PSD | None:
    """A size distribution from the CLI's text: ``"lognormal:D50,GSD"`` or
    ``"lognormal:D50,GSD,TAILS"`` (``PSD.lognormal``), a CSV file of ``diameter`` and
    ``percent_finer`` columns (``PSD.from_csv``), or ``"equal"`` for equal particles (None)."""
    text = str(spec).strip()
    if text.lower() == "equal":
        return None
    if text.lower().startswith("lognormal:"):
        parts = [p.strip() for p in text.split(":", 1)[1].split(",")]
        if len(parts) not in (2, 3):
            raise ValueError(f"psd 'lognormal:D50,GSD[,TAILS]' needs two or three numbers, got {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"psd 'lognormal:D50,GSD[,TAILS]' needs numbers, got {text!r}") from None
        return PSD.lognormal(*values)
    path = Path(text)
    if path.suffix.lower() == ".csv" or path.exists():
        if not path.is_file():
            raise ValueError(f"psd file {path} does not exist")
        return PSD.from_csv(path)
    raise ValueError(f"psd must be 'equal', 'lognormal:D50,GSD[,TAILS]' or a CSV file of diameter and percent_finer, "
                     f"got {text!r}")
