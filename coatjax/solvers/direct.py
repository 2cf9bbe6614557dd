"""A direct factorisation of the Hessian, held on the host, as a reusable preconditioner.

On samples of a few thousand particles CG needs about a hundred iterations per Newton step even
with the two-level preconditioner (gaps of 0.005 radii make bridges ~200x stiffer than their
neighbours, and a damaged network is nearly floppy). A direct factor of the free-free Hessian
costs about as much as 15 to 20 CG iterations preconditioned by it (3D 100 x 10 x 10 tension: a
renewal 26 ms, a CG iteration 1.6 ms), so it pays only if it is kept: the
factor of one Newton step preconditions CG in the following steps and load steps, and is
renewed only when CG starts to need more than a few iterations.

Two factorisations, chosen once per scene from its pairs (``factorise``):

- **Banded Cholesky** (LAPACK ``pbtrf`` through ``scipy.linalg``, ``spbtrs`` from compiled code) with the particles
  in their packing's order (along the sample) or in reverse Cuthill-McKee order, whichever band
  is narrower. Coating samples are long and thin, so the band is narrow: 146 components wide for
  3D 100 x 10 x 10 (4 584 components), 59 for 2D 300 x 30 (bonds at rn = 1). It factors in 7.0 ms
  and solves in 0.28 ms there, against SuperLU's 33 and 0.82 ms, since LAPACK works on dense
  blocks. It is factored in float64 and kept in float32 (``_BandCholesky``).
- **Sparse LU** (SuperLU through ``scipy.sparse.linalg.splu``, minimum degree on the symmetric
  graph, no pivoting) where the band would be wide (a cube-like sample: its band grows with
  the sample's cross-section, a minimum-degree LU's fill more slowly; see ``BAND_LIMIT``), or
  where round-off makes the band's Cholesky fail.

Where even the band is too wide (a sample thick and wide as well as long: its band grows as its
cross-section, the factor's work as the band's square), ``AlgebraicMultigrid`` takes the factor's
place: a V-cycle whose cost grows with the matrix's nonzeros, renewed the same way.

A ``HostSolver`` holds one run's pattern and factor: the loading loop that uses it runs on the
host (``quasistatic.load``), calling compiled kernels for the pair terms and this module's
CG for each Newton direction, so the factor is a plain Python object that the run makes,
renews when CG starts to need more than ``REFACTOR_AFTER`` iterations with it, and drops when
it ends. Everything runs on the caller's thread, where SuperLU frees what it made (SciPy tracks
SuperLU's allocations per thread: a factor freed on another thread is never freed).
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
from typing import Callable, NamedTuple

import numba
import numba.extending
import numpy as np
import scipy.linalg as linalg
import scipy.sparse as sparse
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as sparse_linalg
import threadpoolctl

from coatjax.solvers import newton

_blas = threadpoolctl.ThreadpoolController()


class _Pattern:
    """What of a pair-block Hessian depends only on its pairs (a run's pairs never change): the
    CSC sparsity over ``n * dim`` components (each pair's four blocks and the whole diagonal)
    with where every block lands in it, so that filling a matrix is one pass (``_kernels``)
    instead of a COO sort; the real pairs' indices (for ``_masked_product``); and the band
    form's particle order. Padded slots (self-pairs, zero blocks) are left out of the matrix:
    it, and so the factor to the last bit, does not depend on the scene's capacity.

    The sparsity is found at the particles' level, one ``dim x dim`` block per pair of
    particles (4 P keys for P pairs; a sort of the components' entries takes ``dim^2`` times as
    many), and the band form's slots only where a band is made. For a jittered 10^5-particle
    cubic lattice (46^3, rn = 1) that takes 1.2 s and 0.35 GB over the process's own, against
    6.4 s and 2.1 GB for the components' sort; at 10^6 (100^3) 13 s and 3.0 GB."""

    def __init__(self, i, j, n, dim):
        real = np.flatnonzero(i != j)
        # The real pairs as a slice where they are one run (the bonds of a scene without other
        # contact candidates): taking them is then free, not a copy of every pair's terms.
        one_run = real.size and real[-1] - real[0] + 1 == real.size
        self.take = slice(real[0], real[-1] + 1) if one_run else real
        # Copies: the arguments may be views of XLA's buffers.
        self.i, self.j = np.array(i[self.take]), np.array(j[self.take])
        self.size = n * dim
        # The (ii, jj, ij, ji) blocks of every pair, each at (row particle, column particle), in
        # column-major order: a block's rank among the blocks of its column is its place there.
        rows = np.concatenate([self.i, self.j, self.i, self.j]).astype(np.int64)
        cols = np.concatenate([self.i, self.j, self.j, self.i]).astype(np.int64)
        keys, block = np.unique(cols * n + rows, return_inverse=True)
        block_col = keys // n
        per_col = np.bincount(block_col, minlength=n)  # blocks in each particle's column
        first = np.cumsum(per_col) - per_col
        rank = np.arange(keys.size) - first[block_col]
        # Each component column of a particle with blocks holds dim entries per block; a
        # particle without pairs keeps only its diagonal entries (one per column).
        nnz = np.where(per_col > 0, dim * per_col, 1)
        col_start = np.concatenate([[0], np.cumsum(np.repeat(nnz, dim))])
        if col_start[-1] >= 2**31:
            raise ValueError(f"a Hessian of {col_start[-1]} entries is past the int32 indices of SciPy's sparse matrices")
        self.indptr = col_start.astype(np.int32)
        self.stride = (dim * per_col).astype(np.int64)  # from one component column to the next
        # Entry (r, c) of block u sits at row dim * row + r of column dim * col + c, at
        # ``base[u] + c * stride[col] + r``.
        base = col_start[dim * block_col] + dim * rank
        self.block_slot = base[block].reshape(4, -1)  # (4, P): the pair's ii, jj, ij, ji blocks
        self.indices = _pattern_indices(keys % n, block_col, base, self.stride, per_col, col_start, dim)
        # Diagonal entries: entry (c, c) of a particle's own block, or the lone entry of its column.
        own = np.searchsorted(keys, np.arange(n, dtype=np.int64) * (n + 1))
        own = base[np.minimum(own, keys.size - 1)] if keys.size else np.zeros(n, np.int64)
        comp = np.arange(dim)
        self.diagonal = np.where((per_col == 0)[:, None], col_start[:-1].reshape(n, dim),
                                 own[:, None] + comp * (self.stride[:, None] + 1)).ravel()
        # Band form, each particle's components together: particles in their own order or in
        # reverse Cuthill-McKee order, whichever band is narrower. A packing's own order runs along
        # its length (``packing.pack``), which beats RCM's on long samples: 3D 100 x 10 x 10, 146
        # against 191 components, factored in 0.77 and solved in 0.72 of the time.
        graph = sparse.csr_matrix((np.ones(self.i.size), (self.i, self.j)), shape=(n, n))
        rcm = csgraph.reverse_cuthill_mckee((graph + graph.T).tocsr(), symmetric_mode=True).astype(np.int64)
        orders = (np.arange(n), rcm)
        widths = [_particle_bandwidth(o, self.i, self.j) for o in orders]
        order, width = orders[int(np.argmin(widths))], min(widths)  # the packing's own order on a tie
        self.order = (order[:, None] * dim + comp).ravel()
        # A block between particles w apart in the order spans w dim + dim - 1 components below
        # the diagonal (its first row's last column to its last row's first).
        self.bandwidth = width * dim + dim - 1 if self.i.size else 0
        self.banded = (self.bandwidth + 1) * self.size <= BAND_LIMIT * self.indices.size
        self.lower = self.band_slot = None
        if self.banded:
            self.band_positions()

    def band_positions(self):
        """``lower`` (the matrix entries on or below the diagonal in the band order) and
        ``band_slot`` (where each lands in LAPACK's lower band storage), for ``_BandCholesky``."""
        rank = np.empty(self.size, np.int64)
        rank[self.order] = np.arange(self.size)
        row, col = rank[self.indices], rank[np.repeat(np.arange(self.size), np.diff(self.indptr))]
        self.lower = row >= col
        self.band_slot = ((row - col) * self.size + col)[self.lower]

    def matrix(self, n, k, f_over_d, free):
        """``D H D`` as CSC, ``H`` made of the real pairs' blocks ``k n n^T + (f/d)(I - n n^T)``
        (``n`` (P, dim), ``k``, ``f_over_d`` taken at ``take``), ``D = diag(free)`` (flat)."""
        data = np.zeros(self.indices.size)
        _kernels(n.shape[1]).fill(self.block_slot, self.stride, self.i, self.j, n, k, f_over_d,
                                  free.reshape(-1, n.shape[1]), data)
        return sparse.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))


