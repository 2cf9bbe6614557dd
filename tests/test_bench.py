"""The error-against-run-time benchmark: its Pareto front and a reduced run end to end."""
import csv

import jax
import numpy as np
import pytest

from coatjax import bench, cli

PNG_MAGIC = b"\x89PNG"


def test_pareto_front_keeps_exactly_the_undominated_points():
    seconds = np.array([1.0, 2.0, 3.0, 2.5, 0.5, 3.0])
    errors = np.array([1e-2, 1e-3, 1e-4, 1e-2, 1e-1, 1e-4])
    # 3 is beaten by 1 (faster and as accurate or better); 2 and 5 tie and both stay.
    np.testing.assert_array_equal(bench.pareto(seconds, errors), [True, True, True, False, True, True])
    rng = np.random.default_rng(0)
    s, e = rng.random(50), rng.random(50)
    front = bench.pareto(s, e)
    for k in range(50):  # no point beats a front point; every other point is beaten by one
        beaten = np.any((s <= s[k]) & (e <= e[k]) & ((s < s[k]) | (e < e[k])))
        assert beaten != front[k]


def test_front_pools_the_default_and_keeps_size_and_float32_out_of_it():
    def rows(other_seconds):
        row = lambda knob, seconds, error, default=False: dict(dim=2, test="tension", knob=knob, seconds=seconds,
                                                               error=error, default=default, on_front=False)
        return [row("step", 1.0, 1e-3, True), row("force_tol", 1.2, 1e-3, True), row("break_tol", 5.0, 1e-3, True),
                row("step", other_seconds, 1e-3), row("dtype", 0.5, 1e-3), row("size", 0.1, 1e-9)]

    beaten = rows(1.1)  # faster than the default's median (1.2 s), as accurate
    bench.mark_front(beaten, 2, "tension")
    assert [r["on_front"] for r in beaten] == [False, False, False, True, True, False]
    kept = rows(1.3)  # slower than the median: the default (all three of its runs) is on the front
    bench.mark_front(kept, 2, "tension")
    assert [r["on_front"] for r in kept] == [True, True, True, False, True, False]
    # The float32 point is not part of the float64 front: it does not push the default off.
    assert kept[4]["seconds"] < 1.0 and kept[0]["on_front"]


def test_default_variant_is_recognised():
    marks = [bench.is_default(v) for v in bench.variants()]
    assert sum(marks) == 4  # once in each quasi-static knob's range and once in the size range
    assert all(v.solver == "quasistatic" and v.scale == 1.0 for v, m in zip(bench.variants(), marks) if m)


def test_reduced_benchmark_writes_csv_and_plot(tmp_path, monkeypatch):
    jax.clear_caches()  # so that whether a variant compiles does not depend on earlier tests
    few = [bench.Variant("step", 0.4, options=(("step", 0.4),)), bench.Variant("step", 0.1, options=(("step", 0.1),)),
           bench.Variant("force_tol", 1e-4, options=(("force_tol", 1e-4),))]
    monkeypatch.setattr(bench, "variants", lambda quick=False, dim=2: few)
    monkeypatch.setitem(bench.QUICK_SIZES, 2, (24.0, 8.0))
    assert cli.main(["bench", "--out", str(tmp_path), "--quick", "--repeats", "2", "--dims", "2",
                     "--tests", "tension"]) == 0
    with open(tmp_path / "bench.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["knob"], float(r["value"])) for r in rows] == [("step", 0.4), ("step", 0.1), ("force_tol", 1e-4)]
    assert [r["default"] for r in rows] == ["False", "True", "False"]
    for r in rows:
        errors = [float(r[f"error_{q}"]) for q in ("modulus", "max_stress", "strain_at_failure")]
        assert float(r["error"]) == max(errors) and 0 <= max(errors) < 0.05  # close to the reference
        assert float(r["seconds"]) > 0 and r["runs"] == "2"
    assert any(r["on_front"] == "True" for r in rows)
    # Every variant is warmed up outside its timed runs (its options are static: it compiles).
    # Each compiles anew (the reference runs other options), and on a scene this small compiling
    # takes longer than a run: a timed run that compiled, or a missing warm-up, fails this. (So
    # does tracing with a load from the suite's persistent cache: 0.40 to 0.45 s against 0.04 s.)
    assert all(float(r["compile_seconds"]) > float(r["seconds"]) for r in rows)
    assert (tmp_path / "bench.png").read_bytes().startswith(PNG_MAGIC)

    # Rerunning one knob keeps the other rows as they were and replaces that knob's.
    kept = [r for r in rows if r["knob"] == "step"]
    rerun = bench.run(tmp_path, quick=True, repeats=1, dims=(2,), tests=("tension",), knobs=["force_tol"],
                      progress=False)
    with open(tmp_path / "bench.csv", newline="") as fh:
        again = list(csv.DictReader(fh))
    assert [r["knob"] for r in again] == ["force_tol", "step", "step"] and [r["runs"] for r in again] == ["1", "2", "2"]
    for old, new in zip(kept, again[1:]):
        assert {k: v for k, v in old.items() if k != "on_front"} == {k: v for k, v in new.items() if k != "on_front"}
    assert sum(r["on_front"] for r in rerun) >= 1  # the front is marked over kept and new rows
    with pytest.raises(ValueError, match="knobs must be among"):
        bench.run(tmp_path, quick=True, dims=(2,), tests=("tension",), knobs=["rate"], progress=False)
