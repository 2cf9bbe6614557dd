"""The smooth surrogate model and its derivatives (coatjax.smooth, solvers.sensitivity, gradients)."""
import dataclasses
import importlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from coatjax import scene as scene_lib
from coatjax import smooth, summary
from coatjax.solvers import quasistatic, sensitivity

tension_lib = importlib.import_module("coatjax.tension")

WIDTH = 0.3
TIGHT = quasistatic.QuasiStatic(force_tol=1e-9)  # finite differences need equilibria far below their step


@pytest.fixture(scope="module")
def tiny():
    return cj.pack(2, (24, 8), seed=0)


@pytest.fixture(scope="module")
def binder():
    return cj.binder_from_table("zhu", 58)


# --- the surrogates -------------------------------------------------------------------------------------------

def test_surrogates_become_the_hard_model():
    kappa = jnp.array([0.0, 0.5, 0.99, 1.01, 1.5])
    for w in (0.1, 0.01, 0.001):
        s = smooth.survival(kappa, 1.0, w)
        np.testing.assert_array_equal(np.asarray(s[:2]), 1.0)   # intact well below stf
        np.testing.assert_array_equal(np.asarray(s[-1]), 0.0)   # gone well above
    np.testing.assert_array_equal(np.asarray(smooth.survival(kappa, 1.0, 0.001)), [1, 1, 1, 0, 0])
    h0 = jnp.array([0.5, 0.99, 1.01, 1.5])
    np.testing.assert_array_equal(np.asarray(smooth.bond_weight(h0, 1.0, 0.001)), [1, 1, 0, 0])
    stress = jnp.array([0.0, 3.0, 5.0, 4.0, 1.0, 0.5])
    strain = jnp.arange(6.0)
    assert abs(float(smooth.soft_max(stress, 1e-3)) - 5.0) < 1e-9
    hard, _ = summary.strain_at_failure(np.asarray(strain), np.asarray(stress), 0.5)
    assert abs(float(smooth.soft_failure_strain(strain, stress, 0.5, 1e-3)) - hard) < 1e-9


