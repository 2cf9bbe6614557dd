"""Energy minimisation by a truncated Newton method (Newton-Krylov), two-level preconditioned.

Why not FIRE: bridges at gaps near 0.005 radii are ~200x stiffer than those at one radius, and a
random network adds soft modes on top, so first-order minimisers need thousands of iterations to
reach the force balance a modulus needs. Newton's method on this nearly quadratic energy
converges in a few steps; each step solves ``H p = -g`` by preconditioned conjugate gradients
using Hessian-vector products only, from the exact pair blocks of ``PairHessian``: no matrix is
ever built.

Degenerate directions (zero-stiffness shear modes of a lattice, particles that lost every bond)
carry no gradient, so CG never moves along them; a negative-curvature direction (a buckling
bridge) ends CG early, as in Steihaug's method. Only the free components (``free`` mask) move.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

import numpy as np

from coatjax import scene as scene_lib

# With a direct preconditioner CG is capped: a stale factor is renewed, not iterated around.
MAX_CG_DIRECT = 60


class MinimiseInfo(NamedTuple):
    newton_steps: jax.Array
    cg_steps: jax.Array
    residual: jax.Array  # max |force| on a free component at the end, MPa * length^2
    converged: jax.Array
    gradient: jax.Array  # (N, dim) energy gradient at the end, held components included


class PairHessian(NamedTuple):
    """The Hessian of a sum of central pair energies ``U(d)``, held as one 3-term block per pair.

    For the pair ``(i, j)`` with unit vector ``n = (x_j - x_i)/d``, force ``f = U'(d)`` and axial
    stiffness ``k = U''(d)``, the block is ``k n n^T + (f/d)(I - n n^T)``; it enters ``H`` as
    ``+block`` at ``(i,i)`` and ``(j,j)`` and ``-block`` at ``(i,j)`` and ``(j,i)``. Held this way,
    a Hessian-vector product is one gather and one scatter per pair: no autodiff, no matrix.
    """

    i: jax.Array
    j: jax.Array
    n: jax.Array       # (P, dim)
    k: jax.Array       # (P,)
    f_over_d: jax.Array  # (P,)

    def matvec(self, v):
        w = v[self.j] - v[self.i]
        along = self.n[:, 0] * w[:, 0]
        for c in range(1, w.shape[1]):  # explicit: XLA's CPU row-reduction over 2-3 columns is slow
            along = along + self.n[:, c] * w[:, c]
        hw = ((self.k - self.f_over_d) * along)[:, None] * self.n + self.f_over_d[:, None] * w
        return jnp.zeros_like(v).at[self.j].add(hw).at[self.i].add(-hw)

    def terms(self):
        """The pair terms as one (P, dim + 2) array ``[n, k, f/d]``: what a host solve takes
        (``direct.HostSolver.solve_terms``), one copy off the device, not three."""
        return jnp.concatenate([self.n, self.k[:, None], self.f_over_d[:, None]], axis=1)

    def blocks(self, positive=False):
        """(P, dim, dim) pair blocks; ``positive`` takes both terms in absolute value (a positive
        semi-definite stand-in for preconditioners: a softening bridge has ``k < 0``)."""
        nn = self.n[:, :, None] * self.n[:, None, :]
        k, f_over_d = (jnp.abs(self.k), jnp.abs(self.f_over_d)) if positive else (self.k, self.f_over_d)
        return k[:, None, None] * nn + f_over_d[:, None, None] * (jnp.eye(self.n.shape[1], dtype=self.n.dtype) - nn)

    def diagonal(self, n_particles):
        """Positive approximation of the Hessian's diagonal (both terms in absolute value)."""
        d = jnp.diagonal(self.blocks(positive=True), axis1=1, axis2=2)
        return jnp.zeros((n_particles, self.n.shape[1]), d.dtype).at[self.i].add(d).at[self.j].add(d)


def _pair_terms(geometry, pair_energy):
    """``(n, f, k, f/d)`` of pairs with ``geometry = (sep, d, s)`` (``bonds.pair_stretch``) whose
    energy is ``pair_energy(s)``: ``U'(s)`` and ``U''(s)`` are the force and axial stiffness."""
    sep, d, s = geometry
    safe_d = jnp.where(d > 0, d, 1.0)
    first = lambda r: jax.grad(lambda t: jnp.sum(pair_energy(t)))(r)
    f, k = jax.jvp(first, (s,), (jnp.ones_like(s),))
    return jnp.stack(sep, axis=1) / safe_d[:, None], f, k, f / safe_d


def pair_hessian(disp, alive, scene) -> PairHessian:
    """The exact Hessian of ``scene.energy`` at displacements ``disp``, as pair blocks.

    A bonded pair's bridge and contact terms share one block (``scene.pairs``): a matvec then
    touches each pair once, not twice.
    """
    return pair_state(disp, alive, scene)[2]


