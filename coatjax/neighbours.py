"""Neighbour searches: which pairs of particles are within a distance of each other.

Three searches, for three kinds of geometry, all here:

- ``pairs_within_gap``: a test sample in free space (real ends and surfaces), or with a periodic
  width, by jax-md's cell list (``jax_md.partition.neighbor_list``): bonds and contact candidates
  at set-up.
- ``overlapping_pairs``: a deformed sample after a run, by scipy's k-d tree: its extent follows
  the deformation, which a cell list would compile anew for.
- ``periodic_pairs``: the packing generator's periodic box, by a cell list compiled with numba:
  jamming rebuilds its list hundreds of times, and must round alike on every CPU (``packing``).
"""
from __future__ import annotations

import functools
import importlib
import importlib.util
import itertools
import math
import sys
import types

import jax.numpy as jnp
import numba
import numpy as np


def _import_jax_md():
    """jax-md's ``partition`` and ``space``, without the rest of the package.

    ``import jax_md`` imports every submodule, and some of them (``rigid_body``, ``energy``,
    ``nn``) compile about 130 small XLA programs at import. That took 7.0 s of each process's
    start on this project's machine, against 0.07 s for the two modules used here. Unless
    ``jax_md`` is imported already, they are loaded under a bare stand-in for the package,
    which is then dropped. A later ``import jax_md`` runs the real package, which takes up the
    loaded submodules.
    """
    if "jax_md" not in sys.modules:
        stand_in = types.ModuleType("jax_md")
        stand_in.__path__ = list(importlib.util.find_spec("jax_md").submodule_search_locations)
        sys.modules["jax_md"] = stand_in
        try:
            importlib.import_module("jax_md.partition")
        finally:
            del sys.modules["jax_md"]
    return sys.modules["jax_md.partition"], sys.modules["jax_md.space"]


partition, space = _import_jax_md()


@functools.lru_cache(maxsize=32)
def _neighbor_fn(cell_box: tuple, cutoff: float):
    displacement, _ = space.free()
    return partition.neighbor_list(displacement, jnp.asarray(cell_box), cutoff, format=partition.OrderedSparse,
                                   capacity_multiplier=1.5)


def pairs_within_gap(positions, radii, box, max_gap: float, period=None):
    """All pairs whose surface gap is below ``max_gap``, found with a jax-md neighbour list.

    Free space by default: a test sample has real ends and surfaces. ``period`` (dim,) lengths
    (packing length) makes the axes where it is > 0 periodic with that length (a periodic width,
    ``loading.width_period``): the positions must lie in ``[0, period)`` along them, and a pair's
    gap is that of its nearest image (``min_image``).
    Each such period must be at least twice the search reach ``2 max(radii) + max_gap``, so that
    no pair meets two images of the other particle (a ``ValueError`` says so otherwise).

    Returns ``(i, j, h)`` NumPy arrays, ``i < j``, with ``h`` the current surface gap, sorted
    by ``(i, j)``.
    """
    positions = np.ascontiguousarray(positions, dtype=float)
    radii = np.ascontiguousarray(radii, dtype=float)
    if positions.shape[0] < 2:
        empty = np.zeros(0, dtype=int)
        return empty, empty, np.zeros(0)
    # Rounded up to a 2^(1/16) grid (at most 4.4 % further; the filter below is exact): nearby
    # gaps, such as the rn of a fit, then share one compiled neighbour list.
    cutoff = 2.0 ** (math.ceil(16.0 * math.log2(2.0 * float(radii.max()) + float(max_gap))) / 16.0)
    if period is None:
        lo, hi, h = _search(positions, radii, box, cutoff)
    else:
        period = _checked_period(period, positions, reach=2.0 * float(radii.max()) + float(max_gap))
        lo, hi, h = _periodic_search(positions, radii, box, cutoff, period)
    sel = h < max_gap
    return lo[sel], hi[sel], h[sel]


def min_image(d, period):
    """Separations ``d`` (..., dim) with every periodic axis (``period > 0``) wrapped to the nearest
    image, ``d - period round(d / period)``; free axes (``period == 0``) and ``period=None`` leave
    ``d`` as it is."""
    if period is None:
        return d
    period = np.asarray(period, dtype=float)
    periodic = period > 0
    length = np.where(periodic, period, 1.0)
    return d - np.where(periodic, length * np.round(d / length), 0.0)


def _checked_period(period, positions, reach):
    period = np.asarray(period, dtype=float)
    if period.shape != (positions.shape[1],) or not np.all(np.isfinite(period)) or np.any(period < 0):
        raise ValueError(f"period must hold one length >= 0 per axis ({positions.shape[1]}), got {period!r}")
    for axis in np.flatnonzero(period > 0):
        along = positions[:, axis]
        if along.min() < 0 or along.max() >= period[axis]:
            raise ValueError(f"positions along the periodic axis {axis} must lie in [0, {period[axis]:g})")
        if period[axis] < 2.0 * reach:
            raise ValueError(f"a periodic width of {period[axis]:g} is too narrow for a pair search that reaches "
                             f"{reach:.3g} (two largest radii plus the bond or contact gap): it must be at least "
                             f"{2.0 * reach:.3g}, so that no pair is bonded to two images of the other particle")
    return period