# LAPACK's float32 band Cholesky solve, for ``_band_solve``. Passed to it as an argument, not read
# as a global, so that numba can cache it: a global function pointer is compiled in (its address
# differs from process to process), and numba then compiles the function anew in every process.
_SPBTRS = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 9)(
    numba.extending.get_cython_function_address("scipy.linalg.cython_lapack", "spbtrs"))


@numba.njit(cache=True, nogil=True)
def _band_solve(columns, order, r, out, spbtrs):
    """``out = (L L^T)^-1 r`` (``r``, ``out`` flat), ``L`` a float32 band Cholesky factor in the
    component order ``order``: ``columns[c, d] = L[c + d, c]`` (``pbtrf``'s lower band storage,
    in the memory order LAPACK reads). One compiled call: ``scipy.linalg.cho_solve_banded`` spent
    more time in checks, copies and permutations than LAPACK in the solve on small samples (2D
    60 x 12: 26 against 15 us) and as much on large ones (3D 100 x 10 x 10: 250 us)."""
    size, width = columns.shape
    y = np.empty(size, np.float32)
    for c in range(size):
        y[c] = r[order[c]]
    ints = np.array([76, size, width - 1, 1, width, size, 0], np.int32)  # uplo "L", n, kd, nrhs, ldab, ldb, info
    spbtrs(ints[0:].ctypes, ints[1:].ctypes, ints[2:].ctypes, ints[3:].ctypes, columns.ctypes, ints[4:].ctypes,
           y.ctypes, ints[5:].ctypes, ints[6:].ctypes)
    if ints[6] != 0:
        raise RuntimeError("LAPACK spbtrs rejected its arguments")
    for c in range(size):
        out[order[c]] = y[c]
    return out


