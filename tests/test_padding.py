"""Padded bond and contact arrays: padding changes no result, and a new rn compiles nothing."""
import collections
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from coatjax import loading
from coatjax import scene as scene_lib
from coatjax.solvers import dynamics, newton, quasistatic, sensitivity

BINDER = cj.binder_from_table("zhu", 58)


@pytest.fixture(scope="module")
def packing():
    return cj.pack(dim=2, size=(24, 8), pvc=0.63, seed=0)


def _scene(packing, capacity=None, rn=1.0, contact=True, compression="bridge", smooth=False):
    n, dim = packing.positions.shape
    structure = scene_lib.Structure(dim=dim, contact=contact, compression=compression, smooth=smooth)
    return scene_lib.build_scene(packing, BINDER, rn=rn, rb=1.0, C=1e4, prescribed=np.zeros((n, dim), bool),
                                 drive=np.zeros((n, dim)), support=np.zeros(n, bool), structure=structure,
                                 width=0.1 if smooth else 0.0, capacity=capacity, contact_skin=1.5)


def test_bucket_sizes_bound_the_overhead_and_are_shared():
    assert scene_lib.bucket(0) == (0, 0)
    for m in range(1, 3000):
        size, below = scene_lib.bucket(m)
        assert below < m <= size <= 1.25 * m
        assert scene_lib.bucket(below + 1)[0] == size  # every count in (below, size] shares it


def test_capacity_is_checked(packing):
    m = _scene(packing).n_bonds
    with pytest.raises(ValueError, match=f"capacity.*{m}"):
        _scene(packing, capacity=m - 1)
    assert _scene(packing, capacity=m).bond_i.shape == (m,)


@pytest.mark.parametrize("contact,compression,smooth", [(True, "bridge", False), (False, "literal", False),
                                                        (True, "bridge", True)])
