"""Files written whole or not at all, and results that say when they cannot be trusted."""
import json

import numpy as np
import pytest

import coatjax as cj
from coatjax import io, loading


def test_an_atomic_write_replaces_the_file_only_when_it_completes(tmp_path):
    path = tmp_path / "summary.json"
    io.write_text(path, "old")
    with pytest.raises(RuntimeError):
        with io.atomic(path) as tmp:
            assert tmp.parent == path.parent and tmp.suffix == path.suffix and tmp != path
            tmp.write_text("half a fi")
            raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temporary left behind
    io.write_text(path, "new")
    assert path.read_text() == "new" and len(list(tmp_path.iterdir())) == 1


def test_writers_keep_the_previous_file_when_they_fail(tmp_path):
    """A writer that raises half-way (here: a value JSON cannot hold) leaves the file it would have
    replaced as it was."""
    path = io.write_json({"a": 1}, tmp_path / "d.json")
    with pytest.raises(TypeError):
        io.write_json({"a": object()}, path)
    assert json.loads(path.read_text()) == {"a": 1}
    assert len(list(tmp_path.iterdir())) == 1


@pytest.mark.parametrize("stats, balance, missed, words", [
    (dict(unconverged=3, minimisations=40), 1e-7, False, ["3 of 40 equilibria"]),
    (dict(unconverged=0, minimisations=40), 0.5, False, ["grips do not balance"]),
    (dict(unconverged=0, minimisations=40), float("nan"), False, ["grips do not balance"]),
    (dict(unconverged=0, minimisations=40), 1e-7, True, ["contact set-up did not search"]),
    (dict(unconverged=2, minimisations=9), 0.2, True, ["2 of 9", "balance", "contact"]),
    (dict(unconverged=0, minimisations=40), 1e-7, False, []),
    # Past failure, loose fragments need not settle: only the equilibria before it count.
    (dict(unconverged=2, unconverged_before_failure=0, minimisations=40), 1e-7, False, []),
    (dict(unconverged=2, unconverged_before_failure=1, minimisations=40), 1e-7, False, ["1 of 40"]),
])
def test_problems_name_each_reason_a_result_cannot_be_trusted(stats, balance, missed, words):
    problems = loading._problems(stats, balance, missed)
    assert len(problems) == len(words)
    assert all(w in p for w, p in zip(words, problems))
    diverged = loading._problems(stats, balance, missed, stress=[0.0, 1.0, float("nan"), float("inf")])
    assert diverged[0] == "the load path diverged: 2 of 4 curve points are not finite" and diverged[1:] == problems


def test_a_result_carries_its_validity_to_its_summary(tmp_path):
    packing = cj.pack(2, (20, 6), seed=0)
    res = cj.tension(packing, cj.binder_from_table("zhu", 58))
    assert res.valid and res.problems == ()
    path = io.write_summary_json(res, tmp_path / "summary.json")
    record = json.loads(path.read_text())
    assert record["valid"] is True and record["problems"] == []
    # A run stopped before failure is valid, and its strain at failure is the end of the run
    # (a lower bound), marked by failed=False.
    short = cj.tension(packing, cj.binder_from_table("zhu", 58), max_strain=1e-4)
    assert short.valid and not short.failed
    assert short.strain_at_failure == pytest.approx(short.strain[-1]) and short.strain_at_failure <= 1e-4 + 1e-12
    assert np.isfinite(short.modulus) and short.modulus > 0


