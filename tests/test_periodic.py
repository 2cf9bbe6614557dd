"""The periodic width: its pair search, its exact lattice solution, and its invariance under a
shift along the width (which a sample with free side faces does not have)."""
import dataclasses
import itertools

import numpy as np
import pytest

import coatjax as cj
from coatjax import io, loading, neighbours
from coatjax.model import configure
from coatjax.tension import tension_setup
from conftest import lattice

SPACING, GAP = 2.1, 0.1


def _brute_pairs(x, radii, max_gap, period):
    """Every pair i < j with nearest-image surface gap below ``max_gap``: all N^2 separations, each
    the shortest over the images shifted by -1, 0 and +1 periods along every periodic axis."""
    shifts = [np.array(s) * period for s in itertools.product(*[(-1, 0, 1) if p > 0 else (0,) for p in period])]
    d = x[None, :, :] - x[:, None, :]
    dist = np.min([np.linalg.norm(d + s, axis=-1) for s in shifts], axis=0)
    h = dist - radii[:, None] - radii[None, :]
    i, j = np.nonzero(np.triu(h < max_gap, 1))
    return i, j, h[i, j]


def test_min_image_wraps_periodic_axes_only():
    period = np.array([0.0, 0.0, 10.0])
    d = np.array([[3.0, -7.0, 6.0], [0.0, 0.0, -6.0], [0.0, 0.0, 4.9], [1.0, 1.0, 25.0]])
    np.testing.assert_allclose(neighbours.min_image(d, period), [[3.0, -7.0, -4.0], [0.0, 0.0, 4.0],
                                                                 [0.0, 0.0, 4.9], [1.0, 1.0, 5.0]])
    assert neighbours.min_image(d, None) is d


def _shifted(packing, s):
    """The packing moved by ``s`` along z and wrapped back into its box: the same periodic sample."""
    x = np.array(packing.positions)
    x[:, 2] = np.minimum(np.mod(x[:, 2] + s, packing.box[2]), np.nextafter(packing.box[2], 0.0))
    return cj.Packing(x, packing.radii, packing.box)


@pytest.mark.parametrize("periodic_axes", [(2,), (1, 2)], ids=["z", "y-and-z"])
@pytest.mark.parametrize("max_gap", [0.3, 1.0])
def test_periodic_search_matches_brute_force(small_3d, periodic_axes, max_gap):
    x, radii, box = np.asarray(small_3d.positions), np.asarray(small_3d.radii), np.asarray(small_3d.box)
    period = np.zeros(3)
    period[list(periodic_axes)] = box[list(periodic_axes)]
    got = neighbours.pairs_within_gap(x, radii, box, max_gap, period=period)
    want = _brute_pairs(x, radii, max_gap, period)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-12)
    free = neighbours.pairs_within_gap(x, radii, box, max_gap)
    assert got[0].size > free[0].size  # pairs across the faces are found