def pair_state(disp, alive, scene):
    """``(energy, gradient, PairHessian)`` of the scene at displacements ``disp``, from one
    evaluation of the pairs' stretches.

    The gradient is ``sum_p U'(s_p) n_p`` scattered onto each pair's two particles
    (``ds/dx_j = n``), equal to ``jax.grad(scene.energy)``; a Newton step needs all three at
    each new point, and computing them apart gathered every pair three times (3D 100 x 10 x 10:
    0.88 ms together against 1.97 ms apart).
    """
    i, j = scene_lib.pairs(scene)
    geometry = scene_lib.pair_stretch(disp, scene)
    pair_energy = lambda s: scene_lib.pair_energy(s, alive, scene)
    n, f, k, f_over_d = _pair_terms(geometry, pair_energy)
    fn = f[:, None] * n
    # Rows, not columns: XLA's CPU scatter of 3-vectors is faster than three of scalars here.
    gradient = jnp.zeros_like(disp).at[j].add(fn).at[i].add(-fn)
    return jnp.sum(pair_energy(geometry[2])), gradient, PairHessian(i, j, n, k, f_over_d)


def _masked_system(hessian, free, scene):
    """Operator and two-level preconditioner of ``H`` restricted to the free components.

    Level one is block Jacobi: the exact inverse of each particle's ``dim x dim`` diagonal block
    (transverse terms in absolute value, so it stays positive). It leaves the sample's
    long-wavelength modes to CG, which then needs iterations in proportion to the sample's length
    in particles; the second level corrects them: the particles are grouped into aggregates
    (``scene.aggregate``, cells a few radii wide); the Galerkin coarse matrix ``K_c = P^T H P``
    for rigid translations of each aggregate is small and dense, so it is factored outright.
    ``M^-1 = D^-1 + P K_c^-1 P^T`` (additive).
    """
    n_particles, dim = free.shape
    blocks = hessian.blocks(positive=True)
    diag = jnp.zeros((n_particles, dim, dim), blocks.dtype).at[hessian.i].add(blocks).at[hessian.j].add(blocks)
    mask = free[:, :, None] * free[:, None, :]
    scale = jnp.max(jnp.diagonal(diag, axis1=1, axis2=2))
    # A whisper of Levenberg damping keeps CG well posed on exactly singular directions.
    damping = 1e-12 * scale
    held = jnp.eye(dim, dtype=diag.dtype) * (damping + (1.0 - free[:, :, None]))
    diag_inv = jnp.linalg.inv(diag * mask + held) * mask
    jacobi = lambda r: jnp.einsum("nab,nb->na", diag_inv, r)
    n_coarse = scene.structure.coarse_cells
    if n_coarse == 0:
        precond = jacobi
    else:
        factor = _coarse_factor(blocks, hessian, free, scene.aggregate, n_coarse)

        def precond(r):
            coarse = jax.ops.segment_sum(r * free, scene.aggregate, n_coarse).reshape(-1)
            correction = jax.scipy.linalg.cho_solve(factor, coarse).reshape(n_coarse, dim)
            return jacobi(r) + correction[scene.aggregate] * free

    return (lambda v: hessian.matvec(v * free) * free + damping * v), precond


def _coarse_factor(block, hessian, free, aggregate, n_coarse):
    """Cholesky factor of the aggregates' Galerkin matrix, from the positive pair ``blocks``."""
    dim = free.shape[1]
    fi, fj = free[hessian.i], free[hessian.j]
    ai, aj = aggregate[hessian.i], aggregate[hessian.j]
    comp = jnp.arange(dim)
    kc = jnp.zeros((n_coarse * dim, n_coarse * dim), block.dtype)
    for a, b, fa, fb, sign in ((ai, ai, fi, fi, 1.0), (aj, aj, fj, fj, 1.0), (ai, aj, fi, fj, -1.0),
                               (aj, ai, fj, fi, -1.0)):
        rows = (a[:, None] * dim + comp)[:, :, None] + 0 * comp
        cols = (b[:, None] * dim + comp)[:, None, :] + 0 * comp[:, None]
        kc = kc.at[rows, cols].add(sign * fa[:, :, None] * block * fb[:, None, :])
    d = jnp.diagonal(kc)
    # Aggregates with nothing free (grips) get an identity row; a relative shift keeps it definite.
    kc = kc + jnp.diag(jnp.where(d > 0, 1e-10 * jnp.max(d), 1.0))
    return jax.scipy.linalg.cho_factor(kc)


def host_while(cond, body, state):
    """``jax.lax.while_loop``'s semantics as a Python loop, for ``pcg`` on NumPy arrays."""
    while cond(state):
        state = body(state)
    return state


