"""A sparse direct factorisation of the Hessian, held on the host, as a reusable preconditioner.

On samples of a few thousand particles CG needs about a hundred iterations per Newton step even
with the two-level preconditioner (gaps of 0.005 radii make bridges ~200x stiffer than their
neighbours, and a damaged network is nearly floppy). A sparse LU of the free-free Hessian (SuperLU
through ``scipy.sparse.linalg.splu``, COLAMD ordering) costs about as much as 60 such iterations
(3D 100 x 10 x 10, 4 128 free components: 35 ms to factor, 1 ms per solve, 20 ms to assemble), so
it pays only if it is kept: the factor of one Newton step preconditions CG in the following
steps and load steps, and is renewed only when CG starts to need more than a few iterations.

XLA cannot hold a SuperLU object, so the factors live in a small host-side table and the traced
program carries an integer handle (``-1``: none yet). Each Newton step is one
``jax.pure_callback`` that runs the whole preconditioned CG on the host (NumPy matvecs from the
pair blocks, SuperLU solves), renewing the factor first if the last solve with it needed more
than ``REFACTOR_AFTER`` iterations: one callback per step, not two per CG iteration (each callback
costs about 0.5 ms besides its work). A run's handle is threaded through its loop state, so every
solve depends on the factorisation it uses. The callback does not vectorise (``vmap`` would run
the lanes' host CGs one after another with no gain): batched runs use the two-level iterative
preconditioner instead (``solvers.newton``).

Every SuperLU object is made, used and freed on one host thread of this module's own
(``_host``): XLA runs callbacks on threads of its pool, and a SuperLU factor freed on a thread
other than the one that made it is never freed at all (scipy issue #15921: SciPy tracks SuperLU's
allocations per thread). Made on one callback thread and dropped on another, every factor leaked
(3D 60 x 8 x 8 bending: 55 MB/s, the 3D paper study killed at 24 GB); on the one thread, none does.
"""
from __future__ import annotations

import collections
import concurrent.futures
import itertools
import threading

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg as sparse_linalg

# Live factors. Each run frees its previous factor when it makes a new one; the bound only guards
# against runs abandoned mid-way (an exception, a KeyboardInterrupt), oldest dropped first.
_CAPACITY = 64
_factors: collections.OrderedDict[int, sparse_linalg.SuperLU] = collections.OrderedDict()
_lock = threading.Lock()
_handles = itertools.count(1)
# The one thread that touches SuperLU objects (see the module docstring).
_host = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="coatjax-superlu")


def assemble(i, j, blocks, free):
    """The free-free Hessian as a CSC matrix over all ``N * dim`` components, held components
    replaced by identity rows and a relative shift of ``1e-10`` times the largest diagonal entry
    on the free ones (floppy modes and particles without bonds stay factorable)."""
    i, j, blocks, free = (np.asarray(a) for a in (i, j, blocks, free))
    # Padded slots are self-pairs with zero blocks: left out, the matrix (and so the factor, to
    # the last bit) does not depend on the scene's capacity.
    real = i != j
    i, j, blocks = i[real], j[real], blocks[real]
    n, dim = free.shape
    comp = np.arange(dim)
    ri, rj = i[:, None] * dim + comp, j[:, None] * dim + comp
    # Block (a, b) of pair p sits at rows a-components, columns b-components.
    rows = np.concatenate([np.repeat(r, dim, axis=1).ravel() for r in (ri, rj, ri, rj)])
    cols = np.concatenate([np.tile(c, (1, dim)).ravel() for c in (ri, rj, rj, ri)])
    flat = blocks.reshape(-1)
    f = free.reshape(-1)
    values = np.concatenate([flat, flat, -flat, -flat]) * f[rows] * f[cols]
    k = sparse.csc_matrix((values, (rows, cols)), shape=(n * dim, n * dim))
    scale = max(float(k.diagonal().max(initial=0.0)), 1e-300)
    return k + sparse.diags(np.where(f > 0, 1e-10 * scale, 1.0), format="csc")


# A factor is renewed once CG needs more than this many iterations with it: a factor costs
# about as much as 40 CG iterations with one (3D 100 x 10 x 10), so one this far off pays for its
# own replacement within a few Newton steps.
REFACTOR_AFTER = 8