def test_periodic_search_on_a_width_that_the_rounded_cutoff_spans_both_ways():
    """A period of 6.3 against a reach of 3.1 (2 radii + a gap of 1.1) is allowed (6.3 >= 6.2), but
    the neighbour list's cutoff, rounded up to 3.22, then meets some pairs both directly and across
    the face: two layers 3.15 apart in z, jittered, so that some of those pairs are bonded."""
    grid = np.stack(np.meshgrid(np.arange(8), np.arange(3), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    x = np.column_stack([(grid[:, 0] + 0.5) * 2.1, (grid[:, 1] + 0.5) * 2.1, 0.8 + 3.15 * grid[:, 2]])
    x += np.random.default_rng(0).uniform(-0.04, 0.04, x.shape)
    radii, box, gap = np.ones(len(x)), np.array([16.8, 6.3, 6.3]), 1.1
    period = np.array([0.0, 0.0, box[2]])
    got = neighbours.pairs_within_gap(x, radii, box, gap, period=period)
    want = _brute_pairs(x, radii, gap, period)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
    assert len(set(zip(got[0].tolist(), got[1].tolist()))) == got[0].size  # no pair twice
    cutoff = 2.0 ** (np.ceil(16.0 * np.log2(2.0 + gap)) / 16.0)
    dz = np.abs(x[got[1], 2] - x[got[0], 2])
    both_ways = (dz > 1.0) & (np.hypot(dz, np.linalg.norm(x[got[1], :2] - x[got[0], :2], axis=1)) < cutoff) & (
        np.hypot(box[2] - dz, np.linalg.norm(x[got[1], :2] - x[got[0], :2], axis=1)) < cutoff)
    assert both_ways.any()  # the case this test is for did occur


def test_overlaps_are_found_across_the_periodic_face():
    x = np.array([[5.0, 5.0, 0.3], [5.0, 5.0, 9.9], [5.0, 9.0, 5.0]])
    radii = np.ones(3)
    period = np.array([0.0, 0.0, 10.0])
    i, j = neighbours.overlapping_pairs(x, radii, period=period)
    assert (i.tolist(), j.tolist()) == ([0], [1])
    assert neighbours.overlapping_pairs(x, radii)[0].size == 0
    # a deformed sample's z may leave [0, period): the same pair, still found
    i, j = neighbours.overlapping_pairs(x + [0.0, 0.0, 0.5], radii, period=period)
    assert (i.tolist(), j.tolist()) == ([0], [1])


@pytest.mark.parametrize("binder", [cj.Binder(A=9.4, B=24.0, stf=0.5), cj.Binder(A=1.5, B=2.0, stf=2.0)],
                         ids=["stiff", "soft"])
def test_periodic_lattice_matches_free_lattice_and_hand_derivation(binder):
    """A simple cubic lattice with bonds along its axes has no Poisson effect, so its z-bonds carry
    no load in tension and closing the width (``nx ny`` more bonds, across the z faces) leaves every
    figure as the free lattice's: ``E = k A B pi (a / h0) / S`` with ``k`` chains over ``S``
    (see ``test_tension``)."""
    shape = (10, 3, 3)
    packing = lattice(shape, SPACING)
    free = cj.tension(packing, binder, rn=0.5, grip=1.5)
    closed = cj.tension(packing, binder, rn=0.5, grip=1.5, periodic_width=True)
    assert closed.info["bonds"] - free.info["bonds"] == shape[0] * shape[1]
    # every bond, across the faces too, joins nearest neighbours: its reference length is the spacing
    model, control = configure(None, None, rn=0.5)
    job = loading.prepare("tension", lambda x, r, box: tension_setup(x, r, box, 1.5, periodic_width=True), packing,
                          binder, model, control, extra_options={})
    real = np.asarray(job.scene.bond_mask) > 0
    np.testing.assert_allclose(np.asarray(job.scene.d0)[real], SPACING, rtol=1e-12)
    np.testing.assert_allclose(np.abs(np.asarray(job.scene.sep0)[real]).sum(axis=1), SPACING, rtol=1e-12)
    for figure in ("modulus", "max_stress", "strain_at_failure"):
        assert getattr(closed, figure) == pytest.approx(getattr(free, figure), rel=1e-9)
    chains = shape[1] * shape[2]
    section = packing.box[1] * packing.box[2]
    assert closed.modulus == pytest.approx(chains * binder.A * binder.B * np.pi * (SPACING / GAP) / section, rel=0.02)
    assert closed.failed


@pytest.mark.parametrize("test, kwargs", [
    (cj.tension, dict(max_strain=3e-3)),
    (cj.bending, dict(support=3.0, zone=8.0, max_strain=3e-2)),
], ids=["tension", "bending"])
def test_periodic_width_is_invariant_under_a_shift_along_it(small_3d, test, kwargs):
    """Moving a periodic sample along its width moves no particle relative to another: the same
    bonds, the same answer (to the solver's tolerance once bonds break). With free side faces the
    shift cuts the sample elsewhere and the answer moves by several per cent."""
    binder = cj.binder_from_table("zhu", 58)
    moved = _shifted(small_3d, small_3d.box[2] / 3)
    closed = [test(p, binder, periodic_width=True, **kwargs) for p in (small_3d, moved)]
    free = [test(p, binder, **kwargs) for p in (small_3d, moved)]
    assert closed[0].info["bonds"] == closed[1].info["bonds"] > free[0].info["bonds"]
    bonded = _brute_pairs(np.asarray(small_3d.positions), np.asarray(small_3d.radii), 1.0 * small_3d.radii.mean(),
                          np.array([0.0, 0.0, small_3d.box[2]]))
    assert closed[0].info["bonds"] == bonded[0].size
    assert closed[1].modulus == pytest.approx(closed[0].modulus, rel=1e-9)
    assert closed[1].max_stress == pytest.approx(closed[0].max_stress, rel=1e-3)
    assert all(not r.problems for r in closed)
    assert abs(free[1].modulus / free[0].modulus - 1) > 0.03


def test_a_sweep_row_with_a_periodic_width_equals_the_single_run():
    packing = lattice((10, 3, 3), SPACING)
    binder = cj.Binder(A=9.4, B=24.0, stf=0.5)
    table = cj.sweep("tension", packing, A=binder.A, B=binder.B, stf=binder.stf, rn=0.5, grip=1.5,
                        periodic_width=True)
    single = cj.tension(packing, binder, rn=0.5, grip=1.5, periodic_width=True)
    assert table["bonds"][0] == single.info["bonds"]
    assert table["modulus"][0] == pytest.approx(single.modulus, rel=1e-9)


def test_periodic_width_refuses_what_it_cannot_mean(small_2d):
    binder = cj.binder_from_table("zhu", 58)
    with pytest.raises(ValueError, match="periodic_width needs a 3D packing"):
        cj.tension(small_2d, binder, periodic_width=True)
    with pytest.raises(ValueError, match="periodic_width must be True or False"):
        cj.tension(small_2d, binder, periodic_width="yes")
    with pytest.raises(ValueError, match="periodic_width"):
        cj.sweep("bending", small_2d, A=9.4, B=24.0, stf=0.5, periodic_width=1.0)
    # a width narrower than twice the search's reach (2 radii + rn): one pair would meet two images
    narrow = lattice((10, 3, 2), SPACING)
    with pytest.raises(ValueError, match="periodic width of 4.2 is too narrow"):
        cj.tension(narrow, binder, rn=0.5, grip=1.5, periodic_width=True)
    # a packing that is not periodic along z: its particles overlap their images across the faces
    cut = lattice((10, 3, 4), SPACING)
    cut.box = cut.box - [0.0, 0.0, 1.0]
    cut.positions = cut.positions - [0.0, 0.0, 0.5]
    with pytest.raises(ValueError, match="overlap .*periodic width"):
        cj.tension(cut, binder, rn=0.5, grip=1.5, periodic_width=True)


def test_the_width_study_finds_the_narrowest_width_within_tolerance_of_the_widest_periodic_one(tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("width_study", Path(__file__).parents[1] / "benchmarks" / "width_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    # periodic: 0.80, 0.97, 1.06, 1 (the reference); free: 0.5, 0.8, 0.9, 0.96 (two seeds, averaged)
    table = {(7.0, True): [0.8], (10.0, True): [0.96, 0.98], (14.0, True): [1.06], (20.0, True): [1.0],
             (7.0, False): [0.5], (10.0, False): [0.8], (14.0, False): [0.9], (20.0, False): [0.96]}
    rows = [dict(binder="b", test="tension", width=w, periodic=p, seed=k, particles=10, bonds=20, modulus=v,
                 max_stress=1.0, strain_at_failure=1.0, failed=True, valid=k == 0, run_time=1.0, binder_E=1.0)
            for (w, p), values in table.items() for k, v in enumerate(values)]
    # a resumed study reads its CSV back as it wrote it: booleans stay booleans (a "False" is not valid)
    io.write_rows_csv(rows, tmp_path / "width_study.csv", study.COLUMNS)
    assert study._read(tmp_path / "width_study.csv") == rows
    found = {(e["figure"], e["periodic"]): e for e in study.convergence(rows, 0.05)}
    assert found[("modulus", True)]["ratio"] == pytest.approx([0.8, 0.97, 1.06, 1.0])
    # the reference (periodic, 20) is left out, and 14 is 6 % off: no width shows convergence
    assert found[("modulus", True)]["within"] is None
    # free: 20 is within 5 %, 14 is not; "within from" needs every wider width within too
    assert found[("modulus", False)]["within"] == 20.0 and found[("modulus", False)]["ratio"][0] == pytest.approx(0.5)
    assert found[("max_stress", False)]["within"] == 7.0 and found[("max_stress", True)]["within"] == 7.0
    faces = {e["figure"]: e for e in study.side_faces(rows)}["modulus"]
    # paired by seed: width 10 has a free run for seed 0 only, so its periodic seed 1 is left out
    assert faces["mean"] == pytest.approx([0.5 / 0.8, 0.8 / 0.96, 0.9 / 1.06, 0.96 / 1.0])
    assert faces["seeds"] == [1, 1, 1, 1]
    assert found[("modulus", True)]["seeds"] == 1
    rows = [r for r in rows if not (r["periodic"] is False and r["width"] == 20.0)]
    rows += [dict(rows[0], periodic=False, width=20.0, modulus=0.9)]
    assert {(e["figure"], e["periodic"]): e for e in study.convergence(rows, 0.05)}[("modulus", False)]["within"] is None


def test_widest_rn_is_where_the_width_check_starts_and_fits_keep_below_it(small_3d):
    from coatjax import scene as scene_lib
    from fitting.calibrate import check_rn_range, ensemble_rn_range

    binder = cj.binder_from_table("zhu", 58)
    widest = scene_lib.widest_rn(small_3d.radii, small_3d.box[2])
    assert 1.0 < widest < 2.0  # box_z = 8 radii: rn up to about 2
    model, control = configure(None, None)
    setup = lambda x, r, box: tension_setup(x, r, box, 5.0, periodic_width=True)
    loading.prepare("tension", setup, small_3d, binder, dataclasses.replace(model, rn=widest * (1 - 1e-6)), control,
                    extra_options={})
    with pytest.raises(ValueError, match="too narrow"):
        loading.prepare("tension", setup, small_3d, binder, dataclasses.replace(model, rn=widest * (1 + 1e-6)),
                        control, extra_options={})
    smooth_widest = scene_lib.widest_rn(small_3d.radii, small_3d.box[2], 0.05)
    assert smooth_widest == pytest.approx(widest / 1.05)
    assert ensemble_rn_range(small_3d, True, 0.05)[1] == pytest.approx(smooth_widest)
    assert ensemble_rn_range(small_3d)[1] == 2.0
    with pytest.raises(ValueError, match="rn_range reaches rn = 2"):
        check_rn_range((0.5, 2.0), small_3d, True, 0.05)
    assert check_rn_range((0.5, 1.5), small_3d, True, 0.05) == (0.5, 1.5)