def _periodic_search(positions, radii, box, cutoff, period):
    """``_search`` with the axes where ``period > 0`` periodic: the particles within ``cutoff`` of
    each face of such an axis are copied one period across it (after the axes before it, so that
    edges and corners get their copies too), the free-space search runs on the particles and their
    copies, and a pair with a copy is the pair of the originals at their nearest image. Every image
    within ``cutoff`` of the box is then present, so each pair has a member that is no copy."""
    n = positions.shape[0]
    x, source = positions, np.arange(n)
    for axis in np.flatnonzero(period > 0):
        copies = []
        for near, shift in ((x[:, axis] < cutoff, period[axis]), (x[:, axis] >= period[axis] - cutoff, -period[axis])):
            moved = x[near].copy()
            moved[:, axis] += shift
            copies.append((moved, source[near]))
        x = np.concatenate([x] + [m for m, _ in copies])
        source = np.concatenate([source] + [s for _, s in copies])
    lo, hi, _ = _search(x, np.concatenate([radii, radii[source[n:]]]), box, cutoff)
    real = lo < n  # a pair of copies repeats a pair of originals (or of their images)
    i, j = source[lo[real]].astype(lo.dtype), source[hi[real]].astype(lo.dtype)  # the free search's index type
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    # Each pair across a face is found twice, as (a, copy of b) and (copy of a, b), and may also be
    # found directly where the cutoff, rounded up, reaches both ways; it is kept once. A
    # particle's own copy is a period away, beyond the cutoff.
    pairs = np.unique(np.stack([lo, hi], axis=1)[lo != hi], axis=0).reshape(-1, 2)  # sorted by (i, j)
    lo, hi = pairs[:, 0], pairs[:, 1]
    h = np.linalg.norm(min_image(positions[hi] - positions[lo], period), axis=1) - radii[lo] - radii[hi]
    return lo, hi, h


def _search(positions, radii, box, cutoff):
    """``(i, j, h)`` of every pair with centres closer than ``cutoff`` (jax-md cell list), sorted."""
    n = positions.shape[0]
    # The cell list needs a box that covers every centre: shift the (possibly deformed) sample
    # to the origin and pad it, so nothing wraps around. Rounding the box up to whole cells lets
    # calls on similar samples share one compiled neighbour list.
    origin = np.minimum(positions.min(axis=0), 0.0)
    cover = np.maximum(np.asarray(box, dtype=float), positions.max(axis=0)) - origin + cutoff
    cell_box = tuple(float(c) for c in np.ceil(cover / cutoff) * cutoff)
    shifted = jnp.asarray(positions - origin)
    neighbor_fn = _neighbor_fn(cell_box, round(cutoff, 12))
    nbrs = neighbor_fn.allocate(shifted)
    # Capacity is fixed at allocation; overflow can only be detected on the host.
    if bool(nbrs.did_buffer_overflow):
        nbrs = neighbor_fn.allocate(shifted, extra_capacity=int(nbrs.idx.shape[1]))
    i, j = (np.asarray(a) for a in nbrs.idx)
    keep = i < n
    i, j = i[keep], j[keep]
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    h = np.linalg.norm(positions[hi] - positions[lo], axis=1) - radii[lo] - radii[hi]
    order = np.lexsort((hi, lo))
    return lo[order], hi[order], h[order]


def overlapping_pairs(x, radii, keep=None, period=None):
    """``(i, j)``, ``i < j``, of the pairs whose surfaces overlap at ``x`` (NumPy), among the
    particles where ``keep`` is true (default all); ``period`` as for ``pairs_within_gap`` (the
    nearest image along a periodic axis).

    A k-d tree on the host (scipy's), not ``pairs_within_gap``: a jax-md cell list sized to the
    final, deformed sample would compile anew for nearly every run (its shapes follow the
    positions), and a particle may have flown far from the rest.
    """
    from scipy.spatial import cKDTree  # a dependency of jax

    index = np.arange(x.shape[0]) if keep is None else np.flatnonzero(keep)
    points, boxsize = x[index], None
    if period is not None:
        # scipy's toroidal tree: period 0 leaves an axis free, and a periodic one wants [0, period).
        boxsize = np.asarray(period, dtype=float)
        points = np.where(boxsize > 0, np.mod(points, np.where(boxsize > 0, boxsize, 1.0)), points)
        points = np.where(boxsize > 0, np.minimum(points, np.nextafter(boxsize, 0.0)), points)
    pairs = cKDTree(points, boxsize=boxsize).query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    i, j = index[pairs.min(axis=1)], index[pairs.max(axis=1)]
    overlap = np.linalg.norm(min_image(x[j] - x[i], period), axis=1) < radii[i] + radii[j]
    return i[overlap], j[overlap]


