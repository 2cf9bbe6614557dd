"""Quasi-static loading: displacement steps, equilibrium by energy minimisation, breakage cascade.

At each load displacement ``u`` the free particles are brought to equilibrium (Newton-Krylov
minimisation, ``solvers.newton``). A step that would overshoot a bond's strain to failure by more
than ``break_tol`` is cut back by a secant estimate of where the first bond fails, so the peak
is located rather than stepped over. Bonds past failure then break for good, and the scene is
re-equilibrated at the same ``u`` until no further bond fails (the cascade) before the next step.
Step lengths adapt so that no intact bond's strain grows by more than ``step * stf`` per step.
Results do not depend on any time or rate: there is none.

One-sided supports (bending) are an active set: a held particle is released when the support
would have to pull it down to hold it, and held again if it rises above its start.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import scene as scene_lib
from coatjax import _validate
from coatjax.solvers import newton


@dataclasses.dataclass(frozen=True)
class QuasiStatic:
    """Options of the quasi-static solver.

    Attributes:
      step: largest strain increment of any intact bond per load step, as a fraction of stf,
        and largest increment of its force as a fraction of its strength ``A pi Rb^2``.
      break_tol: the first failure of a step is located to within ``break_tol * stf``.
      force_tol: equilibrium tolerance on every free force component, relative to a bridge's
        maximum force ``A pi Rb^2`` (never below what float round-off of the positions allows,
        ``16 eps k_max |x|_max`` with ``k_max`` the stiffest pair).
      max_steps: load steps at most (a warning says if the sample had not failed by then).
      stop_fraction: the run ends once the load after a break falls below this fraction of peak.
      cg_rtol: relative residual at which each Newton step's conjugate-gradient solve stops.
      tail: after failure, loading goes on to ``tail`` times the failure displacement.
    """

    step: float = 0.1
    break_tol: float = 0.002
    force_tol: float = 1e-6
    max_steps: int = 4000
    stop_fraction: float = 0.02
    cg_rtol: float = 1e-2
    tail: float = 1.2

    def __post_init__(self):
        _validate.positive("step", self.step, upper=1.0)
        _validate.positive("break_tol", self.break_tol, upper=1.0)
        _validate.positive("force_tol", self.force_tol, upper=1e-2)
        _validate.positive("max_steps", self.max_steps, upper=1e7)
        _validate.in_range("stop_fraction", self.stop_fraction, 0.0, 0.5)
        _validate.in_range("tail", self.tail, 1.0, 100.0)
        _validate.positive("cg_rtol", self.cg_rtol, upper=0.5)


@dataclasses.dataclass(frozen=True)
class LoadPath:
    """What a loading run recorded (NumPy arrays, one entry per equilibrium).

    Attributes:
      u: load displacement (length). load: force the loading device applies along the load axis
        (MPa * length^2). counter: the force of all other constraints along that axis (equal and
        opposite to ``load`` at equilibrium). broken: bonds broken so far. tangent: exact
        ``d load / d u`` at ``u = 0``. x, alive: final positions and bond state. stats: solver
        counters and timings. x_failure: positions at the equilibrium where the sample failed
        (None if it did not, or if the solver does not record it).
    """

    u: np.ndarray
    load: np.ndarray
    counter: np.ndarray
    broken: np.ndarray
    tangent: float
    x: np.ndarray
    alive: np.ndarray
    stats: dict
    x_failure: np.ndarray | None = None


@partial(jax.jit, static_argnames=("max_newton", "max_cg"))
def _equilibrium(x, free, alive, scene, force_tol, cg_rtol, max_newton=60, max_cg=4000):
    x, info = newton.minimise(x, free, alive, scene, force_tol=force_tol, cg_rtol=cg_rtol, max_newton=max_newton,
                              max_cg=max_cg)
    g = jax.grad(scene_lib.energy)(x, alive, scene)
    _, gaps = scene_lib.pair_geometry(x, scene, scene.bond_i, scene.bond_j)
    # A padded slot's self-pair has gap -2 r_0: it is no overlap.
    gaps = jnp.where(scene.bond_mask > 0, gaps, jnp.inf)
    return x, g, scene_lib.strains(x, scene), jnp.min(gaps, initial=jnp.inf), info


@jax.jit
def _initial_tangent(free, scene, probe, alive):
    """``(d load/du, d eps/du, dx/du, d grad/du)`` at the unloaded state, bonds weighted ``alive``.

    ``probe`` is a vanishing displacement (~1e-10 radii) along the expected loading path: where
    the compressive and tensile stiffness of a bond differ (the literal law), it puts each bond
    on the branch that loading takes it to; elsewhere it changes nothing.
    """
    x = scene.x0 + probe
    v, _ = newton.linear_response(x, free, alive, scene, scene.drive)
    path = scene.drive + v
    grad = jax.grad(scene_lib.energy)
    dg = jax.jvp(lambda y: grad(y, alive, scene), (x,), (path,))[1]
    deps = jax.jvp(lambda y: scene_lib.strains(y, scene), (x,), (path,))[1]
    return jnp.vdot(dg, scene.drive), deps, path, dg


def initial_tangent(scene, free, held, alive=None):
    """The exact tangent of the equilibrium path at zero load, with two active sets resolved:
    supports that the response would pull on let go, and (literal law) each bond takes the
    stiffness of the side, tension or compression, that loading moves it to. ``alive``: bond
    weights (default all real bonds intact)."""
    free = free.copy()
    alive = scene.bond_mask if alive is None else jnp.asarray(alive)
    probe = np.zeros(scene.x0.shape)
    if scene.structure.compression == "literal":
        # Start from the path of a bond law equally stiff both ways.
        smooth = dataclasses.replace(scene, structure=dataclasses.replace(scene.structure, compression="bridge"))
        _, deps, path, _ = (np.asarray(a) for a in _initial_tangent(jnp.asarray(free), smooth, jnp.asarray(probe), alive))
        probe = 1e-10 * float(scene.r_mean) * path / np.abs(path).max()
        signs = np.sign(deps)
    else:
        signs = None
    previous = np.inf
    for _ in range(50):
        tangent, deps, path, dg = (np.asarray(a) for a in _initial_tangent(jnp.asarray(free), scene, jnp.asarray(probe), alive))
        release = held & (dg[:, 1] > 1e-9 * max(abs(float(tangent)), 1e-300))
        held = held & ~release
        free[release, 1] = 1.0
        new_signs = np.sign(deps) if scene.structure.compression == "literal" else None
        # Settled when no bond changes side, or when only bonds at zero strain rate flip (then
        # the tangent no longer moves).
        settled = new_signs is None or np.array_equal(new_signs, signs) or abs(tangent - previous) <= 1e-12 * abs(tangent)
        previous = tangent
        if not release.any() and (new_signs is None or settled):
            break
        signs = new_signs
        if new_signs is not None:
            probe = 1e-10 * float(scene.r_mean) * path / np.abs(path).max()
    return float(tangent), deps, path, held


def load_axis(scene) -> int:
    return int(np.argmax(np.abs(np.asarray(scene.drive)).sum(axis=0)))


class Constraints:
    """A loading run's constraints: prescribed displacements and the supports' active set.

    ``equilibrate`` brings the free particles to equilibrium for the given bonds at load ``u``
    and resolves which supported particles stay held; ``counters`` collects solver statistics.
    """

    def __init__(self, scene, options: QuasiStatic, counters: dict):
        self.x0 = np.asarray(scene.x0)
        self.prescribed = np.asarray(scene.prescribed)
        self.drive = np.asarray(scene.drive)
        self.support = np.asarray(scene.support)
        self.held = self.support.copy()
        self.axis = load_axis(scene)
        self.options, self.counters = options, counters
        # Forces cannot be resolved below the round-off of positions times the stiffest pair.
        resolution = (16 * np.finfo(self.x0.dtype).eps * float(scene_lib.bond_stiffness_bound(scene))
                      * float(np.abs(self.x0).max()))
        self.force_tol = max(options.force_tol * float(scene.A * scene.area), resolution)

    def free_mask(self):
        free = (~self.prescribed).astype(float)
        free[self.held, 1] = 0.0
        return free

    def place(self, x, u):
        x = np.where(self.prescribed, self.x0 + u * self.drive, x)
        x[self.held, 1] = self.x0[self.held, 1]
        return x

    def equilibrate(self, scene, x, alive, u):
        """``(x, eps, load, counter, grad)`` at equilibrium, supports' active set resolved."""
        counters, x0, support = self.counters, self.x0, self.support
        for _ in range(50):
            x, g, eps, min_gap, info = _equilibrium(jnp.asarray(x), jnp.asarray(self.free_mask()), jnp.asarray(alive),
                                                    scene, self.force_tol, self.options.cg_rtol)
            x, g, eps = np.array(x), np.asarray(g), np.asarray(eps)
            if float(min_gap) < 0 and counters.get("first_overlap_u") is None:
                counters["first_overlap_u"] = u
            counters["minimisations"] += 1
            counters["newton_steps"] += int(info.newton_steps)
            counters["cg_steps"] += int(info.cg_steps)
            counters["unconverged"] += int(not bool(info.converged))
            counters["max_residual"] = max(counters["max_residual"], float(info.residual))
            if not support.any():
                break
            release = self.held & (g[:, 1] > self.force_tol)
            rehold = support & ~self.held & (x[:, 1] > x0[:, 1] + 1e-12)
            if not (release.any() or rehold.any()):
                break
            self.held = (self.held & ~release) | rehold
            x = self.place(x, u)
        axis, drive = self.axis, self.drive
        constrained = self.prescribed[:, axis] | (self.held if axis == 1 else np.zeros_like(self.held))
        load = float(np.sum(g * drive))
        counter = float(np.sum(np.where(constrained & (drive[:, axis] == 0), g[:, axis], 0.0)))
        return x, eps, load, counter, g