class _Kernels(NamedTuple):
    product: Callable
    fill: Callable


@functools.cache
def _kernels(dim):
    """The host's two compiled passes over the pairs, for ``dim`` components: ``dim`` is a
    constant in them, so their loops over components unroll (a loop to ``n.shape[1]`` made
    ``product`` 2x slower). Compiled once per ``dim`` and cached on disk by numba."""

    @numba.njit(cache=True, nogil=True)
    def product(v, i, j, n, k, f_over_d, out):
        """``out = H v``, ``H`` made of the pair blocks ``k n n^T + (f/d)(I - n n^T)`` of pairs
        ``(i, j)``: each pair adds its force to ``j`` and takes it from ``i``."""
        out[:] = 0.0
        for p in range(i.size):
            a, b = i[p], j[p]
            along = 0.0
            for c in range(dim):
                along += n[p, c] * (v[b, c] - v[a, c])
            along *= k[p] - f_over_d[p]
            for c in range(dim):
                y = along * n[p, c] + f_over_d[p] * (v[b, c] - v[a, c])
                out[b, c] += y
                out[a, c] -= y
        return out

    @numba.njit(cache=True, nogil=True)
    def fill(block_slot, stride, i, j, n, k, f_over_d, free, data):
        """Add each pair's four masked blocks ``+-D_a B D_b`` to the CSC ``data``: entry (r, c)
        of the pair's (ii, jj, ij, ji) block at ``block_slot[.., p] + c stride[column] + r``
        (``_Pattern``)."""
        for p in range(i.size):
            a, b = i[p], j[p]
            for r in range(dim):
                for c in range(dim):
                    block = (k[p] - f_over_d[p]) * n[p, r] * n[p, c] + (f_over_d[p] if r == c else 0.0)
                    data[block_slot[0, p] + c * stride[a] + r] += free[a, r] * block * free[a, c]
                    data[block_slot[1, p] + c * stride[b] + r] += free[b, r] * block * free[b, c]
                    data[block_slot[2, p] + c * stride[b] + r] -= free[a, r] * block * free[b, c]
                    data[block_slot[3, p] + c * stride[a] + r] -= free[b, r] * block * free[a, c]

    return _Kernels(product, fill)


