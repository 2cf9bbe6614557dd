"""Fitted parameters and their unconstrained coordinates.

The optimiser works on ``z``: for every blend ``b`` (in ``Space.blends``) ``A_b = exp(z)`` and
``B_b = exp(z)`` (both > 0), and one ``rn = lo + (hi - lo) sigmoid(z_rn)`` shared by all blends
(inside the range the packing allows): ``z = (log A_1, log B_1, log A_2, ..., logit rn)``.
Parameters stay valid by construction: nothing is ever clipped. A single blend (the usual case)
has ``z = (log A, log B, logit rn)`` and plain ``{"A", "B", "rn"}`` parameters.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from coatjax import _validate

NAMES = ("A", "B", "rn")
PER_BLEND = ("A", "B")


@dataclasses.dataclass(frozen=True)
class Space:
    """The map between parameters and ``z``.

    Attributes:
      rn_range: ``(lo, hi)`` of the shared rn, in mean radii.
      blends: labels of the binder blends fitted at once (each has its own A and B); the
        default, one unnamed blend, is a plain fit of ``A``, ``B`` and ``rn``.
    """

    rn_range: tuple[float, float]
    blends: tuple[str, ...] = ("",)

    @property
    def single(self) -> bool:
        return len(self.blends) == 1

    @property
    def labels(self) -> tuple[str, ...]:
        """Name of each coordinate of ``z``: ``("A", "B", "rn")``, or ``"A[blend]"`` ... ``"rn"``."""
        if self.single:
            return NAMES
        return tuple(f"{n}[{b}]" for b in self.blends for n in PER_BLEND) + ("rn",)

    def names(self) -> tuple[str, ...]:
        """The parameter (``"A"``, ``"B"`` or ``"rn"``) of each coordinate of ``z``."""
        return tuple(PER_BLEND) * len(self.blends) + ("rn",)

    def columns(self, blend) -> list[int]:
        """Indices in ``z`` of the ``(A, B, rn)`` that a simulation of ``blend`` uses."""
        k = self.blends.index(blend)
        return [2 * k, 2 * k + 1, 2 * len(self.blends)]

    def to_z(self, params) -> np.ndarray:
        """``params``: ``{"A", "B", "rn"}``; with several blends ``A`` and ``B`` may each be one
        value for all blends or a mapping from blend to value."""
        if not isinstance(params, dict):
            raise ValueError(f"init must be a dict {{'A': MPa, 'B': -, 'rn': mean radii}}, got {type(params).__name__}")
        missing = [k for k in ("A", "B", "rn") if k not in params]
        if missing:
            raise ValueError(f"init gives no {', '.join(missing)}: it needs A (MPa), B and rn (mean radii), "
                             f"got keys {sorted(params)}")
        lo, hi = self.rn_range
        t = (_validate.number("rn", params["rn"]) - lo) / (hi - lo)
        if not 0.0 < t < 1.0:
            raise ValueError(f"rn must lie inside the packing's range ({lo:.4g}, {hi:.4g}), got {params['rn']!r}")
        z = []
        for blend in self.blends:
            for name in PER_BLEND:
                value = params[name]
                if isinstance(value, dict):
                    if blend not in value:
                        raise ValueError(f"{name} gives no value for blend {blend!r} (blends: {list(self.blends)})")
                    value = value[blend]
                if not _validate.number(name, value) > 0:
                    raise ValueError(f"{name} must be > 0, got {value!r}")
                z.append(np.log(float(value)))
        return np.array(z + [np.log(t / (1.0 - t))])

    def blend_params(self, z, blend) -> dict:
        """``{"A", "B", "rn"}`` of one blend at ``z``."""
        lo, hi = self.rn_range
        a, b, r = (z[c] for c in self.columns(blend))
        return dict(A=float(np.exp(a)), B=float(np.exp(b)), rn=float(lo + (hi - lo) / (1.0 + np.exp(-r))))

    def to_params(self, z) -> dict:
        """``{"A", "B", "rn"}`` (floats); with several blends ``A`` and ``B`` map blend to value."""
        if self.single:
            return self.blend_params(z, self.blends[0])
        per = {b: self.blend_params(z, b) for b in self.blends}
        return dict(A={b: p["A"] for b, p in per.items()}, B={b: p["B"] for b, p in per.items()},
                    rn=per[self.blends[0]]["rn"])

    def nest(self, values) -> dict:
        """Per-coordinate ``values`` arranged like ``to_params`` (for uncertainties and flags)."""
        values = list(values)
        if self.single:
            return dict(zip(NAMES, values))
        return dict(A={b: values[2 * k] for k, b in enumerate(self.blends)},
                    B={b: values[2 * k + 1] for k, b in enumerate(self.blends)}, rn=values[-1])

    def jacobian(self, z) -> np.ndarray:
        """``d params / d z`` (diagonal), one entry per coordinate of ``z``."""
        lo, hi = self.rn_range
        s = 1.0 / (1.0 + np.exp(-z[-1]))
        return np.concatenate([np.exp(z[:-1]), [(hi - lo) * s * (1.0 - s)]])


def rn_range(packing, upper: float = 2.0) -> tuple[float, float]:
    """The range of ``rn`` a fit may explore on ``packing``: from twice its smallest surface gap
    in units of the pair's size (``bonds.pair_size``: the mean radius for equal particles, so
    that at its lower end some pairs are still bonded) to ``upper``."""
    from coatjax import bonds

    smallest = bonds.smallest_gap(packing.positions, packing.radii, packing.box)
    if not smallest < 0.5:
        raise ValueError("no two particles of the packing are within half a mean radius of each other: "
                         "nothing can be bonded")
    return (max(2.0 * smallest, 0.02), float(upper))
