"""Throughput of a vmapped sweep against a Python loop over the same jitted runs.

64 tension runs on one 2D 60 x 12 packing: the eight Table 1 binders at eight rn from 0.8 to 1.2.
The loop of ``cj.tension`` calls, ``cj.sweep`` (rows one after another through one compiled
program) and ``cj.sweep(vectorize=True)`` (vmapped) are each run once to compile (the loop
compiles once per bond-capacity bucket, the sweep once for the batch), then timed; prints the medians of ``--repeat`` and the ratio per run, and writes
``sweep_throughput.json`` to ``--out``. Usage: ``python benchmarks/sweep_throughput.py``.

It also times what batching could gain at best (``lockstep``): 64 copies of one row (the
middle binder of Table 1 at rn = 1), whose lanes stay in perfect step at every level of the
loading loop, vmapped against the loop of the same 64 runs.

Two figures say where a vmapped batch's time can go at best: ``loading_s``, the seconds each
timed call spent in the loading loops (``quasistatic.load``), with ``outside_loading_median_s``
the median of the rest (set-up and results, which batching does not touch), and
``newton_steps`` per row (mean and largest): a batched loop runs at least as many steps as its
longest row, so ``mean / max`` is the busiest its lanes can be kept.
"""
import argparse
import contextlib
import json
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj
from coatjax.bench import timed
from coatjax.solvers import quasistatic


@contextlib.contextmanager
def loading_clock():
    """Seconds spent in ``quasistatic.load`` while the block runs (this process only: the
    solvers look ``load`` up at call time)."""
    spent, load = [0.0], quasistatic.load

    def clocked(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return load(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - t0

    quasistatic.load = clocked
    try:
        yield spent
    finally:
        quasistatic.load = load


def loop_and_batches(packing, A, B, stf, rn, repeat, names=("loop", "sweep", "sweep_vmapped")):
    """Timings of the loop, the row-by-row sweep and the vmapped sweep, and the largest relative
    difference of each sweep's figures from the loop's."""

    def loop():
        return [cj.tension(packing, cj.Binder(a, b, s), rn=r) for a, b, s, r in zip(A, B, stf, rn)]

    def batch(vectorize):
        return lambda: cj.sweep("tension", packing, A=A, B=B, stf=stf, rn=rn, progress=False, vectorize=vectorize)

    runs = {"loop": loop, "sweep": batch(False), "sweep_vmapped": batch(True)}

    def clocked(fn, spent):
        def call():
            with loading_clock() as seconds:
                out = fn()
            spent.append(seconds[0])
            return out

        return call

    timings, worst = {}, {}
    for name in names:
        spent = []
        out, timings[name] = timed(clocked(runs[name], spent), repeat)
        # Of each timed call (not the first): seconds in the loading loops, and outside them.
        timings[name]["loading_s"] = spent[1:]
        timings[name]["outside_loading_median_s"] = float(np.median(np.subtract(timings[name]["times_s"], spent[1:])))
        if name == "loop":
            reference = out
            steps = np.array([r.info["solver_stats"]["newton_steps"] for r in out])
        else:
            worst[name] = max(abs(out[q][k] / getattr(reference[k], q) - 1) for k in range(len(A))
                              for q in ("modulus", "max_stress", "strain_at_failure"))
    speedup = {n: timings["loop"]["median_s"] / timings[n]["median_s"] for n in names if n != "loop"}
    return dict(**timings, speedup_per_run=speedup, largest_relative_difference=worst,
                newton_steps=dict(mean=float(steps.mean()), max=int(steps.max())))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--size", default="60x12")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(len(size), size, seed=0)
    table = cj.binder_table()
    rn = np.repeat(np.linspace(0.8, 1.2, 8), len(table))
    A = np.tile([r["A_MPa"] for r in table], 8)
    B = np.tile([r["B"] for r in table], 8)
    stf = np.tile([r["stf_pct"] / 100 for r in table], 8)
    warnings.simplefilter("ignore", RuntimeWarning)
    result = dict(size=args.size, runs=len(A), particles=int(packing.positions.shape[0]),
                  **loop_and_batches(packing, A, B, stf, rn, args.repeat))
    middle = table[len(table) // 2]
    same = lambda v: np.full(len(A), v)
    result["lockstep"] = dict(binder=f"{middle['source']} {middle['latex_wt_pct']:g} % latex", rn=1.0, **loop_and_batches(
        packing, same(middle["A_MPa"]), same(middle["B"]), same(middle["stf_pct"] / 100), same(1.0), args.repeat,
        names=("loop", "sweep_vmapped")))
    print(json.dumps(result, indent=1))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "sweep_throughput.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