def run(scene, options: QuasiStatic = QuasiStatic(), *, u_max=None, failure_drop=0.5, progress=False,
        label="") -> LoadPath:
    """Load ``scene`` quasi-statically until it fails (or ``u_max`` / ``max_steps``).

    The sample has failed once the load after a breakage cascade is at most ``failure_drop``
    times the peak; loading goes on to ``tail`` times that displacement (to show the curve past
    failure), or until the load falls below ``stop_fraction`` of the peak.
    """
    t_start = time.perf_counter()
    x0 = np.asarray(scene.x0)
    stf = float(scene.stf)
    counters = dict(first_overlap_u=None, minimisations=0, newton_steps=0, cg_steps=0, unconverged=0, max_residual=0.0, refinements=0)
    constraints = Constraints(scene, options, counters)
    free_mask, place = constraints.free_mask, constraints.place
    equilibrate = lambda x, alive, u: constraints.equilibrate(scene, x, alive, u)[:4]

    t0 = time.perf_counter()
    tangent, deps_du, path, constraints.held = initial_tangent(scene, free_mask(), constraints.held)
    t_tangent = time.perf_counter() - t0
    rate = float(np.max(np.abs(deps_du))) if deps_du.size else 0.0
    if rate <= 0:
        raise ValueError("the load reaches no bond: no bonded path joins the loaded particles (check rn and grip)")
    u_first_break = stf / rate
    # The first step: within both limits, on the initial tangent (d force/d eps = B at eps = 0).
    du = options.step * u_first_break * min(1.0, 1.0 / (float(scene.B) * stf))
    limit_chosen = u_max is not None
    u_max = 100.0 * u_first_break if u_max is None else u_max

    # Padded slots start (and stay) broken, and count neither as bonds nor as broken ones.
    alive = np.array(scene.bond_mask, dtype=float)
    n_bonds = float(alive.sum())
    x, eps_prev = x0.copy(), np.zeros_like(alive)
    u_current, peak, ended, u_failed, x_failed = 0.0, 0.0, False, None, None
    rec = dict(u=[0.0], load=[0.0], counter=[0.0], broken=[0])
    velocity, steps = path, 0

    def record(u, load, counter):
        rec["u"].append(u), rec["load"].append(load), rec["counter"].append(counter)
        rec["broken"].append(int(n_bonds - alive.sum()))

    bar = _progress(progress, label)
    while steps < options.max_steps and u_current < u_max:
        du = min(du, u_max - u_current)
        refinements = 0
        while True:
            u_try = u_current + du
            x_new, eps, load, counter = equilibrate(place(x + du * velocity, u_try), alive, u_try)
            over = (alive > 0) & (eps > stf * (1 + options.break_tol))
            if over.any() and refinements < 12:
                # Secant on each overshooting bond's strain: where would it have crossed stf?
                target = stf * (1 + 0.5 * options.break_tol)
                rise = np.maximum(eps - eps_prev, 1e-300)
                t = np.min(np.where(over, (target - eps_prev) / rise, 1.0))
                du *= float(np.clip(t, 0.02, 0.9))
                refinements += 1
                counters["refinements"] += 1
                continue
            break
        steps += 1
        u_current = u_try
        record(u_try, load, counter)
        peak = max(peak, load)
        deps = np.max(np.where(alive > 0, eps - eps_prev, 0.0))
        # Eq. (1) saturates within a strain of a few 1/B: where B*stf is large the force, not the
        # strain, is what a step must resolve.
        saturation = lambda e: -np.expm1(-float(scene.B) * np.maximum(e, 0.0))
        dforce = np.max(np.where(alive > 0, saturation(eps) - saturation(eps_prev), 0.0))
        failing = _most_strained(eps, alive, stf, options.break_tol)
        if failing.any():
            while failing.any():  # the cascade, at fixed u
                alive[failing] = 0.0
                x_new, eps, load, counter = equilibrate(x_new, alive, u_try)
                failing = _most_strained(eps, alive, stf, options.break_tol)
            record(u_try, load, counter)
            velocity = path
            if u_failed is None and load <= failure_drop * peak:
                u_failed, x_failed = u_try, x_new.copy()
            if load < options.stop_fraction * peak:
                ended = True
        else:
            velocity = (x_new - x) / du
        if u_failed is not None and u_try >= options.tail * u_failed:
            ended = True
        growth = min(options.step * stf / max(deps, 1e-300), options.step / max(dforce, 1e-300))
        du_next = du * float(np.clip(growth, 0.5, 2.0))
        x, eps_prev, du = x_new, eps, du_next
        bar.update(1)
        bar.set_postfix(u=f"{u_try:.3g}", load=f"{load:.3g}", broken=rec["broken"][-1])
        if ended:
            break
    bar.close()
    if not ended and not (limit_chosen and u_current >= u_max * (1 - 1e-12)):
        warnings.warn(f"{label or 'the run'} stopped at u={u_current:.4g} after {steps} steps before the sample "
                      "failed; raise max_steps or max_strain", RuntimeWarning, stacklevel=3)
    if counters["unconverged"]:
        warnings.warn(f"{counters['unconverged']} of {counters['minimisations']} minimisations stopped above the force "
                      "tolerance", RuntimeWarning, stacklevel=3)
    stats = dict(counters, steps=steps, failed=ended, tangent_seconds=t_tangent,
                 seconds=time.perf_counter() - t_start, force_tol=constraints.force_tol)
    return LoadPath(u=np.array(rec["u"]), load=np.array(rec["load"]), counter=np.array(rec["counter"]),
                    broken=np.array(rec["broken"]), tangent=tangent, x=x, alive=alive, stats=stats,
                    x_failure=x_failed)


def _most_strained(eps, alive, stf, tolerance):
    """Bonds to break next: those past ``stf`` within ``tolerance`` (in units of stf) of the most
    strained. Breaking them in order of strain, not all at once, keeps the crack path from
    depending on the load step; bonds strained alike (a lattice) still break together."""
    ratio = np.where(alive > 0, eps / stf, -np.inf)
    top = ratio.max(initial=-np.inf)
    return (ratio > 1.0) & (ratio >= top - tolerance)


def _progress(enabled, label):
    from tqdm.auto import tqdm

    return tqdm(desc=label or "loading", unit="step", disable=not enabled, leave=False)
