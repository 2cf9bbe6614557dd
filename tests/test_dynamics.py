"""Explicit damped dynamics: integrator accuracy, agreement with the quasi-static solver, rate
independence, stability with the stiffest bonds, one-sided supports, option checks.

Scenes are small and shared (module fixtures), so each compiled program is built once.
"""
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from coatjax import scene as scene_lib
from coatjax.solvers import dynamics
from coatjax.tension import tension_setup

BINDER = cj.Binder(A=32.0, B=36.0, stf=0.13)  # the stiffest binder of Table 1
GRIP = 2.5
# Tension scenes leave contacts out (as tension_scene does, so that programs are shared): with
# them the contact stiffness C sets the time step and a run takes ~10x the steps.


def square_lattice(nx, ny, a=2.1):
    """Square lattice of unit spheres, spacing ``a`` (gap ``a - 2``)."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    x = np.stack([(i.ravel() + 0.5) * a, (j.ravel() + 0.5) * a], axis=1)
    return types.SimpleNamespace(positions=x, radii=np.ones(len(x)), box=np.array([nx * a, ny * a]))


def random_packing(nx=12, ny=5, seed=0):
    """A jittered triangular lattice of unit discs: random gaps between 0.04 and 0.29 radii."""
    rng = np.random.default_rng(seed)
    a = 2.16
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    x = np.stack([(i.ravel() + 0.5 + 0.5 * (j.ravel() % 2)) * a, (j.ravel() + 0.5) * a * np.sqrt(3) / 2], axis=1)
    x = x + rng.uniform(-0.045, 0.045, x.shape)
    box = np.array([(nx + 1) * a, ny * a * np.sqrt(3) / 2 + 0.5])
    return types.SimpleNamespace(positions=x, radii=np.ones(len(x)), box=box)


def tension_scene(packing, binder=BINDER, rn=0.5, rb=1.0, grip=GRIP):
    """The scene ``coatjax.tension`` builds (same shapes, so the same compiled programs)."""
    x, r, box = (np.asarray(a, float) for a in (packing.positions, packing.radii, packing.box))
    setup = tension_setup(x, r, box, grip)
    C = 1e3 * binder.A * binder.B * np.pi * (rb * r.mean()) ** 2
    structure = scene_lib.Structure(dim=2, contact=False)
    return scene_lib.build_scene(packing, binder, rn=rn, rb=rb, C=C, prescribed=setup.prescribed,
                                 drive=setup.drive, support=setup.support, structure=structure)


def rel(a, b):
    return abs(a / b - 1.0)


@pytest.fixture(scope="module")
def random_runs():
    packing = random_packing()
    qs = cj.tension(packing, BINDER, rn=0.5, grip=GRIP, contact=False)
    opts = dynamics.Dynamics()
    dyn = cj.tension(packing, BINDER, rn=0.5, grip=GRIP, contact=False, solver="dynamics", solver_options=opts)
    slow = cj.tension(packing, BINDER, rn=0.5, grip=GRIP, contact=False, solver="dynamics",
                      solver_options=dynamics.Dynamics(rate=opts.rate / 2))
    return qs, dyn, slow


# -------------------------------------------------------------------------------------------
# 1. The integrator
# -------------------------------------------------------------------------------------------


@jax.jit
def _total_energy(state, mass, scene):
    return dynamics._kinetic_energy(state, mass) + scene_lib.energy(state.x, state.alive, scene)


def _energy_error(scene, x_start, mass, dt, t_end, samples=40):
    """Largest relative change of kinetic + potential energy over ``[0, t_end]`` without damping,
    loading or breakage, sampled ``samples`` times."""
    params = dynamics._Params(jnp.asarray(dt), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(1.0 / mass),
                              jnp.asarray(np.inf), jnp.asarray([1.0, 0.0]))
    state, _ = dynamics._begin(jnp.asarray(x_start), jnp.zeros_like(scene.x0), params, scene)
    mass = jnp.asarray(mass)
    e0, worst = float(_total_energy(state, mass, scene)), 0.0
    total = int(round(t_end / dt))
    for k in range(1, samples + 1):
        state, _ = dynamics._advance(state, params, scene, k * total // samples, total)
        worst = max(worst, abs(float(_total_energy(state, mass, scene)) - e0) / e0)
    assert int(state.step) == total
    return worst


def test_undamped_integrator_conserves_energy_to_second_order():
    scene = tension_scene(random_packing())
    mass = dynamics._masses(scene, 1.0)
    omega_max = dynamics._omega_max(scene, mass)
    rng = np.random.default_rng(1)
    free = ~np.asarray(scene.prescribed)
    x_start = np.where(free, rng.normal(0.0, 2e-3, free.shape), 0.0)  # displacements
    t_end = 30 * 2 * np.pi / omega_max
    dt = 0.04 / omega_max
    coarse = _energy_error(scene, x_start, mass, dt, t_end)
    fine = _energy_error(scene, x_start, mass, dt / 2, t_end)
    assert coarse < 1e-4
    assert 3.0 < coarse / fine < 5.0  # velocity Verlet: error ~ dt^2


def test_time_step_bound_holds_on_the_true_spectrum():
    """``omega_max`` from Gershgorin bounds the largest eigenvalue of ``M^-1 K`` (power iteration)."""
    scene = tension_scene(random_packing())
    mass = dynamics._masses(scene, 1.0)
    free = jnp.asarray(~np.asarray(scene.prescribed), float)
    alive = jnp.ones(scene.bond_i.shape)
    grad = lambda y: dynamics._grad(y, alive, scene)
    op = jax.jit(lambda v: jax.jvp(grad, (jnp.zeros_like(scene.x0),), (v * free,))[1] * free / jnp.asarray(mass)[:, None])
    v = jnp.asarray(np.random.default_rng(0).normal(size=scene.x0.shape)) * free
    for _ in range(300):
        w = op(v)
        lam = float(jnp.linalg.norm(w) / jnp.linalg.norm(v))
        v = w / jnp.linalg.norm(w)
    bound = dynamics._omega_max(scene, mass)
    assert np.sqrt(lam) <= bound < 2.0 * np.sqrt(lam)  # safe, and not so loose that dt is wasted


# -------------------------------------------------------------------------------------------
# 2. and 3. Against the quasi-static solver; loading rate
# -------------------------------------------------------------------------------------------


def test_dynamics_matches_quasistatic(random_runs):
    qs, dyn, _ = random_runs
    assert qs.failed and dyn.failed
    assert rel(dyn.modulus, qs.modulus) < 0.02
    assert rel(dyn.max_stress, qs.max_stress) < 0.02
    assert rel(dyn.strain_at_failure, qs.strain_at_failure) < 0.02
    stats = dyn.info["solver_stats"]
    # the modulus is the run's own initial slope (a fit), not the linear solve's exact tangent
    assert stats["fit_points"] >= 6 and dyn.modulus != qs.modulus


def test_halving_the_rate_changes_little(random_runs):
    _, dyn, slow = random_runs
    assert slow.info["solver_stats"]["steps"] > 1.8 * dyn.info["solver_stats"]["steps"]
    assert rel(slow.max_stress, dyn.max_stress) < 0.01
    assert rel(slow.strain_at_failure, dyn.strain_at_failure) < 0.01
    assert rel(slow.modulus, dyn.modulus) < 0.01


def test_records_are_consistent(random_runs):
    _, dyn, _ = random_runs
    info = dyn.info["solver_stats"]
    assert np.all(np.diff(dyn.strain) > 0) and np.all(np.isfinite(dyn.stress))
    assert info["dt"] * info["omega_max"] == pytest.approx(2 * dynamics.Dynamics().dt_safety)
    assert info["omega_1"] < info["omega_max"] and info["failed"]
    assert dyn.info["broken"] > 0 and int(np.sum(dyn.alive == 0)) == dyn.info["broken"]


@pytest.fixture(scope="module")
def lattice_run():
    return cj.tension(square_lattice(12, 4), BINDER, rn=0.5, grip=1.5, contact=False, solver="dynamics")


# The quasi-static solver reproduces the lattice's exact solution (tests/test_tension.py): 4 chains of
# 11 bonds (gap h0 = 0.1, spacing a = 2.1) over the section 8.4 * 2.
A, B, STF, H0, SPACING, CHAINS, SECTION = BINDER.A, BINDER.B, BINDER.stf, 0.1, 2.1, 4, 8.4 * 2.0


def test_lattice_matches_quasistatic(lattice_run):
    assert rel(lattice_run.modulus, CHAINS * A * B * np.pi * (SPACING / H0) / SECTION) < 0.02
    assert rel(lattice_run.max_stress, CHAINS * A * (1 - np.exp(-B * STF)) * np.pi / SECTION) < 0.02


@pytest.mark.xfail(reason="known limitation: every bond of a perfect lattice reaches stf at once, and near stf "
                          "a bond's force is nearly flat (slope exp(-B stf)); the damping force (~ damping * rate) "
                          "then moves the failure strain by ~ -30 * damping * rate (-3.6 % at the defaults)")
def test_lattice_strain_at_failure_matches_quasistatic(lattice_run):
    assert rel(lattice_run.strain_at_failure, STF * H0 / SPACING) < 0.02


# -------------------------------------------------------------------------------------------
# 4. Stability with the stiffest bonds; density; supports
# -------------------------------------------------------------------------------------------


def stiff_packing():
    """The random packing with its closest pair moved to a gap of 0.005 radii."""
    p = random_packing()
    x = p.positions.copy()
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(len(x)) * 1e9
    i, j = np.unravel_index(np.argmin(d), d.shape)
    x[j] -= (d[i, j] - 2.005) * (x[j] - x[i]) / d[i, j]
    gaps = np.sort((np.linalg.norm(x[:, None] - x[None], axis=-1) - 2.0)[np.triu_indices(len(x), 1)])
    assert gaps[0] == pytest.approx(0.005) and gaps[1] > 0.01
    return types.SimpleNamespace(positions=x, radii=p.radii, box=p.box)


@pytest.fixture(scope="module")
def stiff_runs():
    packing = stiff_packing()
    kwargs = dict(rn=0.5, grip=GRIP, C=1e6, contact=True, solver="dynamics")
    out = {}
    options = dict(default_dt=dynamics.Dynamics(rate=0.1), largest_dt=dynamics.Dynamics(rate=0.1, dt_safety=1.0),
                   dense=dynamics.Dynamics(rate=0.1, density=8.0))
    for name, opts in options.items():
        out[name] = cj.tension(packing, BINDER, **kwargs, solver_options=opts)
    return out


def test_stiffest_binder_tiny_gap_huge_C_is_stable(stiff_runs):
    for res in stiff_runs.values():
        assert np.all(np.isfinite(res.stress)) and np.all(np.isfinite(res.strain))
        assert np.all(np.isfinite(res.positions))
        assert np.isfinite(res.modulus) and res.modulus > 0
        assert res.failed and res.info["broken"] > 0
        # nothing flew apart: every particle stays near its place
        assert np.max(np.abs(res.positions - res.reference_positions)) < 5.0


def test_results_do_not_depend_on_density(stiff_runs):
    a, b = stiff_runs["default_dt"], stiff_runs["dense"]
    assert b.info["solver_stats"]["dt"] == pytest.approx(np.sqrt(8.0) * a.info["solver_stats"]["dt"])
    assert b.info["solver_stats"]["steps"] == a.info["solver_stats"]["steps"]
    np.testing.assert_allclose(b.stress, a.stress, rtol=1e-6, atol=1e-9 * a.max_stress)
    assert b.modulus == pytest.approx(a.modulus, rel=1e-6)


def test_supports_are_one_sided():
    """Bending (same compiled program as the stiff tension runs): support particles never rise above
    their start, and the supports carry the load."""
    packing = stiff_packing()
    support = 2.5
    res = cj.bending(packing, BINDER, rn=0.5, support=support, zone=5.0, C=1e6, solver="dynamics",
                     solver_options=dynamics.Dynamics(rate=0.1))
    assert res.failed and np.all(np.isfinite(res.stress)) and res.max_stress > 0
    x, x0 = res.positions, res.reference_positions
    ends = (x0[:, 0] < support) | (x0[:, 0] > packing.box[0] - support)
    assert np.all(x[ends, 1] <= x0[ends, 1])
    # both sides of the constraint occur: some held at their start, some moved down off it
    assert np.any(x[ends, 1] == x0[ends, 1]) and np.any(x[ends, 1] < x0[ends, 1] - 1e-3)
    assert res.info["solver_stats"]["steps"] > 0


# -------------------------------------------------------------------------------------------
# 5. Options
# -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, name", [
    (dict(rate=0.0), "rate"), (dict(rate=2.0), "rate"), (dict(rate=float("nan")), "rate"),
    (dict(damping=-0.1), "damping"), (dict(damping=20.0), "damping"),
    (dict(dt_safety=0.0), "dt_safety"), (dict(dt_safety=1.5), "dt_safety"),
    (dict(density=0.0), "density"), (dict(density=float("inf")), "density"),
    (dict(record_every=0), "record_every"), (dict(record_every=2.5), "record_every"),
    (dict(fit_window=0.0), "fit_window"), (dict(fit_window=0.9), "fit_window"),
    (dict(max_steps=0), "max_steps"), (dict(max_steps=10.0), "max_steps"),
    (dict(stop_fraction=-0.1), "stop_fraction"), (dict(stop_fraction=0.9), "stop_fraction"),
    (dict(tail=0.5), "tail"),
])
def test_bad_options_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        dynamics.Dynamics(**kwargs)


def test_public_api_and_early_stop_warns():
    assert dynamics.__all__ == ["Dynamics", "run"]
    packing = random_packing()
    with pytest.raises(ValueError, match="solver_options"):
        cj.tension(packing, BINDER, rn=0.5, grip=GRIP, contact=False, solver="dynamics",
                   solver_options=cj.QuasiStatic())
    with pytest.warns(RuntimeWarning, match="before the sample failed"):
        res = cj.tension(packing, BINDER, rn=0.5, grip=GRIP, contact=False,
                         solver="dynamics", solver_options=dynamics.Dynamics(max_steps=3000))
    assert res.info["solver_stats"]["steps"] == 3000 and not res.failed