class _Pairs:
    """The pair-block Hessian (``newton.PairHessian``) on the host, free components only."""

    def __init__(self, i, j, n, k, f_over_d, free):
        self.i, self.j, self.n, self.k, self.fd = i, j, n, k, f_over_d
        self.free = free
        # The JAX operator's whisper of Levenberg damping (``newton._masked_system``).
        self.damping = 1e-12 * float(np.max(np.abs(k) + np.abs(f_over_d), initial=0.0))

    def matvec(self, v):
        v = v * self.free
        w = v[self.j] - v[self.i]
        along = np.einsum("pc,pc->p", self.n, w)
        hw = ((self.k - self.fd) * along)[:, None] * self.n + self.fd[:, None] * w
        size = v.shape[0]
        out = np.stack([np.bincount(self.j, hw[:, c], size) - np.bincount(self.i, hw[:, c], size)
                        for c in range(v.shape[1])], axis=1)
        return out * self.free + self.damping * v

    def positive_blocks(self):
        nn = self.n[:, :, None] * self.n[:, None, :]
        eye = np.eye(self.n.shape[1])
        return np.abs(self.k)[:, None, None] * nn + np.abs(self.fd)[:, None, None] * (eye - nn)


def _pcg(matvec, b, precond, rtol, max_iter):
    """``newton._pcg`` on the host: CG for ``H p = b`` preconditioned by ``precond``, stopped at
    ``|r| <= rtol |b|``, after ``max_iter`` iterations or on negative curvature (Steihaug)."""
    z0 = precond(b)
    p, r, d = np.zeros_like(b), b.copy(), z0
    rz, bound = np.vdot(b, z0), rtol * np.linalg.norm(b)
    k = 0
    while k < max_iter and np.linalg.norm(r) > bound:
        hd = matvec(d)
        curvature = np.vdot(d, hd)
        k += 1
        if curvature <= 0:  # keep what we have; if nothing yet, the preconditioned gradient
            p = z0 if k == 1 else p
            break
        alpha = rz / curvature
        p, r = p + alpha * d, r - alpha * hd
        z = precond(r)
        rz, rz_old = np.vdot(r, z), rz
        d = z + (rz / rz_old) * d
    return p, k


_stale: set[int] = set()


def _store(lu, old):
    with _lock:
        _factors.pop(int(old), None)
        _stale.discard(int(old))
        handle = next(_handles) % (2**31 - 1)
        _factors[handle] = lu
        while len(_factors) > _CAPACITY:
            _stale.discard(_factors.popitem(last=False)[0])
    return handle


def _direction_host(*args):
    return _host.submit(_direction, *args).result()


def _direction(handle, i, j, n, k, f_over_d, free, b, rtol, max_iter, keep):
    i, j, free, b = np.asarray(i), np.asarray(j), np.asarray(free, np.float64), np.asarray(b, np.float64)
    pairs = _Pairs(i, j, np.asarray(n, np.float64), np.asarray(k, np.float64), np.asarray(f_over_d, np.float64),
                   free)
    handle = int(handle)
    with _lock:
        lu = _factors.get(handle)
        renew = handle < 0 or handle in _stale
    if lu is None and not renew:
        raise RuntimeError(f"coatjax: direct factor {handle} is no longer held: a handle is good until the "
                           f"factor is renewed or released, and at most {_CAPACITY} are held at once; "
                           "use linear_solver='iterative' to run without host factors")
    if renew:
        lu = sparse_linalg.splu(assemble(i, j, pairs.positive_blocks(), free), permc_spec="COLAMD")
        handle = _store(lu, handle)
    precond = lambda r: lu.solve(r.reshape(-1)).reshape(r.shape) * free
    p, its = _pcg(pairs.matvec, b * free, precond, float(rtol), int(max_iter))
    if not keep:
        _drop(handle)
        handle = -1
    elif its > REFACTOR_AFTER:
        with _lock:
            _stale.add(handle)
    return p.astype(np.asarray(b).dtype), np.asarray(its, np.int32), np.asarray(handle, np.int32)


def newton_direction(handle, hessian, free, b, rtol, max_iter, keep=True):
    """Solve ``H_ff p = b`` (``hessian`` a ``newton.PairHessian``) by CG on the host,
    preconditioned by the sparse LU of an earlier Hessian (both block terms in absolute value, so
    it is positive definite), ``handle``: ``-1`` for none yet. The factor is renewed before the
    solve if the last solve with it took more than ``REFACTOR_AFTER`` iterations (the old one is
    freed). ``keep=False``: a one-off solve, the factor freed at once (handle ``-1`` returned).
    One host callback per solve. Returns ``(p, iterations, handle)``."""
    shapes = (jax.ShapeDtypeStruct(b.shape, b.dtype), jax.ShapeDtypeStruct((), jnp.int32),
              jax.ShapeDtypeStruct((), jnp.int32))
    return jax.pure_callback(_direction_host, shapes, handle, hessian.i, hessian.j, hessian.n, hessian.k,
                             hessian.f_over_d, free, b, rtol, max_iter, keep)


def release(handle):
    """Free a factor from the host table (host side, after a run)."""
    _host.submit(_drop, int(handle)).result()


def _drop(handle):
    with _lock:
        _factors.pop(handle, None)
        _stale.discard(handle)


def held():
    """How many factors the host table holds (for tests)."""
    return len(_factors)
