"""Fitted parameters and their unconstrained coordinates.

The optimiser works on ``z``; ``A = exp(z_A)``, ``B = exp(z_B)`` (both > 0) and
``rn = lo + (hi - lo) sigmoid(z_rn)`` (inside the range the packing allows). Parameters stay
valid by construction: nothing is ever clipped.
"""
from __future__ import annotations

import dataclasses

import numpy as np

NAMES = ("A", "B", "rn")


@dataclasses.dataclass(frozen=True)
class Space:
    """The map between ``params`` (dict A, B, rn) and ``z`` (array of 3)."""

    rn_range: tuple[float, float]

    def to_z(self, params) -> np.ndarray:
        lo, hi = self.rn_range
        t = (float(params["rn"]) - lo) / (hi - lo)
        if not 0.0 < t < 1.0:
            raise ValueError(f"rn must lie inside the packing's range ({lo:.4g}, {hi:.4g}), got {params['rn']!r}")
        for name in ("A", "B"):
            if not float(params[name]) > 0:
                raise ValueError(f"{name} must be > 0, got {params[name]!r}")
        return np.array([np.log(float(params["A"])), np.log(float(params["B"])), np.log(t / (1.0 - t))])

    def to_params(self, z) -> dict:
        lo, hi = self.rn_range
        return dict(A=float(np.exp(z[0])), B=float(np.exp(z[1])), rn=float(lo + (hi - lo) / (1.0 + np.exp(-z[2]))))

    def jacobian(self, z) -> np.ndarray:
        """``d params / d z`` (diagonal), in the order of ``NAMES``."""
        lo, hi = self.rn_range
        s = 1.0 / (1.0 + np.exp(-z[2]))
        return np.array([np.exp(z[0]), np.exp(z[1]), (hi - lo) * s * (1.0 - s)])


def rn_range(packing, upper: float = 2.0) -> tuple[float, float]:
    """The range of ``rn`` a fit may explore on ``packing``: from twice its smallest surface gap
    (so that at its lower end some pairs are still bonded) to ``upper`` mean radii."""
    from coatjax import bonds

    x, r, box = (np.asarray(a, dtype=float) for a in (packing.positions, packing.radii, packing.box))
    _, _, h = bonds.pairs_within_gap(x, r, box, 0.5 * float(r.mean()))
    if not h.size:
        raise ValueError("no two particles of the packing are within half a mean radius of each other: "
                         "nothing can be bonded")
    smallest = float(h.min()) / float(r.mean())
    return (max(2.0 * smallest, 0.02), float(upper))