def test_padded_curve_figures_equal_the_curve_own_and_share_one_program():
    """``summary.smooth_figures`` pads a curve to its bucket's length and masks the padding: the
    figures and their derivatives are those of the curve itself, and curves of lengths in one
    bucket run one compiled program."""
    rng = np.random.default_rng(1)

    def curve(k):
        strain = np.cumsum(rng.uniform(1e-4, 2e-4, k))
        stress = 10 * np.sin(np.linspace(0.1, 2.8, k)) + 0.1 * rng.standard_normal(k)
        return strain, stress, rng.standard_normal((k, 3)), rng.standard_normal((k, 3))

    def own(strain, stress, dstrain, dstress, width=0.1):
        f = lambda e, s: jnp.stack([smooth.soft_max(s, width), smooth.soft_failure_strain(e, s, 0.5, width)])
        jvp = lambda de, ds: jax.jvp(f, (jnp.asarray(strain), jnp.asarray(stress)), (de, ds))[1]
        return np.asarray(f(jnp.asarray(strain), jnp.asarray(stress))), np.asarray(jax.vmap(jvp, 1, 1)(dstrain, dstress))

    k1, k2 = 83, 90
    assert scene_lib.bucket(k1)[0] == scene_lib.bucket(k2)[0] > k2  # both padded, to one length
    for k in (k1, k2):
        c = curve(k)
        (peak, fail), derivative = summary.smooth_figures(*c, 0.1)
        value, expected = own(*c)
        np.testing.assert_allclose([peak, fail], value, rtol=1e-13)
        np.testing.assert_allclose(derivative, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
        if k == k1:
            programs = summary._smooth_figures._cache_size()
    assert summary._smooth_figures._cache_size() == programs


def test_survival_is_the_failed_area_of_a_parabolic_strain_profile():
    """Monte Carlo over the bridge's cross-section: the failed area fraction where the local
    strain eps (1 + w - 2 w rho^2) exceeds stf."""
    rng = np.random.default_rng(0)
    rho2 = rng.random(200_000)  # rho^2 is uniform over a disc's area
    w, stf = 0.3, 0.5
    for kappa in (0.4, 0.45, 0.5, 0.6, 0.7):
        failed = np.mean(kappa * (1 + w - 2 * w * rho2) > stf)
        assert abs(float(smooth.survival(kappa, stf, w)) - (1 - failed)) < 5e-3


@pytest.mark.parametrize("kappa", [0.0, 0.2, 0.35, 0.45, 0.7])
def test_damage_energy_gives_the_surviving_bridge_force(kappa):
    A, B, stf, w = 15.5, 29.0, 0.41, 0.3
    eps = jnp.linspace(-0.2, 0.8, 41)
    force = jax.vmap(jax.grad(lambda e: smooth.damage_energy(e, kappa, 1.0, A, B, stf, 1.0, w)))(eps)
    intact = A * np.where(eps > 0, -np.expm1(-B * np.maximum(eps, 0)), B * eps)
    expected = np.asarray(smooth.survival(jnp.maximum(eps, kappa), stf, w)) * intact
    np.testing.assert_allclose(np.asarray(force), expected, rtol=1e-10, atol=1e-10 * A)


def test_ein_against_quadrature():
    z = np.array([1e-6, 0.3, 1.999, 2.0, 2.001, 7.0, 40.0, 300.0])
    t = np.linspace(0, 1, 200_001)
    for zi, got in zip(z, np.asarray(smooth._ein(jnp.asarray(z)))):
        s = t * zi
        integrand = np.where(s > 0, -np.expm1(-s) / np.where(s > 0, s, 1.0), 1.0)
        expected = np.trapezoid(integrand, s) if zi < 50 else np.euler_gamma + np.log(zi)
        assert abs(got - expected) <= 1e-9 * max(expected, 1e-6)


# --- derivatives against finite differences ------------------------------------------------------------------

def _smooth_scene(packing, binder, rn):
    x, r, box = (np.asarray(a) for a in (packing.positions, packing.radii, packing.box))
    setup = tension_lib.tension_setup(x, r, box, 5.0)
    structure = scene_lib.Structure(dim=2, contact=True, smooth=True)
    area = np.pi * r.mean() ** 2
    return scene_lib.build_scene(packing, binder, rn=rn, rb=1.0, C=1e3 * binder.A * binder.B * area,
                                 prescribed=setup.prescribed, drive=setup.drive, support=setup.support,
                                 structure=structure, width=WIDTH)


@pytest.fixture(scope="module")
def paths(tiny, binder):
    """The smooth path with sensitivities, and the paths at theta +- h for every parameter, up to
    the first onset of failure and the first equilibrium after it (past that, which branch a
    snapping network lands on depends on round-off: see README)."""
    theta = np.array([binder.A, binder.B, binder.stf, 1.0, 1.0])
    run = lambda th, d, options=TIGHT: quasistatic.run(
        _smooth_scene(tiny, binder, th[3]), options, u_max=u_max,
        failure=sensitivity.Softening(tuple(th), contact_factor=1e3, derivatives=d))
    u_max = None
    with warnings.catch_warnings():  # it stops on purpose before the sample fails
        warnings.simplefilter("ignore", RuntimeWarning)
        first = run(theta, False, dataclasses.replace(TIGHT, max_steps=40))
    # 1 % past the first grid point after the onset, so that the +-h runs (whose grids shift with
    # B and stf by 0.1 %) hold the same points.
    u_max = 1.01 * float(first.u[int(np.argmax(first.event)) + 1])
    base = run(theta, True)
    shifted = {}
    for p, name in enumerate(sensitivity.PARAMS):
        h = 1e-3 * theta[p]  # large enough to rise above the equilibria's tolerance
        plus, minus = theta.copy(), theta.copy()
        plus[p] += h
        minus[p] -= h
        shifted[name] = (run(plus, False), run(minus, False), h)
    return base, shifted


@pytest.mark.parametrize("name", sensitivity.PARAMS)
def test_load_path_sensitivities_match_finite_differences(paths, name):
    base, shifted = paths
    plus, minus, h = shifted[name]
    p = sensitivity.PARAMS.index(name)
    # Points are matched by kind: the n-th grid point, the n-th onset event (a parameter can move
    # an onset into the neighbouring grid interval).
    keys = lambda path: [(bool(e), int(n)) for e, n in zip(path.event, _rank_within_kind(path.event))]
    common = set(keys(plus)) & set(keys(minus))
    pick = lambda path: np.array([i for i, key in enumerate(keys(path)) if key in common])
    assert base.event.any() and np.any(np.diff(base.load) < 0)  # the path reaches a failure onset and a drop
    common &= set(keys(base))
    assert len(common) >= len(base.load) - 2
    fd = (plus.load[pick(plus)] - minus.load[pick(minus)]) / (2 * h)
    sens = base.dload[pick(base), p]
    assert np.all(np.isfinite(sens))
    # Within 1e-4 of the largest derivative along the path.
    np.testing.assert_allclose(sens, fd, atol=1e-4 * np.abs(fd).max())
    tangent_fd = (plus.tangent - minus.tangent) / (2 * h)
    if name == "stf":  # the initial tangent does not depend on stf
        assert base.dtangent[p] == 0.0 and tangent_fd == 0.0
    else:
        assert abs(base.dtangent[p] - tangent_fd) <= 1e-4 * abs(tangent_fd)


def test_sensitivities_on_the_direct_solver_match_the_iterative_ones(tiny, binder, paths, monkeypatch):
    """The same load path's sensitivities with the tangents solved on the host (one factor of
    each equilibrium's Hessian, ``_sensitivities_on_host``) as with the two-level CG."""
    base, _ = paths
    calls = []
    on_host = sensitivity._sensitivities_on_host
    monkeypatch.setattr(sensitivity, "_sensitivities_on_host", lambda *a, **k: calls.append(1) or on_host(*a, **k))
    theta = (binder.A, binder.B, binder.stf, 1.0, 1.0)
    direct = quasistatic.run(_smooth_scene(tiny, binder, 1.0), dataclasses.replace(TIGHT, linear_solver="direct"),
                             u_max=1.001 * float(base.u[-1]),
                             failure=sensitivity.Softening(theta, contact_factor=1e3, derivatives=True))
    assert len(calls) >= len(base.load) - 1  # every recorded point's tangents were solved on the host
    np.testing.assert_allclose(direct.u, base.u, rtol=1e-9)
    np.testing.assert_allclose(direct.load, base.load, atol=1e-7 * np.abs(base.load).max())
    for key in ("dload", "du"):
        ref = getattr(base, key)
        np.testing.assert_allclose(getattr(direct, key), ref, atol=1e-6 * np.abs(ref).max())
    np.testing.assert_allclose(direct.dtangent, base.dtangent, rtol=1e-9)


def _rank_within_kind(event):
    """For each point, its index among the points of its own kind (grid or event)."""
    event = np.asarray(event, bool)
    return np.where(event, np.cumsum(event) - 1, np.cumsum(~event) - 1)


def test_jax_grad_through_tension(tiny, binder, paths):
    """The public contract: jax.grad through cj.tension(..., smooth=) in each parameter, against
    central differences of the same smooth model, on a run to just past the first onset of
    failure (the peak). The failure strain's gradient is checked for finiteness only (README)."""
    base, _ = paths
    max_strain = 1.01 * float(base.u[-1]) * _strain_per_u(tiny)  # the same points for the +-h runs

    def figures(A, B, stf, rn, rb):
        res = cj.tension(tiny, cj.Binder(A, B, stf), rn=rn, rb=rb, smooth=WIDTH, max_strain=max_strain,
                         solver_options=TIGHT)
        return jnp.stack([res.modulus, res.max_stress, res.strain_at_failure])

    values = (binder.A, binder.B, binder.stf, 1.0, 1.0)
    args = tuple(jnp.float64(v) for v in values)
    jac = np.stack([np.asarray(g) for g in jax.jacfwd(figures, argnums=(0, 1, 2, 3, 4))(*args)], axis=1)
    grad_peak = jax.grad(lambda *a: figures(*a)[1], argnums=(0, 1, 2, 3, 4))(*args)
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose([float(g) for g in grad_peak], jac[1], rtol=1e-12)
    for p in range(5):
        h = 1e-3 * values[p]
        plus, minus = list(values), list(values)
        plus[p] += h
        minus[p] -= h
        fd = (np.asarray(figures(*plus)) - np.asarray(figures(*minus))) / (2 * h)
        figures_checked = [1] if p == 2 else [0, 1]  # the modulus does not depend on stf
        np.testing.assert_allclose(jac[figures_checked, p], fd[figures_checked], rtol=1e-4)
        assert np.all(jac[figures_checked, p] != 0.0)


def test_failure_strain_gradient_through_a_late_snap(tiny, binder):
    """Run to failure: the sample fails in a snap long after the first onset (bridges part-failed).
    The failure strain's point is placed past that snap's onset event, so its derivative in rn
    matches central differences; it does not depend on A or rb at all (all forces scale with
    them, contacts included), and its derivatives there vanish."""

    def failure_strain(A, rn, rb):
        return cj.tension(tiny, cj.Binder(A, binder.B, binder.stf), rn=rn, rb=rb, smooth=WIDTH,
                          solver_options=TIGHT).strain_at_failure

    args = (jnp.float64(binder.A), jnp.float64(1.0), jnp.float64(1.0))
    jac, value = jax.jacfwd(lambda *a: (failure_strain(*a),) * 2, argnums=(0, 1, 2), has_aux=True)(*args)
    grad, value = [float(g) for g in jac], float(value)
    h = 1e-3
    fd_rn = (float(failure_strain(args[0], 1.0 + h, 1.0)) - float(failure_strain(args[0], 1.0 - h, 1.0))) / (2 * h)
    assert abs(fd_rn) > 1e-3 * value  # rn moves the failure
    assert grad[1] == pytest.approx(fd_rn, rel=1e-3)
    assert abs(grad[0]) * float(binder.A) < 1e-9 * value and abs(grad[2]) < 1e-9 * value


def _strain_per_u(packing):
    """Sample strain per unit load displacement of the tension set-up (1 / gauge length)."""
    x, r, box = (np.asarray(a) for a in (packing.positions, packing.radii, packing.box))
    return tension_lib.tension_setup(x, r, box, 5.0).strain_per_u


def test_hard_model_refuses_tracers(tiny, binder):
    with pytest.raises(ValueError, match="smooth="):
        jax.grad(lambda A: cj.tension(tiny, cj.Binder(A, binder.B, binder.stf)).modulus)(jnp.float64(binder.A))


@pytest.mark.parametrize("bad", [0.0, -0.1, 0.6, float("nan")])
def test_smooth_width_is_checked(tiny, binder, bad):
    with pytest.raises(ValueError, match="smooth"):
        cj.tension(tiny, binder, smooth=bad)


def test_a_bad_set_up_under_a_gradient_is_a_value_error(tiny, binder):
    """A geometry the packing cannot take is refused by name under ``jax.grad`` too, before the
    traced run (whose host callback would wrap the error in a JAX runtime error)."""
    for run, option, match in ((cj.bending, dict(zone=20.0), "zone must be"), (cj.tension, dict(grip=30.0), "grip")):
        with pytest.raises(ValueError, match=match):
            jax.grad(lambda A: run(tiny, cj.Binder(A, binder.B, binder.stf), smooth=0.1, **option).max_stress)(
                jnp.float64(binder.A))


def test_jit_and_vmap_through_tension(tiny, binder):
    """Traced under jit and batched under vmap: each element equals its own concrete run."""
    max_strain = 5e-4  # a few load steps: this checks the plumbing, not the physics

    def modulus(A):
        return cj.tension(tiny, cj.Binder(A, binder.B, binder.stf), smooth=WIDTH, max_strain=max_strain).modulus

    A = jnp.array([binder.A, 2.0 * binder.A])
    batched = np.asarray(jax.jit(jax.vmap(modulus))(A))
    single = [cj.tension(tiny, cj.Binder(float(a), binder.B, binder.stf), smooth=WIDTH, max_strain=max_strain).modulus
              for a in A]
    np.testing.assert_allclose(batched, single, rtol=1e-12)
    assert abs(batched[1] / batched[0] - 2.0) < 1e-7  # the modulus is linear in A (to the tangent solve)


@pytest.mark.parametrize("case", ["stiffest binder", "stf 0.01", "stf 3.55", "C 1e6"])
def test_gradients_finite_on_extreme_cases(tiny, case):
    binder = dict(A=32.0, B=36.0, stf=0.13) if case == "stiffest binder" else dict(A=15.5, B=29.0, stf=0.41)
    if case.startswith("stf"):
        binder["stf"] = float(case.split()[1])
    C = 1e6 if case == "C 1e6" else None

    def figures(A, B, stf, rn, rb):
        res = cj.tension(tiny, cj.Binder(A, B, stf), rn=rn, rb=rb, C=C, smooth=WIDTH, max_strain=1e-3)
        return jnp.stack([res.modulus, res.max_stress, res.strain_at_failure])

    args = tuple(jnp.float64(v) for v in (binder["A"], binder["B"], binder["stf"], 1.0, 1.0))
    jac = np.stack([np.asarray(g) for g in jax.jacfwd(figures, argnums=(0, 1, 2, 3, 4))(*args)], axis=1)
    assert np.all(np.isfinite(jac))
    assert np.all(jac[0, [0, 1, 3, 4]] > 0)  # a stiffer binder, more bonds, wider bridges: stiffer coating


@pytest.mark.slow
def test_gradient_finite_after_a_3d_bending_sample_comes_apart():
    """A narrow surrogate (w = 0.01) on a small 3D bending sample, loaded until it comes apart:
    loose fragments drift off, and a tangent solve on them can give NaN derivatives if they are not
    treated. A sample that has come apart carries no load near these parameters, so its points'
    load derivatives are 0, and the peak's A derivative is the peak over A (every force scales
    with A)."""
    packing = cj.pack(3, (20, 5, 5), seed=0)

    def max_stress(A):
        # (Load steps of 0.3 stf: this sample fails after about 300 of them, not 1 000.)
        return cj.bending(packing, cj.Binder(A, 29.0, 0.41), smooth=0.01, zone=6.0, support=3.0,
                          solver_options=cj.QuasiStatic(step=0.3, force_tol=1e-6)).max_stress

    with warnings.catch_warnings():  # loose fragments after failure: reported, expected here
        warnings.simplefilter("ignore", RuntimeWarning)
        value, grad = jax.value_and_grad(max_stress)(jnp.float64(15.5))
    assert np.isfinite(float(grad))
    assert float(grad) == pytest.approx(float(value) / 15.5, rel=1e-6)