def _masked_product(v, free, pattern, n, k, f_over_d, damping):
    """``D H D v + damping v`` (``D = diag(free)``, ``v`` and ``free`` (N, dim)) for the real
    pairs' blocks (``n``, ``k``, ``f_over_d`` taken at ``take``): the operator of
    ``newton._masked_system``. NumPy's form of it (two sparse products with the pairs' incidence
    matrix and (P, dim) temporaries between them) took 0.28 ms against 0.064 ms for the 8 748
    bonds of 3D 100 x 10 x 10 (medians of 300, two processes each, alternated)."""
    out = _kernels(v.shape[1]).product(v * free, pattern.i, pattern.j, n, k, f_over_d, np.empty_like(v))
    out *= free
    out += damping * v
    return out


@numba.njit(cache=True, nogil=True)
def _pattern_indices(block_row, block_col, base, stride, per_col, col_start, dim):
    """The CSC row indices of ``_Pattern``: block u (at particles ``block_row[u]``,
    ``block_col[u]``) holds rows ``dim block_row + r`` at ``base[u] + c stride + r``; a particle
    without blocks holds its own diagonal entries."""
    indices = np.empty(col_start[-1], np.int32)
    for u in range(block_row.size):
        for c in range(dim):
            for r in range(dim):
                indices[base[u] + c * stride[block_col[u]] + r] = dim * block_row[u] + r
    for a in range(per_col.size):
        if per_col[a] == 0:
            for c in range(dim):
                indices[col_start[dim * a + c]] = dim * a + c
    return indices


def _particle_bandwidth(order, i, j):
    """The largest distance in ``order`` (particle indices) between the two particles of a pair."""
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return int(np.abs(rank[i] - rank[j]).max(initial=0))


class _BandCholesky:
    """Cholesky factor of a pattern's matrix in band form (LAPACK ``pbtrf``), in the pattern's
    particle order, factored in float64 and kept in float32.

    Why float32: a run's solves stream the whole factor from memory twice each (7 MB in float64
    for 3D 100 x 10 x 10 with a 191-wide band, where a solve took 1.0 ms inside a run
    against 0.55 ms back to back),
    so halving it speeds them up, and the factor is only a preconditioner of CG, whose own
    products stay in float64. ``L L^T`` of the rounded factor is still exactly symmetric positive
    definite (the factoring itself is done in float64, where an ill-conditioned matrix still
    factors). Measured on 3D 100 x 10 x 10 tension, alternated with a float64 factor in one
    process: 0.83x the time, 1.5 % more CG iterations.
    """

    def __init__(self, matrix, pattern):
        band = np.zeros((pattern.bandwidth + 1) * pattern.size)
        band[pattern.band_slot] = matrix.data[pattern.lower]
        factor = linalg.cholesky_banded(band.reshape(-1, pattern.size), overwrite_ab=True, lower=True,
                                        check_finite=False)
        # (size, bandwidth + 1): each of L's columns contiguous, as ``_band_solve`` passes it to LAPACK.
        self.factor = np.ascontiguousarray(factor.T, dtype=np.float32)
        self.order = pattern.order

    def solve(self, r):
        """``(L L^T)^-1 r`` (flat)."""
        return _band_solve(self.factor, self.order, r, np.empty_like(r), _SPBTRS)