def pcg(hvp, b, precond, rtol, max_iter, *, xp=jnp, while_loop=jax.lax.while_loop):
    """Preconditioned conjugate gradients for ``H p = b``; stops at ``|r| <= rtol |b|``, after
    ``max_iter`` iterations, or on negative curvature (Steihaug: it keeps what it has, or, at the
    first iteration, the preconditioned right-hand side). Returns ``(p, iterations)``.

    The one CG of the engine: traced (the default, one XLA loop) or, with ``xp=numpy`` and
    ``while_loop=host_while``, on the host (``direct.HostSolver``, whose products and
    preconditioner are NumPy and compiled host code).
    """

    bound = rtol * xp.linalg.norm(b)

    def cond(s):
        k, _, r, _, _, stop = s
        return (k < max_iter) & ~stop & (xp.linalg.norm(r) > bound)

    z0 = precond(b)

    def body(s):
        k, p, r, z_dir, rz, _ = s
        hz = hvp(z_dir)
        curvature = xp.vdot(z_dir, hz)
        negative = curvature <= 0
        # On negative curvature the step is zero, so p and r stay what they are and the loop
        # stops; only scalars are selected, which keeps the host loop as lean as a plain CG.
        alpha = xp.where(negative, 0.0, rz / xp.where(negative, 1.0, curvature))
        r_new = r - alpha * hz
        z = precond(r_new)
        rz_new = xp.vdot(r_new, z)
        d_new = z + (rz_new / xp.where(rz == 0, 1.0, rz)) * z_dir
        return k + 1, p + alpha * z_dir, r_new, d_new, rz_new, negative

    init = (xp.zeros((), xp.int32), xp.zeros_like(b), b, z0, xp.vdot(b, z0), xp.zeros((), bool))
    k, p, _, _, _, negative = while_loop(cond, body, init)
    # Negative curvature at the first iteration leaves nothing: take the preconditioned gradient.
    return xp.where(negative & (k == 1), z0, p), k


def _start(disp, alive, scene):
    """The Newton loop's state at ``disp``: ``(iterations, disp, (energy, gradient, PairHessian),
    cg_iterations, stalled)``."""
    zero = jnp.zeros((), jnp.int32)
    return zero, disp, pair_state(disp, alive, scene), zero, jnp.zeros((), bool)


def _unconverged(s, free, force_tol, max_newton):
    it, _, (_, g, _), _, stalled = s
    return (it < max_newton) & (jnp.max(jnp.abs(g * free)) > force_tol) & ~stalled


def _step(s, p, cg_iterations, free, alive, scene, max_move):
    """The Newton loop's state after a step along the direction ``p`` (from ``H_ff p = -g``):
    at most ``max_move`` per component, backtracked on the energy."""
    it, y, current, cg_total, _ = s
    e, g, _ = current
    g = g * free
    energy = lambda z: scene_lib.energy(z, alive, scene)
    # A loose fragment pushed by a contact has (almost) no stiffness along its escape, so the
    # Newton step there is unbounded; no particle moves more than max_move per step.
    p = p * jnp.minimum(1.0, max_move / jnp.maximum(jnp.max(jnp.abs(p)), 1e-300))
    slope = jnp.vdot(g, p)
    # Backtracking on the energy, with slack for its round-off near the minimum.
    slack = max(1e-13, 16 * float(jnp.finfo(e.dtype).eps)) * (jnp.abs(e) + 1.0)

    def ls_cond(c):
        a, e_try = c
        # A trial point whose energy is not finite is rejected like one that is too high.
        too_high = ~jnp.isfinite(e_try) | (e_try > e + 1e-4 * a * slope + slack)
        return too_high & (a > 1e-8)

    def ls_body(c):
        a, _ = c
        return a * 0.5, energy(y + 0.5 * a * p)

    # The full step is nearly always taken, so the next step's gradient and Hessian are
    # evaluated with its energy; only a backtracked step evaluates them again.
    trial = pair_state(y + p, alive, scene)
    alpha, e_new = jax.lax.while_loop(ls_cond, ls_body, (jnp.ones((), y.dtype), trial[0]))
    accept = jnp.isfinite(e_new)
    y_new = jnp.where(accept, y + alpha * p, y)
    new = jax.lax.cond(alpha < 1, lambda: pair_state(y_new, alive, scene), lambda: trial)
    new = jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, current)
    # A rejected step leaves y as it was, and the next iteration would repeat it exactly.
    return it + 1, y_new, new, cg_total + cg_iterations, ~accept


def _info(s, free, force_tol):
    it, disp, (_, g, _), cg_total, _ = s
    residual = jnp.max(jnp.abs(g * free))
    return disp, MinimiseInfo(it, cg_total, residual, residual <= force_tol, g)


