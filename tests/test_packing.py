"""Tests for coatjax.packing: the Packing container, pack(), with_pvc() and packing_report().

Gaps are checked by brute force over all pairs, both in free space (how the rest of the package
sees a sample: cut ends and faces) and with periodic images (how the packing was generated).
"""
import json
import math
import re
import os
import subprocess
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from coatjax import neighbours, packing  # noqa: E402
from coatjax.packing import Packing, pack, packing_report, with_pvc  # noqa: E402

SMALL_3D = (30.0, 10.0, 10.0)
SMALL_2D = (40.0, 10.0)


def _gaps(positions, radii, box, periodic):
    """Surface gaps of all pairs i < j; with ``periodic`` to the nearest periodic image.

    In a rectangular box the nearest image is found axis by axis (the squared distance is a sum
    over axes), so this is exact however thin the box.
    """
    d = positions[:, None, :] - positions[None, :, :]
    if periodic:
        d -= box * np.round(d / box)
    dist = np.linalg.norm(d, axis=-1)
    i, j = np.triu_indices(len(radii), 1)
    return dist[i, j] - radii[i] - radii[j], i, j


# ------------------------------------------------------------------------------------------------
# Packing validation
# ------------------------------------------------------------------------------------------------


def _valid():
    return dict(positions=[[1.0, 1.0], [3.0, 1.5]], radii=[0.5, 0.5], box=[5.0, 4.0])


def test_packing_converts_and_derives():
    p = Packing(**_valid())
    assert p.positions.dtype == np.float64 and p.radii.dtype == np.float64 and p.box.dtype == np.float64
    assert (p.dim, p.n) == (2, 2)
    assert p.mean_radius == 0.5
    assert math.isclose(p.volume_fraction, 2 * math.pi * 0.25 / 20.0, rel_tol=1e-14)
    p3 = Packing(positions=[[1.0, 1.0, 1.0]], radii=[0.7], box=[2.0, 3.0, 4.0])
    assert math.isclose(p3.volume_fraction, 4 / 3 * math.pi * 0.7**3 / 24.0, rel_tol=1e-14)


def test_a_saved_packing_loads_back_bit_for_bit(tmp_path):
    rng = np.random.default_rng(0)
    box = np.array([7.0, 5.0, 3.0])
    original = Packing(positions=rng.uniform(0, 1, (9, 3)) * box, radii=rng.uniform(0.5, 1.5, 9), box=box)
    path = original.save(tmp_path / "sample.npz")
    loaded = Packing.load(path)
    for name in ("positions", "radii", "box"):
        assert np.array_equal(getattr(loaded, name), getattr(original, name))
        assert getattr(loaded, name).dtype == np.float64
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sample.npz"]  # no temporary left beside it


def test_a_file_that_is_no_saved_packing_is_named(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("not an archive")
    other = tmp_path / "other.npz"
    np.savez(other, positions=np.zeros((2, 2)))
    bad = tmp_path / "bad.npz"
    np.savez(bad, positions=[[1.0, 1.0]], radii=[-1.0], box=[4.0, 4.0])
    single = tmp_path / "single.npy"
    np.save(single, np.zeros((3, 2)))
    cut = tmp_path / "cut.npz"
    Packing(**_valid()).save(cut)
    cut.write_bytes(cut.read_bytes()[:100])
    for path, words in ((tmp_path / "missing.npz", "missing.npz: not a saved packing"),
                        (text, "notes.npz: not a saved packing"), (other, "other.npz: not a saved packing (no radii, box"),
                        (bad, "bad.npz: radii[0]"), (cut, "cut.npz: not a saved packing"),
                        (single, "single.npy: not a saved packing (one array of shape (3, 2)")):
        with pytest.raises(ValueError, match=re.escape(words)):
            Packing.load(path)


def test_packing_arrays_are_private_and_read_only():
    source = np.array([[1.0, 1.0], [3.0, 1.5]])
    p = Packing(positions=source, radii=[0.5, 0.5], box=[5.0, 4.0])
    source[0, 0] = 4.5  # the caller's array stays writable and is not shared
    assert p.positions[0, 0] == 1.0
    with pytest.raises(ValueError):
        p.positions[0, 0] = 2.0


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("positions", [[1.0, np.nan], [3.0, 1.5]], r"positions must be finite.*positions\[0, 1\]"),
        ("positions", [[1.0, 1.0], [3.0, np.inf]], r"positions must be finite"),
        ("positions", [[1.0, 1.0], [5.0, 1.5]], r"positions must lie in \[0, box\).*particle 1.*coordinate 0"),
        ("positions", [[1.0, -1e-9], [3.0, 1.5]], r"particle 0 has coordinate 1"),
        ("positions", [[1.0, 1.0, 1.0, 1.0], [3.0, 1.5, 1.0, 1.0]], r"positions must have shape \(N, dim\)"),
        ("positions", [1.0, 1.0], r"positions must have shape \(N, dim\)"),
        ("positions", [[1.0, 1.0], [3.0]], r"positions must be an array"),
        ("radii", [0.5], r"radii must have shape \(N,\)"),
        ("radii", [0.5, 0.0], r"radii\[1\] must be a finite number in \(0"),
        ("radii", [-0.5, 0.5], r"radii\[0\]"),
        ("radii", [0.5, np.nan], r"radii\[1\]"),
        ("box", [5.0, 4.0, 3.0], r"box must have shape \(dim,\)"),
        ("box", [5.0, 0.0], r"box\[1\] must be a finite number in \(0"),
        ("box", [np.inf, 4.0], r"box\[0\]"),
    ],
)
def test_packing_rejects_bad_input(field, value, match):
    kwargs = _valid()
    kwargs[field] = value
    with pytest.raises(ValueError, match=match):
        Packing(**kwargs)