def factorise(matrix, pattern):
    """A factor of ``matrix`` (from ``assemble``) with a ``solve`` method: banded Cholesky where
    the pattern's band is narrow, SuperLU otherwise."""
    if pattern.banded:
        try:
            return _BandCholesky(matrix, pattern)
        except linalg.LinAlgError:
            # Not definite in round-off: LU without pivoting still goes through, for this run's
            # later factors too.
            pattern.banded = False
    # The matrix is symmetric positive definite: a minimum-degree ordering of its own graph and
    # no pivoting (15-20 % less time to factor and to solve than COLAMD, 3D 100 x 10 x 10).
    return sparse_linalg.splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                              options=dict(SymmetricMode=True))


def rigid_modes(positions):
    """The rigid-body displacement fields of particles at ``positions`` (N, dim), flat, as the
    columns of a (N dim, dim (dim + 1) / 2) array: ``dim`` translations, then the rotations
    (one in 2D, three in 3D), each rotation about the particles' centroid. They are the
    near-null space of a bond network's Hessian, which smoothed aggregation keeps exactly on
    every level (``AlgebraicMultigrid``)."""
    x = np.asarray(positions, np.float64)
    x = x - x.mean(axis=0)
    n, dim = x.shape
    planes = [(0, 1)] if dim == 2 else [(0, 1), (1, 2), (2, 0)]
    modes = np.zeros((n, dim, dim + len(planes)))
    modes[:, range(dim), range(dim)] = 1.0
    for m, (a, b) in enumerate(planes, start=dim):
        modes[:, a, m], modes[:, b, m] = -x[:, b], x[:, a]
    return modes.reshape(n * dim, -1)


class AlgebraicMultigrid:
    """One V-cycle of smoothed-aggregation algebraic multigrid (pyamg) on ``matrix`` (from
    ``assemble``), with the rigid-body modes of the particles as its near-null space and
    symmetric Gauss-Seidel as its smoother: a symmetric positive definite preconditioner whose
    CG iteration count barely grows with the sample's size, and whose set-up and cycle cost
    grow as its nonzeros, where a band factor's grow as the band's square.

    Why these choices (``benchmarks/solver_scaling.py``'s 3D jittered cubic lattice at rn = 1
    with 5 % of the bonds broken, CG to ``rtol`` 1e-6 on a random right-hand side): with the
    rotations in the near-null space CG needs 15 iterations on 22^3 particles against 22 with
    translations alone; point Gauss-Seidel needs as many as pyamg's 3 x 3 block Gauss-Seidel at
    a quarter of the cycle's time (16 against 58 ms) and a third of Jacobi's iterations.
    """

    def __init__(self, matrix, modes):
        import pyamg  # only runs on this path need it to be imported

        smoother = ("gauss_seidel", {"sweep": "symmetric"})
        self.hierarchy = pyamg.smoothed_aggregation_solver(
            matrix.tocsr(), B=modes, symmetry="symmetric", presmoother=smoother, postsmoother=smoother,
            max_coarse=COARSEST, coarse_solver="splu")
        self.cycle = self.hierarchy.aspreconditioner(cycle="V")

    def solve(self, r):
        """One V-cycle from zero on ``r`` (flat)."""
        return self.cycle.matvec(r)


# Unknowns of the coarsest level, which SuperLU solves outright (pyamg's default, a pseudo-inverse by
# SVD, fails to converge on the nearly singular coarse matrices of a broken network).
COARSEST = 500

# The band is factored where it holds at most this many times the matrix's own entries. Band
# against SuperLU, factor and solve in ms (``_BandCholesky`` against ``factorise``'s ``splu``, one
# process, medians of 5 and 30; the bonds of Zhu 77 % packings at rn = 1, seed 0): 3D
# 100 x 10 x 10 (ratio 3.9) 7.0/33 and 0.28/0.82; 2D 300 x 30 (4.5) 2.6/11 and 0.27/0.57;
# 3D 30 x 30 x 10 (10.6) 38/65 and 0.41/1.22; 20 x 20 x 20 (14.0) 45/88 and 0.49/1.57;
# 26 x 26 x 26 (22.4) 140/461 and 3.2/5.4; 32 x 32 x 32 (33.2) 826/1923 and 10.2/14.6. A band's
# fill grows faster with a sample's width than a minimum-degree LU's (as the cross-section against
# its side), but up to these sizes LAPACK's dense kernels more than make up for it.
BAND_LIMIT = 36

