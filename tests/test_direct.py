"""The direct (band Cholesky or sparse LU) preconditioner: its matrix, its factors, the host
loop that owns them, and runs that agree with CG's."""
import gc
import types
import weakref

import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from coatjax.solvers import direct, newton, quasistatic
from test_newton import _scene


def test_assembled_matrix_is_the_masked_pair_hessian(small_3d):
    scene = _scene(small_3d, True, "bridge")
    rng = np.random.default_rng(2)
    x = 0.02 * jnp.asarray(rng.standard_normal(scene.x0.shape))  # displacements
    hessian = newton.pair_hessian(x, jnp.ones(scene.bond_i.shape), scene)
    free = np.ones(scene.x0.shape)
    free[:7] = 0.0
    k = direct.assemble(hessian.i, hessian.j, hessian.n, hessian.k, hessian.f_over_d, free)
    v = rng.standard_normal(scene.x0.shape)
    # The positive stand-in of H on the free components, identity on the held ones.
    positive = newton.PairHessian(hessian.i, hessian.j, hessian.n, jnp.abs(hessian.k), jnp.abs(hessian.f_over_d))
    expected = np.asarray(positive.matvec(jnp.asarray(v * free))) * free + (1 - free) * v
    got = (k @ v.reshape(-1)).reshape(v.shape)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(got, expected, atol=1e-8 * scale)
    np.testing.assert_allclose((k - k.T).toarray(), 0.0, atol=1e-12 * scale)


@pytest.mark.parametrize("dim", [2, 3])
def test_host_product_is_the_masked_pair_hessian(dim, small_2d, small_3d):
    """The host CG's compiled Hessian product against the traced one (``newton.PairHessian``),
    with compressed bridges (negative ``f/d``) and held components."""
    scene = _scene(small_2d if dim == 2 else small_3d, True, "bridge")
    rng = np.random.default_rng(3)
    x = 0.05 * jnp.asarray(rng.standard_normal(scene.x0.shape))
    hessian = newton.pair_hessian(x, jnp.ones(scene.bond_i.shape), scene)
    assert (np.asarray(hessian.f_over_d) < 0).any() and (np.asarray(hessian.f_over_d) > 0).any()
    free = np.ones(scene.x0.shape)
    free[:4] = 0.0
    free[9, 0] = 0.0
    v = rng.standard_normal(scene.x0.shape)
    i, j = np.asarray(hessian.i), np.asarray(hessian.j)
    pattern = direct._Pattern(i, j, *free.shape)
    take = lambda a: np.ascontiguousarray(np.asarray(a)[pattern.take])
    got = direct._masked_product(v, free, pattern, take(hessian.n), take(hessian.k), take(hessian.f_over_d), 0.25)
    expected = np.asarray(hessian.matvec(jnp.asarray(v * free))) * free + 0.25 * v
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def test_band_takes_the_narrower_of_the_packings_order_and_rcm(small_3d):
    """Packings are numbered along their longest axis; the band keeps that order where it is
    narrower than reverse Cuthill-McKee's, and takes RCM's where the numbers are shuffled."""
    from coatjax.bonds import find_bonds

    assert np.all(np.diff(small_3d.positions[:, np.argmax(small_3d.box)]) >= 0)
    bonds = find_bonds(small_3d.positions, small_3d.radii, small_3d.box, 1.0)
    i, j, n = np.asarray(bonds.i), np.asarray(bonds.j), small_3d.n
    own = direct._Pattern(i, j, n, 3)
    np.testing.assert_array_equal(own.order, np.arange(3 * n))
    renumber = np.random.default_rng(4).permutation(n)
    shuffled = direct._Pattern(renumber[i], renumber[j], n, 3)
    assert not np.array_equal(shuffled.order, np.arange(3 * n))
    assert own.bandwidth <= shuffled.bandwidth < 3 * direct._particle_bandwidth(np.arange(n), renumber[i], renumber[j])


