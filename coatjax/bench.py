"""Error against run time: how much accuracy each second of a virtual test buys.

For tension and bending in 2D and 3D, every *knob* that trades accuracy for time is turned over
a range while the others stay at their defaults, and each run's modulus, peak stress and failure
strain are compared with a tightly converged *reference* of the same scene:

- quasi-static ``step`` (largest strain increment of a bond per load step, in units of stf),
- quasi-static ``force_tol`` (equilibrium tolerance) and ``break_tol`` (how closely the first
  failure of a step is located),
- ``dtype``: the quasi-static solver in float32 (value 32) against the default float64,
- ``dynamics`` against quasi-static, over the dynamics solver's loading ``rate``,
- sample ``size``: the default run on samples of 0.7 and 1 times the length against a reference
  on a sample twice as long (the finite-size error; the other knobs' references share their scene).

The reference is the quasi-static solver with ``step = 0.02``, ``break_tol = 1e-4`` and
``force_tol = 1e-9``. The error of a run is the largest relative error of its three figures.
Times are wall-clock seconds of the run after compilation (each variant is run once first to
compile, since the solver's options are static in its compiled loop; that run's extra time is
reported as ``compile_seconds``), medians of ``repeats``
(one run for the dynamics solver, whose runs are long).

Writes ``bench.csv`` (one row per run) and ``bench.png`` (error against time per scene, the
Pareto front drawn and the default marked), and prints the default's error and whether it sits
on the front. ``coatjax bench --out runs/bench`` (``--quick`` for a smoke run; ``--knobs step
force_tol`` reruns those knobs only and keeps the other rows of ``bench.csv``).
"""
from __future__ import annotations

import csv
import dataclasses
import statistics
import time
import warnings
from pathlib import Path

import numpy as np

from coatjax import io
from coatjax.summary import FIGURES

# Bending needs a sample at least two pull-up zones (40 radii) long, also at the size knob's 0.7.
SIZES = {2: (60.0, 12.0), 3: (60.0, 6.0, 6.0)}
QUICK_SIZES = {2: (44.0, 8.0), 3: (44.0, 5.0, 5.0)}
BINDER = "zhu-58"
REFERENCE = dict(step=0.02, break_tol=1e-4, force_tol=1e-9)
COLUMNS = ("dim", "test", "size", "knob", "value", "default", "seconds", "compile_seconds", "runs",
           *(f"error_{q}" for q in FIGURES), "error", "on_front", *FIGURES)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One point of a knob's range: ``solver`` and its options, on a sample ``scale`` times the
    default length (reference: ``reference_scale``)."""

    knob: str
    value: float
    solver: str = "quasistatic"
    options: tuple = ()
    scale: float = 1.0
    reference_scale: float = 1.0


def variants(quick=False, dim=2) -> list[Variant]:
    """The runs of the benchmark: each knob over its range, the others at their defaults. (In 3D
    the slowest dynamics rate is left out: one run there takes about ten minutes.)"""
    from coatjax.solvers.dynamics import Dynamics
    from coatjax.solvers.quasistatic import QuasiStatic

    qs, dyn = QuasiStatic(), Dynamics()
    steps = (0.4, 0.2, qs.step) if quick else (0.4, 0.2, qs.step, 0.05)
    tols = (1e-2, qs.force_tol) if quick else (1e-2, 3e-3, qs.force_tol, 1e-4, 1e-6, 1e-8)
    breaks = (0.02, qs.break_tol) if quick else (0.02, 0.01, 0.005, 0.002, 0.001, qs.break_tol, 2.5e-4)
    rates = (0.02,) if quick else (0.02, 0.01, 0.005, dyn.rate)[:4 if dim == 2 else 3]
    out = [Variant("step", s, options=(("step", s),)) for s in steps]
    out += [Variant("force_tol", t, options=(("force_tol", t),)) for t in tols]
    out += [Variant("break_tol", b, options=(("break_tol", b),)) for b in breaks]
    out += [Variant("dtype", 32.0, options=(("dtype", "float32"),))]
    out += [Variant("dynamics_rate", r, solver="dynamics", options=(("rate", r),)) for r in rates]
    if not quick:
        out += [Variant("size", s, scale=s, reference_scale=2.0) for s in (0.7, 1.0)]
    return out


def is_default(v: Variant) -> bool:
    from coatjax.solvers.quasistatic import QuasiStatic

    qs = QuasiStatic()
    return v.solver == "quasistatic" and v.scale == 1.0 and all(getattr(qs, k) == x for k, x in v.options)


def pareto(seconds, errors) -> np.ndarray:
    """Mask of the points no other point beats in both time and error (ties kept)."""
    seconds, errors = np.asarray(seconds, float), np.asarray(errors, float)
    better = (seconds[None, :] <= seconds[:, None]) & (errors[None, :] <= errors[:, None])
    strictly = (seconds[None, :] < seconds[:, None]) | (errors[None, :] < errors[:, None])
    return ~np.any(better & strictly, axis=1)


def mark_front(rows, dim, test):
    """Set ``on_front`` for the scene's rows, the front taken over the float64 solver knobs.

    The size knob's points are measured against another reference (the longer sample), so they
    stay off it; the float32 point is another precision (float64 is the default by rule), so it
    is marked as on the front if no float64 point beats it, without being part of it. The
    default is measured once in each knob's range: those runs are one configuration, pooled
    into one point (their median time) so that it is not beaten by its own noise."""
    scene = [r for r in rows if r["dim"] == dim and r["test"] == test]
    base = [r for r in scene if r["knob"] not in ("size", "dtype") and not r["default"]]
    defaults = [r for r in scene if r["default"] and r["knob"] != "size"]
    pooled = [dict(seconds=float(np.median([r["seconds"] for r in defaults])), error=defaults[0]["error"])] if defaults else []
    points = base + pooled
    front = pareto([r["seconds"] for r in points], [r["error"] for r in points])
    for r, f in zip(base, front):
        r["on_front"] = bool(f)
    for r in defaults:
        r["on_front"] = bool(front[-1])
    for r in scene:
        if r["knob"] == "size":
            r["on_front"] = False
        elif r["knob"] == "dtype":
            r["on_front"] = bool(pareto([p["seconds"] for p in points] + [r["seconds"]],
                                        [p["error"] for p in points] + [r["error"]])[-1])


def relative_errors(result, reference) -> dict:
    return {q: abs(getattr(result, q) / getattr(reference, q) - 1.0) for q in FIGURES}


def timed(fn, repeat):
    """``(first output, timings)`` of ``fn()`` called ``1 + repeat`` times: the first call's
    seconds (compilation included) and the median and each of the ``repeat`` later calls'."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return out, dict(first_s=first, median_s=statistics.median(times), times_s=times)


