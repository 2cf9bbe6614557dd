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


def test_band_width_bounds_the_host_solvers_band(small_3d):
    """``auto``'s width is the band's in the packing's own order, which the solver's band
    (the narrower of that order and RCM's) never exceeds."""
    scene = _scene(small_3d, True, "bridge")
    hessian = newton.pair_hessian(jnp.zeros_like(scene.x0), jnp.ones(scene.bond_i.shape), scene)
    pattern = direct._Pattern(np.asarray(hessian.i), np.asarray(hessian.j), *scene.x0.shape)
    width = quasistatic.band_width(scene)
    assert pattern.bandwidth + 1 <= width
    rank = np.arange(scene.n)
    own = direct._particle_bandwidth(rank, np.asarray(hessian.i), np.asarray(hessian.j))
    assert width == 3 * (own + 1)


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
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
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


def test_direct_multigrid_and_iterative_runs_agree(small_2d, monkeypatch):
    hierarchies = []
    made = direct.AlgebraicMultigrid.__init__
    monkeypatch.setattr(direct.AlgebraicMultigrid, "__init__", lambda self, *a: hierarchies.append(1) or made(self, *a))
    binder = cj.binder_from_table("zhu", 58)
    # At a force tolerance well below the default's, so that the linear solvers, not where each
    # Newton iteration happens to stop, decide the agreement.
    runs = {solver: cj.tension(small_2d, binder, rn=1.0,
                               solver_options=quasistatic.QuasiStatic(linear_solver=solver, force_tol=1e-6))
            for solver in ("direct", "amg", "iterative")}
    assert hierarchies  # the "amg" run did solve by multigrid
    a = runs["direct"]
    assert a.info["broken"] > 0
    assert a.info["solver_stats"]["cg_steps"] < runs["iterative"].info["solver_stats"]["cg_steps"]
    for other in ("amg", "iterative"):
        for name in ("modulus", "max_stress", "strain_at_failure"):
            assert getattr(a, name) == pytest.approx(getattr(runs[other], name), rel=1e-6), (other, name)