def minimise(disp, free, alive, scene, *, force_tol, max_newton=60, max_cg=4000, cg_rtol=1e-6, max_move=None):
    """Minimise the scene's energy over the components where ``free`` is 1 (traced: one XLA
    program, which ``jit``, ``vmap`` and accelerators take). Each Newton step's CG is
    preconditioned by the two-level preconditioner (``_masked_system``).

    Args:
      disp: (N, dim) start, displacements from ``scene.x0``; prescribed components keep their
        values.
      free: (N, dim) 1.0 where a component may move, 0.0 where it is held.
      alive: (M,) bond weights.
      force_tol: stop when every free force component is below this (MPa * length^2).
      max_move: largest move of any component per Newton step (default a tenth of the mean
        radius).

    Returns ``(disp, MinimiseInfo)``.
    """
    max_move = 0.1 * scene.r_mean if max_move is None else max_move

    def body(s):
        _, _, (_, g, hessian), _, _ = s
        hvp, precond = _masked_system(hessian, free, scene)
        p, k = pcg(hvp, -g * free, precond, cg_rtol, max_cg)
        return _step(s, p, k, free, alive, scene, max_move)

    s = jax.lax.while_loop(lambda s: _unconverged(s, free, force_tol, max_newton), body, _start(disp, alive, scene))
    return _info(s, free, force_tol)


def host_terms(s, free):
    """What a host solve needs of the Newton state ``s``: the Hessian's pair terms as one
    (P, dim + 2) array ``[n, k, f/d]`` and the right-hand side ``-g`` on the free components."""
    _, _, (_, g, hessian), _, _ = s
    return hessian.terms(), -g * free


@partial(jax.jit, static_argnames="max_newton")
def _step_on_host(s, p, cg_iterations, free, alive, scene, max_move, force_tol, max_newton):
    """``_step``, whether the Newton loop goes on, and the next host solve's ``host_terms``, in
    one compiled call."""
    s = _step(s, p, cg_iterations, free, alive, scene, 0.1 * scene.r_mean if max_move is None else max_move)
    return s, _unconverged(s, free, force_tol, max_newton), host_terms(s, free)


def iterate_on_host(s, going, terms, free, alive, scene, *, force_tol, solver, max_newton=60, max_cg=MAX_CG_DIRECT,
                    cg_rtol=1e-6, max_move=None):
    """The Newton loop of ``minimise`` from its state ``s`` (``_start``; ``going``: whether it
    is unconverged there; ``terms``: its ``host_terms``), with each direction from ``solver`` (a
    ``direct.HostSolver``): the loop runs here, each step is one compiled call, each direction
    a solve on the host. Returns the final state (``_info`` gives ``minimise``'s result)."""
    i, j = scene_lib.pairs(scene)
    free_host = np.asarray(free)
    while bool(going):
        p, k = solver.solve_terms(i, j, terms[0], free_host, terms[1], cg_rtol, max_cg)
        # NumPy arguments: jit copies them in on its own fast path.
        s, going, terms = _step_on_host(s, p.astype(free_host.dtype), np.int32(k), free, alive, scene, max_move,
                                        force_tol, max_newton)
    return s


def linear_response(disp, free, alive, scene, direction, *, rtol=1e-10, max_cg=20000, solver=None):
    """Free displacement ``v`` that balances a prescribed displacement ``direction`` to first order.

    Solves ``H_ff v = -(H direction)_f`` at displacements ``disp``; ``direction + v`` is the tangent of the
    equilibrium path, so ``d(reaction)/du`` comes out exactly (no fitted slope). ``solver``: a
    ``direct.HostSolver`` to solve on the host (not traceable) instead of by the two-level CG.
    ``rtol`` is floored at 100 times the precision's epsilon (1.2e-5 in float32).
    """
    rtol = max(rtol, 100 * float(jnp.finfo(disp.dtype).eps))
    if solver is not None:
        hessian, rhs = _response_system_jit(disp, free, alive, scene, direction)
        v, k = solver.solve(hessian, free, rhs, rtol, max_cg)
        return jnp.asarray(v, disp.dtype) * free, k
    hessian, rhs = _response_system(disp, free, alive, scene, direction)
    hvp, precond = _masked_system(hessian, free, scene)
    v, k = pcg(hvp, rhs, precond, rtol, max_cg)
    return v * free, k


def _response_system(disp, free, alive, scene, direction):
    hessian = pair_hessian(disp, alive, scene)
    return hessian, -hessian.matvec(direction) * free


_response_system_jit = jax.jit(_response_system)


def hessian_diagonal(disp, alive, scene):
    """(N, dim) positive approximation of the Hessian diagonal of the scene's energy."""
    return pair_hessian(disp, alive, scene).diagonal(disp.shape[0])