def _run(test, packing, binder, variant: Variant | None, repeats):
    """``(result, median seconds, first-run seconds)`` of ``repeats`` identical runs (``variant``
    None: the reference)."""
    import coatjax as cj
    from coatjax.solvers.dynamics import Dynamics
    from coatjax.solvers.quasistatic import QuasiStatic

    if variant is None:
        solver, options = "quasistatic", QuasiStatic(**REFERENCE)
    else:
        make = QuasiStatic if variant.solver == "quasistatic" else Dynamics
        solver, options = variant.solver, make(**dict(variant.options))
    times = []
    for _ in range(repeats):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            t0 = time.perf_counter()
            result = getattr(cj, test)(packing, binder, solver=solver, solver_options=options)
            times.append(time.perf_counter() - t0)
    return result, statistics.median(times), times[0]


KNOBS = ("step", "force_tol", "break_tol", "dtype", "dynamics_rate", "size")


def run(out, quick=False, repeats=3, dims=(2, 3), tests=("tension", "bending"), knobs=None,
        progress=True) -> list[dict]:
    """Run the benchmark, write ``bench.csv`` and ``bench.png`` to ``out``; return the rows.

    ``knobs``: run only these (names in ``KNOBS``; None: all). The rows of a ``bench.csv``
    already in ``out`` that this call does not rerun (other knobs, dims or tests) are kept, so
    that, e.g., the hour of dynamics runs need not be redone after a change to the quasi-static
    solver; the fronts are marked over all rows.
    """
    import coatjax as cj

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    binder = cj.parse_binder(BINDER)
    say = print if progress else (lambda *a, **k: None)
    if knobs is not None:
        unknown = sorted(set(knobs) - set(KNOBS))
        if unknown:
            raise ValueError(f"knobs must be among {KNOBS}, got {unknown}")
    rerun = lambda r: (knobs is None or r["knob"] in knobs) and r["dim"] in dims and r["test"] in tests
    kept = [r for r in read_csv(out / "bench.csv") if not rerun(r)] if (out / "bench.csv").exists() else []
    rows = []
    for dim in dims:
        base = (QUICK_SIZES if quick else SIZES)[dim]
        packings = {}

        def packing(scale):
            if scale not in packings:
                size = (base[0] * scale, *base[1:])
                packings[scale] = (cj.pack(dim, size, pvc=0.63, seed=0), "x".join(f"{s:g}" for s in size))
            return packings[scale]

        for test in tests:
            references, compiled = {}, set()
            for variant in variants(quick, dim):
                if knobs is not None and variant.knob not in knobs:
                    continue
                for scale in {variant.scale, variant.reference_scale}:
                    if scale not in references:
                        references[scale] = _run(test, packing(scale)[0], binder, None, 1)[0]
                p, size = packing(variant.scale)
                # The solver's options are static in its compiled loop: each variant compiles.
                key = (variant.solver, variant.scale, variant.options)
                first = None
                if key not in compiled:  # compile outside the timed runs
                    first = _run(test, p, binder, variant, 1)[1]
                    compiled.add(key)
                # Dynamics runs are long (and so less noisy): one timed run each.
                n = repeats if variant.solver == "quasistatic" else 1
                result, seconds, _ = _run(test, p, binder, variant, n)
                errors = relative_errors(result, references[variant.reference_scale])
                rows.append(dict(dim=dim, test=test, size=size, knob=variant.knob, value=variant.value,
                                 default=is_default(variant), seconds=seconds,
                                 compile_seconds=0.0 if first is None else max(first - seconds, 0.0),
                                 runs=n, **{f"error_{q}": e for q, e in errors.items()},
                                 error=max(errors.values()), on_front=False, **{q: getattr(result, q) for q in FIGURES}))
                row = rows[-1]
                say(f"{dim}D {test:<7} {variant.knob}={variant.value:g}: {seconds:.3g} s, error {row['error']:.2e}",
                    flush=True)
            rows += [r for r in kept if (r["dim"], r["test"]) == (dim, test)]
            mark_front(rows, dim, test)
            scene = [r for r in rows if r["dim"] == dim and r["test"] == test]
            defaults = [r for r in scene if r["default"] and r["knob"] != "size"]
            seconds = statistics.median(r["seconds"] for r in defaults)
            say(f"{dim}D {test}: default error {defaults[0]['error']:.2e} in {seconds:.3g} s (median of its "
                f"{len(defaults)} points); {'on' if defaults[0]['on_front'] else 'not on'} the float64 Pareto front",
                flush=True)
            for r in (r for r in scene if r["knob"] == "dtype"):
                say(f"{dim}D {test}: float32 error {r['error']:.2e} in {r['seconds']:.3g} s; "
                    f"{'not beaten' if r['on_front'] else 'beaten'} by the float64 front", flush=True)
    rows += [r for r in kept if (r["dim"], r["test"]) not in {(r2["dim"], r2["test"]) for r2 in rows}]
    write_csv(rows, out / "bench.csv")
    plot(rows, out / "bench.png")
    say(f"wrote {out / 'bench.csv'} and {out / 'bench.png'}")
    return rows