def test_auto_picks_direct_only_for_large_single_runs_on_the_cpu(small_2d, monkeypatch):
    auto = lambda scene, batched=False: quasistatic.resolved(quasistatic.QuasiStatic(), scene, batched).linear_solver
    scene = _scene(small_2d, False, "bridge")
    assert scene.x0.size < quasistatic.DIRECT_FROM and auto(scene) == "iterative"
    hard, smooth = (types.SimpleNamespace(smooth=s, contact=False) for s in (False, True))
    near = dict(bond_i=np.arange(4), bond_j=np.arange(4) + 1)  # neighbours in the packing's order: a narrow band
    large = types.SimpleNamespace(x0=np.zeros((quasistatic.DIRECT_FROM // 2, 2)), structure=hard, **near)
    batch = types.SimpleNamespace(x0=np.zeros((3, quasistatic.DIRECT_FROM, 2)), structure=hard, **near)
    # The smooth model's tight tolerances make the direct solver pay from smaller samples.
    assert quasistatic.DIRECT_FROM_SMOOTH < quasistatic.DIRECT_FROM
    mid = np.zeros((-(-quasistatic.DIRECT_FROM_SMOOTH // 2), 2))  # just over the smooth threshold
    mid_hard, mid_smooth = (types.SimpleNamespace(x0=mid, structure=s, **near) for s in (hard, smooth))
    for backend, solver in (("cpu", "direct"), ("gpu", "iterative"), ("tpu", "iterative")):
        monkeypatch.setattr(quasistatic.jax, "default_backend", lambda: backend)
        assert auto(large) == solver, backend
        assert auto(mid_smooth) == solver and auto(mid_hard) == "iterative", backend
        assert auto(batch, batched=True) == "iterative", backend  # a host loop runs one run at a time
    explicit = quasistatic.QuasiStatic(linear_solver="iterative")
    assert quasistatic.resolved(explicit, batch, batched=True) is explicit
    for host in ("direct", "amg"):
        with pytest.raises(ValueError, match=f"linear_solver='{host}'.*vmapped batch"):
            quasistatic.resolved(quasistatic.QuasiStatic(linear_solver=host), batch, batched=True)
    # A band wider than AMG_FROM_WIDTH (a pair from the first particle to the last) takes multigrid.
    monkeypatch.setattr(quasistatic.jax, "default_backend", lambda: "cpu")
    n = large.x0.shape[0]
    assert quasistatic.band_width(large) == 2 * 2
    wide = types.SimpleNamespace(x0=large.x0, structure=hard, bond_i=np.array([0, 0]), bond_j=np.array([1, n - 1]))
    assert quasistatic.band_width(wide) == 2 * n
    monkeypatch.setattr(quasistatic, "AMG_FROM_WIDTH", quasistatic.band_width(wide) - 1)
    assert auto(wide) == "amg" and auto(large) == "direct"
    assert auto(types.SimpleNamespace(x0=np.zeros((3, n, 2)), structure=hard, bond_i=wide.bond_i,
                                      bond_j=wide.bond_j), batched=True) == "iterative"
    with pytest.raises(ValueError, match="linear_solver"):
        quasistatic.QuasiStatic(linear_solver="lu")


def _lattice_system(side, seed=0):
    """A jittered simple cubic lattice (spacing 2.05, unit spheres) bonded to its face and edge
    neighbours, stiffness ``1 / gap`` along each bond, the first layer held: the matrix
    ``assemble`` makes for it, the free mask, the positions and a right-hand side."""
    from scipy.spatial import cKDTree

    g = np.arange(side) * 2.05
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    x += np.random.default_rng(seed).uniform(-0.01, 0.01, x.shape)
    pairs = cKDTree(x).query_pairs(2.05 * 1.5, output_type="ndarray")
    i, j = pairs.min(axis=1), pairs.max(axis=1)
    d = x[j] - x[i]
    dist = np.linalg.norm(d, axis=1)
    free = np.ones(x.shape)
    free[x[:, 0] < 1.0] = 0.0
    matrix = direct.assemble(i, j, d / dist[:, None], 1.0 / (dist - 2.0), np.zeros(i.size), free)
    b = np.random.default_rng(seed + 1).standard_normal(x.size) * free.reshape(-1)
    return matrix, free, x, b


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_modes_span_the_null_space_of_an_unloaded_network(dim, small_2d, small_3d):
    """Unloaded (no bridge force), the pair blocks are ``k n n^T``: every rigid translation and
    rotation leaves each pair's length unchanged, so it is in the null space of the free
    Hessian, up to the matrix's 1e-10 diagonal shift."""
    scene = _scene(small_2d if dim == 2 else small_3d, False, "bridge")
    hessian = newton.pair_hessian(jnp.zeros_like(scene.x0), jnp.ones(scene.bond_i.shape), scene)
    matrix = direct.assemble(hessian.i, hessian.j, hessian.n, hessian.k, hessian.f_over_d, np.ones(scene.x0.shape))
    modes = direct.rigid_modes(scene.x0)
    assert modes.shape == (scene.x0.size, dim * (dim + 1) // 2)
    assert np.linalg.matrix_rank(modes) == modes.shape[1]
    scale = abs(matrix).max()
    residual = np.abs(matrix @ modes).max(axis=0) / np.abs(modes).max(axis=0)
    assert residual.max() < 1e-8 * scale
    # A displacement that is not rigid is not in it.
    bend = np.zeros(scene.x0.shape)
    bend[:, 1] = (np.asarray(scene.x0)[:, 0] - float(scene.x0[:, 0].mean())) ** 2
    assert np.abs(matrix @ bend.reshape(-1)).max() > 1e-3 * scale * np.abs(bend).max() / float(scene.x0[:, 0].ptp())


def test_multigrid_preconditions_cg_to_the_factors_answer():
    matrix, free, x, b = _lattice_system(6)
    pattern_free = free.reshape(-1)
    exact = direct.sparse_linalg.spsolve(matrix.tocsc(), b)
    amg = direct.AlgebraicMultigrid(matrix, direct.rigid_modes(x))
    # One V-cycle is symmetric (CG needs it) and near the inverse on the smooth modes.
    u, v = (np.random.default_rng(s).standard_normal(b.size) * pattern_free for s in (5, 6))
    assert u @ amg.solve(v) == pytest.approx(v @ amg.solve(u), rel=1e-10)
    p, its = newton.pcg(lambda q: matrix @ q, b, amg.solve, 1e-10, 200, xp=np, while_loop=newton.host_while)
    np.testing.assert_allclose(p, exact, rtol=0, atol=1e-8 * np.abs(exact).max())
    assert 1 < int(its) < 40


def test_multigrid_iterations_do_not_grow_with_size():
    """The reason for multigrid: CG's iterations to a fixed relative residual stay nearly flat as
    the lattice grows 13-fold, where Jacobi-preconditioned CG's grow with its side."""
    counts = {}
    for side in (6, 14):
        matrix, free, x, b = _lattice_system(side)
        amg = direct.AlgebraicMultigrid(matrix, direct.rigid_modes(x))
        jacobi = 1.0 / matrix.diagonal()
        solve = lambda pre: int(newton.pcg(lambda q: matrix @ q, b, pre, 1e-6, 2000, xp=np,
                                           while_loop=newton.host_while)[1])
        counts[side] = solve(amg.solve), solve(lambda r: jacobi * r)
    (amg_small, jacobi_small), (amg_large, jacobi_large) = counts[6], counts[14]
    assert amg_large <= amg_small + 4, counts
    assert jacobi_large > 1.5 * jacobi_small, counts


def test_host_solver_with_multigrid_solves_and_renews(small_3d, monkeypatch):
    scene = _scene(small_3d, False, "bridge")
    x = scene.x0 * 0.001
    hessian = newton.pair_hessian(x, jnp.ones(scene.bond_i.shape), scene)
    free = jnp.ones(scene.x0.shape).at[:6].set(0.0)
    b = jnp.asarray(np.random.default_rng(4).standard_normal(scene.x0.shape)) * free
    solver = direct.HostSolver("amg", positions=scene.x0)
    p, its = solver.solve(hessian, free, b, 1e-10, 500)
    assert isinstance(solver.factor, direct.AlgebraicMultigrid) and solver.factorisations == 1 and its > 1
    hvp, _ = newton._masked_system(hessian, free, scene)
    np.testing.assert_allclose(np.asarray(hvp(jnp.asarray(p))), np.asarray(b), atol=1e-8 * float(jnp.abs(b).max()))
    # Past RENEW_AMG_AFTER iterations the hierarchy is rebuilt at the next solve, not before.
    assert solver.renew_after == direct.RENEW_AMG_AFTER and solver.stale == (its > direct.RENEW_AMG_AFTER)
    solver.stale, solver.renew_after = False, its
    solver.solve(hessian, free, b, 1e-10, 500)
    assert solver.factorisations == 1 and not solver.stale
    solver.renew_after = its - 1
    solver.solve(hessian, free, b, 1e-10, 500)
    assert solver.factorisations == 1 and solver.stale
    solver.solve(hessian, free, b, 1e-10, 500)
    assert solver.factorisations == 2
    with pytest.raises(ValueError, match="preconditioner"):
        direct.HostSolver("ilu")
    with pytest.raises(ValueError, match="positions"):
        direct.HostSolver("amg")
    with pytest.raises(ValueError, match="positions must be"):
        direct.HostSolver("amg", positions=np.zeros(12))
    with pytest.raises(ValueError, match="components"):
        direct.HostSolver("amg", positions=scene.x0[:-1]).solve(hessian, free, b, 1e-10, 500)



@pytest.mark.parametrize("dim", [2, 3])
def test_pattern_of_lone_particles_padding_and_repeated_pairs(dim):
    """The block-level pattern against a dense assembly: particles without pairs keep only their
    diagonal, padded self-pairs are left out, a pair listed twice (or both ways) adds twice."""
    rng = np.random.default_rng(8)
    n, lone = 40, 5
    i = rng.integers(0, n - lone, 120)
    j = (i + rng.integers(1, 9, 120)) % (n - lone)
    i, j = np.concatenate([i, j[:10], [0, 0, 0]]), np.concatenate([j, i[:10], [0, 0, 0]])  # repeats, padding
    pattern = direct._Pattern(i, j, n, dim)
    assert pattern.i.size == i.size - 3
    m = pattern.i.size
    nv = rng.standard_normal((m, dim))
    nv /= np.linalg.norm(nv, axis=1, keepdims=True)
    k, fod = rng.uniform(1.0, 2.0, m), rng.uniform(-0.3, 0.3, m)
    free = (rng.uniform(size=n * dim) > 0.2).astype(float)
    matrix = pattern.matrix(nv, k, fod, free)
    expected = np.zeros((n * dim, n * dim))
    D = free.reshape(n, dim)
    for p, (a, b) in enumerate(zip(pattern.i, pattern.j)):
        block = (k[p] - fod[p]) * np.outer(nv[p], nv[p]) + fod[p] * np.eye(dim)
        for r, c, sign in ((a, a, 1), (b, b, 1), (a, b, -1), (b, a, -1)):
            expected[r * dim:(r + 1) * dim, c * dim:(c + 1) * dim] += sign * D[r][:, None] * block * D[c][None, :]
    np.testing.assert_allclose(matrix.toarray(), expected, rtol=1e-13, atol=1e-13 * np.abs(expected).max())
    blocks = {(a, b) for a, b in zip(pattern.i, pattern.j)} | {(b, a) for a, b in zip(pattern.i, pattern.j)}
    blocks |= {(a, a) for a, _ in blocks}
    assert matrix.nnz == dim * dim * len(blocks) + dim * lone and matrix.has_sorted_indices
    for c in range(n * dim):  # every column's diagonal entry, where ``diagonal`` says
        s = pattern.diagonal[c]
        assert matrix.indptr[c] <= s < matrix.indptr[c + 1] and matrix.indices[s] == c
    for c in range((n - lone) * dim, n * dim):  # a lone particle's column holds its diagonal only
        assert matrix.indptr[c + 1] - matrix.indptr[c] == 1
    rank = np.argsort(pattern.order)
    coo = matrix.tocoo()
    assert np.abs(rank[coo.row] - rank[coo.col]).max() == pattern.bandwidth
    pattern.band_positions()
    rows, cols = rank[matrix.indices], rank[np.repeat(np.arange(n * dim), np.diff(matrix.indptr))]
    np.testing.assert_array_equal(pattern.lower, rows >= cols)
