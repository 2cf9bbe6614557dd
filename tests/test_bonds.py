import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coatjax import bonds, neighbours


def test_force_is_eq1_in_tension_and_linear_in_compression():
    A, B, area = 9.4, 24.0, np.pi
    eps = np.array([-0.3, -1e-6, 0.0, 1e-6, 0.05, 2.0])
    f = np.asarray(bonds.bond_force(eps, A, B, area))
    expected = np.where(eps > 0, A * (1 - np.exp(-B * eps)) * area, A * B * eps * area)
    np.testing.assert_allclose(f, expected, rtol=1e-12, atol=1e-300)


def test_force_is_the_derivative_of_the_energy():
    # dU/dh = F, with eps = (h - h0)/h0 and U = h0 * integral F deps.
    A, B, area, h0 = 15.5, 29.0, np.pi * 0.8**2, 0.03
    h = jnp.linspace(0.2 * h0, 4 * h0, 41)
    dU = jax.vmap(jax.grad(lambda hh: bonds.bond_energy((hh - h0) / h0, h0, A, B, area)))(h)
    np.testing.assert_allclose(dU, bonds.bond_force((h - h0) / h0, A, B, area), rtol=1e-10)
    # and agrees with a central finite difference of the energy itself
    U = lambda hh: bonds.bond_energy((hh - h0) / h0, h0, A, B, area)
    step = 1e-7 * h0
    fd = (U(h + step) - U(h - step)) / (2 * step)
    np.testing.assert_allclose(fd, dU, rtol=1e-6)


def test_initial_tangent_is_exact_at_zero_strain():
    # The slope at eps = 0 must be A*B*area from both sides; a max/min split would halve it.
    A, B, area = 32.0, 36.0, 1.0
    k = jax.grad(jax.grad(lambda e: bonds.bond_energy(e, 1.0, A, B, area)))(0.0)
    assert float(k) == pytest.approx(A * B * area, rel=1e-14)
    tiny = jax.grad(lambda e: bonds.bond_energy(e, 1.0, A, B, area))(1e-12)
    assert float(tiny) == pytest.approx(A * B * area * 1e-12, rel=1e-9)


def test_energy_stays_finite_far_in_compression_and_tension():
    e = bonds.bond_energy(jnp.array([-50.0, 500.0]), 0.005, 32.0, 36.0, 1.0)
    g = jax.vmap(jax.grad(lambda x: bonds.bond_energy(x, 0.005, 32.0, 36.0, 1.0)))(jnp.array([-50.0, 500.0]))
    assert np.all(np.isfinite(e)) and np.all(np.isfinite(g))


def test_contact_repels_only_on_overlap():
    f = jax.vmap(jax.grad(lambda h: bonds.contact_energy(h, 1e6, 1.0)))(jnp.array([-0.01, 0.0, 0.01]))
    np.testing.assert_allclose(f, [-1e4, 0.0, 0.0])


def test_find_bonds_matches_brute_force():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (150, 3)) * np.array([20.0, 8.0, 8.0])
    r = np.full(150, 0.7)
    table = bonds.find_bonds(x, r, np.array([20.0, 8.0, 8.0]), rn=1.0)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) - 1.4
    i, j = np.nonzero(np.triu(d < 0.7, 1))
    assert set(zip(table.i.tolist(), table.j.tolist())) == set(zip(i.tolist(), j.tolist()))
    np.testing.assert_allclose(table.h0, d[table.i, table.j])


def test_free_space_pair_search_matches_brute_force_wherever_the_sample_lies():
    rng = np.random.default_rng(3)
    box = np.array([20.0, 8.0, 8.0])
    x = rng.uniform(0, 1, (150, 3)) * box
    r = np.full(150, 0.7)

    def brute(x, gap):
        d = np.linalg.norm(x[:, None] - x[None], axis=-1) - 1.4
        i, j = np.nonzero(np.triu(d < gap, 1))
        return i, j, d[i, j]

    for gap in (0.7, 0.69, 0.2, 3.0):
        for got, want in zip(neighbours.pairs_within_gap(x, r, box, gap), brute(x, gap)):
            np.testing.assert_allclose(got, want)
    # Move one particle onto another's surface: the answer follows the positions.
    moved = x.copy()
    moved[0] = x[1] + np.array([1.45, 0.0, 0.0])
    for got, want in zip(neighbours.pairs_within_gap(moved, r, box, 0.69), brute(moved, 0.69)):
        np.testing.assert_allclose(got, want)
    # A sample that has moved out of its box (negative coordinates, past the far end) is searched
    # whole.
    shifted = x + np.array([-5.0, 3.0, 9.0])
    for got, want in zip(neighbours.pairs_within_gap(shifted, r, box, 0.69), brute(shifted, 0.69)):
        np.testing.assert_allclose(got, want)


def test_pair_stretch_is_d_minus_d0_and_keeps_float32_precision():
    rng = np.random.default_rng(2)
    x0 = rng.uniform(0, 100, (40, 3))
    i, j = np.arange(0, 40, 2), np.arange(1, 40, 2)
    disp = 1e-3 * rng.normal(size=x0.shape)
    sep0 = x0[j] - x0[i]
    d0 = np.linalg.norm(sep0, axis=1)
    exact = np.linalg.norm(sep0 + disp[j] - disp[i], axis=1) - d0
    sep, d, s = bonds.pair_stretch(jnp.asarray(disp), i, j, jnp.asarray(sep0), jnp.asarray(d0))
    np.testing.assert_allclose(np.asarray(s), exact, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(d), d0 + exact, rtol=1e-12)
    np.testing.assert_allclose(np.stack(sep, axis=1), sep0 + disp[j] - disp[i], rtol=1e-12)
    # Float32: the stretch keeps the displacements' relative precision (about 1e-7), where
    # differencing float32 positions near 100 would leave errors of 1e-5, as large as the stretch.
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    s32 = np.asarray(bonds.pair_stretch(f32(disp), i, j, f32(sep0), f32(d0))[2], float)
    assert np.max(np.abs(s32 - exact)) < 1e-4 * np.max(np.abs(exact))
    naive = np.linalg.norm(np.asarray(f32(x0 + disp), float)[j] - np.asarray(f32(x0 + disp), float)[i], axis=1) - d0
    assert np.max(np.abs(naive - exact)) > 100 * np.max(np.abs(s32 - exact))
    # A self-pair (a padded slot) has no separation, no stretch and a finite gradient.
    g = jax.grad(lambda u: bonds.pair_stretch(u, np.array([0]), np.array([0]), jnp.zeros((1, 3)),
                                              jnp.ones(1))[2].sum())(jnp.zeros((2, 3)))
    assert np.all(np.isfinite(g)) and np.all(g == 0)


def test_coatjax_loads_only_the_jax_md_modules_it_uses_and_jax_md_still_imports():
    script = ("import sys, coatjax; "
              "assert 'jax_md.rigid_body' not in sys.modules and 'jax_md.energy' not in sys.modules; "
              "import jax_md; from coatjax import neighbours; "
              "assert jax_md.partition is neighbours.partition and jax_md.space is neighbours.space; "
              "assert callable(jax_md.energy.soft_sphere_pair) and callable(jax_md.simulate.nve)")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