def write_csv(rows, path) -> Path:
    """``bench.csv``: one row per run, columns ``COLUMNS`` (``io.write_rows_csv``)."""
    return io.write_rows_csv(rows, path, COLUMNS)


def read_csv(path) -> list[dict]:
    """The rows of a ``bench.csv``, with numbers and flags as ``run`` returns them."""
    text = {"test", "size", "knob"}
    flags = {"default", "on_front"}
    with open(path, newline="") as fh:
        return [{k: (v if k in text else v == "True" if k in flags else int(v) if k in ("dim", "runs") else float(v))
                 for k, v in r.items()} for r in csv.DictReader(fh)]


def plot(rows, path) -> Path:
    """Error against run time, one panel per (dim, test): a marker per knob, the front as a line,
    the default as a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({(r["dim"], r["test"]) for r in rows})
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.2 * len(scenes), 3.8), squeeze=False)
    markers = dict(step="o", force_tol="s", break_tol="v", dtype="P", dynamics_rate="^", size="D")
    for ax, (dim, test) in zip(axes[0], scenes):
        scene = [r for r in rows if (r["dim"], r["test"]) == (dim, test)]
        floor = 1e-8  # an error of exactly 0 (the reference's own settings) cannot sit on a log axis
        for knob, marker in markers.items():
            pts = [r for r in scene if r["knob"] == knob]
            if pts:
                ax.scatter([r["seconds"] for r in pts], [max(r["error"], floor) for r in pts], marker=marker,
                           label=knob, alpha=0.8)
        defaults = [r for r in scene if r["default"] and r["knob"] != "size"]
        default = dict(defaults[0], seconds=float(np.median([r["seconds"] for r in defaults])))  # pooled
        front = [r for r in scene if r["on_front"] and r["knob"] != "dtype" and not r["default"]]
        front = sorted(front + ([default] if default["on_front"] else []), key=lambda r: r["seconds"])
        ax.step([r["seconds"] for r in front], [max(r["error"], floor) for r in front], where="post", color="k",
                lw=0.8, label="float64 Pareto front")
        ax.scatter([default["seconds"]], [max(default["error"], floor)], marker="*", s=220, facecolor="none",
                   edgecolor="r", label="default (median of its runs)")
        ax.set(xscale="log", yscale="log", xlabel="run time after compilation (s)",
               ylabel="largest relative error", title=f"{dim}D {test} ({scene[0]['size']})")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
