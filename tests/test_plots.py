"""Figures: curve and sample panels, failed bonds drawn red at their reference positions, no pyplot leaks."""
import dataclasses
import math

import numpy as np
import pytest
from matplotlib.collections import EllipseCollection, LineCollection

from coatjax import plots
from coatjax.result import TestResult as _Result

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def synthetic_result(n_failed=3, dim=2, seed=0):
    """A hand-made TestResult: a row of particles with chain and skip bonds, a known set failed."""
    rng = np.random.default_rng(seed)
    n = 12
    x0 = np.zeros((n, dim))
    x0[:, 0] = 2.1 * np.arange(n) + 1.0
    x0[:, 1] = 1.0 + (np.arange(n) % 2) * 1.5
    if dim == 3:
        x0[:, 2] = rng.uniform(0, 3, n)
    x1 = x0.copy()
    x1[n // 2:, 0] += 0.01  # the right half pulled apart by 0.01 radii
    x1[:, 1] += rng.normal(0, 1e-3, n)
    bonds = np.array([(i, i + 1) for i in range(n - 1)] + [(i, i + 2) for i in range(n - 2)])
    alive = np.ones(len(bonds))
    failed = rng.choice(len(bonds), n_failed, replace=False)
    alive[failed] = 0.0
    strain = np.array([0.0, 1e-4, 2e-4, 3e-4, 3e-4, 4e-4, 4e-4])
    stress = np.array([0.0, 2.0, 3.0, 3.5, 2.5, 2.6, 1.0])
    return _Result(test="tension", strain=strain, stress=stress, modulus=2.5e4, max_stress=3.5,
                      strain_at_failure=4e-4, failed=True, options=dict(failure_drop=0.5), run_time=0.1, info={},
                      positions=x1, reference_positions=x0, radii=np.full(n, 1.0), bonds=bonds, alive=alive,
                   bond_strain=np.zeros(len(bonds)), bond_force=np.zeros(len(bonds)))


def _collection(ax, label, kind):
    found = [c for c in ax.collections if c.get_label() == label]
    assert len(found) == 1, [c.get_label() for c in ax.collections]
    assert isinstance(found[0], kind)
    return found[0]


@pytest.fixture
def no_pyplot_leak():
    import matplotlib.pyplot as plt

    before = list(plt.get_fignums())
    yield
    assert plt.get_fignums() == before, "a pyplot figure was left open"


@pytest.mark.parametrize("dim,n_failed", [(2, 3), (2, 0), (3, 5)])
def test_sample_failed_bonds_red_where_the_particles_are_drawn(dim, n_failed, no_pyplot_leak):
    r = synthetic_result(n_failed=n_failed, dim=dim, seed=dim + n_failed)
    ax = plots.plot_sample(r)
    failed = _collection(ax, plots.FAILED_LABEL, LineCollection)
    shown = _collection(ax, plots.PARTICLES_LABEL, EllipseCollection).get_offsets()
    segs = failed.get_segments()
    dead = np.flatnonzero(r.alive == 0)
    assert len(segs) == len(dead) == n_failed
    for seg, k in zip(segs, dead):
        i, j = r.bonds[k]
        np.testing.assert_allclose(seg, shown[[i, j]])
        assert not np.allclose(seg, r.reference_positions[[i, j], :2])  # magnified, not as loaded
    assert np.allclose(failed.get_colors()[0][:3], (1.0, 0.0, 0.0))
    intact = _collection(ax, plots.INTACT_LABEL, LineCollection)
    assert len(intact.get_segments()) == int(np.sum(r.alive != 0))


def test_sample_default_magnification_shows_two_radii(no_pyplot_leak):
    r = synthetic_result()
    scale = plots.displacement_scale(r)
    disp = np.linalg.norm((r.positions - r.reference_positions)[:, :2], axis=1)
    assert math.isclose(scale * np.percentile(disp, 99), plots.TARGET_DISPLACEMENT * r.radii.mean(), rel_tol=1e-12)
    assert 100 < scale < 300  # the right half moved by ~0.01 radii
    # a particle set loose and flying off does not decide the scale; large motions are not shrunk
    x1 = np.concatenate([r.positions] * 10)  # 120 particles, one of them 50 radii away
    x1[0, 0] += 50.0
    loose = dataclasses.replace(r, positions=x1, reference_positions=np.concatenate([r.reference_positions] * 10),
                                radii=np.concatenate([r.radii] * 10))
    assert plots.displacement_scale(loose) > 0.5 * scale
    moved = dataclasses.replace(r, positions=r.reference_positions + 10.0)
    assert plots.displacement_scale(moved) == 1.0
    ax = plots.plot_sample(r)
    particles = _collection(ax, plots.PARTICLES_LABEL, EllipseCollection)
    shown = particles.get_offsets()
    np.testing.assert_allclose(shown, (r.reference_positions + scale * (r.positions - r.reference_positions))[:, :2])
    assert f"x{scale:.3g}" in ax.get_title()
    ax = plots.plot_sample(r, magnification=1.0)
    shown = _collection(ax, plots.PARTICLES_LABEL, EllipseCollection).get_offsets()
    np.testing.assert_allclose(shown, r.positions[:, :2])
    with pytest.raises(ValueError, match="magnification"):
        plots.plot_sample(r, magnification=-1.0)


def test_curve_marks_peak_and_failure(no_pyplot_leak):
    r = synthetic_result()
    ax = plots.plot_curve(r)
    assert "strain (%)" in ax.get_xlabel() and "MPa" in ax.get_ylabel()
    title = ax.get_title()
    assert "25 GPa" in title and "3.5 MPa" in title and "0.04 %" in title
    lines = {line.get_label(): line for line in ax.get_lines()}
    peak = next(v for k, v in lines.items() if k.startswith("peak"))
    fail = next(v for k, v in lines.items() if k.startswith("failure"))
    assert (peak.get_xdata()[0], peak.get_ydata()[0]) == pytest.approx((3e-4 * 100, 3.5))
    # the failure point is the first equilibrium at or below half the peak: (4e-4, 1.0), not (4e-4, 2.6)
    assert (fail.get_xdata()[0], fail.get_ydata()[0]) == pytest.approx((4e-4 * 100, 1.0))


def test_real_result_figure(tension_result, tmp_path, no_pyplot_leak):
    r = tension_result
    fig = plots.result_figure(r)
    curve_ax, sample_ax = fig.axes[:2]
    assert len(curve_ax.get_lines()) >= 2
    failed = _collection(sample_ax, plots.FAILED_LABEL, LineCollection)
    assert int(np.sum(r.alive == 0)) > 0, "the tension test should have broken bonds"
    assert len(failed.get_segments()) == int(np.sum(r.alive == 0))
    assert fig.get_suptitle() == "" and plots.result_figure(r, title="zhu-77, seed 0").get_suptitle() == "zhu-77, seed 0"
    path = plots.save_result_figure(r, tmp_path / "sub" / "fig.png")
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def _paper_rows():
    rows = []
    rng = np.random.default_rng(1)
    for source, latex, A, B, stf in (("zhu", 77, 9.4, 24, 2.0), ("najafi", 40, 11, 60, 0.05)):
        for dim, test, rn in ((2, "tension", 1.0), (2, "bending", 1.0), (3, "tension", 1.0), (3, "bending", 1.0),
                              (3, "tension", 1.5)):
            for seed in (0, 1):
                rows.append(dict(source=source, latex=float(latex), dim=dim, test=test, rn=rn, seed=seed,
                                 modulus=1e4 * rng.uniform(1, 2), max_stress=rng.uniform(3, 10),
                                 strain_at_failure=rng.uniform(1e-3, 3e-3), failed=True, error="",
                                 binder_A=A, binder_B=B, binder_E=A * B, binder_stf=stf))
    return rows


def test_plot_paper(tmp_path, no_pyplot_leak):
    rows = _paper_rows()
    fig = plots.paper_figure(rows)
    assert len(fig.axes) == 6
    assert all(ax.get_yscale() == "log" for ax in fig.axes)
    # per panel: 2 sources x (2D, 3D [, 3D rn 1.5 in tension]) series with error bars, plus the binder films
    tension_ax, bending_ax = fig.axes[0], fig.axes[1]
    assert len(tension_ax.containers) == 6 and len(bending_ax.containers) == 4
    # the 2D (C0) series: one per source, circles for zhu; the plotted mean is the mean over seeds
    series = {c.lines[0].get_marker(): c for c in tension_ax.containers if c.lines[0].get_color() == "C0"}
    assert sorted(series) == ["o", "s"]
    zhu = [r["modulus"] for r in rows if (r["source"], r["dim"], r["test"], r["rn"]) == ("zhu", 2, "tension", 1.0)]
    assert float(np.ravel(series["o"].lines[0].get_ydata())[0]) == pytest.approx(np.mean(zhu))
    # binder film moduli A*B of Table 1 on the same axes (all eight films, both sources)
    film = [line for line in tension_ax.get_lines() if line.get_color() == "k"]
    assert sorted(np.concatenate([line.get_ydata() for line in film])) == pytest.approx(
        sorted([3.0, 73.5, 168.0, 660.0, 12.0, 225.6, 449.5, 1152.0]))
    path = plots.plot_paper(rows, tmp_path / "paper.png")
    assert path.read_bytes().startswith(PNG_MAGIC)


@pytest.fixture(scope="module")
def tension_result():
    import coatjax

    packing = coatjax.pack(2, (40, 10), pvc=0.63, seed=0)
    return coatjax.tension(packing, coatjax.parse_binder("zhu-77"))