def assemble(i, j, n, k, f_over_d, free):
    """The free-free Hessian of the pair blocks ``|k| n n^T + |f/d| (I - n n^T)`` of pairs
    ``(i, j)`` (``newton.PairHessian.blocks(positive=True)``) as a CSC matrix over all
    ``N * dim`` components (``_assemble``)."""
    i, j, n, k, f_over_d, free = (np.asarray(a) for a in (i, j, n, k, f_over_d, free))
    pattern = _Pattern(i, j, *free.shape)
    take = lambda a: np.ascontiguousarray(a[pattern.take], dtype=np.float64)
    return _assemble(pattern, take(n), np.abs(take(k)), np.abs(take(f_over_d)), free)


def _assemble(pattern, n, k, f_over_d, free):
    """``pattern``'s matrix of the real pairs' blocks, held components replaced by identity
    rows and a relative shift of ``1e-10`` times the largest diagonal entry on the free ones
    (floppy modes and particles without bonds stay factorable). 0.59 ms for the 8 748 bonds of 3D
    100 x 10 x 10, against 3.1 ms with NumPy's (P, dim, dim) blocks and a weighted ``bincount``
    into the slots (medians of 50, two processes each, alternated)."""
    f = free.reshape(-1).astype(np.float64)
    matrix = pattern.matrix(n, k, f_over_d, f)
    scale = max(float(matrix.data[pattern.diagonal].max(initial=0.0)), 1e-300)
    matrix.data[pattern.diagonal] += np.where(f > 0, 1e-10 * scale, 1.0)
    return matrix


# A factor is renewed once CG needs more than this many iterations with it: a factor costs
# about as much as 20 CG iterations with one (3D 100 x 10 x 10: 7.5 ms to factor and
# 0.8 ms to assemble, against 0.29 ms per solve, 0.074 ms per product and 0.04 ms of vector work),
# so one this far off pays for its own replacement within a few Newton steps. 6, 10, 12 and 16
# were no better over three seeds and the other speed-target scenes.
REFACTOR_AFTER = 8


# A multigrid hierarchy is renewed once CG needs more than this many iterations with it. A fresh
# one takes a Newton step's CG (``cg_rtol`` 1e-2) in 3 to 7 iterations on a lattice and in 30 to
# 45 on a damaged packing, where its set-up costs about as much as 25 V-cycles. Tension to failure
# of a 3D 60 x 8 x 8 packing (Zhu 77 %, rn = 1, seed 0): 61 s renewing after 12 or 20, 49 s after
# 35 (and 98 s renewing only past twice a fresh hierarchy's count, where most solves hit
# ``newton.MAX_CG_DIRECT``).
RENEW_AMG_AFTER = 35