def test_padded_slots_contribute_exactly_nothing(packing, contact, compression, smooth):
    # rn = 0.6 below the skin of 1.5: the contact list also holds pairs that are not bonds.
    tight = _scene(packing, rn=0.6, contact=contact, compression=compression, smooth=smooth)
    m = tight.n_bonds
    tight = _scene(packing, capacity=m, rn=0.6, contact=contact, compression=compression, smooth=smooth)
    padded = _scene(packing, capacity=2 * m, rn=0.6, contact=contact, compression=compression, smooth=smooth)
    assert padded.bond_i.shape == (2 * m,) and padded.n_bonds == m
    np.testing.assert_array_equal(np.asarray(padded.bond_mask), np.repeat([1.0, 0.0], m))
    np.testing.assert_array_equal(np.asarray(padded.bond_i[m:]), np.asarray(padded.bond_j[m:]))  # self-pairs
    if contact:
        # The Scene invariant, padding included: one Hessian block per pair.
        np.testing.assert_array_equal(np.asarray(padded.contact_i[:2 * m]), np.asarray(padded.bond_i))
        np.testing.assert_array_equal(np.asarray(padded.contact_j[:2 * m]), np.asarray(padded.bond_j))
        np.testing.assert_array_equal(np.asarray(padded.contact_mask[:2 * m]), np.asarray(padded.bond_mask))
        assert int(np.sum(np.asarray(padded.contact_mask))) == int(np.sum(np.asarray(tight.contact_mask))) > m
    rng = np.random.default_rng(0)
    x = 0.05 * jnp.asarray(rng.standard_normal(tight.x0.shape))  # displacements: stretched, squeezed, overlapping
    alive = jnp.asarray((rng.random(m) > 0.2).astype(float))
    # Padding weighted 1 on purpose: the mask, not alive, must silence it.
    alive_padded = jnp.concatenate([alive, jnp.ones(m)])
    if smooth:
        kappa = 0.5 * float(tight.stf) * jnp.asarray(rng.random(m))
        tight = dataclasses.replace(tight, kappa=kappa)
        padded = dataclasses.replace(padded, kappa=jnp.concatenate([kappa, jnp.full(m, 5.0)]))
    e_t, e_p = (float(scene_lib.energy(x, a, s)) for a, s in ((alive, tight), (alive_padded, padded)))
    assert e_t > 0 and e_p == pytest.approx(e_t, rel=1e-12)
    grad = jax.grad(scene_lib.energy)
    g_t, g_p = grad(x, alive, tight), grad(x, alive_padded, padded)
    np.testing.assert_allclose(np.asarray(g_p), np.asarray(g_t), rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(g_t))))
    v = jnp.asarray(rng.standard_normal(x.shape))
    hv_t = newton.pair_hessian(x, alive, tight).matvec(v)
    hv_p = newton.pair_hessian(x, alive_padded, padded).matvec(v)
    scale = float(jnp.max(jnp.abs(hv_t)))
    np.testing.assert_allclose(np.asarray(hv_p), np.asarray(hv_t), rtol=0, atol=1e-12 * scale)
    # jvp of the gradient through the padded self-pairs (d = 0): finite, and the same.
    jv = jax.jvp(lambda y: grad(y, alive_padded, padded), (x,), (v,))[1]
    assert np.all(np.isfinite(np.asarray(jv)))
    np.testing.assert_allclose(np.asarray(jv), np.asarray(hv_t), rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(np.asarray(newton.hessian_diagonal(x, alive_padded, padded)),
                               np.asarray(newton.hessian_diagonal(x, alive, tight)), rtol=1e-12)
    eps = np.asarray(scene_lib.strains(x, padded))
    np.testing.assert_array_equal(eps[m:], 0.0)
    np.testing.assert_allclose(eps[:m], np.asarray(scene_lib.strains(x, tight)), rtol=1e-14)
    assert float(scene_lib.bond_stiffness_bound(padded)) == float(scene_lib.bond_stiffness_bound(tight))
    np.testing.assert_allclose(dynamics._pair_stiffness_bound(padded), dynamics._pair_stiffness_bound(tight),
                               rtol=1e-14)
    if smooth:
        theta = jnp.asarray([float(BINDER.A), float(BINDER.B), float(BINDER.stf), 0.6, 1.0])
        w = sensitivity.bond_weights(padded, theta)
        dw = jax.jacfwd(sensitivity.bond_weights, argnums=1)(padded, theta)
        np.testing.assert_array_equal(np.asarray(w[m:]), 0.0)
        np.testing.assert_array_equal(np.asarray(dw[m:]), 0.0)


def _with_capacity(monkeypatch, factor):
    """Make ``run_test`` build its scene with ``capacity = factor * M``."""
    build = scene_lib.build_scene
    built = []

    def padded(*args, **kwargs):
        kwargs.pop("capacity", None)
        m = build(*args, **kwargs).n_bonds
        built.append(build(*args, capacity=factor * m, **kwargs))
        return built[-1]

    monkeypatch.setattr(loading.scene_lib, "build_scene", padded)
    return built


def _run(monkeypatch, factor, test, **kwargs):
    with monkeypatch.context() as patch:
        built = _with_capacity(patch, factor)
        result = test(**kwargs)
    assert built[-1].bond_i.shape[0] == factor * result.info["bonds"]
    return result


def _same(a, b, rtol=1e-9):
    figures = {name: abs(getattr(b, name) / getattr(a, name) - 1) for name in ("modulus", "max_stress",
                                                                                "strain_at_failure")}
    print(a.test, a.options["smooth"], a.options["solver"], "relative changes:",
          ", ".join(f"{k} {v:.1e}" for k, v in figures.items()))
    for name, change in figures.items():
        assert change <= rtol, name
    assert a.stress.shape == b.stress.shape
    np.testing.assert_allclose(b.strain, a.strain, rtol=rtol, atol=0)
    # Up to the peak the curves agree to round-off. After a breakage cascade the network is
    # nearly unstable and an equilibrium is only defined to the solver's force tolerance (1e-6 of
    # a bridge's strength): the round-off of sums over arrays of other lengths then shows at ~1e-8.
    upto = int(np.argmax(a.stress)) + 1
    peak = np.abs(a.stress).max()
    print(f"  curve: {np.max(np.abs(b.stress[:upto] - a.stress[:upto])) / peak:.1e} of the peak up to it, "
          f"{np.max(np.abs(b.stress - a.stress)) / peak:.1e} overall")
    np.testing.assert_allclose(b.stress[:upto], a.stress[:upto], rtol=rtol, atol=rtol * peak)
    np.testing.assert_allclose(b.stress, a.stress, rtol=0, atol=1e-6 * peak)
    for key in ("bonds", "broken", "contact_pairs"):
        assert b.info[key] == a.info[key], key
    np.testing.assert_array_equal(b.bonds, a.bonds)
    # alive: 0/1 in the hard model; in the smooth one a survival, which a final state's round-off moves.
    print(f"  alive: {np.max(np.abs(b.alive - a.alive)):.1e} at most")
    np.testing.assert_allclose(b.alive, a.alive, rtol=0, atol=1e-12)


@pytest.mark.parametrize("smooth", [None, 0.1])
@pytest.mark.parametrize("test", ["tension", "bending"])
def test_results_do_not_depend_on_the_capacity(packing, monkeypatch, test, smooth):
    # The smooth runs solve each equilibrium more tightly than the default: each step starts from the
    # last one's history, so differences at the level of the force tolerance (which round-off of sums
    # over arrays of another length can tip) add up over its thousands of steps: with the default,
    # smooth bending agrees only to 1e-7 (3e-9 on the peak, 8e-8 on the curve before it).
    options = quasistatic.QuasiStatic() if smooth is None else quasistatic.QuasiStatic(force_tol=1e-9)
    fn = functools.partial(getattr(cj, test), packing, BINDER, rn=1.0, smooth=smooth, solver_options=options,
                           **(dict(support=2.0, zone=8.0) if test == "bending" else {}))
    tight, padded = _run(monkeypatch, 1, fn), _run(monkeypatch, 2, fn)
    assert tight.info["broken"] > 0 and tight.bonds.shape == (tight.info["bonds"], 2)
    assert tight.alive.shape == (tight.info["bonds"],)
    _same(tight, padded)


def test_dynamics_does_not_depend_on_the_capacity(packing, monkeypatch):
    fn = functools.partial(cj.tension, packing, BINDER, rn=1.0, solver="dynamics", max_strain=0.004,
                           solver_options=dynamics.Dynamics(rate=0.05))
    tight, padded = _run(monkeypatch, 1, fn), _run(monkeypatch, 2, fn)
    assert tight.info["broken"] > 0
    _same(tight, padded)


def _compiles(run):
    """Number of XLA compilations while ``run()`` runs (every jit, eager ops included). A program
    loaded from JAX's persistent compilation cache (the test session keeps one, ``conftest``)
    counts too: it is a program the run needed anew."""
    count = collections.Counter()

    def listener(event, _seconds, **_):
        count[event] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        run()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    return sum(v for k, v in count.items() if "backend_compile" in k or "cache_retrieval" in k)


SOLVER_JITS = (quasistatic._equilibrium, quasistatic._iterative_tangent, quasistatic._tangent_of,
               quasistatic._host_start, quasistatic._host_settle, quasistatic._settle_or_decide, newton._step_on_host,
               sensitivity._tangent_and_gradient, sensitivity._sensitivities, sensitivity._host_tangent_rhs,
               sensitivity._host_tangent_finish)


@pytest.mark.parametrize("smooth", [None, 0.1])
def test_a_new_rn_in_the_same_bucket_compiles_nothing(packing, smooth):
    assert _scene(packing, rn=1.0).bond_i.shape == _scene(packing, rn=1.02).bond_i.shape
    assert _scene(packing, rn=1.0).n_bonds != _scene(packing, rn=1.02).n_bonds
    if smooth is None:
        run = lambda rn: cj.tension(packing, BINDER, rn=rn)
    else:  # the gradient: a run with sensitivities (every jitted function of the smooth solver), to
        # a third of the failure strain: the programs are those of the whole run, in less time
        run = lambda rn: jax.grad(lambda r: cj.tension(packing, BINDER, rn=r, smooth=smooth,
                                                       max_strain=0.004).max_stress)(rn)
    first = run(1.0)
    caches = [f._cache_size() for f in SOLVER_JITS]
    second = []
    compiles = _compiles(lambda: second.append(run(1.02)))
    assert [f._cache_size() for f in SOLVER_JITS] == caches
    if smooth is None:
        assert compiles == 0
    # (The smooth run is held to the solver's programs only: its summary figures, padded to their
    # curve length's bucket, compile again where a new rn moves the curve into another bucket.)
    if smooth is None:
        assert second[0].info["bonds"] != first.info["bonds"]
    else:
        assert np.isfinite(float(second[0])) and float(second[0]) != float(first)