def test_band_and_sparse_lu_factors_solve_the_assembled_matrix(small_3d, monkeypatch):
    scene = _scene(small_3d, True, "bridge")
    x = 0.02 * jnp.asarray(np.random.default_rng(5).standard_normal(scene.x0.shape))
    hessian = newton.pair_hessian(x, jnp.ones(scene.bond_i.shape), scene)
    i, j = np.asarray(hessian.i), np.asarray(hessian.j)
    free = np.ones(scene.x0.shape)
    free[:5] = 0.0
    k = direct.assemble(i, j, hessian.n, hessian.k, hessian.f_over_d, free)
    pattern = direct._Pattern(i, j, *free.shape)
    # The ordering is a permutation of the components, and every entry of the matrix lies in the band.
    assert np.array_equal(np.sort(pattern.order), np.arange(pattern.size))
    rank = np.argsort(pattern.order)
    coo = k.tocoo()
    assert np.abs(rank[coo.row] - rank[coo.col]).max() == pattern.bandwidth < pattern.size // 4
    assert pattern.banded  # a thin sample
    b = np.random.default_rng(6).standard_normal(pattern.size)
    band, lu = direct.factorise(k, pattern), direct.sparse_linalg.splu(k.tocsc())
    assert isinstance(band, direct._BandCholesky) and band.factor.dtype == np.float32
    np.testing.assert_allclose(k @ lu.solve(b), b, atol=1e-8 * np.abs(b).max())
    # The band factor is kept in float32: it solves to that precision (a misplaced entry would
    # leave an error of order one), and as CG's preconditioner it still reaches 1e-10 at once.
    np.testing.assert_allclose(k @ band.solve(b), b, atol=1e-3 * np.abs(b).max())
    x, its = newton.pcg(lambda v: k @ v, b, band.solve, 1e-10, 50, xp=np, while_loop=newton.host_while)
    assert its <= 3, its
    np.testing.assert_allclose(k @ x, b, atol=1e-9 * np.abs(b).max())
    # Where the band would be wide, or not definite in round-off, SuperLU takes it.
    monkeypatch.setattr(pattern, "banded", False)
    assert isinstance(direct.factorise(k, pattern), direct.sparse_linalg.SuperLU)
    monkeypatch.setattr(pattern, "banded", True)
    indefinite = k.copy()
    indefinite.data[pattern.diagonal[-1]] = -1.0
    factor = direct.factorise(indefinite, pattern)
    assert isinstance(factor, direct.sparse_linalg.SuperLU)
    np.testing.assert_allclose(indefinite @ factor.solve(b), b, atol=1e-6 * np.abs(b).max())
    assert not pattern.banded  # the run's later factors go to SuperLU too


def test_host_solver_solves_and_renews_its_factor(small_2d):
    scene = _scene(small_2d, False, "bridge")
    x = scene.x0 * 0.001  # displacements: every bridge stretched: H positive definite (up to floppy modes)
    hessian = newton.pair_hessian(x, jnp.ones(scene.bond_i.shape), scene)
    free = jnp.ones(scene.x0.shape).at[:4].set(0.0)
    b = jnp.asarray(np.random.default_rng(4).standard_normal(scene.x0.shape)) * free
    solver = direct.HostSolver()
    p, its = solver.solve(hessian, free, b, 1e-10, 100)
    assert solver.factorisations == 1 and its <= 3  # its own Hessian: (nearly) exact
    hvp, _ = newton._masked_system(hessian, free, scene)
    np.testing.assert_allclose(np.asarray(hvp(jnp.asarray(p))), np.asarray(b), atol=1e-8 * float(jnp.abs(b).max()))
    # A factor of another Hessian preconditions worse; past REFACTOR_AFTER iterations it is
    # renewed at the next solve (and the old one let go).
    first = weakref.ref(solver.factor)
    other = newton.pair_hessian(x * 1.05, jnp.ones(scene.bond_i.shape).at[::3].set(0.0), scene)
    _, its_other = solver.solve(other, free, b, 1e-10, 200)
    assert solver.factorisations == 1 and its_other > direct.REFACTOR_AFTER
    _, its_renewed = solver.solve(other, free, b, 1e-10, 200)
    gc.collect()
    assert solver.factorisations == 2 and its_renewed < its_other and first() is None
    # Nothing outside the solver holds a factor: dropping it frees it.
    second = weakref.ref(solver.factor)
    del solver
    gc.collect()
    assert second() is None