class HostSolver:
    """Newton directions of one run: CG on the host, preconditioned by a direct factor of an
    earlier Hessian (``factorise``; both block terms in absolute value, so it is positive
    definite) or, with ``preconditioner="amg"``, by a multigrid V-cycle on it
    (``AlgebraicMultigrid``, with the rigid-body modes of the particles at ``positions``). The
    preconditioner is renewed before a solve once the last one needed more than
    ``REFACTOR_AFTER`` (``RENEW_AMG_AFTER``) iterations. The pattern is made from the first
    Hessian's pairs (a run's pairs never change).
    """

    def __init__(self, preconditioner="factor", positions=None):
        if preconditioner not in ("factor", "amg"):
            raise ValueError(f"preconditioner must be 'factor' or 'amg', got {preconditioner!r}")
        if preconditioner == "amg" and positions is None:
            raise ValueError("preconditioner='amg' needs the particles' positions (its rigid-body modes)")
        if preconditioner == "amg" and (np.ndim(positions) != 2 or np.shape(positions)[1] not in (2, 3)):
            raise ValueError(f"positions must be (N, 2) or (N, 3) particle centres, got shape {np.shape(positions)}")
        self.modes = rigid_modes(positions) if preconditioner == "amg" else None
        self.renew_after = RENEW_AMG_AFTER if preconditioner == "amg" else REFACTOR_AFTER
        self.pattern = None
        self.factor = None
        self.stale = True
        self.factorisations = 0
        self._one_blas_thread = None

    # One BLAS thread: OpenBLAS's second thread only contends with XLA's threads for the two
    # cores of a laptop-sized machine (3D 100 x 10 x 10 tension: 6.9 against 8.4 s with two).
    # A run that holds the solver as a context sets that once; a bare solve sets it around itself.
    def __enter__(self):
        self._one_blas_thread = _blas.limit(limits=1, user_api="blas")
        return self

    def __exit__(self, *exc):
        self._one_blas_thread.restore_original_limits()
        self._one_blas_thread = None
        self.factor = None

    def renew(self):
        """Factor afresh at the next solve: for a system whose free components changed, where
        the last factor would precondition worse than a new one costs (``initial_tangent``)."""
        self.stale = True

    def solve(self, hessian, free, b, rtol, max_iter):
        """``(p, iterations)`` with ``H_ff p = b`` to ``|r| <= rtol |b|`` (``hessian`` a
        ``newton.PairHessian``, ``free`` and ``b`` (N, dim); NumPy or JAX arrays)."""
        return self.solve_terms(hessian.i, hessian.j, hessian.terms(), free, b, rtol, max_iter)

    def solve_many(self, i, j, terms, free, rhs, rtol, max_iter):
        """``solve_terms`` for several right-hand sides ``rhs`` (Q, N, dim) of one Hessian, all
        preconditioned by one fresh factor of it (the tangents of an equilibrium: a factor of
        this very matrix takes CG to a tight ``rtol`` in a few iterations, where an older one
        would need many). The factor is kept for the solves that follow. Returns (Q, N, dim)."""
        self.renew()
        out = np.empty_like(np.asarray(rhs, np.float64))
        for q, b in enumerate(rhs):
            out[q], _ = self.solve_terms(i, j, terms, free, b, rtol, max_iter)
            self.stale = False  # this Hessian's own factor, whatever CG needed with it
        return out

    def solve_terms(self, i, j, terms, free, b, rtol, max_iter):
        """``solve`` with the Hessian's pair terms as one (P, dim + 2) array ``[n, k, f/d]`` of
        the pairs ``(i, j)`` (``newton.host_terms``: one copy off the device, not three)."""
        if self.modes is not None and self.modes.shape[0] != np.size(free):
            raise ValueError(f"the solver's positions give {self.modes.shape[0]} components, the system has "
                             f"{np.size(free)}")
        if self.pattern is None:
            self.pattern = _Pattern(np.asarray(i), np.asarray(j), *np.shape(free))
        pattern = self.pattern
        free = np.asarray(free, np.float64)
        b = np.asarray(b, np.float64)
        dim = free.shape[1]
        # Padded slots (self-pairs, 15 % of the 3D 100 x 10 x 10 scene's) carry nothing: left out.
        real = np.asarray(terms, np.float64)[pattern.take]
        n, k, f_over_d = (np.ascontiguousarray(a) for a in (real[:, :dim], real[:, dim], real[:, dim + 1]))
        with contextlib.nullcontext() if self._one_blas_thread else _blas.limit(limits=1, user_api="blas"):
            if self.stale or self.factor is None:
                self.factor = None  # freed before its successor is made
                matrix = _assemble(pattern, n, np.abs(k), np.abs(f_over_d), free)
                self.factor = (AlgebraicMultigrid(matrix, self.modes) if self.modes is not None
                               else factorise(matrix, pattern))
                self.factorisations += 1
            # The operator of ``newton._masked_system``: H on the free components, with its whisper
            # of Levenberg damping.
            damping = 1e-12 * float(np.max(np.abs(k) + np.abs(f_over_d), initial=0.0))
            matvec = lambda v: _masked_product(v, free, pattern, n, k, f_over_d, damping)
            precond = lambda r: self.factor.solve(r.reshape(-1)).reshape(b.shape) * free
            p, its = newton.pcg(matvec, b * free, precond, rtol, max_iter, xp=np, while_loop=newton.host_while)
        its = int(its)
        self.stale = its > self.renew_after
        return p, its
