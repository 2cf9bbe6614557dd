"""Explicit damped dynamics: the grip moves at a prescribed speed, the particles follow by inertia.

As in the reference paper, the loading device moves at constant speed, ``u(t) = v t``, every free
component obeys Newton's law with the elastic force ``-grad E`` and a viscous, mass-proportional
damping force ``-gamma m v``, and the equations are integrated with velocity Verlet. A bond whose
strain exceeds ``stf`` after a step breaks for good before the forces of that step are taken.

Units. Lengths are the packing's, forces MPa * length^2 and the mass of a particle is
``density * 4/3 pi r^3`` (spheres; a 2D scene is a monolayer of spheres, so the same). Time is
in the integrator's own unit ``sqrt(mass unit * length / force unit)``; with the default
``density = 1`` nothing here is a physical time. Nothing a user sets is a time either: the time
step comes from the stiffest pair and the loading speed from the fundamental period, so a
quasi-static result (slow enough ``rate``) depends on neither ``density`` nor any time unit.

Time step. The highest angular frequency obeys the Gershgorin bound on ``M^-1 K``,

    omega_max^2 <= max_i 2 * sum_{pairs p touching i} k_p / m_i,

with ``k_p`` an upper bound of the pair's stiffness (axial ``A B pi Rb^2 / L0`` plus the
transverse ``|F|/d`` for bonds, ``C / r_mean`` for contact candidates, ``C / L0`` for the
literal compression law). ``dt = dt_safety * 2 / omega_max``: velocity Verlet is stable for
``omega dt < 2``.

Loading speed. The quasi-static initial tangent (``quasistatic.initial_tangent``) gives the
load stiffness ``K = d load / du``, the equilibrium path ``p = dx/du`` and the displacement of
the first break ``u_fb = stf / max |d eps / du|``. The fundamental period of the loading mode
is ``T1 = 2 pi / omega_1`` with ``omega_1^2 = K / M_eff`` and the Rayleigh mass
``M_eff = sum_free m |p|^2`` (``M/3`` for a uniform bar held at one end and pulled at the
other). The grip moves at ``v = rate * u_fb / T1``: ``1/rate`` fundamental periods to reach
the first break. Damping is ``gamma = 2 damping omega_1``: ``damping`` is the fraction of
critical damping of that mode.

Start. The run starts in the steady state of the linearised scene moving at speed ``v``:
velocities ``v p`` and positions displaced by the static deflection that the damping force
``-gamma m v p`` causes (one linear solve, regularised by a small mass shift so that floppy
mechanisms stay bounded). Starting from rest instead would ring the fundamental mode with an
amplitude comparable to that deflection, which spoils the initial slope. The first recorded
load is that of the deflection, ``~ damping * rate / pi`` of the first-break load.

Modulus. ``LoadPath.tangent`` is the initial slope of the run's own curve (as the paper reads
it): the coefficient ``b`` of a least-squares fit ``load = a + b u + c u^2`` to the recorded
points with ``u`` below ``u_w = u_fb * min(fit_window, 0.1 / (B stf))``. The second bound keeps
``B eps < 0.1`` in every bond, where the quadratic fit of eq. (1) is good to ~0.1 %: the slope is
only as good as the curve is smooth and nearly linear there. For strongly nonlinear binders
(large ``B stf``) the window lasts a fraction of a period; the steady start keeps the fit
accurate all the same (0.1 % for ``B stf = 48``), but a run started any other way would not be.
The exact linear tangent is in ``stats["tangent_linear"]`` for comparison.

Records. Every ``record_every`` steps the solver records ``u``, the load (``sum grad E * drive``:
the force the loading device applies, MPa * length^2), the counter force (the other
constraints' force along the load axis: the fixed grip's, or the supports' in bending) and the
broken bonds. Load and counter are averaged over the steps since the last record, as a load cell
would read them, and ``u`` is the mean over the same steps: the ringing of the high modes after a
break would otherwise put spikes in the curve that are not loads. At equilibrium ``load =
-counter``; here they differ by inertia and damping.

End. As in the quasi-static solver, the sample has failed at the first ``u`` after a break where
the load is at or below ``failure_drop`` times the peak, here for a whole fundamental period
(after a break the load rings, through zero); loading goes on to ``tail`` times that ``u``. The
run ends earlier once the load stays below ``stop_fraction`` of the peak for two periods, and
at ``u_max`` or ``max_steps`` (with a RuntimeWarning if the sample had not failed by then).

Accuracy and cost. Two errors pull against each other. The damping force on the moving sample
(~ ``damping * rate`` of the load) strains the bonds near the moving grip a little more than
the rest; near ``stf`` a bond's force is nearly flat (slope ``A B exp(-B stf)``), so this
shifts where bonds fail by much more than it shifts the load. Too little damping, on the other
hand, leaves the waves sent out by a break undamped, and they break further bonds that the
quasi-static cascade keeps. The defaults (``damping = 0.5``, ``rate = 0.0025``) put peak stress
and failure strain of small random 2D packings within ~0.5 % of the quasi-static solver's, and
halving the rate changes them by less than that. A perfect lattice, where every bond of a chain
reaches ``stf`` at once, is the worst case: its failure strain comes out ~3.6 % early (and
~ ``-30 * damping * rate`` in general). A run takes about ``2 pi (omega_max / omega_1) / rate``
steps per first-break displacement; ``omega_max / omega_1`` grows with the sample's length, the
smallest gaps and (with contacts) ``sqrt(C)``.

One-sided supports (bending): a support particle may not rise above its start; after each step
its ``y`` is clamped to ``y <= y0`` and an upward velocity there is set to zero.
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings
from functools import partial
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import _validate
from coatjax import scene as scene_lib
from coatjax.solvers import newton, quasistatic

__all__ = ["Dynamics", "run"]

# Records per jitted chunk (static: one compilation per scene). The steps between records are a
# traced argument, so choosing them never recompiles.
_RECORDS_PER_CHUNK = 64
# Records per first-break displacement, and points in the initial-slope window (automatic spacing).
_RECORDS_PER_UFB = 1000
_FIT_POINTS = 32
# Nonlinearity allowed in the initial-slope window: B * eps of the most strained bond.
_FIT_NONLINEARITY = 0.1
# The sample has failed once the load stayed at or below failure_drop * peak this long; the run
# ends once it stayed below stop_fraction * peak this long.
_FAIL_PERIODS, _FAIL_RECORDS = 1.0, 4
_SETTLE_PERIODS, _SETTLE_RECORDS = 2.0, 16
# Mass shift (omega_1 * _SHIFT)^2 that regularises the start's linear solve.
_SHIFT = 0.1


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """Options of the explicit dynamics solver (see the module docstring for the definitions).

    Attributes:
      rate: grip speed in first-break displacements per fundamental period: ``1/rate`` periods
        ``T1`` pass before the first bond breaks. In (0, 1]. The default keeps peak stress and
        failure strain of random packings within ~1 % of the quasi-static solver's (slower is
        closer and costlier: the run takes ~``(u_fail/u_fb) / rate`` periods; see "Accuracy and
        cost" in the module docstring).
      damping: viscous damping as a fraction of critical damping of the fundamental mode, [0, 10].
      dt_safety: time step as a fraction of the stability limit ``2/omega_max``, (0, 1].
      density: particle density (mass per volume), (0, 1e15]. Quasi-static results do not
        depend on it; it only scales the time unit.
      record_every: steps between recorded points, or None (default) for automatic spacing
        (``u_fb / 1000`` apart, and 32 points in the initial-slope window).
      fit_window: the initial slope is fitted to ``u <= fit_window * u_fb`` (or less, see the
        module docstring), (0, 0.5].
      max_steps: time steps at most (a warning says if the sample had not failed by then).
      stop_fraction: the run ends once the load after a break stays below this fraction of peak.
      tail: after failure, loading goes on to ``tail`` times the failure displacement, [1, 100].
    """

    rate: float = 0.0025
    damping: float = 0.5
    dt_safety: float = 0.5
    density: float = 1.0
    record_every: Optional[int] = None
    fit_window: float = 0.05
    max_steps: int = 20_000_000
    stop_fraction: float = 0.02
    tail: float = 1.5

    def __post_init__(self):
        _validate.positive("rate", self.rate, upper=1.0)
        _validate.in_range("damping", self.damping, 0.0, 10.0)
        _validate.positive("dt_safety", self.dt_safety, upper=1.0)
        _validate.positive("density", self.density, upper=1e15)
        if self.record_every is not None:
            _integer("record_every", self.record_every, 1e9)
        _validate.positive("fit_window", self.fit_window, upper=0.5)
        _integer("max_steps", self.max_steps, 1e10)
        _validate.in_range("stop_fraction", self.stop_fraction, 0.0, 0.5)
        _validate.in_range("tail", self.tail, 1.0, 100.0)


def _integer(name, value, upper):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= upper:
        raise ValueError(f"{name} must be an integer in [1, {upper:g}], got {value!r}")


# --------------------------------------------------------------------------------------------
# Integrator (private; the tests drive it directly)
# --------------------------------------------------------------------------------------------


class _State(NamedTuple):
    x: jax.Array  # (N, dim) displacements from scene.x0
    v: jax.Array  # (N, dim) velocities
    g: jax.Array  # (N, dim) grad E at x (minus the elastic force)
    alive: jax.Array  # (M,) 1 intact, 0 broken
    step: jax.Array  # int, steps taken; t = step * dt


class _Params(NamedTuple):
    dt: jax.Array
    gamma: jax.Array  # damping rate, 1/time
    v_grip: jax.Array  # du/dt
    inv_mass: jax.Array  # (N,)
    break_strain: jax.Array  # stf, or inf to switch breakage off
    axis: jax.Array  # (dim,) one-hot load axis (traced, so tension and bending share a program)


def _masses(scene, density):
    """(N,) particle masses ``density * 4/3 pi r^3`` (2D: a monolayer of spheres)."""
    return density * (4.0 / 3.0) * math.pi * np.asarray(scene.radii, dtype=float) ** 3


def _pair_stiffness_bound(scene):
    """Per-particle sum of upper bounds of the stiffness (spectral norm of the pair's Hessian
    block) of every pair touching it, (N,) NumPy, MPa * length."""
    n = scene.n
    radii = np.asarray(scene.radii)
    A, B, C = (float(np.asarray(a)) for a in (scene.A, scene.B, scene.C))
    area = np.asarray(scene.bond_area)
    total = np.zeros(n)
    # Padded slots (mask 0) add nothing: their self-pair has no stiffness at all.
    bi, bj = np.asarray(scene.bond_i), np.asarray(scene.bond_j)
    if bi.size:
        L0 = np.asarray(scene.rest_length)
        axial = A * B * area / L0
        if scene.structure.compression == "literal":
            axial = np.maximum(axial, C / L0)
        # Transverse |F|/d: |F| <= A B area (a bridge squeezed to contact) over d >= r_i + r_j.
        transverse = A * max(B, 1.0) * area / (radii[bi] + radii[bj])
        k = (axial + transverse) * np.asarray(scene.bond_mask)
        np.add.at(total, bi, k)
        np.add.at(total, bj, k)
    ci, cj = np.asarray(scene.contact_i), np.asarray(scene.contact_j)
    if scene.structure.contact and ci.size:
        k = C / float(scene.r_mean) * np.asarray(scene.contact_mask)
        np.add.at(total, ci, k)
        np.add.at(total, cj, k)
    return total


def _omega_max(scene, mass):
    """Gershgorin bound of the highest angular frequency, ``sqrt(max_i 2 sum k / m_i)``."""
    k = _pair_stiffness_bound(scene)
    return float(np.sqrt(np.max(2.0 * k / mass)))


def _grad(x, alive, scene):
    return jax.grad(scene_lib.energy)(x, alive, scene)


def _step(state: _State, params: _Params, scene) -> _State:
    """One velocity Verlet step with mass-proportional damping (trapezoidal in the damping term)."""
    dt, gamma = params.dt, params.gamma
    inv_m = params.inv_mass[:, None]
    prescribed = scene.prescribed
    step = state.step + 1
    u = params.v_grip * (step * dt)
    v_half = state.v + 0.5 * dt * (-state.g * inv_m - gamma * state.v)
    x = state.x + dt * v_half
    x = jnp.where(prescribed, u * scene.drive, x)  # displacements, as every x here
    at_support = scene.support & (x[:, 1] >= 0.0)
    x = x.at[:, 1].set(jnp.where(at_support, 0.0, x[:, 1]))
    eps = scene_lib.strains(x, scene)
    alive = jnp.where(eps > params.break_strain, 0.0, state.alive)
    g = _grad(x, alive, scene)
    v = (v_half - 0.5 * dt * g * inv_m) / (1.0 + 0.5 * dt * gamma)
    v = jnp.where(prescribed, params.v_grip * scene.drive, v)
    v = v.at[:, 1].set(jnp.where(at_support, jnp.minimum(v[:, 1], 0.0), v[:, 1]))
    return _State(x, v, g, alive, step)


def _measure(state: _State, params: _Params, scene):
    """``load, counter, broken`` at a state (see ``quasistatic.run`` for load and counter)."""
    g, e = state.g, params.axis
    load = jnp.sum(g * scene.drive)
    g_axis = g @ e
    constrained = jnp.any(scene.prescribed & (e > 0), axis=1) & (scene.drive @ e == 0)
    # Supports push along y: they count when the load axis is y (bending).
    held = scene.support & (state.x[:, 1] >= 0.0) & (e[1] > 0)
    counter = jnp.sum(jnp.where(constrained | held, g_axis, 0.0))
    broken = jnp.sum((state.alive <= 0) & (scene.bond_mask > 0))
    return load, counter, broken


@partial(jax.jit, static_argnames=("n_records",))
def _advance(state: _State, params: _Params, scene, limit, steps_per_record, n_records=_RECORDS_PER_CHUNK):
    """``n_records`` records, ``steps_per_record`` steps apart, never past step ``limit``.

    Each record holds the step reached, the number of steps it averages over, the mean load and
    counter over those steps (a load cell's reading: it filters the ringing of high modes) and
    the broken bonds at its end. Records at the limit average over no step (the caller drops them).
    """

    def record(s, _):
        n = jnp.clip(limit - s.step, 0, steps_per_record)

        def body(_, c):
            s, load_sum, counter_sum = c
            s = _step(s, params, scene)
            load, counter, _ = _measure(s, params, scene)
            return s, load_sum + load, counter_sum + counter

        zero = jnp.zeros((), s.x.dtype)
        s, load_sum, counter_sum = jax.lax.fori_loop(0, n, body, (s, zero, zero))
        _, _, broken = _measure(s, params, scene)
        w = jnp.maximum(n, 1)
        return s, (s.step, n, load_sum / w, counter_sum / w, broken)

    return jax.lax.scan(record, state, None, length=n_records)


@jax.jit
def _begin(x, v, params: _Params, scene):
    """The state at ``x, v`` with every bond intact (padded slots not alive), and its ``_measure``."""
    alive = scene.bond_mask.astype(x.dtype)
    state = _State(x, v, _grad(x, alive, scene), alive, jnp.zeros((), jnp.int64))
    return state, _measure(state, params, scene)


def _kinetic_energy(state: _State, mass):
    return 0.5 * jnp.sum(jnp.asarray(mass)[:, None] * state.v**2)


@jax.jit
def _start_deflection(free, scene, rhs, shift_mass):
    """Solve ``(K_ff + shift M) delta = rhs`` on the free components at the reference state
    (``shift_mass = shift * m``, (N,)) by Jacobi-preconditioned CG (``newton.pcg``)."""
    alive = scene.bond_mask
    grad = lambda y: _grad(y, alive, scene)
    rest = jnp.zeros_like(scene.x0)
    diag = newton.hessian_diagonal(rest, alive, scene) * free + shift_mass[:, None]
    minv = free / jnp.where(free > 0, diag, 1.0)
    op = lambda d: (jax.jvp(grad, (rest,), (d * free,))[1] + shift_mass[:, None] * d) * free
    x, k = newton.pcg(op, rhs * free, lambda r: minv * r, 1e-12, 20000)
    return x * free, k


def _initial_slope(u, load, u_window):
    """Least-squares ``d load / du`` at ``u = 0`` from the points with ``u <= u_window``:
    quadratic fit (linear with fewer than 6 points). Returns ``(slope, points)``."""
    sel = u <= u_window
    n = int(sel.sum())
    if n < 2:
        return float("nan"), n
    deg = 2 if n >= 6 else 1
    scale = max(float(u[sel].max()), 1e-300)
    coef = np.polynomial.polynomial.polyfit(u[sel] / scale, load[sel], deg)
    return float(coef[1] / scale), n


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------


def run(scene, options: Dynamics = Dynamics(), *, u_max=None, failure_drop=0.5, progress=False,
        label="", scale=(1.0, 1.0)) -> quasistatic.LoadPath:
    """Load ``scene`` dynamically at constant grip speed until it fails (or ``u_max`` / ``max_steps``).

    The sample has failed once, after a break, the load has stayed at or below ``failure_drop``
    times the peak for a fundamental period; loading goes on to ``tail`` times that displacement
    (as the quasi-static solver does), or ends earlier once the load stays below
    ``stop_fraction`` of the peak.
    """
    t_start = time.perf_counter()
    if not isinstance(options, Dynamics):
        raise ValueError(f"solver_options must be a coatjax.solvers.dynamics.Dynamics for solver='dynamics', "
                         f"got {type(options).__name__}")
    prescribed = np.asarray(scene.prescribed)
    support = np.asarray(scene.support)
    stf = float(scene.stf)
    axis = quasistatic.load_axis(scene)
    mass = _masses(scene, options.density)

    # Linear response at the reference state (supports held, as the quasi-static solver starts).
    free_qs = (~prescribed).astype(float)
    free_qs[support, 1] = 0.0
    tangent_linear, deps_du, path, _ = quasistatic.initial_tangent(scene, free_qs, support.copy())
    deps_max = float(np.max(np.abs(deps_du))) if deps_du.size else 0.0
    if deps_max <= 0:
        raise ValueError("the load reaches no bond: no bonded path joins the loaded particles (check rn and grip)")
    u_fb = stf / deps_max

    free = (~prescribed).astype(float)
    omega_max = _omega_max(scene, mass)
    m_eff = float(np.sum(mass[:, None] * free * path**2))
    omega_1 = math.sqrt(max(tangent_linear, 0.0) / m_eff) if m_eff > 0 else 0.0
    if not 0 < omega_1 < omega_max:  # degenerate estimate: fall back to the stability bound
        omega_1 = omega_max
    period = 2.0 * math.pi / omega_1
    dt = options.dt_safety * 2.0 / omega_max
    gamma = 2.0 * options.damping * omega_1
    v_grip = options.rate * u_fb / period

    # Steady state of the linearised scene at grip speed v: velocity v p, damping deflection delta.
    v0 = np.where(prescribed, v_grip * np.asarray(scene.drive), v_grip * path * free)
    x_start = np.zeros(np.shape(scene.x0))
    cg_steps = 0
    if gamma > 0:
        rhs = -gamma * mass[:, None] * v0 * free
        delta, cg_steps = _start_deflection(jnp.asarray(free_qs), scene, jnp.asarray(rhs),
                                            jnp.asarray((_SHIFT * omega_1) ** 2 * mass))
        x_start = x_start + np.asarray(delta)
        cg_steps = int(cg_steps)
    params = _Params(*(jnp.asarray(a, dtype=scene.x0.dtype) for a in (dt, gamma, v_grip)),
                     jnp.asarray(1.0 / mass), jnp.asarray(stf, dtype=scene.x0.dtype),
                     jnp.asarray(np.eye(scene.x0.shape[1])[axis]))
    state, first = _begin(jnp.asarray(x_start), jnp.asarray(v0), params, scene)

    # Record spacing: fine in the initial-slope window, coarser after it.
    du_step = v_grip * dt
    u_window = u_fb * min(options.fit_window, _FIT_NONLINEARITY / max(float(scene.B) * stf, 1e-300))
    if options.record_every is not None:
        fine = coarse = int(options.record_every)
    else:
        coarse = max(1, int(round(u_fb / _RECORDS_PER_UFB / du_step)))
        fine = max(1, min(coarse, int(u_window / _FIT_POINTS / du_step)))
    limit_chosen = u_max is not None
    u_max = 100.0 * u_fb if u_max is None else float(u_max)
    limit = int(min(options.max_steps, math.ceil(u_max / du_step)))
    # A break rings the load (through zero): failure counts once the load stayed at or below
    # failure_drop * peak for one period (4 records), the end once it stayed below stop_fraction *
    # peak for two periods (16 records).
    fail_settle = max(_FAIL_RECORDS, math.ceil(_FAIL_PERIODS * period / (coarse * dt)))
    settle = max(_SETTLE_RECORDS, math.ceil(_SETTLE_PERIODS * period / (coarse * dt)))

    load0, counter0, _ = (float(a) for a in first)
    rec = dict(u=[0.0], load=[load0], counter=[counter0], broken=[0])
    peak, chunks = max(load0, 0.0), 0
    run_failed = run_below = 0  # consecutive records after a break at or below failure_drop / stop_fraction
    u_failed, ended = None, False
    bar = quasistatic.LoadBar(progress, label, scale)
    steps = 0
    while steps < limit and not ended:
        spacing = fine if steps * du_step <= u_window else coarse
        state, out = _advance(state, params, scene, limit, spacing)
        chunks += 1
        step_c, n_c, load_c, counter_c, broken_c = (np.asarray(a) for a in out)
        if not np.all(np.isfinite(load_c)):
            raise FloatingPointError(f"{label or 'the run'}: the dynamics diverged (non-finite load) near step "
                                     f"{int(step_c[-1])}")
        new = n_c > 0
        # A record's u is the mean over the steps it averages.
        u_c = (step_c - 0.5 * (n_c - 1)) * du_step
        for s, uu, ld, ct, br in zip(step_c[new], u_c[new], load_c[new], counter_c[new], broken_c[new]):
            rec["u"].append(float(uu)), rec["load"].append(float(ld))
            rec["counter"].append(float(ct)), rec["broken"].append(int(br))
            broke = br > 0
            peak = max(peak, float(ld))
            run_failed = run_failed + 1 if (broke and ld <= failure_drop * peak) else 0
            run_below = run_below + 1 if (broke and ld < options.stop_fraction * peak) else 0
            if u_failed is None and run_failed >= fail_settle:
                u_failed = rec["u"][-fail_settle]
                limit = min(limit, max(int(s), math.ceil(options.tail * u_failed / du_step)))
            if run_below >= settle or (u_failed is not None and s >= limit):
                ended = True
        bar.update(int(step_c[-1]) - steps)
        steps = int(step_c[-1])
        bar.show(steps * du_step, rec["load"][-1], rec["broken"][-1])
    bar.close()
    if not ended and not (limit_chosen and steps * du_step >= u_max * (1 - 1e-12)):
        warnings.warn(f"{label or 'the run'} stopped at u={steps * du_step:.4g} after {steps} steps before the sample "
                      "failed; raise max_steps or max_strain", RuntimeWarning, stacklevel=3)

    u = np.array(rec["u"])
    load = np.array(rec["load"])
    tangent, fit_points = _initial_slope(u, load, u_window)
    if not np.isfinite(tangent):
        warnings.warn(f"{label or 'the run'}: too few points below u={u_window:.3g} for the initial slope; "
                      "lower record_every", RuntimeWarning, stacklevel=3)
    stats = dict(steps=steps, dt=dt, time=steps * dt, omega_max=omega_max, omega_1=omega_1, period=period,
                 gamma=gamma, v_grip=v_grip, u_first_break=u_fb, fit_window=u_window, fit_points=fit_points,
                 tangent_linear=tangent_linear, records=len(u), chunks=chunks, record_every=[fine, coarse],
                 start_cg_steps=cg_steps, failed=u_failed is not None or ended, u_failed=u_failed,
                 seconds=time.perf_counter() - t_start)
    return quasistatic.LoadPath(u=u, load=load, counter=np.array(rec["counter"]), broken=np.array(rec["broken"]),
                                tangent=tangent, x=np.asarray(scene.x0) + np.asarray(state.x), alive=np.asarray(state.alive), stats=stats)

