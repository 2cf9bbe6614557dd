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

import contextlib
import dataclasses
import time
import warnings
from functools import partial
from typing import NamedTuple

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
        maximum force ``A pi Rb^2`` (never below what round-off of the displacements allows,
        see ``dtype``); the smooth model's runs default to ``SMOOTH.force_tol`` = 1e-6, since
        their derivatives are those of an exact equilibrium.
      max_steps: load steps at most (a warning says if the sample had not failed by then).
      stop_fraction: the run ends once the load after a break falls below this fraction of peak.
      cg_rtol: relative residual at which each Newton step's conjugate-gradient solve stops.
      tail: after failure, loading goes on to ``tail`` times the failure displacement.
      linear_solver: how each Newton step solves ``H p = -g``: ``"direct"`` (CG preconditioned by
        a reused direct factor on the host, ``solvers.direct.HostSolver``; the loading
        loop then runs in Python around compiled steps), ``"amg"`` (the same host loop with CG
        preconditioned by an algebraic multigrid V-cycle, ``direct.AlgebraicMultigrid``: cost
        and memory in proportion to the sample, for samples whose factor's band would be too
        wide), ``"iterative"`` (CG with the two-level preconditioner; the whole loop is one XLA
        program, so it vmaps and runs on an accelerator) or ``"auto"`` (the default): a host
        solver for a single run of at least ``DIRECT_FROM`` position components on the CPU
        (``DIRECT_FROM_SMOOTH`` for the smooth model), multigrid where the band would be wider
        than ``AMG_FROM_WIDTH`` components, iterative otherwise (``resolved``).
      dtype: ``"float64"`` (default) or ``"float32"``: the precision the scene is solved in
        (the hard model only; results come back as float64). Float32 works because the state is
        displacements (``scene``); each equilibrium's force tolerance is raised to
        ``eps k_max max|x|`` (``k_max`` the stiffest pair, ``eps`` = 1.2e-7, ``x`` the
        displacements) where that is higher: round-off of the displacements stops Newton's
        method near a fifth of it.

    ``force_tol`` 1e-3 is 1.6 times faster than 1e-6 in the 3D scenes of ``coatjax.bench``, for
    errors within 4.3e-5 of its. Equilibria that are not recorded (a trial step that is cut
    back, a round of a cascade that breaks more bonds) are solved to ``10 * force_tol`` (at most
    ``LOOSE_TOL`` of a bridge's strength); one that is recorded is polished to ``force_tol``
    before anything is decided on it. On 3D 100 x 10 x 10 tension (Zhu 77 %) that takes 8 %
    fewer Newton steps (1 246 against 1 356) and 7 % fewer CG iterations, and moves the peak and
    failure strain by 1e-8 and 3e-6. ``break_tol`` 5e-4: on that scene, against a reference at
    ``force_tol=1e-6, break_tol=2e-4``, it is off by 2.8e-5 (peak) and 1.1e-4 (failure strain),
    against 8.8e-5 and 3.2e-4 at 0.001, in the same time (7.6 s against 7.5 s, alternated); on
    2D 300 x 30 bending by 3.1e-5 and 3.9e-5 against 7.9e-5 and 1.1e-4.
    """

    step: float = 0.1
    break_tol: float = 5e-4
    force_tol: float = 1e-3
    max_steps: int = 4000
    stop_fraction: float = 0.02
    cg_rtol: float = 1e-2
    tail: float = 1.2
    linear_solver: str = "auto"
    dtype: str = "float64"

    def __post_init__(self):
        _validate.choice("linear_solver", self.linear_solver, ("auto", "direct", "amg", "iterative"))
        _validate.choice("dtype", self.dtype, ("float64", "float32"))
        _validate.positive("step", self.step, upper=1.0)
        _validate.positive("break_tol", self.break_tol, upper=1.0)
        _validate.positive("force_tol", self.force_tol, upper=1e-2)
        _validate.positive("max_steps", self.max_steps, upper=1e7)
        if not isinstance(self.max_steps, (int, np.integer)) or isinstance(self.max_steps, bool):
            raise ValueError(f"max_steps must be a whole number of load steps, got {self.max_steps!r}")
        _validate.in_range("stop_fraction", self.stop_fraction, 0.0, 0.5)
        _validate.in_range("tail", self.tail, 1.0, 100.0)
        _validate.positive("cg_rtol", self.cg_rtol, upper=0.5)


# The smooth model's default options (``coatjax.smooth``): implicit derivatives of a loose
# equilibrium are off by about its residual over the forces (3.7e-4 at force_tol 1e-3, 3D bending).
SMOOTH = QuasiStatic(force_tol=1e-6)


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

    The smooth model's runs (``sensitivity.Softening``) also record, with ``P`` parameters
    (``sensitivity.PARAMS``): du, dload: (K, P) the derivatives of ``u`` and ``load``; event:
    (K,) whether a point is a located failure onset; dtangent: (P,) the gradient of
    ``tangent``; kappa: (M,) the bonds' history-maximum strains; weights: (M,) the smooth bond
    criterion. Their ``alive`` is ``weights`` times the bonds' survival, and ``broken`` counts
    the bonds whose survival has reached 0.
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
    du: np.ndarray | None = None
    dload: np.ndarray | None = None
    event: np.ndarray | None = None
    dtangent: np.ndarray | None = None
    kappa: np.ndarray | None = None
    weights: np.ndarray | None = None
    frames: "Frames | None" = None


class Frames:
    """The sample at each recorded equilibrium of a run (the curve's points), kept on the host as
    the run records them: positions (length) and bond states, for ``TestResult.frames``. A run
    that keeps them hands ``keep`` its loop state after every equilibrium (``_Loop.x_rec``,
    ``alive_rec``), or ``add`` each recorded state (the smooth model's driver)."""

    def __init__(self, scene, alive=None):
        self.x0 = np.asarray(scene.x0, np.float64)
        self.positions = [self.x0.copy()]  # the curve's first point: the packing as loaded
        self.alive = [np.asarray(scene.bond_mask if alive is None else alive, np.float64)]

    def add(self, displacement, alive):
        # Copies: the loop's state is donated to its next step, so no view of it may be kept.
        self.positions.append(self.x0 + np.array(displacement, np.float64))
        self.alive.append(np.array(alive, np.float64))

    def keep(self, state):
        """Add the loop's last record if it is new: one equilibrium records once at most."""
        n = int(state.n_records)
        if n > len(self.positions) + 1:
            raise RuntimeError(f"frames: {n - len(self.positions)} records since the last call; keep needs every one")
        if n > len(self.positions):
            self.add(state.x_rec, state.alive_rec)


# Where the direct solver starts to win (after compilation, Zhu 77 % tension to failure at rn = 1,
# seed 0, medians of 5, alternated twice in one process): 2D 60 x 12 (398
# components) 0.099-0.108 s direct against 0.079-0.082 s iterative; 2D 80 x 12 (532) 0.18-0.20
# against 0.21-0.23 s; 2D 100 x 12 (664) 0.52-0.56 against 1.03-1.09 s; 3D 30 x 8 x 8 (879) 1.17
# against 1.71-1.76 s; 2D 150 x 20 (1 662) 0.64-0.78 against 1.89-1.95 s.
DIRECT_FROM = 500
# The smooth model solves every equilibrium to force_tol 1e-6 and each tangent to 1e-10, where CG
# needs several times the iterations and one factor of the equilibrium's own Hessian serves all of
# a load step's tangents, so the direct solver wins from smaller samples. Its forward derivatives
# (``jax.jacfwd`` of tension's three figures to A, B, rn; Zhu 58 %, rn 1.1, w 0.1, seed 0; after
# compilation, alternated in one process, seconds direct against iterative): 2D 40 x 10 (222
# components) 2.70-2.74 against 2.63-2.75; 3D 20 x 5 x 5 (228) 28.2-28.8 against 33.6-34.5; 2D
# 60 x 12 (398) 2.78-2.96 against 3.99-4.28; 3D 30 x 6 x 6 (495) 22.4 against 92.2.
DIRECT_FROM_SMOOTH = 225

# Where ``auto`` takes algebraic multigrid rather than a direct factor: a band wider than this many
# components (``band_width``). The width, not the band's size, decides: a factor's work per
# particle grows with the width, and a long sample's width stays the same at any length. One
# Newton direction of a 3D jittered lattice (``benchmarks/solver_scaling.py``, set-up then solve):
# 22^3 particles (width 1 520) factor 2.8 s and 52 ms, multigrid 0.51 s and 76 ms; 30^3 (2 792,
# past ``direct.BAND_LIMIT``, so SuperLU) factor 228 s and 0.64 s at 4.8 GB peak, multigrid 1.4 s
# and 0.20 s at 1.3 GB; L x 10 x 10 (332) the factor 5 times faster at every length to 10^5
# particles (1.9 against 10.0 us per particle per solve).
AMG_FROM_WIDTH = 2000

# Smallest step a cut-back may make, as a fraction of the first step (``_decide``).
MIN_STEP = 1e-3

# Largest force tolerance of an equilibrium that is not recorded, relative to a bridge's strength
# (``_loose_tol``): the loosest ``force_tol`` accepts. With every equilibrium this loose,
# ``coatjax.bench`` found errors of 4.6e-4 to 1.3e-3; used for unrecorded ones only
# (the default), they are 6.3e-5 to 2.9e-4.
LOOSE_TOL = 1e-2


def resolved(options: QuasiStatic, scene, batched=False) -> QuasiStatic:
    """``options`` with ``linear_solver="auto"`` replaced by the choice it makes for ``scene``:
    a host loop (``direct.HostSolver``) for one run of at least ``DIRECT_FROM`` position
    components on the CPU (``DIRECT_FROM_SMOOTH`` for a scene of the smooth model), with a direct
    factor (``"direct"``) unless its band would be wider than ``AMG_FROM_WIDTH`` components, where
    it is algebraic multigrid (``"amg"``: a sample thick and wide as well as long); the iterative
    solver (all XLA) otherwise: for smaller runs, for vmapped batches (a host loop runs one run at
    a time) and on an accelerator (where the host solves would copy every Newton step off the
    device and back).
    """
    if batched and on_host(options):
        raise ValueError(f"linear_solver={options.linear_solver!r} solves on the host, one run at a time; a vmapped "
                         "batch needs linear_solver='iterative' or 'auto' (or run the rows one after another)")
    if options.linear_solver != "auto":
        return options
    smallest = DIRECT_FROM_SMOOTH if scene.structure.smooth else DIRECT_FROM
    large = scene.x0.shape[-2] * scene.x0.shape[-1] >= smallest
    if not (large and not batched and jax.default_backend() == "cpu"):
        return dataclasses.replace(options, linear_solver="iterative")
    return dataclasses.replace(options, linear_solver="amg" if band_width(scene) > AMG_FROM_WIDTH else "direct")


def band_width(scene) -> int:
    """The width in components of a band factor of ``scene``'s Hessian in the packing's own
    order (the particles numbered along the sample), ``dim (max |i - j| + 1)`` over its pairs: an
    upper bound of ``direct.HostSolver``'s band (which takes reverse Cuthill-McKee's order where
    that is narrower)."""
    i, j = (np.asarray(a) for a in scene_lib.pairs(scene))
    return scene.x0.shape[-1] * (int(np.abs(i.astype(np.int64) - j).max(initial=0)) + 1)


def _measured(x, alive, scene, info):
    """``(x, gradient, bond strains, smallest bond gap, info)`` of an equilibrium."""
    # (XLA merges the stretches computed here and in ``strains``.)
    gap = scene_lib.bond_gap(scene_lib.bond_stretch(x, scene)[2], scene)
    gap = jnp.where(scene.bond_mask > 0, gap, jnp.inf)  # padded slots: no overlap
    return x, info.gradient, scene_lib.strains(x, scene), jnp.min(gap, initial=jnp.inf), info


@partial(jax.jit, static_argnames=("max_newton", "max_cg"))
def _equilibrium(x, free, alive, scene, force_tol, cg_rtol, max_newton=60, max_cg=4000):
    x, info = newton.minimise(x, free, alive, scene, force_tol=force_tol, cg_rtol=cg_rtol, max_newton=max_newton,
                              max_cg=max_cg)
    return _measured(x, alive, scene, info)


@jax.jit
def _tangent_of(v, free, scene, probe, alive):
    """``(d load/du, d eps/du, dx/du, d grad/du)`` at ``probe`` from the free response ``v`` to
    the drive (``newton.linear_response``)."""
    path = scene.drive + v
    grad = jax.grad(scene_lib.energy)
    dg = jax.jvp(lambda y: grad(y, alive, scene), (probe,), (path,))[1]
    deps = jax.jvp(lambda y: scene_lib.strains(y, scene), (probe,), (path,))[1]
    return jnp.vdot(dg, scene.drive), deps, path, dg


@jax.jit
def _iterative_tangent(free, scene, probe, alive):
    v, _ = newton.linear_response(probe, free, alive, scene, scene.drive)
    return _tangent_of(v, free, scene, probe, alive)


def _initial_tangent(free, scene, probe, alive, solver=None):
    """``(d load/du, d eps/du, dx/du, d grad/du)`` at the unloaded state, bonds weighted ``alive``.

    ``probe`` is a vanishing displacement (~1e-10 radii) along the expected loading path: where
    the compressive and tensile stiffness of a bond differ (the literal law), it puts each bond
    on the branch that loading takes it to; elsewhere it changes nothing. ``solver``: a
    ``direct.HostSolver`` to solve the response on the host (with a factor of its own, since
    ``free`` changes between calls), else the iterative solver.
    """
    if solver is None:
        return _iterative_tangent(free, scene, probe, alive)
    solver.renew()
    v, _ = newton.linear_response(probe, free, alive, scene, scene.drive, solver=solver)
    return _tangent_of(v, free, scene, probe, alive)


def initial_tangent(scene, free, held, alive=None, options: QuasiStatic = QuasiStatic(), solver=None):
    """The exact tangent of the equilibrium path at zero load, with two active sets resolved:
    supports that the response would pull on let go, and (literal law) each bond takes the
    stiffness of the side, tension or compression, that loading moves it to. ``alive``: bond
    weights (default all real bonds intact). ``options.linear_solver`` picks the linear solver;
    ``solver``: the run's ``direct.HostSolver`` where it is the direct one (else one is made
    here), so that its pattern of the pairs is made once for every solve of the run."""
    free = free.copy()
    options = resolved(options, scene)
    solver = (solver or _host_solver(options, scene.x0)) if on_host(options) else None
    f = lambda a: jnp.asarray(a, scene.x0.dtype)  # the scene's precision (float32 scenes stay so)
    alive = scene.bond_mask if alive is None else f(alive)
    probe = np.zeros(scene.x0.shape)
    if scene.structure.compression == "literal":
        # Start from the path of a bond law equally stiff both ways.
        smooth = dataclasses.replace(scene, structure=dataclasses.replace(scene.structure, compression="bridge"))
        _, deps, path, _ = (np.asarray(a) for a in _initial_tangent(f(free), smooth, f(probe), alive, solver))
        probe = 1e-10 * float(scene.r_mean) * path / np.abs(path).max()
        signs = np.sign(deps)
    else:
        signs = None
    previous = np.inf
    for _ in range(50):
        tangent, deps, path, dg = (np.asarray(a) for a in _initial_tangent(f(free), scene, f(probe), alive, solver))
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


def load_rate(deps_du) -> float:
    """The largest bond strain rate ``max |d eps/du|`` of the initial tangent (1/length), which
    sets the first load step; a ``ValueError`` if the load reaches no bond."""
    rate = float(np.max(np.abs(deps_du))) if np.size(deps_du) else 0.0
    if not rate > 0:
        raise ValueError("the load reaches no bond: no bonded path joins the loaded particles (check rn and grip)")
    return rate


def load_axis(scene) -> int:
    return int(np.argmax(np.abs(np.asarray(scene.drive)).sum(axis=0)))


class Constraints:
    """A loading run's constraints: prescribed displacements and the supports' active set.

    ``equilibrate`` brings the free particles to equilibrium for the given bonds at load ``u``
    and resolves which supported particles stay held; ``counters`` collects solver statistics.
    With the direct linear solver the run's ``direct.HostSolver`` lives here, and goes with it.
    """

    def __init__(self, scene, options: QuasiStatic, counters: dict):
        options = resolved(options, scene)
        self.prescribed = np.asarray(scene.prescribed)
        self.drive = np.asarray(scene.drive)
        self.support = np.asarray(scene.support)
        self.held = self.support.copy()
        self.axis = load_axis(scene)
        self.options, self.counters = options, counters
        self.force_tol = options.force_tol * float(scene.A * scene.area)
        self.positions = np.asarray(scene.x0)
        self.host = _host_solver(options, self.positions)

    def free_mask(self):
        free = (~self.prescribed).astype(float)
        free[self.held, 1] = 0.0
        return free

    def place(self, x, u):
        """Displacements ``x`` with the prescribed components set for load ``u``."""
        x = np.where(self.prescribed, u * self.drive, x)
        x[self.held, 1] = 0.0
        return x

    def equilibrate(self, scene, x, alive, u):
        """``(x, eps, load, counter)`` at equilibrium, supports' active set resolved (the loading
        loop's own ``_equilibrate``), with the solver counters updated."""
        # Fixed argument types (a Python int or float is weakly typed, an array is not): each
        # change of type would compile the whole equilibrium again.
        args = (jnp.asarray(x), jnp.asarray(alive), np.asarray(u, scene.x0.dtype), jnp.asarray(self.held), scene,
                np.asarray(self.force_tol, scene.x0.dtype), self.options, self.axis)
        if self.host is None:
            x, eps, load, counter, held, counts, residual, overlap = _equilibrate_jit(*args)
        else:
            x, eps, load, counter, held, counts, residual, overlap = _equilibrate_on_host(*args, self.host)
        self.held = np.array(held)
        c = self.counters
        if bool(overlap) and c.get("first_overlap_u") is None:
            c["first_overlap_u"] = u
        for key, value in zip(("minimisations", "newton_steps", "cg_steps", "unconverged"), np.asarray(counts)[:4]):
            c[key] += int(value)
        c["max_residual"] = max(c["max_residual"], float(residual))
        return np.array(x), np.asarray(eps), float(load), float(counter)

    def close(self):
        """Drop the direct solver's factor (if any)."""
        self.host = _host_solver(self.options, self.positions)


def on_host(options: QuasiStatic) -> bool:
    """Whether a run with these (``resolved``) options solves its Newton directions on the host,
    in a Python loop around compiled steps (``linear_solver`` "direct" or "amg")."""
    return options.linear_solver in ("direct", "amg")


def _host_solver(options, positions):
    """A fresh ``direct.HostSolver`` for a run of particles at ``positions`` (N, dim) on a host
    linear solver, else None."""
    if not on_host(options):
        return None
    from coatjax.solvers import direct

    preconditioner = "amg" if options.linear_solver == "amg" else "factor"
    return direct.HostSolver(preconditioner, positions=np.asarray(positions))


class Lane(NamedTuple):
    """What one loading run needs besides its scene and the static options (a PyTree: a batch of
    runs stacks these along a leading axis).

    Attributes:
      scene: the ``Scene``. path: (N, dim) equilibrium path ``dx/du`` at zero load (the first
        step's predictor). held: (N,) supports holding after the initial tangent's active set.
      du: first load step. u_max: largest load displacement. force_tol: equilibrium tolerance
        (MPa * length^2).
    """

    scene: scene_lib.Scene
    path: jax.Array
    held: jax.Array
    du: jax.Array
    u_max: jax.Array
    force_tol: jax.Array


class _Loop(NamedTuple):
    """The loading loop's state: one iteration is one equilibrium (a trial step, a cut-back
    retrial or one round of a breakage cascade)."""

    x: jax.Array          # last completed step's equilibrium (displacements, as every x here)
    eps_prev: jax.Array   # and its bond strains
    alive: jax.Array
    held: jax.Array
    velocity: jax.Array   # predictor dx/du for the next trial
    x_new: jax.Array      # the equilibrium the cascade goes on from
    x_failed: jax.Array
    u: jax.Array
    du: jax.Array
    u_try: jax.Array
    peak: jax.Array
    u_failed: jax.Array   # inf until the sample has failed
    deps: jax.Array       # the step's largest strain and force increments (for the next du)
    dforce: jax.Array
    first_overlap: jax.Array
    steps: jax.Array
    refinements: jax.Array
    cascade: jax.Array    # bool: breaking bonds at fixed u
    polish: jax.Array     # bool: this equilibrium redoes the last one (in x_new) at force_tol
    ended: jax.Array
    iterations: jax.Array
    n_records: jax.Array
    records: jax.Array    # (R, 4): u, load, counter, broken
    x_rec: jax.Array      # the last recorded equilibrium and the bond states it was solved with
    alive_rec: jax.Array  # (what ``Frames`` keeps of each record)
    counts: jax.Array     # (6,) minimisations, Newton steps, CG steps, unconverged, refinements,
    #                       unconverged before failure
    max_residual: jax.Array


def _place(x, u, held, scene):
    x = jnp.where(scene.prescribed, u * scene.drive, x)
    return x.at[:, 1].set(jnp.where(held, 0.0, x[:, 1]))


def _free(held, scene):
    free = (~scene.prescribed).astype(scene.x0.dtype)
    return free.at[:, 1].set(jnp.where(held, 0.0, free[:, 1]))


def _force_floor(force_tol, x, scene):
    """Forces cannot be resolved below the round-off of the displacements times the stiffest
    pair: in float32 Newton's method stalls near 0.2 eps k_max max|x| (2D 60 x 12 tension), so
    the tolerance rises to eps k_max max|x| where that is above it (never, in float64, at 1e-9)."""
    return jnp.maximum(force_tol, jnp.finfo(scene.x0.dtype).eps * scene_lib.bond_stiffness_bound(scene)
                       * jnp.max(jnp.abs(x)))


def _settle_start(x, alive, held):
    zero = jnp.zeros((), x.dtype)
    return (0, x, jnp.zeros_like(x), jnp.zeros_like(alive), held, False, jnp.zeros(5, int), zero, False)


def _settling(c):
    return (c[0] < 50) & ~c[5]


def _settle(c, equilibrium, u, scene, force_tol):
    """The supports' active set after one equilibrium (``equilibrium`` from ``_measured``): a
    support lets go where it would have to pull, and holds again a particle that rose above its
    start; where it changed, the next equilibrium starts from the new set."""
    k, _, _, _, held, _, counts, residual, overlap = c
    x, g, eps, min_gap, info = equilibrium
    counts = counts + jnp.stack([1, info.newton_steps, info.cg_steps, 1 - info.converged.astype(int), 0])
    release = held & (g[:, 1] > force_tol)
    rehold = scene.support & ~held & (x[:, 1] > 1e-12)
    change = jnp.any(release | rehold)
    new_held = (held & ~release) | rehold
    x = jnp.where(change, _place(x, u, new_held, scene), x)
    return (k + 1, x, g, eps, jnp.where(change, new_held, held), ~change, counts,
            jnp.maximum(residual, info.residual), overlap | (min_gap < 0))


def _settled(c, scene, axis):
    """``(x, eps, load, counter, held, counts, max_residual, overlapped)`` of a settled active set."""
    _, x, g, eps, held, _, counts, residual, overlap = c
    load = jnp.sum(g * scene.drive)
    constrained = scene.prescribed[:, axis] | (held if axis == 1 else jnp.zeros_like(held))
    counter = jnp.sum(jnp.where(constrained & (scene.drive[:, axis] == 0), g[:, axis], 0.0))
    return x, eps, load, counter, held, counts, residual, overlap


def _equilibrate(x, alive, u, held, scene, force_tol, options, axis):
    """Equilibrium of the free particles at load ``u``, the supports' active set resolved
    (``_settle``), by the iterative solver (traced). Returns ``(x, eps, load, counter, held,
    counts, max_residual, overlapped)``."""
    force_tol = _force_floor(force_tol, x, scene)

    def body(c):
        # Vmapped, the body runs for lanes that have settled too (their result is discarded): an
        # infinite tolerance keeps them from taking Newton steps.
        tol = jnp.where(_settling(c), force_tol, jnp.inf)
        result = _equilibrium(c[1], _free(c[4], scene), alive, scene, tol, options.cg_rtol)
        return _settle(c, result, u, scene, force_tol)

    return _settled(jax.lax.while_loop(_settling, body, _settle_start(x, alive, held)), scene, axis)


def _host_start_body(x, alive, held, scene, force_tol):
    """The host loop's start of an equilibrium: its tolerance, the active set's loop state, and
    the first minimisation's Newton state (``newton._start``) with whether it is unconverged."""
    force_tol = _force_floor(force_tol, x, scene)
    c = _settle_start(x, alive, held)
    free = _free(held, scene)
    s = newton._start(x, alive, scene)
    return force_tol, c, free, s, newton._unconverged(s, free, force_tol, 60), newton.host_terms(s, free)


def _host_settle_body(c, s, free, alive, u, scene, force_tol, axis):
    """After a minimisation on the host: ``_settle``; whether the active set still changes; the
    next minimisation's free mask, Newton state and whether it is unconverged (made only if the
    set changed); and ``_settled``'s figures."""
    x, info = newton._info(s, free, force_tol)
    c = _settle(c, _measured(x, alive, scene, info), u, scene, force_tol)
    settling = _settling(c)
    free = _free(c[4], scene)
    s = jax.lax.cond(settling, lambda: newton._start(c[1], alive, scene), lambda: s)
    going = settling & newton._unconverged(s, free, force_tol, 60)
    return c, settling, free, s, going, newton.host_terms(s, free), _settled(c, scene, axis)


_host_settle = jax.jit(_host_settle_body, static_argnames="axis")
_host_start = jax.jit(_host_start_body)


def _equilibrate_on_host(x, alive, u, held, scene, force_tol, options, axis, solver):
    """``_equilibrate`` with the Newton directions from ``solver`` (a ``direct.HostSolver``): the
    loops run here, their steps are compiled kernels."""
    force_tol, c, free, s, going, terms = _host_start(x, alive, held, scene, force_tol)
    settling = True
    while settling:
        s = newton.iterate_on_host(s, going, terms, free, alive, scene, force_tol=force_tol, cg_rtol=options.cg_rtol,
                                   solver=solver)
        c, settling, free, s, going, terms, result = _host_settle(c, s, free, alive, u, scene, force_tol, axis)
        settling = bool(settling)
    return result


_equilibrate_jit = jax.jit(_equilibrate, static_argnames=("options", "axis"))


def _most_strained(eps, alive, stf, tolerance):
    """Bonds to break next: those past ``stf`` within ``tolerance`` (in units of stf) of the most
    strained. Breaking them in order of strain, not all at once, keeps the crack path from
    depending on the load step; bonds strained alike (a lattice) still break together."""
    ratio = jnp.where(alive > 0, eps / stf, -jnp.inf)
    top = jnp.max(ratio, initial=-jnp.inf)
    return (ratio > 1.0) & (ratio >= top - tolerance)


def _running(c: _Loop, lane, options):
    # Between steps the run goes on while under max_steps and u_max; a step once begun (cut back
    # or cascading) is always finished.
    within = (c.steps < options.max_steps) & (c.u < lane.u_max)
    return ~c.ended & (c.cascade | c.polish | (c.refinements > 0) | within)


def _trial(c: _Loop, lane: Lane, running=True):
    """Where the loading loop's next equilibrium is sought: ``(du, u_try, x_start, force_tol)``.
    ``running`` False (a lane of a vmapped batch that has stopped; its result is discarded): an
    infinite tolerance, so no Newton step."""
    scene = lane.scene
    trial = ~c.cascade
    du = jnp.where(trial & (c.refinements == 0), jnp.minimum(c.du, lane.u_max - c.u), c.du)
    u_try = jnp.where(trial, c.u + du, c.u_try)
    x_start = jnp.where(trial & ~c.polish, _place(c.x + du * c.velocity, u_try, c.held, scene), c.x_new)
    # Equilibria that only decide what happens next (a trial that is cut back, a round of a
    # cascade that breaks more bonds) are solved to a looser tolerance; one that is recorded is
    # redone from there to force_tol (a polish, mostly one Newton step) and decided again.
    loose = _loose_tol(lane.force_tol, scene)
    return du, u_try, x_start, jnp.where(running, jnp.where(c.polish, lane.force_tol, loose), jnp.inf)


def _iterate(c: _Loop, lane: Lane, options: QuasiStatic, failure_drop, axis, running=True) -> _Loop:
    """One equilibrium of the loading loop on the iterative solver (see ``run`` for what the
    steps do)."""
    du, u_try, x_start, force_tol = _trial(c, lane, running)
    equilibrium = _equilibrate(x_start, c.alive, u_try, c.held, lane.scene, force_tol, options, axis)
    return _decide(c, lane, options, failure_drop, du, u_try, equilibrium)


def _decide(c: _Loop, lane: Lane, options: QuasiStatic, failure_drop, du, u_try, equilibrium) -> _Loop:
    """The loading loop's state after the equilibrium ``equilibrium`` (``_equilibrate``'s) at
    ``u_try``: cut back, break, polish, record, or step on."""
    scene = lane.scene
    stf, B, tol = scene.stf, scene.B, options.break_tol
    trial = ~c.cascade
    loose = _loose_tol(lane.force_tol, scene)
    x_eq, eps, load, counter, held, counts, residual, overlap = equilibrium
    # A trial that overshoots a bond's stf is cut back: a secant on each overshooting bond's
    # strain says where it would have crossed. Where a bond's strain jumps past the band at some
    # u* (a snap of the network), every cut-back lands short of u*, is accepted, and the next
    # trial overshoots again: steps shrink geometrically toward u* and the run stalls there
    # (seen: 1 200 steps at u = 5.29 in 3D tension). So a step already below MIN_STEP of the first
    # is not cut back: its overshoot is accepted and the bond breaks.
    over = (c.alive > 0) & (eps > stf * (1 + tol))
    refine = trial & jnp.any(over) & (c.refinements < 12) & (du > MIN_STEP * lane.du)
    rise = jnp.maximum(eps - c.eps_prev, 1e-300)
    t = jnp.min(jnp.where(over, (stf * (1 + 0.5 * tol) - c.eps_prev) / rise, 1.0))
    failing = _most_strained(eps, c.alive, stf, tol)
    breaking = ~refine & jnp.any(failing)
    # Would this equilibrium be recorded (an accepted trial, the end of a cascade)? Then polish it
    # first, changing nothing else.
    defer = ~c.polish & (loose > lane.force_tol) & (trial & ~refine | c.cascade & ~breaking)
    breaking = breaking & ~defer
    accept = trial & ~refine & ~defer
    # Eq. (1) saturates within a strain of a few 1/B: where B*stf is large the force, not the
    # strain, is what a step must resolve.
    saturation = lambda e: -jnp.expm1(-B * jnp.maximum(e, 0.0))
    deps = jnp.where(accept, jnp.max(jnp.where(c.alive > 0, eps - c.eps_prev, 0.0)), c.deps)
    dforce = jnp.where(accept, jnp.max(jnp.where(c.alive > 0, saturation(eps) - saturation(c.eps_prev), 0.0)),
                       c.dforce)
    peak = jnp.where(accept, jnp.maximum(c.peak, load), c.peak)
    done = ~refine & ~breaking & ~defer  # the step is complete
    cascade_end = c.cascade & done
    # Records: the accepted trial (before its bonds break) and the end of a cascade.
    record = accept | cascade_end
    n_bonds = jnp.sum(scene.bond_mask)
    row = jnp.stack([u_try, load, counter, n_bonds - jnp.sum(c.alive)])
    slot = jnp.minimum(c.n_records, c.records.shape[0] - 1)
    records = c.records.at[slot].set(jnp.where(record, row, c.records[slot]))
    newly_failed = cascade_end & jnp.isinf(c.u_failed) & (load <= failure_drop * peak)
    u_failed = jnp.where(newly_failed, u_try, c.u_failed)
    ended = c.ended | (cascade_end & (load < options.stop_fraction * peak))
    ended = ended | (done & jnp.isfinite(u_failed) & (u_try >= options.tail * u_failed))
    growth = jnp.minimum(options.step * stf / jnp.maximum(deps, 1e-300), options.step / jnp.maximum(dforce, 1e-300))
    du_next = jnp.where(refine, du * jnp.clip(t, 0.02, 0.9), jnp.where(done, du * jnp.clip(growth, 0.5, 2.0), du))
    velocity = jnp.where(accept & done, (x_eq - c.x) / du, jnp.where(cascade_end, lane.path, c.velocity))
    return _Loop(
        x=jnp.where(done, x_eq, c.x), eps_prev=jnp.where(done, eps, c.eps_prev),
        alive=jnp.where(breaking & failing, 0.0, c.alive), held=held, velocity=velocity,
        x_new=jnp.where(breaking | defer, x_eq, c.x_new), x_failed=jnp.where(newly_failed, x_eq, c.x_failed),
        u=jnp.where(done, u_try, c.u), du=du_next, u_try=u_try, peak=peak, u_failed=u_failed, deps=deps,
        dforce=dforce, first_overlap=jnp.where(overlap & jnp.isinf(c.first_overlap), u_try, c.first_overlap),
        steps=c.steps + accept, refinements=jnp.where(refine, c.refinements + 1, jnp.where(done, 0, c.refinements)),
        cascade=jnp.where(defer, c.cascade, breaking), polish=defer, ended=ended, iterations=c.iterations + 1,
        n_records=c.n_records + record, records=records, x_rec=jnp.where(record, x_eq, c.x_rec),
        alive_rec=jnp.where(record, c.alive, c.alive_rec),
        # The sixth counter: unconverged equilibria before the sample failed, the ones that can
        # make a figure wrong (past failure, loose fragments need not settle).
        counts=jnp.concatenate([counts.at[4].add(refine), jnp.where(jnp.isinf(c.u_failed), counts[3:4], 0)])
        + c.counts,
        # (Of the equilibria solved to force_tol: a loose one that missed its own is ``unconverged``.)
        max_residual=jnp.where(c.polish | (loose <= lane.force_tol), jnp.maximum(c.max_residual, residual),
                               c.max_residual))


def _loose_tol(force_tol, scene):
    """The force tolerance of equilibria that are not recorded: ten times ``force_tol``, at most
    ``LOOSE_TOL`` of a bridge's strength (never below ``force_tol``)."""
    return jnp.maximum(force_tol, jnp.minimum(10.0 * force_tol, LOOSE_TOL * scene.A * scene.area))


def _start(lane: Lane, options: QuasiStatic) -> _Loop:
    scene = lane.scene
    rest, dtype = jnp.zeros_like(scene.x0), scene.x0.dtype  # displacements
    n_rec = 2 * int(options.max_steps) + 1  # one record per step and one per cascade at most
    inf, zero = jnp.asarray(jnp.inf, dtype), jnp.zeros((), dtype)
    return _Loop(x=rest, eps_prev=jnp.zeros_like(scene.h0), alive=scene.bond_mask.astype(dtype), held=lane.held,
                 velocity=lane.path, x_new=rest, x_failed=rest, u=zero, du=lane.du, u_try=zero, peak=zero, u_failed=inf,
                 deps=zero, dforce=zero, first_overlap=inf, steps=0, refinements=0, cascade=False, polish=False,
                 ended=False, iterations=0, n_records=1, records=jnp.zeros((n_rec, 4), dtype),
                 x_rec=rest, alive_rec=scene.bond_mask.astype(dtype), counts=jnp.zeros(6, int),
                 max_residual=zero)


@partial(jax.jit, static_argnames=("options", "failure_drop", "axis"))
def _advance(c: _Loop, lane: Lane, limit, options, failure_drop, axis):
    """Run the loading loop until it ends or has done ``limit`` equilibria in all."""
    running = lambda s: _running(s, lane, options) & (s.iterations < limit)
    return jax.lax.while_loop(running, lambda s: _iterate(s, lane, options, failure_drop, axis, running(s)), c)


@partial(jax.jit, static_argnames=("options",))
def _start_jit(lane, options):
    return _start(lane, options)


def prepare(scene, options: QuasiStatic = QuasiStatic(), u_max=None, solver=None):
    """The initial tangent and first step of a run: ``(lane, tangent, seconds)``; ``solver``:
    the run's ``direct.HostSolver``, if it has one (``initial_tangent``).

    Loading starts on the exact initial tangent (``initial_tangent``); the first step keeps
    every bond within both step limits there (``d force/d eps = B`` at ``eps = 0``).
    """
    t0 = time.perf_counter()
    scene = scene_lib.astype(scene, options.dtype)
    constraints = Constraints(scene, options, {})
    tangent, deps_du, path, held = initial_tangent(scene, constraints.free_mask(), constraints.held,
                                                   options=options, solver=solver)
    rate = load_rate(deps_du)
    stf = float(scene.stf)
    u_first_break = stf / rate
    du = options.step * u_first_break * min(1.0, 1.0 / (float(scene.B) * stf))
    u_max = 100.0 * u_first_break if u_max is None else u_max
    f = lambda v: jnp.asarray(v, scene.x0.dtype)
    lane = Lane(scene=scene, path=f(path), held=jnp.asarray(held), du=f(du), u_max=f(u_max),
                force_tol=f(constraints.force_tol))
    return lane, tangent, time.perf_counter() - t0


# The loop state is donated: its records are updated in place, not copied at every equilibrium.
@partial(jax.jit, static_argnames=("options", "failure_drop", "axis"), donate_argnums=0)
def _settle_or_decide(c, lane, options, failure_drop, axis, trial, start, s):
    """The host loop's one compiled call after a minimisation (Newton state ``s``, begun from
    ``start``, ``_host_start``'s tuple, for the equilibrium ``trial``): the supports' active set
    (``_host_settle_body``); where it changed, the start of the same equilibrium's next minimisation;
    else ``_decide`` with the settled figures, then the next equilibrium's ``_trial`` and start.
    Returns ``(decided, c, trial, running, start)``. Deciding in the call that settles saves a
    round trip to the host per equilibrium."""
    scene = lane.scene
    du, u_try = trial[0], trial[1]
    force_tol, settle, free = start[:3]
    settle, settling, free, s, going, terms, settled = _host_settle_body(settle, s, free, c.alive, u_try, scene,
                                                                         force_tol, axis)

    def again():
        return c, trial, jnp.asarray(True), (force_tol, settle, free, s, going, terms)

    def decide():
        loop = _decide(c, lane, options, failure_drop, du, u_try, settled)
        following = _trial(loop, lane)
        return (loop, following, _running(loop, lane, options),
                _host_start_body(following[2], loop.alive, loop.held, scene, following[3]))

    return ~settling, *jax.lax.cond(settling, again, decide)


_trial_jit = jax.jit(_trial)


def _load_on_host(state, lane, options, failure_drop, axis, progress, chunk, solver=None):
    """The loading loop of one lane on a host linear solver: each minimisation is
    ``newton.iterate_on_host``'s, each settling of the supports and decision one compiled call
    (``_settle_or_decide``)."""
    # The run's solver (its pattern made by the initial tangent), else one made here.
    with contextlib.nullcontext(solver) if solver is not None else _host_solver(options, lane.scene.x0) as solver:
        solver.renew()  # the tangent's factor is of other free components
        trial, running, done = _trial_jit(state, lane), _running_jit(state, lane, options), 0
        start = _host_start(trial[2], state.alive, state.held, lane.scene, trial[3])
        while bool(running):
            force_tol, _, free, s, going, terms = start
            s = newton.iterate_on_host(s, going, terms, free, state.alive, lane.scene, force_tol=force_tol,
                                       cg_rtol=options.cg_rtol, solver=solver)
            decided, state, trial, running, start = _settle_or_decide(state, lane, options, failure_drop, axis, trial,
                                                                      start, s)
            if bool(decided):
                done += 1
                if progress is not None and (done == 1 or done % chunk == 0):
                    progress(state)
    if progress is not None:
        progress(state)
    return state


_running_jit = jax.jit(_running, static_argnames="options")


def load(lane: Lane, options: QuasiStatic, failure_drop, axis, *, progress=None, chunk=64, solver=None) -> _Loop:
    """Run the loading loop of one lane, or of a batch of lanes stacked along a leading axis
    (vmapped: one computation), in chunks of ``chunk`` equilibria between progress updates.
    ``progress(state)`` is called after every chunk. With the direct linear solver (one lane,
    ``resolved``) the loop runs on the host (``_load_on_host``) with ``solver``, the run's
    ``direct.HostSolver`` (made here if None), else it is one XLA program."""
    batched = lane.du.ndim == 1
    options = resolved(options, lane.scene, batched)
    start = jax.vmap(_start_jit, in_axes=(0, None)) if batched else _start_jit
    state = start(lane, options)
    if on_host(options):
        return _load_on_host(state, lane, options, float(failure_drop), int(axis), progress, chunk, solver)
    advance = jax.vmap(_advance, in_axes=(0, 0, None, None, None, None)) if batched else _advance
    running = jax.jit(jax.vmap(_running, in_axes=(0, 0, None)), static_argnames="options") if batched else _running_jit
    limit = 0
    while True:
        limit += chunk
        state = advance(state, lane, limit, options, float(failure_drop), int(axis))
        if progress is not None:
            progress(state)
        if not bool(np.any(np.asarray(running(state, lane, options)))):
            return state


def path_of(state: _Loop, lane: Lane, tangent, options, *, u_max_chosen, t_start=None, t_tangent=0.0) -> LoadPath:
    """The ``LoadPath`` of one lane's final loop state (``warn_incomplete`` says what its stats
    show it did not finish)."""
    n = int(state.n_records)
    records = np.asarray(state.records)[:n]
    counts = [int(v) for v in np.asarray(state.counts)]
    u, steps, ended = float(state.u), int(state.steps), bool(state.ended)
    first = float(state.first_overlap)
    stats = dict(first_overlap_u=first if np.isfinite(first) else None, minimisations=counts[0],
                 newton_steps=counts[1], cg_steps=counts[2], unconverged=counts[3], max_residual=float(state.max_residual),
                 refinements=counts[4], unconverged_before_failure=counts[5], steps=steps, failed=ended, tangent_seconds=t_tangent,
                 seconds=0.0 if t_start is None else time.perf_counter() - t_start, force_tol=float(lane.force_tol),
                 u_end=u, stopped_early=not ended and not (u_max_chosen and u >= float(lane.u_max) * (1 - 1e-12)))
    x0 = np.asarray(lane.scene.x0, np.float64)
    position = lambda disp: x0 + np.asarray(disp, np.float64)
    return LoadPath(u=records[:, 0].astype(np.float64), load=records[:, 1].astype(np.float64),
                    counter=records[:, 2].astype(np.float64), broken=records[:, 3].astype(int), tangent=tangent,
                    x=position(state.x), alive=np.asarray(state.alive, np.float64), stats=stats,
                    x_failure=position(state.x_failed) if np.isfinite(float(state.u_failed)) else None)


@dataclasses.dataclass(frozen=True)
class Breakage:
    """The hard model's failure: a bond past ``stf`` breaks for good.

    Each load step: predict the equilibrium along the last step's velocity ``dx/du``, bring the
    free particles to equilibrium; if a bond overshot ``stf`` by more than ``break_tol``, cut
    the step back (secant) and retry (at most 12 times, and not below ``MIN_STEP`` of the first
    step, where a bond's strain jumps rather than crosses): the first failure is located. Then
    break the bonds past ``stf`` that are within ``break_tol`` of the most strained,
    re-equilibrate at the same ``u``, and repeat until none fails (the cascade). The next step
    grows or shrinks (by at most 2x) so that no intact bond's strain grows by more than
    ``step * stf`` and its force by more than ``step`` of its strength. On the iterative solver
    the whole loop is one jitted ``while_loop`` (``_advance``), so a batch of runs vmaps
    (``coatjax.sweep``); on the direct one it runs here around the same compiled decisions.

    The sample has failed once the load after a breakage cascade is at most ``failure_drop``
    times the peak; loading goes on to ``tail`` times that displacement (to show the curve past
    failure), or until the load falls below ``stop_fraction`` of the peak.
    """

    def load(self, scene, options: QuasiStatic, *, u_max, failure_drop, bar, label, frames=False) -> LoadPath:
        t_start = time.perf_counter()
        seen = [0]
        kept = Frames(scene) if frames else None

        def update(state):
            if kept is not None:
                kept.keep(state)
            if bar is None:
                return
            steps = int(state.steps)
            bar.update(steps - seen[0])
            seen[0] = steps
            last = np.asarray(state.records)[max(int(state.n_records) - 1, 0)]
            bar.show(float(last[0]), float(last[1]), int(last[3]))

        # One host solver for the run (where it has one): a pattern of its pairs, made once.
        with _host_solver(resolved(options, scene), scene.x0) or contextlib.nullcontext() as solver:
            lane, tangent, t_tangent = prepare(scene, options, u_max, solver)
            # Frames are kept from the loop state after every equilibrium (chunks of one).
            state = load(lane, options, failure_drop, load_axis(scene), solver=solver, chunk=1 if frames else 64,
                         progress=update if bar is not None or frames else None)
        path = path_of(state, lane, tangent, options, u_max_chosen=u_max is not None, t_start=t_start,
                       t_tangent=t_tangent)
        return dataclasses.replace(path, frames=kept)


def run(scene, options: QuasiStatic = QuasiStatic(), *, failure=Breakage(), u_max=None, failure_drop=0.5,
        progress=False, label="", scale=(1.0, 1.0), frames=False) -> LoadPath:
    """Load ``scene`` quasi-statically until it fails (or ``u_max`` / ``max_steps``).

    The one load-path driver of both bond models: ``failure`` is the strategy that steps the
    load and decides what fails, ``Breakage()`` (the hard model) or ``sensitivity.Softening``
    (the smooth model, with the path's derivatives). Both start from the exact initial tangent
    (``initial_tangent``), size their first step by its largest bond strain rate
    (``load_rate``), solve each equilibrium with ``Constraints.equilibrate``'s Newton solver, and
    end once the load has fallen well below ``failure_drop`` times the peak. The driver shows the
    progress bar and warns (``warn_incomplete``) about a run that stopped before the sample
    failed, equilibria left above the force tolerance and inexact derivatives. ``scale``: the
    sample's strain and stress per unit ``u`` and load, for the bar (``LoadBar``). ``frames``:
    also keep the sample at every recorded equilibrium (``LoadPath.frames``).
    """
    t_start = time.perf_counter()
    bar = LoadBar(progress, label, scale)
    try:
        path = failure.load(scene, options, u_max=u_max, failure_drop=failure_drop, bar=bar if progress else None,
                            label=label, frames=frames)
    finally:
        bar.close()
    path.stats["seconds"] = time.perf_counter() - t_start
    warn_incomplete(path.stats, label, stacklevel=4)
    return path


def warn_incomplete(stats, label, stacklevel=5):
    """RuntimeWarnings for what a run's ``stats`` say it did not finish: loading that stopped
    before the sample failed (``stopped_early``), equilibria above the force tolerance, and
    derivative solves left inexact."""
    if stats.get("stopped_early"):
        warnings.warn(f"{label or 'the run'} stopped at u={stats['u_end']:.4g} after {stats['steps']} steps before "
                      "the sample failed; raise max_steps or max_strain", RuntimeWarning, stacklevel=stacklevel)
    if stats.get("unconverged"):
        warnings.warn(f"{stats['unconverged']} of {stats['minimisations']} minimisations stopped above the force "
                      "tolerance", RuntimeWarning, stacklevel=stacklevel)
    if stats.get("inexact_tangents"):
        warnings.warn(f"{stats['inexact_tangents']} sensitivity solves left a relative residual above 1e-6 (the "
                      "Hessian was indefinite or CG hit its cap): derivatives there are approximate",
                      RuntimeWarning, stacklevel=stacklevel)


class LoadBar:
    """The progress bar of a loading run: load steps done, and the sample's strain (%) and stress
    (MPa) at the last recorded equilibrium. ``scale``: strain and stress per unit of the driver's
    ``u`` and ``load`` (the test's ``Setup``). Until the first figures come it says it is
    compiling, since the first equilibria compile the run's programs."""

    def __init__(self, enabled, label, scale=(1.0, 1.0)):
        from tqdm.auto import tqdm

        self.label, self.scale, self.compiling = label or "loading", scale, True
        self.tqdm = tqdm(desc=self.label + " (compiling)", unit="step", disable=not enabled, leave=False)

    def update(self, steps):
        self.tqdm.update(steps)

    def show(self, u, load, broken=None):
        """The figures at load displacement ``u`` and load ``load`` (``broken`` bonds so far)."""
        if self.compiling:
            self.compiling = False
            self.tqdm.set_description_str(self.label, refresh=False)
        text = f"strain {100.0 * u * self.scale[0]:.3g} %, stress {load * self.scale[1]:.4g} MPa"
        self.tqdm.set_postfix_str(text + ("" if broken is None else f", broken bonds {broken}"))

    def close(self):
        self.tqdm.close()
