"""Physics of the assembled scene: Newton's third law, invariances, forces from the energy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from jax.extend.core import Literal

from coatjax import scene as scene_lib


def _scene(packing, contact=True, compression="bridge"):
    n, dim = packing.positions.shape
    binder = cj.binder_from_table("zhu", 58)
    structure = scene_lib.Structure(dim=dim, contact=contact, compression=compression)
    return scene_lib.build_scene(packing, binder, rn=1.0, rb=1.0, C=1e4, prescribed=np.zeros((n, dim), bool),
                                 drive=np.zeros((n, dim)), support=np.zeros(n, bool), structure=structure)


def _deformed(scene, seed=0, amplitude=0.02):
    """Random displacements (what the scene's functions take) of up to a few ``amplitude``."""
    rng = np.random.default_rng(seed)
    return amplitude * jnp.asarray(rng.standard_normal(scene.x0.shape))


def _rotation(dim, seed=3):
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((dim, dim)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture(scope="module", params=["2d", "3d"])
def scene(request, small_2d, small_3d):
    return _scene(small_2d if request.param == "2d" else small_3d)


def test_newtons_third_law(scene):
    alive = jnp.ones(scene.bond_i.shape)
    f = -jax.grad(scene_lib.energy)(_deformed(scene), alive, scene)
    scale = float(jnp.max(jnp.abs(f)))
    assert scale > 0
    np.testing.assert_allclose(np.asarray(jnp.sum(f, axis=0)), 0.0, atol=1e-10 * scale * scene.n)


def test_energy_and_forces_invariant_under_translation_and_rotation(scene):
    alive = jnp.ones(scene.bond_i.shape)
    x = _deformed(scene)
    e = scene_lib.energy(x, alive, scene)
    f = jax.grad(scene_lib.energy)(x, alive, scene)
    shift = jnp.asarray(np.linspace(3.0, -7.0, scene.x0.shape[1]))
    rot = jnp.asarray(_rotation(scene.x0.shape[1]))
    e_t = scene_lib.energy(x + shift, alive, scene)
    # Rotating the deformed sample about the origin: positions x0 + x go to (x0 + x) R^T.
    rotated = (scene.x0 + x) @ rot.T - scene.x0
    e_r = scene_lib.energy(rotated, alive, scene)
    f_r = jax.grad(scene_lib.energy)(rotated, alive, scene)
    assert float(e) > 0
    assert float(e_t) == pytest.approx(float(e), rel=1e-9)
    assert float(e_r) == pytest.approx(float(e), rel=1e-9)
    np.testing.assert_allclose(np.asarray(f_r), np.asarray(f @ rot.T), atol=1e-8 * float(jnp.max(jnp.abs(f))))


def test_gradient_matches_finite_differences_of_the_energy(scene):
    alive = jnp.ones(scene.bond_i.shape).at[::3].set(0.0)
    x = _deformed(scene, seed=2)
    g = jax.grad(scene_lib.energy)(x, alive, scene)
    rng = np.random.default_rng(5)
    for _ in range(3):
        v = jnp.asarray(rng.standard_normal(x.shape))
        h = 1e-6
        fd = (scene_lib.energy(x + h * v, alive, scene) - scene_lib.energy(x - h * v, alive, scene)) / (2 * h)
        assert float(fd) == pytest.approx(float(jnp.vdot(g, v)), rel=1e-6)


def test_broken_bonds_carry_no_force_and_contacts_repel_overlaps(small_2d):
    scene = _scene(small_2d)
    nothing = jnp.zeros(scene.bond_i.shape)
    # pull everything apart by 10 %: with every bond broken, no force remains
    x = 0.1 * scene.x0  # (displacements)
    assert float(jnp.max(jnp.abs(jax.grad(scene_lib.energy)(x, nothing, scene)))) == 0.0
    # squeeze by 10 %: overlaps appear and only contacts resist
    x = -0.1 * scene.x0
    assert float(scene_lib.energy(x, nothing, scene)) > 0.0
    no_contact = _scene(small_2d, contact=False)
    assert float(scene_lib.energy(x, nothing, no_contact)) == 0.0


def test_literal_law_repels_broken_neighbours(small_2d):
    scene = _scene(small_2d, contact=False, compression="literal")
    nothing = jnp.zeros(scene.bond_i.shape)
    assert float(scene_lib.energy(-0.001 * scene.x0, nothing, scene)) > 0.0
    assert float(scene_lib.energy(0.001 * scene.x0, nothing, scene)) == 0.0


def _unused_fields(fn, scene):
    """Scene fields none of whose leaves the traced program of ``fn(scene)`` reads."""
    closed = jax.make_jaxpr(fn)(scene)
    used = {v for eqn in closed.jaxpr.eqns for v in eqn.invars if not isinstance(v, Literal)}
    used |= {v for v in closed.jaxpr.outvars if not isinstance(v, Literal)}
    names = [f.name for f in scene.__dataclass_fields__.values() if f.name != "structure"]
    return {name for name, var in zip(names, closed.jaxpr.invars) if var not in used}


def test_programs_leave_out_what_the_structure_does_not_have(small_2d):
    """Specialised at trace time: without contact the energy, its gradient and the Hessian never
    touch the contact arrays; without the smooth law no history strain (kappa) or width."""
    from coatjax.solvers import newton

    plain, with_contact = _scene(small_2d, contact=False), _scene(small_2d, contact=True)
    alive = jnp.ones(plain.bond_i.shape)
    programs = dict(energy=lambda s: scene_lib.energy(s.x0 * 0.01, alive, s),
                    gradient=lambda s: jax.grad(scene_lib.energy)(s.x0 * 0.01, alive, s),
                    hessian=lambda s: newton.pair_hessian(s.x0 * 0.01, alive, s).matvec(s.x0))
    for name, fn in programs.items():
        unused = _unused_fields(fn, plain)
        assert {"contact_i", "contact_j", "kappa", "width"} <= unused, name
        # The check can fail: with contact the candidates are read.
        assert not {"contact_i", "contact_j"} & _unused_fields(fn, with_contact), name