def test_a_run_on_the_direct_solver_keeps_no_host_state(small_2d, monkeypatch):
    """A run on the host loop solves with one ``HostSolver``, which makes the pattern of the run's
    pairs once for all its solves (the initial tangent's, several here as the supports let go, and
    the loading loop's); every solver goes with the run: no module of the engine holds factors
    between runs."""
    made, patterns, tangent_solves = [], [], []
    host_solver, pattern = direct.HostSolver, direct._Pattern

    class Tracked(host_solver):
        def __init__(self):
            super().__init__()
            made.append(weakref.ref(self))

    class Counted(pattern):
        def __init__(self, *args):
            super().__init__(*args)
            patterns.append(1)

    tangent = quasistatic._initial_tangent
    monkeypatch.setattr(direct, "HostSolver", Tracked)
    monkeypatch.setattr(direct, "_Pattern", Counted)
    monkeypatch.setattr(quasistatic, "_initial_tangent", lambda *a: tangent_solves.append(1) or tangent(*a))
    binder = cj.binder_from_table("zhu", 58)
    result = cj.bending(small_2d, binder, solver_options=quasistatic.QuasiStatic(linear_solver="direct"))
    gc.collect()
    assert result.failed and len(tangent_solves) > 1
    assert made and len(patterns) == 1
    assert all(ref() is None for ref in made)


def test_direct_and_iterative_runs_agree(small_2d):
    binder = cj.binder_from_table("zhu", 58)
    # At a force tolerance well below the default's, so that the linear solvers, not where each
    # Newton iteration happens to stop, decide the agreement.
    runs = {solver: cj.tension(small_2d, binder, rn=1.0,
                               solver_options=quasistatic.QuasiStatic(linear_solver=solver, force_tol=1e-6))
            for solver in ("direct", "iterative")}
    a, b = runs["direct"], runs["iterative"]
    assert a.info["broken"] > 0
    assert a.info["solver_stats"]["cg_steps"] < b.info["solver_stats"]["cg_steps"]
    for name in ("modulus", "max_stress", "strain_at_failure"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-6), name


def test_auto_picks_direct_only_for_large_single_runs_on_the_cpu(small_2d, monkeypatch):
    auto = lambda scene, batched=False: quasistatic.resolved(quasistatic.QuasiStatic(), scene, batched).linear_solver
    scene = _scene(small_2d, False, "bridge")
    assert scene.x0.size < quasistatic.DIRECT_FROM and auto(scene) == "iterative"
    hard, smooth = types.SimpleNamespace(smooth=False), types.SimpleNamespace(smooth=True)
    large = types.SimpleNamespace(x0=np.zeros((quasistatic.DIRECT_FROM // 2, 2)), structure=hard)
    batch = types.SimpleNamespace(x0=np.zeros((3, quasistatic.DIRECT_FROM, 2)), structure=hard)
    # The smooth model's tight tolerances make the direct solver pay from smaller samples.
    assert quasistatic.DIRECT_FROM_SMOOTH < quasistatic.DIRECT_FROM
    mid = np.zeros((-(-quasistatic.DIRECT_FROM_SMOOTH // 2), 2))  # just over the smooth threshold
    mid_hard, mid_smooth = (types.SimpleNamespace(x0=mid, structure=s) for s in (hard, smooth))
    for backend, solver in (("cpu", "direct"), ("gpu", "iterative"), ("tpu", "iterative")):
        monkeypatch.setattr(quasistatic.jax, "default_backend", lambda: backend)
        assert auto(large) == solver, backend
        assert auto(mid_smooth) == solver and auto(mid_hard) == "iterative", backend
        assert auto(batch, batched=True) == "iterative", backend  # a host loop runs one run at a time
    explicit = quasistatic.QuasiStatic(linear_solver="iterative")
    assert quasistatic.resolved(explicit, batch, batched=True) is explicit
    with pytest.raises(ValueError, match="linear_solver='direct'.*vmapped batch"):
        quasistatic.resolved(quasistatic.QuasiStatic(linear_solver="direct"), batch, batched=True)
    with pytest.raises(ValueError, match="linear_solver"):
        quasistatic.QuasiStatic(linear_solver="lu")
