"""Quasi-static loading of the smooth model, with the curve's derivatives to the parameters.

The smooth model (``coatjax.smooth``) replaces breakage by a survival factor on each bridge's
history-maximum strain ``kappa``, and the bond criterion by a weight. Loading then needs no
cascade: at load step ``k`` the free particles minimise the incremental energy
``E(x; kappa_{k-1}, theta)`` at the prescribed displacement ``u_k`` (one minimisation; a bridge
stretched past its history within the step softens inside it), and ``kappa_k = max(kappa_{k-1},
eps(x_k))``.

Derivatives are forward sensitivities by implicit differentiation at each equilibrium: with
``g`` the free components of ``dE/dx``, ``g(x_k, kappa_{k-1}, theta, u_k) = 0`` gives, per
parameter ``p``,

    H_ff dx_k/dp = -(dg/dtheta_p + dg/dkappa . dkappa_{k-1}/dp + dg/du . du_k/dp),

one conjugate-gradient solve with the Hessian the minimiser already uses, and ``dkappa_k/dp``
follows ``deps/dx . dx_k/dp`` where the bridge is at its history maximum. Nothing of the
minimiser's iterations is stored: the memory is ``P`` tangents of the bond history (``P x M``)
and one number per parameter and load step. The load steps are uniform, ``u_k = k du`` with
``du = step stf / rate min(1, 1 / (B stf))`` (``rate`` the largest bond strain rate of the
unweighted initial tangent: it depends on rn only through which pairs are listed, i.e. it jumps
where a gap crosses ``rn (1 + w)``), so the grid itself is a smooth function of ``stf`` and ``B``
and enters the derivatives.

Onset events. A softening bridge in a stiff network fails at once (the path snaps), so on a fixed
grid the peak would sit on a grid point and not move with ``stf``. Whenever a step would take an
intact bridge past the onset of failure ``stf/(1+w)`` (less ``EVENT_MARGIN``) while no bridge is
part-failed (later onsets, in a network with part-failed bridges, stay on the grid), the load ``u_e`` at which the most strained one reaches it is found by regula falsi
and an equilibrium is recorded there, with ``du_e/dp = (d onset/dp - deps*/dp) / (deps*/du)`` from
one extra tangent along ``u``. That point carries the peak and moves smoothly with every
parameter. The same is done for the onset within the step where the load first falls to
``failure_drop`` times the peak, part-failed bridges or not, and the equilibrium after that snap
is recorded just past the onset, at ``u_e (1 + rho)`` (``SNAP_OFFSETS``) with derivative
``(1 + rho) du_e/dp``: it is the failure strain's point, which then moves smoothly with the
parameters too. Past a snap,
which branch the minimiser lands on can depend on round-off.

The modulus is the initial tangent ``T = w^T H w`` at ``w`` the tangent path; by the envelope
theorem ``dT/dtheta = w^T (dH/dtheta) w``: one Hessian-vector product, no solve.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import scene as scene_lib
from coatjax import smooth as smooth_lib
from coatjax.solvers import newton
from coatjax.solvers import quasistatic

PARAMS = ("A", "B", "stf", "rn", "rb")
# Onset events are placed this far (relative) below the survival ramp: on the stable branch,
# where the equilibrium is a smooth function of the parameters (1e-6 was too close: the
# finite-difference neighbours then differed from the sensitivities by 0.6 %).
EVENT_MARGIN = 1e-3
# The equilibrium after a failing snap goes at ``u_e (1 + rho)``, the first of these ``rho`` at
# which the network has snapped (the onset itself is ``EVENT_MARGIN`` above the event in strain).
# A fixed ladder, so that nearby parameters pick the same rho.
SNAP_OFFSETS = tuple(EVENT_MARGIN * 2.0**k for k in range(1, 11))


def scene_at(base, theta, contact_factor):
    """``base`` with the parameters ``theta = (A, B, stf, rn, rb)`` (rn, rb in mean radii).

    ``contact_factor``: if not None, the overlap stiffness follows the binder,
    ``C = contact_factor * A * B * pi Rb^2`` (the default of ``tension``/``bending``).
    """
    A, B, stf, _, rb = theta
    area = math.pi * (rb * base.r_mean) ** 2
    C = base.C if contact_factor is None else contact_factor * A * B * area
    return dataclasses.replace(base, A=A, B=B, stf=stf, area=area, C=C)


def bond_weights(base, theta):
    """(M,) smooth bond criterion of every listed pair at ``rn = theta[3]`` (0, with zero
    derivative, in padded slots)."""
    return base.bond_mask * smooth_lib.bond_weight(base.h0, theta[3] * base.r_mean * base.bond_size, base.width)


def load_step(theta, rate, step):
    """The uniform load step ``du`` (length) as a smooth function of ``theta``."""
    _, B, stf, _, _ = theta
    return step * stf / rate * jnp.minimum(1.0, 1.0 / (B * stf))


@partial(jax.jit, static_argnames=("contact_factor",))
def _tangent_and_gradient(base, theta, free, path, contact_factor):
    """Initial tangent ``w^T H w`` and its gradient in ``theta`` (envelope theorem)."""

    def tangent(th):
        sc = scene_at(base, th, contact_factor)
        grad = lambda y: jax.grad(scene_lib.energy)(y, bond_weights(base, th), sc)
        return jnp.vdot(path, jax.jvp(grad, (jnp.zeros_like(sc.x0),), (path,))[1])

    return jax.value_and_grad(tangent)(theta)


def _gradient(base, contact_factor):
    """``(y, theta, kappa) -> dE/dx``: the energy's gradient as a function of the displacements,
    the parameters and the bond history."""

    def gradient(y, th, kap):
        sc = dataclasses.replace(scene_at(base, th, contact_factor), kappa=kap)
        return jax.grad(scene_lib.energy)(y, bond_weights(base, th), sc)

    return gradient


def _tangent_rhs(x, kappa_prev, dtheta, dkappa_prev, du, theta, base, contact_factor):
    """The linear systems of the tangents at one equilibrium ``x``, one per direction.

    A direction is ``(dtheta, dkappa_prev, du)``: a change of the parameters, of the bond history
    the step started from, and of the load displacement. Returns ``(hessian, dg)``: the
    ``newton.PairHessian`` at ``x`` and each direction's change of the gradient at fixed free
    displacements (Q, N, dim); the tangent's free part solves ``H_ff v = -dg_f``.
    """
    sc = dataclasses.replace(scene_at(base, theta, contact_factor), kappa=kappa_prev)
    hessian = newton.pair_hessian(x, bond_weights(base, theta), sc)
    gradient = _gradient(base, contact_factor)
    dg = jax.vmap(lambda e_p, dk_p, du_p: jax.jvp(gradient, (x, theta, kappa_prev), (du_p * base.drive, e_p, dk_p))[1])(
        dtheta, dkappa_prev, du)
    return hessian, dg


def _tangent_finish(v, hessian, dg, x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base, contact_factor):
    """``(dkappa, dload, residual)`` from the free solutions ``v`` (Q, N, dim) of
    ``_tangent_rhs``'s systems: the change of the history after the step (Q, M), of the load
    (Q,), and the relative residual each solve left (Q,)."""
    drive, gradient = base.drive, _gradient(base, contact_factor)
    sc = dataclasses.replace(scene_at(base, theta, contact_factor), kappa=kappa_prev)
    hvp, _ = newton._masked_system(hessian, free, sc)

    def one(v, dg_p, e_p, dk_p, du_p):
        # The solve may stop early (iteration cap, negative curvature): measure what it left.
        residual = jnp.linalg.norm(hvp(v * free) + dg_p * free) / jnp.maximum(jnp.linalg.norm(dg_p * free), 1e-300)
        dx = du_p * drive + v * free
        eps, deps = jax.jvp(lambda y: scene_lib.strains(y, sc), (x,), (dx,))
        dk = jnp.where(eps > kappa_prev, deps, dk_p)
        load = lambda y, th, kap: jnp.vdot(gradient(y, th, kap), drive)
        return dk, jax.jvp(load, (x, theta, kappa_prev), (dx, e_p, dk_p))[1], residual

    return jax.vmap(one)(v, dg, dtheta, dkappa_prev, du)


@partial(jax.jit, static_argnames=("contact_factor", "max_cg"))
def _sensitivities(x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base, contact_factor, rtol, max_cg=20000):
    """``_tangent_finish`` of ``_tangent_rhs``'s systems, each solved by the two-level CG: one
    XLA program (the iterative linear solver)."""
    hessian, dg = _tangent_rhs(x, kappa_prev, dtheta, dkappa_prev, du, theta, base, contact_factor)
    sc = dataclasses.replace(scene_at(base, theta, contact_factor), kappa=kappa_prev)
    hvp, precond = newton._masked_system(hessian, free, sc)
    v = jax.vmap(lambda g: newton.pcg(hvp, -g * free, precond, rtol, max_cg)[0])(dg)
    return _tangent_finish(v, hessian, dg, x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base, contact_factor)


@partial(jax.jit, static_argnames=("contact_factor",))
def _host_tangent_rhs(x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base, contact_factor):
    """``_tangent_rhs``, with what the host solve takes: the pair terms and ``-dg_f``."""
    hessian, dg = _tangent_rhs(x, kappa_prev, dtheta, dkappa_prev, du, theta, base, contact_factor)
    return hessian, dg, hessian.terms(), -dg * free


_host_tangent_finish = jax.jit(_tangent_finish, static_argnames=("contact_factor",))


def _sensitivities_on_host(x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base, contact_factor, rtol, solver,
                           max_cg=20000):
    """``_sensitivities`` with the tangents solved on the host by ``solver`` (a
    ``direct.HostSolver``): one fresh factor of this equilibrium's Hessian preconditions every
    direction's CG, which then needs a few iterations, where the two-level CG needs hundreds at
    ``rtol`` 1e-10. The factor stays for the next load step's Newton solves. The Hessian and
    ``dg`` stay on the device between the two compiled calls."""
    hessian, dg, terms, rhs = _host_tangent_rhs(x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base,
                                                contact_factor)
    i, j = scene_lib.pairs(base)
    v = solver.solve_many(i, j, np.asarray(terms), np.asarray(free), np.asarray(rhs), rtol, max_cg)
    return _host_tangent_finish(jnp.asarray(v), hessian, dg, x, kappa_prev, dtheta, dkappa_prev, du, theta, free, base,
                                contact_factor)


@dataclasses.dataclass(frozen=True, eq=False)
class Softening:
    """The smooth model's failure: each bridge softens along its survival factor, tracked with
    the load path's derivatives to ``theta`` (a failure strategy of ``quasistatic.run``).

    Attributes:
      theta: the parameters ``(A, B, stf, rn, rb)`` (MPa, -, -, mean radii, mean radii); the
        scene's A, B, stf, area and C are replaced by them (``scene_at``). The scene must be
        built with ``Structure(smooth=True)``.
      contact_factor: if not None, the overlap stiffness follows the binder (``scene_at``).
      derivatives: track the sensitivities (else only the path).

    Load steps are uniform (``load_step``) and a failure onset within a step is located by
    regula falsi (see the module's docstring); loading ends once the load has fallen well below
    ``failure_drop`` times the peak, or at ``u_max`` / ``options.max_steps``.
    """

    theta: tuple
    contact_factor: float | None = None
    derivatives: bool = True

    def load(self, base, options, *, u_max, failure_drop, bar, label, frames=False) -> quasistatic.LoadPath:
        contact_factor, derivatives = self.contact_factor, self.derivatives
        theta = jnp.asarray(self.theta, dtype=float)
        n_params = theta.shape[0]
        scene = scene_at(base, theta, contact_factor)
        weights = bond_weights(base, theta)
        counters = dict(minimisations=0, newton_steps=0, cg_steps=0, unconverged=0, max_residual=0.0, inexact_tangents=0)
        constraints = quasistatic.Constraints(scene, options, counters)
        # The step's rate from the unweighted tangent: it then depends on no parameter value (only on
        # which pairs rn lists).
        _, deps_unit, _, _ = quasistatic.initial_tangent(scene, constraints.free_mask(), constraints.held.copy(),
                                                         options=options)
        rate = quasistatic.load_rate(deps_unit)
        tangent, _, path, constraints.held = quasistatic.initial_tangent(scene, constraints.free_mask(),
                                                                         constraints.held, alive=weights,
                                                                         options=options)
        free0 = jnp.asarray(constraints.free_mask())
        dtangent = np.zeros(n_params)
        if derivatives:
            _, dtangent = _tangent_and_gradient(base, theta, free0, jnp.asarray(path), contact_factor)
            dtangent = np.asarray(dtangent)
        du_fn = lambda th: load_step(th, rate, options.step)
        du, ddu = float(du_fn(theta)), np.asarray(jax.grad(du_fn)(theta))
        limit_chosen = u_max is not None
        u_max = 100.0 * float(scene.stf) / rate if u_max is None else u_max
        n_bonds = base.bond_i.shape[0]
        eye = np.eye(n_params)
        # Bridges start failing at stf/(1+w); just below it every step's equilibrium is still stable.
        onset = float(scene.stf) / (1.0 + float(base.width)) * (1.0 - EVENT_MARGIN)
        donset = eye[PARAMS.index("stf")] * onset / float(scene.stf)
        state = dict(x=np.zeros(np.shape(scene.x0)), u=0.0, kappa=jnp.zeros(n_bonds), dkappa=jnp.zeros((n_params, n_bonds)),
                     velocity=path)
        rec = dict(u=[0.0], load=[0.0], counter=[0.0], du=[np.zeros(n_params)], dload=[np.zeros(n_params)], event=[False],
                   broken=[0])
        stf, width, bonded = float(scene.stf), float(base.width), np.asarray(weights) > 0
        survival = lambda kappa: np.asarray(smooth_lib.survival(np.asarray(kappa), stf, width))
        peak, ended, k = 0.0, False, 0
        kept = quasistatic.Frames(scene, alive=weights) if frames else None

        def solve(u):
            """Equilibrium at ``u`` from the current state's history, extrapolated along its path."""
            guess = constraints.place(state["x"] + (u - state["u"]) * state["velocity"], u)
            step_scene = dataclasses.replace(scene, kappa=state["kappa"])
            return constraints.equilibrate(step_scene, guess, weights, u)[:4]

        def accept(u, x_new, eps, load, counter, du_dtheta, event=False):
            """Record an equilibrium and move the state (history, tangents) to it."""
            nonlocal peak
            dload = np.zeros(n_params)
            if du_dtheta is None:
                du_dtheta = np.zeros(n_params)  # an event's, until the derivatives place it
            # A network that has come apart carries no load, nor does it near these parameters: its
            # load's derivatives are 0 (and a tangent solve on its loose fragments, some far away,
            # is ill-posed: it gave NaN on a 3D bending sample).
            separated = not event and peak > 0 and abs(load) <= 1e-12 * peak
            if derivatives and not separated:
                free = jnp.asarray(constraints.free_mask())
                rows, dk_rows, du_rows = eye, state["dkappa"], du_dtheta
                if event:  # one more direction: the load displacement alone
                    rows = np.vstack([eye, np.zeros(n_params)])
                    dk_rows = jnp.vstack([state["dkappa"], jnp.zeros((1, n_bonds))])
                    du_rows = np.append(np.zeros(n_params), 1.0)
                args = (jnp.asarray(x_new), state["kappa"], jnp.asarray(rows), dk_rows, jnp.asarray(du_rows), theta, free,
                        base, contact_factor, 1e-10)
                dk, dl, residual = (_sensitivities(*args) if constraints.host is None
                                    else _sensitivities_on_host(*args, constraints.host))
                dk, dl = np.asarray(dk), np.asarray(dl)
                counters["inexact_tangents"] += int(np.sum(np.asarray(residual) > 1e-6))
                if event:
                    # The event sits where the critical bridge reaches the onset: d eps*/dtheta = d onset/dtheta.
                    critical = int(np.argmax(np.where(np.asarray(state["kappa"]) < onset, eps, -np.inf)))
                    rate_u = dk[n_params, critical]
                    if eps[critical] >= onset * (1.0 - 1e-6) and rate_u > 0:
                        du_dtheta = (donset - dk[:n_params, critical]) / rate_u
                    else:
                        # The stable branch ended before any bridge reached the onset (a snap of another
                        # kind): the point stays where the search stopped.
                        du_dtheta = np.zeros(n_params)
                    dk = dk[:n_params] + np.outer(du_dtheta, dk[n_params])
                    dl = dl[:n_params] + du_dtheta * dl[n_params]
                state["dkappa"], dload = jnp.asarray(dk), dl
            # An event located at the state's own u (a bracket that collapsed onto its lower end, where
            # the network snaps at once) has no length to divide by: the last velocity stays.
            if u - state["u"] > 1e-9 * du:
                state["velocity"] = (x_new - state["x"]) / (u - state["u"])
            state.update(x=x_new, u=u, kappa=jnp.maximum(state["kappa"], jnp.asarray(eps)))
            broken = int(np.sum(bonded & (survival(state["kappa"]) <= 0)))
            for key, value in zip(rec, (u, load, counter, du_dtheta, dload, event, broken)):
                rec[key].append(value)
            if kept is not None:
                kept.add(x_new, np.asarray(weights) * survival(state["kappa"]))
            peak = max(peak, load)

        def locate_onset(u_lo, u_hi, eps_hi):
            """Regula falsi (Illinois) for the load at which the most strained intact bridge reaches
            the onset of failure. Past the onset the network may snap to another branch, so the
            bracket's lower side (still on the stable branch) is what is returned."""
            intact = np.asarray(state["kappa"]) < onset
            g = lambda e: float(np.max(np.where(intact, e, -np.inf))) - onset
            g_lo, g_hi = g(np.asarray(scene_lib.strains(jnp.asarray(state["x"]), scene))), g(eps_hi)
            lower, g_lower, side = None, -np.inf, 0
            for _ in range(80):
                u_try = u_lo + (u_hi - u_lo) * g_lo / (g_lo - g_hi)
                result = solve(u_try)
                g_try = g(result[1])
                if g_try <= 0:
                    u_lo, g_lo, lower, g_lower = u_try, g_try, result, g_try
                    g_hi = g_hi / 2 if side == -1 else g_hi
                    side = -1
                else:
                    u_hi, g_hi = u_try, g_try
                    g_lo = g_lo / 2 if side == 1 else g_lo  # Illinois: only the secant's weight
                    side = 1
                # The stop looks at the lower point's own residual, not at the halved weight.
                if (lower is not None and g_lower >= -1e-9 * onset) or u_hi - u_lo <= 1e-13 * u_hi:
                    break
            if lower is None:
                lower = solve(u_lo)
            return u_lo, lower

        failed = False  # has an accepted point fallen below failure_drop * peak?
        while k < options.max_steps and (k + 1) * du <= u_max * (1 + 1e-12):
            k += 1
            u = k * du
            x_new, eps, load, counter = solve(u)
            kappa_now = np.asarray(state["kappa"])
            settled = not np.any((kappa_now > onset) & (survival(kappa_now) > 0))
            fails_here = not failed and load < failure_drop * peak
            take_grid, n_before = True, len(rec["load"])
            if (settled or fails_here) and np.any((kappa_now < onset) & (eps > onset)):
                # A bridge starts to fail within this step, the first one or the one whose failure
                # brings the sample down: put an equilibrium exactly at the onset, so that the peak
                # and the drop after it move smoothly with the parameters.
                u_event, (x_e, eps_e, load_e, counter_e) = locate_onset(state["u"], u, eps)
                accept(u_event, x_e, eps_e, load_e, counter_e, None, event=True)
                x_new, eps, load, counter = solve(u)
                if not failed and load < failure_drop * peak:
                    # The sample fails in this snap: its first point below failure_drop * peak (the
                    # failure strain) goes just past the onset, at u_e (1 + rho) with the smallest
                    # rho of SNAP_OFFSETS at which the network has snapped, not at the grid point, so
                    # that it too moves with the parameters. It takes the grid point's place if it
                    # lies beyond it.
                    for rho in SNAP_OFFSETS:
                        u_after = u_event * (1.0 + rho)
                        if u_after >= u + 0.5 * du:
                            break
                        after = solve(u_after)
                        if after[2] < failure_drop * peak:
                            accept(u_after, *after, (1.0 + rho) * rec["du"][-1])
                            take_grid = u_after < u
                            x_new, eps, load, counter = solve(u) if take_grid else after
                            break
            if take_grid:
                accept(u, x_new, eps, load, counter, k * ddu)
            failed = failed or min(rec["load"][n_before:]) < failure_drop * peak
            if bar is not None:
                bar.update(1)
                bar.show(u, load)
            # Far enough below the failure level that the soft failure strain no longer sees the
            # points to come (its sigmoid argument below -30), or nearly unloaded.
            if load < max(failure_drop - 30 * smooth_lib.FIGURE_SOFTNESS * float(base.width), options.stop_fraction) * peak:
                ended = True
                break
        constraints.close()
        stats = dict(counters, steps=k, failed=ended, force_tol=constraints.force_tol, u_end=k * du,
                     stopped_early=not ended and not limit_chosen)
        kappa = np.asarray(state["kappa"])
        f = lambda key: np.array(rec[key])
        return quasistatic.LoadPath(
            u=f("u"), load=f("load"), counter=f("counter"), broken=f("broken"), tangent=float(tangent),
            x=np.asarray(scene.x0) + state["x"], alive=np.asarray(weights) * survival(kappa), stats=stats,
            du=f("du"), dload=f("dload"), event=f("event"), dtangent=dtangent, kappa=kappa, weights=np.asarray(weights),
            frames=kept)
