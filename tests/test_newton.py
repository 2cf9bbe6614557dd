"""The Newton solver's Hessian and preconditioner against autodiff."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from coatjax import scene as scene_lib
from coatjax.solvers import newton


def _scene(packing, contact, compression):
    n, dim = packing.positions.shape
    structure = scene_lib.Structure(dim=dim, contact=contact, compression=compression)
    return scene_lib.build_scene(packing, cj.binder_from_table("zhu", 58), rn=0.3, rb=1.0, C=1e4,
                                 prescribed=np.zeros((n, dim), bool), drive=np.zeros((n, dim)),
                                 support=np.zeros(n, bool), structure=structure)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("contact,compression", [(True, "bridge"), (False, "bridge"), (True, "literal")])
def test_pair_hessian_is_the_energy_hessian(dim, contact, compression, small_2d, small_3d):
    scene = _scene(small_2d if dim == 2 else small_3d, contact, compression)
    if contact:
        # One block per pair relies on the bonds leading the contact candidates.
        m = scene.bond_i.shape[0]
        assert scene.contact_i.shape[0] > m
        np.testing.assert_array_equal(np.asarray(scene.contact_i[:m]), np.asarray(scene.bond_i))
        np.testing.assert_array_equal(np.asarray(scene.contact_j[:m]), np.asarray(scene.bond_j))
    rng = np.random.default_rng(0)
    # Large enough that bonds stretch, compress and some surfaces overlap.
    x = 0.05 * jnp.asarray(rng.standard_normal(scene.x0.shape))  # displacements
    alive = jnp.asarray((rng.random(scene.bond_i.shape[0]) > 0.2).astype(float))
    v = jnp.asarray(rng.standard_normal(scene.x0.shape))
    grad = lambda y: jax.grad(scene_lib.energy)(y, alive, scene)
    expected = jax.jvp(grad, (x,), (v,))[1]
    got = newton.pair_hessian(x, alive, scene).matvec(v)
    scale = float(jnp.max(jnp.abs(expected)))
    assert scale > 0
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-9 * scale)
    # The Newton loop's energy and gradient come with the Hessian, from one set of stretches.
    e, g, _ = newton.pair_state(x, alive, scene)
    g_expected = grad(x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_expected), atol=1e-10 * float(jnp.max(jnp.abs(g_expected))))
    # Shared stretches give the energy of the bond and contact lists taken apart.
    apart = jnp.sum(scene_lib.bond_pair_energy(scene_lib.bond_stretch(x, scene)[2], alive, scene))
    if contact:
        apart = apart + jnp.sum(scene_lib.contact_pair_energy(scene_lib.contact_stretch(x, scene)[2], scene))
    assert float(e) == pytest.approx(float(apart), rel=1e-12) and float(e) == pytest.approx(float(
        scene_lib.energy(x, alive, scene)), rel=1e-14)


def test_preconditioner_is_symmetric_positive(small_3d):
    scene = _scene(small_3d, True, "bridge")
    x = 0.02 * jnp.asarray(np.random.default_rng(1).standard_normal(scene.x0.shape))  # displacements
    free = jnp.ones(scene.x0.shape).at[:5].set(0.0)
    _, precond = newton._masked_system(newton.pair_hessian(x, jnp.ones(scene.bond_i.shape), scene), free, scene)
    n = scene.x0.size
    basis = jnp.eye(n).reshape(n, *scene.x0.shape)
    m = np.asarray(jax.vmap(precond)(basis).reshape(n, n))
    np.testing.assert_allclose(m, m.T, atol=1e-12 * np.abs(m).max())
    held = np.asarray(free).reshape(-1) == 0
    eig = np.linalg.eigvalsh(m[~held][:, ~held])
    assert eig.min() > 0
    assert np.abs(m[held]).max() == 0.0


def test_the_one_cg_gives_the_same_answer_traced_and_on_the_host():
    """``newton.pcg`` runs as one XLA loop and as a Python loop on NumPy arrays: the same
    iterates, the same count, and Steihaug's stop on an indefinite matrix in both."""
    import numpy as np

    rng = np.random.default_rng(0)
    q = rng.standard_normal((40, 40))
    for matrix in (q @ q.T + 0.1 * np.eye(40), q + q.T):  # positive definite, then indefinite
        b = rng.standard_normal(40)
        diag = np.abs(np.diag(matrix)) + 1.0
        host = newton.pcg(lambda v: matrix @ v, b, lambda r: r / diag, 1e-10, 200, xp=np, while_loop=newton.host_while)
        traced = jax.jit(lambda b: newton.pcg(lambda v: jnp.asarray(matrix) @ v, b, lambda r: r / diag, 1e-10, 200))(b)
        assert int(host[1]) == int(traced[1])
        np.testing.assert_allclose(host[0], np.asarray(traced[0]), rtol=1e-9, atol=1e-12)
        if np.all(np.linalg.eigvalsh(matrix) > 0):
            np.testing.assert_allclose(matrix @ host[0], b, atol=1e-8 * np.abs(b).max())
        else:
            assert int(host[1]) < 200  # stopped at negative curvature, not at the cap
