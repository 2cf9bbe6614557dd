"""Binder bridges between pigment particles: detection, strain, eq. (1), and contact repulsion.

All forces are central and act along the line of centres. The sign convention is that a
positive ``bond_force`` pulls the two particles together (tension). Units: lengths in the
packing's unit, stresses (``A``) in MPa, so forces are in MPa * length^2.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import neighbours


@dataclasses.dataclass(frozen=True)
class BondTable:
    """Bonded pairs found once at set-up (fixed topology).

    Attributes:
      i, j: (M,) int particle indices with ``i < j``.
      h0: (M,) initial surface gap ``|x_i - x_j| - r_i - r_j`` (length).
    """

    i: np.ndarray
    j: np.ndarray
    h0: np.ndarray

    @property
    def count(self) -> int:
        return int(self.i.shape[0])


def pair_size(radii, i, j):
    """(P,) size of each pair ``(i, j)`` in mean radii: ``min(r_i, r_j) / r_mean``.

    The bond criterion and the bridge radius of a pair of unequal particles scale with the
    smaller particle: a pair is bonded if ``h0 < rn * r_mean * pair_size`` and its bridge has
    radius ``rb * r_mean * pair_size``. A bridge neck scales with the smaller particle it holds
    (the convention of the parallel-bond model, Potyondy & Cundall, Int. J. Rock Mech. Min. Sci.
    41 (2004) 1329, ``Rb = lambda min(R_A, R_B)``), and the binder gathered at a contact, which
    sets how wide a gap it spans, scales with the same surface. For equal particles it is
    exactly 1, so the model reduces exactly (bit for bit) to the equal-sphere one.
    """
    radii = np.asarray(radii, dtype=float)
    i, j = np.asarray(i, dtype=int), np.asarray(j, dtype=int)
    if radii.size == 0 or np.ptp(radii) == 0:
        return np.ones(i.shape)
    return np.minimum(radii[i], radii[j]) / float(radii.mean())


def largest_pair_size(radii) -> float:
    """The largest ``pair_size`` any pair can have: the largest radius over the mean (exactly 1
    for equal particles). ``rn`` times it (and the mean radius) is the widest gap a bond spans."""
    radii = np.asarray(radii, dtype=float)
    return float(radii.max() / radii.mean()) if np.ptp(radii) else 1.0


def smallest_gap(positions, radii, box) -> float:
    """The smallest initial surface gap of any pair over its ``r_mean * pair_size`` (mean
    radii for equal particles): the ``rn`` below which no pair is bonded. Pairs farther apart
    than four largest radii are not searched; inf if there is none closer."""
    radii = np.asarray(radii, dtype=float)
    i, j, h = neighbours.pairs_within_gap(positions, radii, box, 4.0 * float(radii.max()))
    return float(np.min(h / pair_size(radii, i, j))) / float(radii.mean()) if h.size else float("inf")


def find_bonds(positions, radii, box, rn: float) -> BondTable:
    """Bonds: pairs whose initial surface gap ``h0`` is below ``rn`` times the pair's size,
    ``r_mean * pair_size`` (the mean radius for equal particles)."""
    radii = np.asarray(radii, dtype=float)
    reach = rn * float(np.mean(radii)) * largest_pair_size(radii)
    i, j, h0 = neighbours.pairs_within_gap(positions, radii, box, reach)
    bonded = h0 < rn * float(np.mean(radii)) * pair_size(radii, i, j)
    return BondTable(i=i[bonded], j=j[bonded], h0=h0[bonded])


@jax.custom_jvp
def _tension_potential(x):
    """``x + expm1(-x)``, the integral of ``1 - exp(-x)``; its custom derivative ``-expm1(-x)``
    avoids the cancellation of ``1 - exp(-x)`` at the tiny strains (1e-8) of the initial tangent."""
    return x + jnp.expm1(-x)


@_tension_potential.defjvp
def _tension_potential_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _tension_potential(x), -jnp.expm1(-x) * dx


def bond_force(eps, A, B, area):
    """Eq. (1) with a bridge in compression, force in MPa * length^2 (positive pulls together).

    ``F = A (1 - exp(-B eps)) area`` for ``eps >= 0`` and ``F = A B eps area`` for ``eps < 0``:
    a compressed bridge resists with the binder's own modulus ``A*B``, so ``F`` and its slope
    ``A B area`` are continuous at ``eps = 0``. ``area = pi Rb^2``.
    """
    tension = -jnp.expm1(-B * jnp.where(eps > 0, eps, 0.0))
    return A * area * (tension + B * jnp.where(eps > 0, 0.0, eps))


def bond_energy(eps, L0, A, B, area, C_literal=None):
    """Energy stored in one bridge, ``U = L0 * integral_0^eps F(e) de`` (MPa * length^3).

    ``L0`` is the rest length that ``eps`` is measured on (``h0`` for the gap strain), so that
    ``dU/dh = F``. Tension: ``U = L0 A area (eps + expm1(-B eps)/B)``. Compression: ``U = L0 A B
    area eps^2 / 2``, or with the paper's literal law ``F = C eps`` (``C_literal`` given),
    ``U = L0 C eps^2 / 2``. Each branch sees only its own sign of ``eps`` so neither overflows.
    """
    # where, not maximum/minimum: at eps == 0 those split the derivative between the branches
    # and would halve the initial tangent.
    et, ec = jnp.where(eps > 0, eps, 0.0), jnp.where(eps > 0, 0.0, eps)
    tension = A * area * _tension_potential(B * et) / B
    stiffness = A * B * area if C_literal is None else C_literal
    return L0 * (tension + 0.5 * stiffness * ec**2)


def contact_energy(h, C, r_mean):
    """Repulsion of overlapping surfaces (``h < 0``), bonded or not: ``F = C * (-h) / r_mean``.

    ``C`` is in force units (MPa * length^2): the force at an overlap of one mean radius.
    ``U = C h^2 / (2 r_mean)`` for ``h < 0``, zero otherwise.
    """
    overlap = jnp.maximum(-h, 0.0)
    return 0.5 * C * overlap**2 / r_mean


def pair_columns(x, i, j):
    """``x[j] - x[i]`` as a list of its ``dim`` columns: XLA's CPU gather of one column is about
    four times faster than that of rows of 2-3 (measured on 8 800 pairs: 79 against 320 us
    for the distances), so pair kernels gather and compute column by column."""
    return [x[:, c][j] - x[:, c][i] for c in range(x.shape[1])]


def pair_stretch(disp, i, j, sep0, d0):
    """Separation and stretch of pairs from the particles' displacements ``disp`` (N, dim).

    ``sep0`` (P, dim) and ``d0`` (P,) are the pairs' reference separation ``x0[j] - x0[i]`` and
    distance. Returns ``(sep, d, s)``: the current separation as a list of its ``dim`` columns,
    the distance ``d = |sep|`` (0 with a finite gradient for a self-pair, ``safe_norm``) and the
    stretch ``s = d - d0``, written as ``(2 sep0 + w).w / (d + d0)`` with ``w = disp[j] - disp[i]``
    so that it carries the relative precision of ``w``: in float32 a gap of 0.005 radii at 100
    radii from the origin keeps its strain to about 1e-4, where ``d - d0`` of positions would
    leave none (a position's round-off is 1e-5 radii there).
    """
    w = pair_columns(disp, i, j)
    sep = [s0 + wc for s0, wc in zip(_columns(sep0), w)]
    sq = sum(c * c for c in sep)
    positive = sq > 0
    d = jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)
    s = sum((2.0 * s0 + wc) * wc for s0, wc in zip(_columns(sep0), w)) / (d + d0)
    return sep, d, s


def _columns(a):
    return [a[:, c] for c in range(a.shape[1])]


def bond_strain(s, h0, d0, strain: str = "gap"):
    """Local strain of a bridge whose pair is stretched by ``s = d - d0`` (``pair_stretch``).

    ``"gap"`` (default): ``eps = (h - h0) / h0 = s / h0`` with ``h`` the current surface gap,
    i.e. the strain of a bridge spanning the gap. ``"center"``: ``eps = (d - d0) / d0 = s / d0``
    on the centre-to-centre distance, the strain of a spring between centres (much softer: the
    same separation change is divided by ``d0 ~ 2`` radii instead of ``h0 ~ 0.01 - 1``).
    """
    if strain not in ("gap", "center"):
        raise ValueError(f"strain must be 'gap' or 'center', got {strain!r}")
    return s / (h0 if strain == "gap" else d0)