def test_vtk_frames_hold_the_particles_and_bonds_meshio_reads_back(tmp_path):
    """The .vtu frames read back (meshio) with every particle and bond, the bonds' strains are the
    gap strains of the positions written, their forces eq. (1)'s, and the .pvd orders the frames
    by strain."""
    import xml.etree.ElementTree as ET

    import meshio

    packing = cj.pack(2, (20, 6), seed=0)
    binder = cj.binder_from_table("zhu", 58)
    res = cj.tension(packing, binder)
    assert res.failed and res.info["broken"] > 0
    series = res.to_vtk(tmp_path / "vtk")
    entries = ET.parse(series).getroot().find("Collection").findall("DataSet")
    assert [int(e.get("timestep")) for e in entries] == [0, 1]
    first, last = (meshio.read(series.parent / e.get("file")) for e in entries)
    n = packing.n
    for mesh, x in ((first, res.reference_positions), (last, res.positions)):
        assert mesh.points.shape == (n, 3) and np.array_equal(mesh.points[:, :2], x) and not mesh.points[:, 2].any()
        assert np.array_equal(mesh.cells_dict["line"], res.bonds) and len(mesh.cells_dict["vertex"]) == n
        assert np.array_equal(mesh.point_data["radius"], res.radii)
    lines = [k for k, c in enumerate(last.cells) if c.type == "line"][0]
    strain, force, broken = (last.cell_data[k][lines] for k in ("strain", "force", "broken"))
    i, j = res.bonds.T
    gap = lambda x: np.linalg.norm(x[j] - x[i], axis=1) - res.radii[i] - res.radii[j]
    h0 = gap(res.reference_positions)
    np.testing.assert_allclose(strain, (gap(res.positions) - h0) / h0, rtol=1e-7, atol=1e-9)
    intact = broken == 0
    area = np.pi * np.mean(res.radii) ** 2
    np.testing.assert_allclose(force[intact], binder.A * area * -np.expm1(-binder.B * strain[intact]) *
                               (strain[intact] > 0) + binder.A * binder.B * area * np.minimum(strain[intact], 0),
                               rtol=1e-9, atol=1e-12)
    assert not force[~intact].any() and broken.sum() == res.info["broken"]
    assert strain[intact].max() <= binder.stf * (1 + 1e-6)  # the hard model keeps no bond past stf
    assert last.point_data["broken_bonds"].sum() == 2 * res.info["broken"]
    np.testing.assert_allclose(last.point_data["displacement"][:, :2], res.positions - res.reference_positions)
    assert not first.cell_data["broken"][lines].any() and not first.cell_data["strain"][lines].any()
    assert sorted(p.name for p in series.parent.iterdir()) == ["frame_0000.vtu", "frame_0001.vtu", "sample.pvd"]
    with pytest.raises(ValueError, match="is a file"):
        res.to_vtk(series)


@pytest.mark.parametrize("smooth, solver", [(None, "iterative"), (None, "direct"), (0.1, "auto")])
def test_frames_follow_the_curve_point_by_point(tmp_path, smooth, solver):
    """``frames=True`` keeps the sample at every point of the curve (the hard model's compiled
    and host loops, the smooth model's driver): the first as loaded, each bond's state never
    recovering, the last as the result ends; the figures are those of the run without frames,
    and to_vtk writes one file per frame."""
    import xml.etree.ElementTree as ET

    import meshio

    packing = cj.pack(2, (20, 6), seed=0)
    binder = cj.binder_from_table("zhu", 58)
    options = dict(smooth=smooth, solver_options=cj.QuasiStatic(linear_solver=solver) if smooth is None else None)
    plain = cj.tension(packing, binder, **options)
    res = cj.tension(packing, binder, frames=True, **options)
    assert (res.modulus, res.max_stress, res.strain_at_failure) == (plain.modulus, plain.max_stress,
                                                                    plain.strain_at_failure)
    assert plain.frames == () and len(res.frames) == len(res.strain) > 5
    assert [f.strain for f in res.frames] == list(res.strain) and [f.stress for f in res.frames] == list(res.stress)
    assert np.array_equal(res.frames[0].positions, res.reference_positions) and res.frames[0].alive.min() > 0
    np.testing.assert_allclose(res.frames[-1].positions, res.positions, atol=1e-9)
    np.testing.assert_allclose(res.frames[-1].alive, res.alive, atol=1e-12)
    alive = np.array([f.alive for f in res.frames])
    assert np.all(np.diff(alive, axis=0) <= 1e-12)  # a broken or softened bond never recovers
    if smooth is None:
        assert [int(np.sum(f.alive == 0)) for f in res.frames][-1] == res.info["broken"]
    series = res.to_vtk(tmp_path / "vtk")
    entries = ET.parse(series).getroot().find("Collection").findall("DataSet")
    assert [int(e.get("timestep")) for e in entries] == list(range(len(res.frames)))
    assert len(list((tmp_path / "vtk").glob("frame_*.vtu"))) == len(res.frames)
    k = len(res.frames) // 2
    mesh = meshio.read(series.parent / entries[k].get("file"))  # frame k: the curve's point k
    assert np.array_equal(mesh.points[:, :2], res.frames[k].positions)
    assert np.array_equal(mesh.point_data["radius"], res.radii)
    plain.to_vtk(tmp_path / "vtk")  # a shorter series into the same folder leaves no stale frames
    assert sorted(p.name for p in (tmp_path / "vtk").iterdir()) == ["frame_0000.vtu", "frame_0001.vtu", "sample.pvd"]
    with pytest.raises(ValueError, match="frames must be True or False"):
        cj.LoadControl(frames="yes")
    with pytest.raises(ValueError, match="frames needs solver='quasistatic'"):
        cj.tension(packing, binder, solver="dynamics", frames=True)
