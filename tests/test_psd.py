"""Particle size distributions: the PSD tables, the particles drawn from them, packings of unequal
particles, and how bonds between unequal particles are sized."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coatjax as cj
from coatjax import bonds, packing as packing_lib, scene as scene_lib
from coatjax.psd import PSD, parse_psd, volume_stats

NARROW = PSD.lognormal(2.0, 1.3)


# ---------------------------------------------------------------------------------------------
# The distribution
# ---------------------------------------------------------------------------------------------


def test_lognormal_quantiles_follow_the_truncated_normal_in_log_d():
    from scipy import stats

    d50, gsd, tails = 2.0, 1.6, 0.02
    psd = PSD.lognormal(d50, gsd, tails=tails)
    assert psd.d50 == pytest.approx(d50, rel=1e-12)
    for q in (0.1, 0.25, 0.9):
        # The table leaves out `tails` of the volume at each end and renormalises the rest.
        exact = d50 * gsd ** stats.norm.ppf(tails + q * (1 - 2 * tails))
        assert psd.quantile(q) == pytest.approx(exact, rel=2e-4)
    assert psd.diameters[0] == pytest.approx(d50 * gsd ** stats.norm.ppf(tails), rel=1e-9)


def test_a_table_is_sorted_and_read_log_linearly(tmp_path):
    psd = PSD.from_table([4.0, 1.0, 2.0], [100, 0, 40])
    assert psd.diameters == (1.0, 2.0, 4.0) and psd.finer == (0.0, 0.4, 1.0)
    assert psd.quantile(0.4) == pytest.approx(2.0)
    assert psd.d50 == pytest.approx(2.0 * 2.0 ** (0.1 / 0.6))
    path = tmp_path / "sedigraph.csv"
    path.write_text("\ufeffdiameter,percent_finer,comment\n1,0,a\n2,40,b\n4,100,c\n", encoding="utf-8")
    read = PSD.from_csv(path)
    assert (read.diameters, read.finer, read.label) == (psd.diameters, psd.finer, "sedigraph.csv")
    assert parse_psd(str(path)).diameters == psd.diameters
    assert parse_psd("lognormal:2,1.5").d50 == pytest.approx(2.0)
    assert parse_psd("Equal") is None


@pytest.mark.parametrize("make, words", [
    (lambda: PSD.lognormal(2.0, 1.0), "gsd must be a number in (1, 4]"),
    (lambda: PSD.lognormal(-2.0, 1.5), "d50 must be a finite number > 0"),
    (lambda: PSD.lognormal(2.0, 1.5, tails=0.3), "tails must be a number in (0, 0.2]"),
    (lambda: PSD.lognormal("2", 1.5), "d50 must be a single number"),
    (lambda: PSD.from_table([1, 2, 4], [0, 50, 90]), "percent_finer must run from 0 at the smallest diameter to 100"),
    (lambda: PSD.from_table([[1, 2], [3, 4]], [[0, 20], [60, 100]]), "must be 1D sequences"),
    (lambda: PSD(("a", "b"), (0, 1)), "diameters must be an array of numbers"),
    (lambda: PSD.from_table([1, 2, 3, 4], [0, 60, 50, 100]), "must not decrease"),
    (lambda: PSD.from_table([1, 2], [0, 50, 100]), "same length"),
    (lambda: PSD.from_table([1, 1, 4], [0, 50, 100]), "increase strictly"),
    (lambda: PSD.from_table([0, 1, 4], [0, 50, 100]), "finite and > 0"),
    (lambda: PSD.from_table([1, 2, 4], [0, 50, 101]), "percent_finer must lie in [0, 100]"),
    (lambda: parse_psd("lognormal:2"), "two or three numbers"),
    (lambda: parse_psd("lognormal:a,b"), "needs numbers"),
    (lambda: parse_psd("gaussian"), "psd must be 'equal'"),
    (lambda: parse_psd("missing.csv"), "does not exist"),
])
def test_bad_distributions_are_refused_by_name(make, words):
    with pytest.raises(ValueError) as err:
        make()
    assert words in str(err.value)


def test_a_csv_without_the_columns_is_named(tmp_path):
    path = tmp_path / "psd.csv"
    path.write_text("size,pct\n1,0\n2,100\n")
    with pytest.raises(ValueError, match="needs the columns diameter and percent_finer"):
        PSD.from_csv(path)


@pytest.mark.parametrize("dim", [2, 3])
def test_drawn_particles_reproduce_the_volume_curve(dim):
    psd = PSD.from_table([1.0, 2.0, 4.0], [0, 40, 100])
    measure = 2e5
    d = psd.draw(np.random.default_rng(0), measure, dim)
    unit = math.pi / 6 if dim == 3 else math.pi / 4
    total = unit * np.sum(d**dim)
    # Drawing stops at the first particle that reaches the measure.
    assert measure <= total < measure + unit * d[-1] ** dim
    assert d.size == pytest.approx(psd.expected_count(measure, dim), rel=0.02)
    stats = volume_stats(d / 2)
    for q, key in ((0.1, "d10"), (0.5, "d50"), (0.9, "d90")):
        assert stats[key] == pytest.approx(psd.quantile(q), rel=0.01)
    assert np.all((d >= 1.0) & (d <= 4.0))
    np.testing.assert_array_equal(d, psd.draw(np.random.default_rng(0), measure, dim))


# ---------------------------------------------------------------------------------------------
# Packings
# ---------------------------------------------------------------------------------------------


def _gaps(p):
    d = p.positions[:, None, :] - p.positions[None, :, :]
    d -= p.box * np.round(d / p.box)
    i, j = np.triu_indices(p.n, 1)
    r = p.radii
    return np.linalg.norm(d, axis=-1)[i, j] - r[i] - r[j], np.minimum(r[i], r[j])


@pytest.mark.parametrize("dim, size", [(2, (40.0, 12.0)), (3, (14.0, 8.0, 8.0))])
def test_a_psd_packing_is_jammed_without_overlap_and_follows_the_curve(dim, size):
    p = cj.pack(dim, size, seed=3, psd=NARROW)
    assert tuple(p.box) == size and np.ptp(p.radii) > 0
    gap, smaller = _gaps(p)
    # The closest pair (over periodic images, as it was packed) has exactly min_gap of its
    # smaller radius; none is closer.
    assert np.min(gap / smaller) == pytest.approx(0.005, rel=1e-9)
    assert np.all(gap >= 0.005 * smaller * (1 - 1e-9))
    report = cj.packing_report(p)
    assert report["size"]["d50"] == pytest.approx(NARROW.d50, rel=0.12)
    assert 1.1 < report["size"]["gsd"] < 1.45
    assert report["volume_fraction"] > (0.82 if dim == 2 else 0.62)
    assert report["bonds_per_particle"] > (3.5 if dim == 2 else 7.0)
    packing_lib._generate.cache_clear()
    again = cj.pack(dim, size, seed=3, psd=NARROW)
    np.testing.assert_array_equal(again.positions, p.positions)
    np.testing.assert_array_equal(again.radii, p.radii)


def test_lower_pvc_shrinks_a_psd_packing_by_one_factor():
    p = cj.pack(3, (14.0, 8.0, 8.0), seed=3, psd=NARROW)
    thin = cj.pack(3, (14.0, 8.0, 8.0), seed=3, psd=NARROW, pvc=0.5)
    assert thin.volume_fraction == pytest.approx(0.5, rel=1e-12)
    ratio = thin.radii / p.radii
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    np.testing.assert_array_equal(thin.positions, p.positions)


@pytest.mark.parametrize("kwargs, words", [
    (dict(dim=3, size=(14.0, 6.0, 6.0), psd=NARROW), "size (every box length, in the psd's length unit)"),
    (dict(dim=2, size=(4000.0, 4000.0), psd=PSD.lognormal(0.5, 2.0)), "particles, more than"),
    (dict(dim=2, size=(40.0, 12.0), psd="lognormal:2,1.3"), "psd must be None (equal particles) or a coatjax.PSD"),
])
def test_bad_psd_packings_are_refused_before_packing(kwargs, words):
    with pytest.raises(ValueError) as err:
        cj.pack(**kwargs)
    assert words in str(err.value)


# ---------------------------------------------------------------------------------------------
# Bonds between unequal particles
# ---------------------------------------------------------------------------------------------


def test_pair_size_is_the_smaller_radius_and_exactly_one_for_equal_particles():
    np.testing.assert_array_equal(bonds.pair_size(np.full(4, 0.37), [0, 1, 2], [1, 2, 3]), np.ones(3))
    np.testing.assert_allclose(bonds.pair_size(np.array([1.0, 0.5, 1.5]), [0, 1, 0], [1, 2, 2]),
                               np.array([0.5, 0.5, 1.0]) / 1.0)


def test_unequal_bonds_match_brute_force():
    rng = np.random.default_rng(1)
    box = np.array([20.0, 8.0, 8.0])
    x = rng.uniform(0, 1, (150, 3)) * box
    r = rng.uniform(0.3, 0.9, 150)
    table = bonds.find_bonds(x, r, box, rn=0.8)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) - r[:, None] - r[None]
    limit = 0.8 * np.minimum(r[:, None], r[None])  # rn * r_mean * min(r_i, r_j) / r_mean
    i, j = np.nonzero(np.triu(d < limit, 1))
    assert len(i) > 20
    assert set(zip(table.i.tolist(), table.j.tolist())) == set(zip(i.tolist(), j.tolist()))


def _pair_scene(radii, gap, rn=1.0, rb=0.8):
    x = np.array([[2.0, 3.0], [2.0 + radii[0] + radii[1] + gap, 3.0]])
    p = cj.Packing(positions=x, radii=radii, box=[10.0, 6.0])
    structure = scene_lib.Structure(dim=2, contact=False)
    return scene_lib.build_scene(p, cj.parse_binder("zhu-58"), rn=rn, rb=rb, C=1e4, prescribed=np.zeros((2, 2), bool),
                                 drive=np.zeros((2, 2)), support=np.zeros(2, bool), structure=structure)


def test_a_bridge_between_unequal_particles_is_sized_by_the_smaller_one():
    radii, gap, rb = np.array([1.0, 0.5]), 0.2, 0.8
    scene = _pair_scene(radii, gap, rb=rb)
    assert scene.n_bonds == 1
    b = cj.parse_binder("zhu-58")
    for eps in (-0.1, 0.02, 0.3):
        # dU/ds of the bond's energy is eq. (1) with Rb = rb * min(r_i, r_j).
        force = jax.grad(lambda s: jnp.sum(scene_lib.bond_pair_energy(s, jnp.ones(scene.bond_i.shape), scene)))(
            jnp.full(scene.bond_i.shape, eps * gap))[0]
        expected = b.A * math.pi * (rb * 0.5) ** 2 * (-math.expm1(-b.B * eps) if eps > 0 else b.B * eps)
        assert float(force) == pytest.approx(expected, rel=1e-12)
    # The criterion h0 < rn * min(r_i, r_j): 0.2 < 0.5 rn holds for rn 0.41, not for rn 0.39.
    assert _pair_scene(radii, gap, rn=0.41).n_bonds == 1
    assert _pair_scene(radii, gap, rn=0.39).n_bonds == 0


@pytest.mark.parametrize("c", [4.0, 0.25])
def test_figures_do_not_depend_on_the_length_unit(c):
    """A PSD packing in other units gives the same stresses and strains: a bridge's force and
    the sample's cross-section both scale as length^2, and every length the model derives
    (tolerances, skins, steps) scales with the lengths. A power-of-two factor scales every
    floating-point operation exactly, so the figures are equal to the last bit (a factor such as
    2.5 rounds, and the failure cascade then moves by about 1e-5)."""
    p = cj.pack(2, (40.0, 12.0), seed=1, psd=NARROW)
    q = cj.Packing(positions=p.positions * c, radii=p.radii * c, box=p.box * c)
    b = cj.parse_binder("zhu-58")
    r1, r2 = cj.tension(p, b, grip=4.0), cj.tension(q, b, grip=4.0 * c)
    assert r1.info["bonds"] == r2.info["bonds"] and r1.info["broken"] > 0
    assert (r2.modulus, r2.max_stress, r2.strain_at_failure) == (r1.modulus, r1.max_stress, r1.strain_at_failure)


def test_smooth_gradients_in_rn_and_rb_on_unequal_particles_match_finite_differences():
    p = cj.pack(2, (24.0, 8.0), seed=1, psd=NARROW)
    b = cj.parse_binder("zhu-58")

    def modulus(rn, rb):
        # The modulus is the initial tangent: loading just past the first steps is enough.
        return cj.tension(p, b, rn=rn, rb=rb, smooth=0.05, grip=4.0, max_strain=2e-4).modulus

    g = jax.grad(modulus, argnums=(0, 1))(1.0, 1.0)
    h = 1e-4
    fd = [(modulus(1 + h, 1.0) - modulus(1 - h, 1.0)) / (2 * h), (modulus(1.0, 1 + h) - modulus(1.0, 1 - h)) / (2 * h)]
    assert abs(float(g[0])) > 0 and abs(float(g[1])) > 0
    # Central differences at h = 1e-4 agree to a few 1e-6 (the criterion ramp's curvature).
    np.testing.assert_allclose([float(g[0]), float(g[1])], fd, rtol=2e-5)