def periodic_pairs(positions: np.ndarray, box: np.ndarray, reach: float):
    """All pairs ``i < j`` whose minimum-image distance is below ``reach`` (periodic box).

    A cell list compiled with numba: cells of side >= reach, each pair of neighbouring cells
    visited once. An axis with fewer than 3 such cells is kept as one cell (all pairs along it
    are candidates), which keeps thin boxes exact. jax-md's neighbour list does the same job,
    but on a CPU its rebuild costs ~50 ms for 1500 particles and the first relaxation from
    random centres needs hundreds.

    The pairs come in a fixed order: by cell offset (in ``itertools.product`` order, each pair
    of cells once), then by particle ``a``, then by the other particle's index within its cell.
    The jamming sums its forces in this order, so the order is part of what makes a seed's
    packing the same everywhere (``packing._Relaxer``).

    Returns (i, j) int64 arrays.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    box = np.ascontiguousarray(box, dtype=np.float64)
    cells = np.floor(box / reach).astype(np.int64)
    cells = np.where(cells >= 3, cells, 1)
    axes = [(-1, 0, 1) if c >= 3 else (0,) for c in cells]
    # Each pair of neighbouring cells once: the offsets whose first nonzero entry is positive.
    offsets = np.array([o for o in itertools.product(*axes) if next((x for x in o if x), 1) > 0],
                       dtype=np.int64).reshape(-1, box.size)
    # Room for 1.25 times the pairs of a uniform density, so that one pass fills it; a second
    # pass, sized by the first's count, where the particles are more clustered than that.
    n, dim = positions.shape
    ball = math.pi * reach**2 if dim == 2 else 4.0 / 3.0 * math.pi * reach**3
    room = min(int(1.25 * n * n * ball / (2.0 * float(np.prod(box)))) + 64, n * (n - 1) // 2)
    i, j = np.empty(room, np.int64), np.empty(room, np.int64)
    count = _cell_pairs(positions, box, cells, offsets, float(reach), i, j)
    if count > room:
        i, j = np.empty(count, np.int64), np.empty(count, np.int64)
        _cell_pairs(positions, box, cells, offsets, float(reach), i, j)
    return i[:count], j[:count]


@numba.njit(cache=True, nogil=True)
def _cell_pairs(positions, box, cells, offsets, reach, out_i, out_j):
    """The cell-list pass of ``periodic_pairs``: counts the pairs closer than ``reach`` and
    writes (``min, max`` of the two indices) as many of them as ``out_i`` and ``out_j`` hold.
    Distances round as NumPy's ``d - box round(d / box)`` and a left-to-right sum of squares do."""
    n, dim = positions.shape
    ncell = 1
    for c in range(dim):
        ncell *= cells[c]
    coord = np.empty((n, dim), np.int64)
    flat = np.empty(n, np.int64)
    for a in range(n):
        f = 0
        for c in range(dim):
            k = min(np.int64(positions[a, c] / box[c] * np.float64(cells[c])), cells[c] - 1)
            coord[a, c] = k
            f = f * cells[c] + k
        flat[a] = f
    counts = np.zeros(ncell, np.int64)
    for a in range(n):
        counts[flat[a]] += 1
    starts = np.empty(ncell, np.int64)
    total = 0
    for q in range(ncell):
        starts[q] = total
        total += counts[q]
    order = np.empty(n, np.int64)  # particles by cell, in index order within a cell
    fill = starts.copy()
    for a in range(n):
        order[fill[flat[a]]] = a
        fill[flat[a]] += 1
    reach2 = reach * reach
    m = 0
    for o in range(offsets.shape[0]):
        same_cell = True
        for c in range(dim):
            if offsets[o, c] != 0:
                same_cell = False
        for a in range(n):
            other = 0
            for c in range(dim):
                other = other * cells[c] + (coord[a, c] + offsets[o, c]) % cells[c]
            for k in range(counts[other]):
                b = order[starts[other] + k]
                if same_cell and b <= a:
                    continue
                d2 = 0.0
                for c in range(dim):
                    x = positions[a, c] - positions[b, c]
                    if 2.0 * abs(x) >= box[c]:  # else rint(x / L) = 0 and x is its own image
                        x = x - box[c] * np.rint(x / box[c])
                    d2 = x * x if c == 0 else d2 + x * x
                if d2 < reach2:
                    if m < out_i.size:
                        out_i[m] = min(a, b)
                        out_j[m] = max(a, b)
                    m += 1
    return m


def squared_norms(d):
    """Row-wise ``|d|^2``, summed axis by axis (``einsum`` may fuse multiply-adds on some CPUs)."""
    out = d[:, 0] * d[:, 0]
    for c in range(1, d.shape[1]):
        out = out + d[:, c] * d[:, c]
    return out
