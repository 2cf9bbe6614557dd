"""Command line, run records (io) and the paper reproduction on a reduced set."""
import csv
import json
import math
import os
import sys
import warnings

import numpy as np
import pytest

from coatjax import cli, io, paper
from coatjax.binder import binder_table

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SIZE_2D = "40x10"  # the conftest's small 2D packing: shared packing cache and compiled programs


def test_tension_writes_curve_summary_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["tension", "--binder", "zhu-77", "--dim", "2", "--size", SIZE_2D, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    strain, stress = io.read_curve_csv(out / "curve.csv")
    assert len(strain) >= 5 and strain.shape == stress.shape
    assert strain[0] == 0.0 and stress[0] == 0.0 and np.all(np.diff(strain) >= 0)
    assert np.all(np.isfinite(stress)) and stress.max() > 0
    with open(out / "curve.csv") as fh:
        assert next(csv.reader(fh)) == ["strain", "stress_MPa"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["test"] == "tension" and summary["modulus"] > 0
    assert summary["max_stress"] == pytest.approx(stress.max())
    assert summary["strain_at_failure"] > 0 and summary["failed"] is True
    assert summary["valid"] is True and summary["problems"] == [] and "NOT VALID" not in printed
    assert summary["files"] == ["curve.csv", "curve.png"]  # written last: the set is complete
    assert sorted(p.name for p in out.iterdir()) == ["curve.csv", "curve.png", "summary.json"]
    assert summary["options"]["rn"] == 1.0 and summary["run_time"] > 0
    assert summary["packing"]["n"] == summary["info"]["particles"] > 10
    assert summary["binder"]["A"] == 9.4 and summary["sample"]["size"] == [40.0, 10.0]
    png = (out / "curve.png").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 10_000
    for word in ("modulus", "max stress", "strain at failure", "run time"):
        assert word in printed
    assert f"{summary['modulus']:.6g}" in printed


@pytest.mark.parametrize("args,names", [
    (["tension", "--binder", "foo"], "--binder"),
    (["tension", "--binder", "zhu-99"], "latex must be one of"),
    (["bending", "--binder", "nobody-40"], "source must be one of"),
    (["tension", "--size", "10x"], "--size"),
    (["tension", "--dim", "2", "--size", "40x10x10"], "--size"),
    (["tension", "--dim", "3"], "--size"),
    (["tension", "--size", "40x10x10x10"], "--size"),
    (["tension", "--dim", "4"], "--dim"),
    (["tension", "--pvc", "2"], "--pvc"),
    (["tension", "--pvc", "0.01"], "pvc"),
    (["tension", "--grip", "-1"], "--grip"),
    (["bending", "--zone", "abc"], "--zone"),
    (["tension", "--solver", "euler"], "--solver"),
    (["tension", "--size", "2x10"], "size"),
    (["tension", "--grip", "30"], "grip"),
    (["tension", "--smooth", "0.7"], "smooth"),
    (["bending", "--smooth", "x"], "--smooth"),
    (["tension", "--vtk", "--solver", "dynamics"], "--vtk"),
    (["bending", "--periodic-width"], "periodic_width needs a 3D packing"),
])
def test_bad_input_exits_2_with_one_line(args, names, tmp_path, capsys):
    argv = list(args)
    if "--binder" not in argv:
        argv += ["--binder", "zhu-77"]
    if "--size" not in argv:
        argv += ["--size", SIZE_2D]
    argv += ["--out", str(tmp_path / "bad")]
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    last = [line for line in err.replace("\r", "\n").splitlines() if line.strip()][-1]  # after any progress bar
    assert last.startswith("coatjax: error: ") and names in last
    assert "Traceback" not in err
    assert not (tmp_path / "bad" / "summary.json").exists()


def test_missing_out_and_command(capsys):
    for argv in (["tension", "--binder", "zhu-77", "--size", SIZE_2D], []):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2
    assert capsys.readouterr().err.count("coatjax: error: ") == 2


def test_parse_size():
    assert cli.parse_size("100x10x10") == (100.0, 10.0, 10.0)
    assert cli.parse_size("300X30") == (300.0, 30.0)
    for bad in ("10x", "x", "10x-3", "axb", "10xnan"):
        with pytest.raises(Exception):
            cli.parse_size(bad)


def test_pack_command(tmp_path, capsys):
    out = tmp_path / "pack"
    assert cli.main(["pack", "--size", SIZE_2D, "--seed", "0", "--out", str(out)]) == 0
    report = json.loads((out / "packing.json").read_text())
    printed = capsys.readouterr().out
    assert report["dim"] == 2 and report["box"] == [40.0, 10.0] and report["n"] > 10 and report["bonds"] > 0
    assert json.loads(printed[:printed.rindex("}") + 1]) == report
    data = np.load(out / "packing.npz")
    assert data["positions"].shape == (report["n"], 2)


def test_pack_with_a_size_distribution_from_a_csv(tmp_path, capsys):
    curve = tmp_path / "sedigraph.csv"
    curve.write_text("diameter,percent_finer\n1.2,0\n2,45\n3.2,100\n")
    out = tmp_path / "pack"
    assert cli.main(["pack", "--size", "30x10", "--psd", str(curve), "--out", str(out)]) == 0
    report = json.loads((out / "packing.json").read_text())
    assert report["psd"] == "sedigraph.csv" and report["box"] == [30.0, 10.0]
    assert 1.2 * 0.9 < report["size"]["d10"] < report["size"]["d50"] < report["size"]["d90"] < 3.2 * 1.1
    radii = np.load(out / "packing.npz")["radii"]
    assert np.ptp(radii) > 0 and radii.size == report["n"]


@pytest.mark.parametrize("extra, words", [
    (["--size", "30x10", "--psd", "lognormal:2"], "argument --psd: psd 'lognormal:D50,GSD[,TAILS]' needs two or three"),
    (["--size", "30x10", "--psd", "lognormal:2,0.5"], "gsd must be a number in (1, 4]"),
    (["--size", "30x5", "--psd", "lognormal:2,1.3"], "size (every box length, in the psd's length unit)"),
    (["--size", "30x10", "--psd", "nofile.csv"], "psd file nofile.csv does not exist"),
])
def test_a_bad_psd_exits_2_naming_it(extra, words, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["pack", *extra, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and words in err and "Traceback" not in err


def test_a_test_runs_on_a_saved_packing_as_on_the_packed_one(tmp_path, capsys):
    """``--packing FILE`` runs what ``coatjax pack`` wrote, and gives the figures of the same
    sample packed in place; ``--binder`` takes a film's own data."""
    assert cli.main(["pack", "--size", SIZE_2D, "--out", str(tmp_path / "pack")]) == 0
    film = "A=9.4,B=24,stf=2.0"  # zhu-77's Table 1 row
    assert cli.main(["tension", "--binder", film, "--packing", str(tmp_path / "pack" / "packing.npz"), "--vtk",
                     "--out", str(tmp_path / "saved")]) == 0
    assert cli.main(["tension", "--binder", "Zhu-77", "--size", SIZE_2D, "--out", str(tmp_path / "packed")]) == 0
    saved, packed = (json.loads((tmp_path / k / "summary.json").read_text()) for k in ("saved", "packed"))
    for figure in ("modulus", "max_stress", "strain_at_failure"):
        assert saved[figure] == packed[figure]
    assert saved["binder"]["A"] == packed["binder"]["A"] == 9.4 and saved["binder"]["spec"] == film
    assert saved["sample"]["packing"].endswith("packing.npz") and saved["sample"]["size"] == [40.0, 10.0]
    assert saved["sample"]["seed"] is None and packed["sample"]["seed"] == 0
    vtk = [f"vtk/frame_{k:04d}.vtu" for k in range(len(saved["strain"]))] + ["vtk/sample.pvd"]  # a frame a point
    assert saved["files"] == ["curve.csv", "curve.png", *vtk] and all((tmp_path / "saved" / f).is_file() for f in vtk)
    assert saved["options"]["frames"] is True and packed["options"]["frames"] is False
    assert packed["files"] == ["curve.csv", "curve.png"] and not (tmp_path / "packed" / "vtk").exists()


@pytest.mark.parametrize("extra, words", [
    (["--size", SIZE_2D], "leave out --size"), (["--seed", "1", "--pvc", "0.5"], "leave out --seed, --pvc"),
    (["--psd", "lognormal:2,1.3"], "leave out --psd"),
    ([], "not a saved packing"),
])
def test_a_bad_saved_packing_run_exits_2_naming_why(extra, words, tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("positions")
    with pytest.raises(SystemExit) as exc:
        cli.main(["bending", "--binder", "zhu-77", "--packing", str(notes), *extra, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and words in err and "Traceback" not in err


def test_python_dash_m(tmp_path, monkeypatch, capsys):
    # ``python -m coatjax`` runs coatjax/__main__.py; run it in-process (a subprocess would re-import JAX)
    import runpy

    monkeypatch.setattr(sys, "argv", ["coatjax", "tension", "--binder", "foo", "--size", SIZE_2D,
                                      "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as exc:
        runpy.run_module("coatjax", run_name="__main__")
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("coatjax: error: argument --binder")


def test_curve_csv_round_trip(tmp_path):
    class R:
        strain = np.array([0.0, 1e-4, 2.5e-4])
        stress = np.array([0.0, 1.23456789012345, 0.5])

    path = io.write_curve_csv(R, tmp_path / "a" / "c.csv")
    strain, stress = io.read_curve_csv(path)
    np.testing.assert_array_equal(strain, R.strain)
    np.testing.assert_array_equal(stress, R.stress)
    (tmp_path / "bad.csv").write_text("x,y\n1,2\n")
    with pytest.raises(ValueError, match="header"):
        io.read_curve_csv(tmp_path / "bad.csv")


def test_paper_plan_covers_the_study():
    runs = paper.plan()
    assert len(runs) == 8 * 3 * (2 + 3)  # binders x seeds x (2D: tension, bending; 3D: + tension rn 1.5)
    assert {r[2] for r in runs} == {(300.0, 30.0), (100.0, 10.0, 10.0)}
    extra = [r for r in runs if r[7] != 1.0]
    assert len(extra) == 8 * 3 and all(r[0] == 3 and r[6] == "tension" and r[7] == 1.5 for r in extra)
    quick = paper.plan(seeds=(4, 5), quick=True)
    assert {r[1] for r in quick} == {4} and len(quick) == 8 * 5
    with pytest.raises(ValueError):
        paper.plan(binders=["zhu-1"])


def test_paper_reproduce_reduced(tmp_path, monkeypatch):
    # the quick set restricted to two binders in 2D, on the small 40x10 packing shared with the tests above
    monkeypatch.setitem(paper.QUICK_SIZES, 2, (40.0, 10.0))
    binders = ["zhu-77", "najafi-40"]
    rows = paper.reproduce(tmp_path, quick=True, progress=False, binders=binders, dims=(2,))
    assert len(rows) == 4
    with open(tmp_path / "results.csv", newline="") as fh:
        written = list(csv.DictReader(fh))
    assert len(written) == 4
    assert {(r["source"], float(r["latex"]), r["test"]) for r in written} == {
        (s, lx, t) for s, lx in (("zhu", 77.0), ("najafi", 40.0)) for t in ("tension", "bending")}
    table = {(t["source"], t["latex_wt_pct"]): t for t in binder_table()}
    for r in written:
        assert r["error"] == "", r["error"]
        assert r["dim"] == "2" and r["seed"] == "0" and float(r["rn"]) == 1.0
        assert float(r["modulus"]) > 0 and float(r["max_stress"]) > 0 and float(r["strain_at_failure"]) > 0
        t = table[(r["source"], float(r["latex"]))]
        assert float(r["binder_E"]) == pytest.approx(t["A_MPa"] * t["B"])
        assert float(r["binder_stf"]) == pytest.approx(t["stf_pct"] / 100)
    summary = paper.read_csv(tmp_path / "summary.csv")
    assert len(summary) == 4
    for s in summary:
        match = [r for r in rows if (r["source"], r["latex"], r["test"]) == (s["source"], s["latex"], s["test"])]
        assert s["n"] == 1 and s["modulus_mean"] == pytest.approx(match[0]["modulus"])
        assert math.isnan(s["modulus_std"])
        assert s["modulus_over_binder_E"] == pytest.approx(s["modulus_mean"] / s["binder_E"])
    assert (tmp_path / "paper.png").read_bytes().startswith(PNG_MAGIC)
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["runs"] == 4 and timing["errors"] == 0 and timing["total_wall_time_s"] > 0

    # Resume: drop the last row from results.csv; only that run is done again.
    lines = (tmp_path / "results.csv").read_text().splitlines(keepends=True)
    (tmp_path / "results.csv").write_text("".join(lines[:-1]))
    resumed = paper.reproduce(tmp_path, quick=True, progress=False, binders=binders, dims=(2,), resume=True)
    assert [paper._run_key(r) for r in resumed] == [paper._run_key(r) for r in rows]
    assert [r["run_time"] for r in resumed[:3]] == [float(w["run_time"]) for w in written[:3]]  # kept, not rerun
    assert resumed[3]["run_time"] != float(written[3]["run_time"])
    assert resumed[3]["modulus"] == pytest.approx(rows[3]["modulus"], rel=1e-9)


def test_tension_with_the_smooth_model(tmp_path, capsys):
    out = tmp_path / "smooth"
    assert cli.main(["tension", "--binder", "zhu-58", "--dim", "2", "--size", "24x8", "--smooth", "0.1",
                     "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["options"]["smooth"] == 0.1 and summary["modulus"] > 0 and summary["max_stress"] > 0
    assert (out / "curve.png").stat().st_size > 0


def test_sweep_command_runs_a_toml_grid(tmp_path):
    config = tmp_path / "sweep.toml"
    config.write_text('test = "tension"\ndim = 2\nsize = [24, 8]\n[grid]\nbinder = ["zhu-58", "najafi-80"]\n'
                      'rn = [0.9, 1.1]\n[options]\ngrip = 4.0\n')
    out = tmp_path / "sweep"
    assert cli.main(["sweep", str(config), "--out", str(out)]) == 0
    with open(out / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(float(r["A"]), float(r["rn"])) for r in rows] == [(15.5, 0.9), (15.5, 1.1), (4.9, 0.9), (4.9, 1.1)]
    assert [r["binder"] for r in rows] == ["zhu-58", "zhu-58", "najafi-80", "najafi-80"]
    assert all(r["size"] == "24x8" for r in rows)
    assert all(float(r["modulus"]) > 0 and r["seed"] == "0" for r in rows)
    assert (out / "sweep.png").read_bytes().startswith(PNG_MAGIC)
    assert json.loads((out / "sweep.json").read_text())["runs"] == 4
    # Each row's packing by its seed and its PVC (the packings' default where the row set none).
    assert "packing" not in rows[0] and all(float(r["pvc"]) == 0.63 for r in rows)
    # Resume: a file cut inside its third row keeps two rows and runs the other two again; a
    # whole file runs nothing.
    data = (out / "sweep.csv").read_bytes()
    lines = data.splitlines(keepends=True)
    (out / "sweep.csv").write_bytes(b"".join(lines[:3]) + lines[3][: len(lines[3]) // 2])
    with pytest.warns(RuntimeWarning, match=r"sweep.csv: line 4 \(cut short\) not kept"):
        assert cli.main(["sweep", str(config), "--out", str(out), "--resume"]) == 0
    assert (out / "sweep.csv").read_bytes() == data  # the same rows, the same figures
    assert cli.main(["sweep", str(config), "--out", str(out), "--resume"]) == 0
    assert json.loads((out / "sweep.json").read_text())["runs"] == 4
    # A params list must match the rows; errors name the key.
    config.write_text('test = "tension"\ndim = 2\nsize = [24, 8]\n[grid]\nrn = [0.9, 1.1]\n[params]\nA = [1, 2, 3]\n')
    with pytest.raises(SystemExit):
        cli.main(["sweep", str(config), "--out", str(out)])
    with pytest.raises(ValueError, match="params.A has 3 values for 2 rows"):
        cli.sweep_config(config)


def test_a_results_file_cut_at_any_byte_resumes_its_complete_rows_only(tmp_path):
    """A kill mid-write (of an older file, or of a copy) leaves a cut ``results.csv``: at every
    byte offset, resume keeps exactly the rows written whole, warns where it drops one, and never
    raises."""
    full = []
    for k, (source, latex) in enumerate((("zhu", 77.0), ("najafi", 40.0), ("zhu", 58.0))):
        full.append(dict(source=source, latex=latex, dim=2, test="tension", rn=1.0, rb=1.0, seed=k, size="60x12",
                         pvc=0.63, particles=100 + k, bonds=250 + k, broken=3, modulus=1234.5 + k, max_stress=6.5,
                         strain_at_failure=0.0031, failed=k != 1, run_time=1.25, binder_A=9.4, binder_B=24.0,
                         binder_E=225.6, binder_stf=2.0, warnings="w | x" if k == 2 else "", error=""))
    path = tmp_path / "results.csv"
    paper.write_results(full, path)
    data = path.read_bytes()
    # Where each row's fields end (before its "\r\n"): a row cut only in its line ending is whole.
    ends = [i for i, b in enumerate(data) if b == ord("\r")][1:]
    assert len(ends) == len(full)
    for cut in range(len(data) + 1):
        path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            kept = paper.resumable_rows(path)
        assert len(kept) == sum(1 for e in ends if e <= cut), cut
        for row, original in zip(kept, full):
            assert paper._run_key(row) == paper._run_key(original)
            assert row["modulus"] == original["modulus"] and row["failed"] == original["failed"]
            assert row["warnings"] == original["warnings"]
        tail = data[:cut].rsplit(b"\n", 1)[-1]  # what follows the last line ending
        partial = tail.rstrip(b"\r") != b"" and cut not in ends and cut - 1 not in ends
        if partial or not kept:
            assert caught, cut  # a dropped row, or that nothing was kept, is said
        else:
            assert not caught, cut


def test_one_out_folder_holds_one_run_at_a_time(tmp_path, capsys):
    """A second run into a folder that a live run holds is refused at once, by name; a lock left
    by a run that died is taken over; --out naming a file is refused before any work."""
    import socket
    import subprocess

    out = tmp_path / "pack"
    out.mkdir()
    lock = out / io.LOCK_NAME
    lock.write_text(f"{os.getpid()}@{socket.gethostname()}")  # held by a live process: this one
    with pytest.raises(SystemExit) as exc:
        cli.main(["pack", "--size", SIZE_2D, "--out", str(out)])
    assert exc.value.code == 2 and "in use by another coatjax run" in capsys.readouterr().err
    assert not (out / "packing.json").exists() and lock.exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lock.write_text(f"{dead.stdout.strip()}@{socket.gethostname()}")  # its process has ended
    assert cli.main(["pack", "--size", SIZE_2D, "--out", str(out)]) == 0
    assert (out / "packing.json").exists() and not lock.exists()  # released at the end
    assert sorted(p.name for p in out.iterdir()) == ["packing.json", "packing.npz"]  # no temporaries left
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    with pytest.raises(SystemExit) as exc:
        cli.main(["tension", "--binder", "zhu-77", "--size", SIZE_2D, "--out", str(a_file)])
    assert exc.value.code == 2 and "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("top, tables, words", [
    ("", '[grid]\nrnn = [0.8, 1.0]\n', "[grid] has unknown keys ['rnn']"),
    ("", '[params]\nAA = 3\n', "[params] has unknown keys ['AA']"),
    ("", '[grid]\nrn = []\n', "grid.rn must be a non-empty list"),
    ("", '[grid]\nrn = 1.0\n', "grid.rn must be a non-empty list"),
    ("", '[grid]\nrn = ["abc"]\n', "grid.rn[0] must be a number, got 'abc'"),
    ("", '[grid]\nbinder = [77]\n', "grid.binder[0] must be a Table 1 name"),
    ("", '[grid]\nrn = [1.0]\n[params]\nrn = []\n', "params.rn is an empty list"),
    ("", '[grid]\nrn = [1.0]\n[params]\nA = "x"\n', "params.A must be a number"),
    ("seeds = []\n", "", "seeds must be a non-empty list"),
    ('seeds = ["a"]\n', "", "seeds must be a non-empty list"),
    ('pvc = "0.5"\n', "", "pvc must be a number"),
    ('size = "20x6"\n', "", "size must be a list of 2 box lengths in radii"),
    ("", '[grid]\nbinder = ["zhu-99"]\n', "grid.binder 'zhu-99': latex must be one of"),
    ("", '[grid]\nrn = [1.0]\n[options]\ngripp = 5\n', "unknown [options] keys ['gripp']"),
    ("", '[grid]\nrn = [1.0]\n[options]\nsmooth = 0.1\n', "unknown [options] keys ['smooth']"),
    ("", '[grid]\nbinder = ["zhu-77"]\n[params]\nA = 3\n', "a binder sets A, B and stf; give either binder or ['A']"),
])
def test_a_sweep_config_names_what_is_wrong(tmp_path, top, tables, words):
    config = tmp_path / "sweep.toml"
    size = "" if "size" in top else "size = [24, 8]\n"
    binder = "" if "binder" in tables or "[options]" in tables else '[options]\n'
    config.write_text('test = "tension"\ndim = 2\n' + size + top + tables + binder)
    with pytest.raises(ValueError) as err:
        cli.sweep_config(config)
    assert str(config) in str(err.value) and words in str(err.value)


def test_a_sweep_config_takes_binders_by_name_in_any_case_or_by_their_film_data(tmp_path):
    config = tmp_path / "sweep.toml"
    config.write_text('test = "bending"\ndim = 2\nsize = [24, 8]\n[grid]\nbinder = ["Zhu-77", "A=15.5,B=29,stf=0.41"]\n'
                      '[options]\nsupport = 4.0\n')
    cfg = cli.sweep_config(config)
    assert [(r["A"], r["B"], r["stf"]) for r in cfg["rows"]] == [(9.4, 24.0, 2.0), (15.5, 29.0, 0.41)]
    assert [r["binder"] for r in cfg["rows"]] == ["Zhu-77", "A=15.5,B=29,stf=0.41"]
    assert cfg["options"] == {"support": 4.0}
    config.write_text('test = "tension"\ndim = 3\nsize = [30, 6, 8]\n[grid]\nbinder = ["zhu-77"]\n[options]\n'
                      'periodic_width = true\n')
    assert cli.sweep_config(config)["options"] == {"periodic_width": True}
    config.write_text('test = "bending"\ndim = 2\nsize = [24, 8]\n[grid]\nrn = [0.9, 1.1]\n'
                      '[params]\nbinder = ["zhu-38", "najafi-40"]\n')
    cfg = cli.sweep_config(config)  # one binder per row
    assert [(r["binder"], r["A"], r["rn"]) for r in cfg["rows"]] == [("zhu-38", 32.0, 0.9), ("najafi-40", 11.0, 1.1)]