# ------------------------------------------------------------------------------------------------
# pack(): argument checks (all fail before any generation)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((4, (10, 10, 10, 10)), {}, "dim"),
        ((1, (10,)), {}, "dim"),
        ((3, (10, 10)), {}, "size"),
        ((3, 10), {}, "size"),
        ((3, (10, 3.9, 10)), {}, "size"),
        ((2, (10, np.nan)), {}, "size"),
        ((3, (10, 10, 10)), {"seed": -1}, "seed"),
        ((3, (10, 10, 10)), {"seed": 1.5}, "seed"),
        ((3, (10, 10, 10)), {"min_gap": 0.0}, "min_gap"),
        ((3, (10, 10, 10)), {"min_gap": 0.6}, "min_gap"),
        ((2, (10, 10)), {"pvc": 0.7}, r"pvc must be a finite number in \[0.05, 0.63\]"),
        ((2, (10, 10)), {"pvc": 0.01}, r"pvc.*0\.05"),
        ((2, (10, 10)), {"pvc": 0.5, "cpvc": 1.5}, "cpvc"),
        ((2, (10, 10)), {"pvc": "half"}, "pvc must be a single number"),
        ((3, (10, 10, 10)), {"min_gap": "small"}, "min_gap"),
    ],
)
def test_pack_rejects_bad_arguments(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        pack(*args, **kwargs)


@pytest.mark.parametrize(
    "box, n", [((40.0, 10.0, 10.0), 400), ((30.0, 9.0), 200), ((12.0, 4.0, 4.0), 40), ((5.0, 4.5), 12)]
)
def test_periodic_pair_search_matches_brute_force(box, n):
    # The generator's own cell list (thin axes included) against all pairs, nearest image.
    box = np.asarray(box)
    x = np.random.default_rng(7).uniform(size=(n, box.size)) * box
    reach = 2.37
    i, j = neighbours.periodic_pairs(x, box, reach)
    d = x[:, None] - x[None]
    d -= box * np.round(d / box)
    bi, bj = np.nonzero(np.triu(np.linalg.norm(d, axis=-1) < reach, 1))
    assert len(i) == len(set(zip(i.tolist(), j.tolist())))  # no pair twice
    assert set(zip(i.tolist(), j.tolist())) == set(zip(bi.tolist(), bj.tolist()))


def test_periodic_pair_search_of_clustered_particles():
    # Far denser than the box's mean density: more pairs than the search makes room for at first.
    box = np.array([30.0, 30.0, 30.0])
    x = np.random.default_rng(4).uniform(size=(300, 3)) * 4.0 + 28.0
    x = np.mod(x, box)  # a cluster across the periodic corner
    i, j = neighbours.periodic_pairs(x, box, 2.37)
    ref_i, ref_j = _numpy_periodic_pairs(x, box, 2.37)
    assert i.size > 1.25 * 300 * 300 * (4 / 3 * math.pi * 2.37**3) / (2 * 30.0**3) + 64
    np.testing.assert_array_equal(i, ref_i)
    np.testing.assert_array_equal(j, ref_j)


def _numpy_periodic_pairs(positions, box, reach):
    """The periodic cell list in plain NumPy, visiting cells and particles in the order the
    compiled one documents (offsets in ``itertools.product`` order, then particle, then the
    other particle's index within its cell)."""
    import itertools

    n, dim = positions.shape
    cells = np.floor(box / reach).astype(np.int64)
    cells = np.where(cells >= 3, cells, 1)
    coord = np.minimum((positions / box * cells).astype(np.int64), cells - 1)
    flat = np.ravel_multi_index(coord.T, cells)
    order = np.argsort(flat, kind="stable")
    members = {c: order[flat[order] == c] for c in np.unique(flat)}
    out = []
    for offset in itertools.product(*[(-1, 0, 1) if c >= 3 else (0,) for c in cells]):
        nonzero = [o for o in offset if o != 0]
        if nonzero and nonzero[0] < 0:
            continue
        for a in range(n):
            other = np.ravel_multi_index(tuple((coord[a] + offset) % cells), cells)
            for b in members.get(int(other), ()):
                if not nonzero and b <= a:
                    continue
                d = positions[a] - positions[b]
                d -= box * np.round(d / box)
                if neighbours.squared_norms(d[None])[0] < reach**2:
                    out.append((min(a, b), max(a, b)))
    return np.array(out, dtype=np.int64).reshape(-1, 2).T


@pytest.mark.parametrize("box, n", [((40.0, 10.0, 10.0), 300), ((30.0, 9.0), 200), ((12.0, 4.0, 4.0), 40)])
def test_periodic_pair_search_lists_pairs_in_its_documented_order(box, n):
    # The jamming sums forces in this order, so a different order would change the packings.
    box = np.asarray(box)
    x = np.random.default_rng(5).uniform(size=(n, box.size)) * box
    x[0] = np.nextafter(box, 0.0)  # a particle at the far corner, in the last cell on every axis
    i, j = neighbours.periodic_pairs(x, box, 2.37)
    ref_i, ref_j = _numpy_periodic_pairs(x, box, 2.37)
    np.testing.assert_array_equal(i, ref_i)
    np.testing.assert_array_equal(j, ref_j)


def _numpy_forces(relaxer, R, diameter):
    """The jamming's pair forces as the NumPy expression the compiled pass rounds like."""
    F = np.zeros_like(R)
    contact = relaxer.contact(diameter)
    for d in relaxer.separations(R):
        d2 = neighbours.squared_norms(d)
        touching = (d2 < contact**2) & (d2 > 0.0)
        scale = np.where(touching, contact / np.sqrt(np.where(touching, d2, 1.0)) - 1.0, 0.0)
        for c in range(R.shape[1]):
            f = scale * d[:, c]
            F[:, c] += np.bincount(relaxer.i, f, relaxer.n) - np.bincount(relaxer.j, f, relaxer.n)
    return F


@pytest.mark.parametrize(
    "box, n, sizes, reach",
    [((20.0, 8.0, 8.0), 250, False, 1.0), ((30.0, 9.0), 180, False, 1.0), ((20.0, 8.0, 8.0), 250, True, 1.5),
     ((5.0, 4.5), 12, False, 2.0)],
)
def test_compiled_jamming_steps_round_as_numpy_does(box, n, sizes, reach):
    # Bit for bit, on a dense random state (many overlaps), with sizes, and on a box thin enough
    # to need extra images (5 x 4.5 at a reach of two diameters): the packings then do not
    # depend on the compiled code.
    box = np.asarray(box)
    rng = np.random.default_rng(2)
    R = rng.uniform(size=(n, box.size)) * box
    s = rng.uniform(0.5, 1.5, n) if sizes else None
    diameter = packing._diameter_at(0.8, n, box, s)
    relaxer = packing._Relaxer(box, n, diameter * reach, s)
    relaxer.build(R)
    assert (len(relaxer.shifts) > 1) == (box[1] == 4.5)
    np.testing.assert_array_equal(relaxer.force(R, diameter), _numpy_forces(relaxer, R, diameter))

    fire = packing._fire_passes(box.size)
    V, F = rng.normal(size=R.shape), rng.normal(size=R.shape)
    V[0], F[0] = -1e-3, 0.0
    R[0] = 1e-17  # drifts just below zero: mod must give NumPy's wrap there too
    reference = np.mod(R + rng.normal(scale=0.2, size=R.shape), box)
    want_V = V + 0.05 * F
    want_R = np.mod(R + 0.1 * want_V, box)
    d = want_R - reference
    d -= box * np.round(d / box)
    largest = fire.drift(R, V, F, 0.05, 0.1, box, reference)
    np.testing.assert_array_equal(V, want_V)
    np.testing.assert_array_equal(R, want_R)
    assert largest == neighbours.squared_norms(d).max()

    F = rng.normal(size=R.shape)
    want_V = V + 0.05 * F
    FV, FF, VV = (np.empty_like(R) for _ in range(3))
    largest = fire.kick(V, F, 0.05, FV, FF, VV)
    np.testing.assert_array_equal(V, want_V)
    assert (np.sum(FV), np.sum(FF), np.sum(VV)) == (np.sum(F * V), np.sum(F * F), np.sum(V * V))
    assert largest == neighbours.squared_norms(F).max()
    want_V = (1.0 - 0.07) * V + (0.07 * 1.3) * F
    fire.mix(V, F, 1.0 - 0.07, 0.07 * 1.3)
    np.testing.assert_array_equal(V, want_V)


def test_packing_benchmark_counts_the_steps_of_one_packing():
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("packing_scaling", root / "benchmarks" / "packing_scaling.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    relax = packing._Relaxer.relax
    steps = []
    row = bench.child("3d", 8, 3, str(root))
    assert packing._Relaxer.relax is relax  # the count is undone
    p = packing._generate.__wrapped__(3, (8.0, 8.0, 8.0), 3, 0.005)  # the same packing, counted here

    def counted(self, *args, **kwargs):
        R, n_steps = relax(self, *args, **kwargs)
        steps.append(n_steps)
        return R, n_steps

    try:
        packing._Relaxer.relax = counted
        packing._generate.__wrapped__(3, (8.0, 8.0, 8.0), 3, 0.005)
    finally:
        packing._Relaxer.relax = relax
    assert row["particles"] == p.n and row["relaxations"] == len(steps) and row["fire_steps"] == sum(steps) > 0
    assert row["volume_fraction"] == pytest.approx(p.volume_fraction, rel=1e-12)
    assert row["us_per_step"] == pytest.approx(1e6 * row["pack_s"] / (p.n * row["fire_steps"]))


# ------------------------------------------------------------------------------------------------
# pack(): the generated packings
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim, size", [(3, SMALL_3D), (2, SMALL_2D)])
def test_pack_shape_box_and_equal_radii(dim, size):
    p = pack(dim, size, seed=0)
    assert p.dim == dim
    np.testing.assert_array_equal(p.box, np.asarray(size, dtype=float))  # exactly, not approximately
    assert np.all(p.positions >= 0.0) and np.all(p.positions < p.box)
    assert np.all(p.radii == p.radii[0])
    # N comes from the nominal fraction at radius 1, so the radius is ~1 (within ~1%).
    assert abs(p.radii[0] - 1.0) < 0.02
    unit = 4 / 3 * math.pi if dim == 3 else math.pi
    assert p.n == round(packing._PHI_NOMINAL[dim] * np.prod(size) / unit)


def test_pack_is_deterministic_and_seed_dependent(capsys):
    cached = pack(3, SMALL_3D, seed=0)
    assert pack(3, SMALL_3D, seed=0) is cached  # served from the in-process cache
    fresh = packing._generate.__wrapped__(3, SMALL_3D, 0, 0.005)  # regenerated from scratch
    np.testing.assert_array_equal(fresh.positions, cached.positions)
    np.testing.assert_array_equal(fresh.radii, cached.radii)
    other = pack(3, SMALL_3D, seed=1)
    assert other.positions.shape == cached.positions.shape
    assert not np.allclose(other.positions, cached.positions)
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""  # progress=False prints nothing


def test_pack_is_the_same_without_the_cpus_vector_extensions(tmp_path):
    """A seed gives one packing whatever the CPU: the same arithmetic with NumPy's, XLA's and
    numba's use of the host's wider vector units and fused multiply-adds switched off (an FMA
    rounds once where a multiply and an add round twice, and the jamming is chaotic in the last
    bit)."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # NumPy 1
        from numpy.core import _multiarray_umath as umath

    found = [f for f in umath.__cpu_dispatch__ if umath.__cpu_features__.get(f)]
    if not found:
        pytest.skip("this CPU has no vector extension beyond NumPy's baseline to switch off")
    script = ("import sys, numpy as np; from coatjax import packing; "
              "p = packing._generate(3, (8.0, 4.0, 4.0), 0, 0.005); np.save(sys.argv[1], p.positions)")
    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(found), XLA_FLAGS="--xla_cpu_max_isa=SSE4_2",
               NUMBA_CPU_NAME="generic")
    out = tmp_path / "positions.npy"
    run = subprocess.run([sys.executable, "-c", script, str(out)], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    np.testing.assert_array_equal(np.load(out), packing._generate(3, (8.0, 4.0, 4.0), 0, 0.005).positions)


@pytest.mark.parametrize(
    "dim, size, min_gap",
    [(3, SMALL_3D, 0.005), (2, SMALL_2D, 0.005), (2, SMALL_2D, 0.05), (3, (12.0, 4.0, 4.0), 0.005)],
)
def test_min_gap_is_exact_and_nothing_overlaps(dim, size, min_gap):
    p = pack(dim, size, seed=0, min_gap=min_gap)
    r = p.radii[0]
    periodic, _, _ = _gaps(p.positions, p.radii, p.box, periodic=True)
    free, _, _ = _gaps(p.positions, p.radii, p.box, periodic=False)
    # With periodic images (as generated) the closest pair is exactly at min_gap * r ...
    assert periodic.min() == pytest.approx(min_gap * r, rel=1e-6)
    # ... and a particle's own images are far away.
    assert p.box.min() - 2 * r > min_gap * r
    # In free space (cut ends) pairs can only be further apart; none overlaps.
    assert free.min() >= min_gap * r * (1 - 1e-9)
    assert np.all(free > 0)


def test_small_3d_box_is_dense():
    p = pack(3, SMALL_3D, seed=0)  # only 10 radii thick
    assert p.volume_fraction >= 0.63
    assert p.volume_fraction < 0.66  # random, not crystalline (FCC would be 0.74)


def test_2d_monolayer_is_dense():
    p = pack(2, SMALL_2D, seed=0)
    # Jammed equal discs: random ~0.84, hexagonal 0.907; gap and small N cost a little.
    assert 0.80 < p.volume_fraction < 0.907


@pytest.mark.slow
def test_reference_3d_sample_reaches_cpvc_density():
    p = pack(3, (100.0, 10.0, 10.0), seed=0)
    assert p.volume_fraction >= 0.63
    periodic, _, _ = _gaps(p.positions, p.radii, p.box, periodic=True)
    assert periodic.min() == pytest.approx(0.005 * p.radii[0], rel=1e-6)


# ------------------------------------------------------------------------------------------------
# with_pvc
# ------------------------------------------------------------------------------------------------


def test_with_pvc_3d_hits_target_exactly():
    p = pack(3, SMALL_3D, seed=0)
    phi0 = p.volume_fraction
    for pvc in (0.05, 0.3, 0.5, phi0):
        q = with_pvc(p, pvc)
        assert q.volume_fraction == pytest.approx(pvc, rel=1e-12)
        np.testing.assert_array_equal(q.positions, p.positions)
        np.testing.assert_array_equal(q.box, p.box)
        assert np.all(q.radii == q.radii[0])
    # pack() with pvc is the same as shrinking the packed result
    np.testing.assert_array_equal(pack(3, SMALL_3D, pvc=0.4, seed=0).radii, with_pvc(p, 0.4).radii)


def test_with_pvc_3d_bounds():
    p = pack(3, SMALL_3D, seed=0)
    phi0 = p.volume_fraction
    with pytest.raises(ValueError, match=rf"pvc must be a finite number in \[0.05, {phi0:g}\]"):
        with_pvc(p, phi0 * 1.001)
    with pytest.raises(ValueError, match=r"pvc.*\[0\.05"):
        pack(3, SMALL_3D, pvc=phi0 + 0.01, seed=0)
    with pytest.raises(ValueError, match="pvc"):
        with_pvc(p, 0.04)
    with pytest.raises(ValueError, match="pvc"):
        with_pvc(p, float("nan"))


def test_with_pvc_2d_scales_sphere_volume_from_cpvc():
    p = pack(2, SMALL_2D, seed=0)
    for pvc, cpvc in ((0.5, 0.63), (0.3, 0.63), (0.63, 0.63), (0.4, 0.55)):
        q = pack(2, SMALL_2D, pvc=pvc, seed=0, cpvc=cpvc)
        np.testing.assert_allclose(q.radii, p.radii * (pvc / cpvc) ** (1 / 3), rtol=1e-14)
        np.testing.assert_array_equal(q.positions, p.positions)
    np.testing.assert_allclose(with_pvc(p, 0.5).radii, p.radii * (0.5 / 0.63) ** (1 / 3), rtol=1e-14)
    with pytest.raises(ValueError, match=r"pvc must be a finite number in \[0.05, 0.63\]"):
        with_pvc(p, 0.64)
    with pytest.raises(ValueError, match=r"pvc must be a finite number in \[0.05, 0.5\]"):
        with_pvc(p, 0.55, cpvc=0.5)


def test_with_pvc_3d_with_explicit_cpvc():
    p = pack(3, SMALL_3D, seed=0)
    q = with_pvc(p, 0.45, cpvc=0.6)
    np.testing.assert_allclose(q.radii, p.radii * (0.45 / 0.6) ** (1 / 3), rtol=1e-14)
    with pytest.raises(ValueError, match="cpvc"):
        with_pvc(p, 0.45, cpvc=0.0)


# ------------------------------------------------------------------------------------------------
# packing_report
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "dim, size, pvc, rn", [(3, SMALL_3D, None, 1.0), (3, SMALL_3D, 0.5, 0.3), (2, SMALL_2D, 0.5, 1.0)]
)
def test_packing_report_matches_brute_force(dim, size, pvc, rn):
    p = pack(dim, size, pvc=pvc, seed=0)
    rep = packing_report(p, rn=rn)
    json.dumps(rep)  # JSON-serialisable as is

    max_gap = rn * p.mean_radius
    gaps, i, j = _gaps(p.positions, p.radii, p.box, periodic=False)
    near = gaps < max_gap
    m = int(near.sum())
    assert m > 0  # else the comparison below is vacuous
    degree = np.bincount(np.concatenate([i[near], j[near]]), minlength=p.n)

    assert rep["n"] == p.n and rep["dim"] == dim and rep["box"] == list(size)
    assert rep["volume_fraction"] == pytest.approx(p.volume_fraction, rel=1e-15)
    assert rep["mean_radius"] == pytest.approx(p.radii[0])
    assert rep["bonds"] == m
    assert rep["bonds_per_particle"] == pytest.approx(2 * m / p.n, rel=1e-15)
    assert rep["isolated_fraction"] == pytest.approx(np.mean(degree == 0))
    g = rep["gap"]
    assert g["count"] == m and g["n_overlapping"] == 0
    assert g["min"] == pytest.approx(gaps.min(), rel=1e-9)
    for key, q in (("p01", 1), ("p05", 5), ("p50", 50)):
        assert g[key] == pytest.approx(np.percentile(gaps[near], q), rel=1e-9)
    counts, edges = g["histogram"]["counts"], g["histogram"]["edges"]
    assert sum(counts) == m and len(edges) == len(counts) + 1
    assert edges[0] == 0.0 and edges[-1] == pytest.approx(max_gap)
    if dim == 2:
        assert rep["area_fraction"] == rep["volume_fraction"]
        assert rep["area_fraction"] == pytest.approx(np.sum(np.pi * p.radii**2) / np.prod(p.box), rel=1e-12)
    if pvc is None and dim == 3:
        # A jammed packing has ~6 contacts per sphere (isostatic); within a gap of r, more.
        assert rep["bonds_per_particle"] > 6.0
        assert g["min"] >= 0.005 * p.radii[0] * (1 - 1e-9)


def test_packing_report_without_near_pairs():
    lonely = Packing(positions=[[1.0, 1.0, 1.0], [8.0, 8.0, 8.0]], radii=[0.5, 0.5], box=[10.0, 10.0, 10.0])
    rep = packing_report(lonely)
    json.dumps(rep)
    assert rep["bonds"] == 0 and rep["isolated_fraction"] == 1.0 and rep["gap"]["min"] is None
    with pytest.raises(ValueError, match="rn"):
        packing_report(lonely, rn=0.0)
