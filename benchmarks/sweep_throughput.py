"""Throughput of a vmapped sweep against a Python loop over the same jitted runs.

64 tension runs on one 2D 60 x 12 packing: the eight Table 1 binders at eight rn from 0.8 to 1.2.
The loop of ``cj.tension`` calls, ``cj.sweep`` (rows one after another through one compiled
program) and ``cj.sweep(vectorize=True)`` (vmapped) are each run once to compile (the loop
compiles once per bond-capacity bucket, the sweep once for the batch), then timed; prints the medians of ``--repeat`` and the ratio per run, and writes
``sweep_throughput.json`` to ``--out``. Usage: ``python benchmarks/sweep_throughput.py``.

It also times what batching could gain at best: one CG iteration (Hessian-vector product and
two-level preconditioner) of one scene, against the same iteration vmapped over the 64 scenes of
the batch (each row's binder at rn = 1), both in a jitted loop of 2 000 iterations: the per-row
cost of a loop whose levels ran in perfect step.
"""
import argparse
import json
import statistics
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj


def cg_iteration_per_row(packing, A, B, stf, iterations=2000):
    """Seconds per row of one CG iteration, one scene alone and vmapped over the batch."""
    import jax
    import jax.numpy as jnp

    from coatjax import scene as scene_lib
    from coatjax.solvers import newton

    n, dim = packing.positions.shape
    structure = scene_lib.Structure(dim=dim, contact=True, compression="bridge")
    scenes = [scene_lib.build_scene(packing, cj.Binder(a, b, s), rn=1.0, rb=1.0, C=1e4, prescribed=np.zeros((n, dim), bool),
                                    drive=np.zeros((n, dim)), support=np.zeros(n, bool), structure=structure)
              for a, b, s in zip(A, B, stf)]

    def iterate(scene):
        # The solver's own CG (newton._pcg) with no tolerance: it runs ``iterations`` iterations
        # unless it meets negative curvature, so it returns its count too.
        x = scene.x0 * 0.001  # displacements
        hessian = newton.pair_hessian(x, scene.bond_mask.astype(x.dtype), scene)
        hvp, precond = newton._masked_system(hessian, jnp.ones_like(x), scene)
        return newton._pcg(hvp, jnp.ones_like(x), precond, 0.0, iterations)

    single, batched = jax.jit(iterate), jax.jit(jax.vmap(iterate))
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *scenes)

    def seconds(fn, arg):
        done = int(np.max(jax.block_until_ready(fn(arg))[1]))  # a vmapped loop runs to its longest lane
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(arg))
            times.append(time.perf_counter() - t0)
        return statistics.median(times) / done

    one, many = seconds(single, scenes[0]), seconds(batched, stacked) / len(scenes)
    return dict(single_us=one * 1e6, vmapped_per_row_us=many * 1e6, gain=one / many)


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

    def loop():
        return [cj.tension(packing, cj.Binder(a, b, s), rn=r) for a, b, s, r in zip(A, B, stf, rn)]

    def batch(vectorize):
        return lambda: cj.sweep("tension", packing, A=A, B=B, stf=stf, rn=rn, progress=False, vectorize=vectorize)

    timings, worst = {}, {}
    for name, fn in (("loop", loop), ("sweep", batch(False)), ("sweep_vmapped", batch(True))):
        t0 = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        timings[name] = dict(first_s=first, median_s=statistics.median(times), times_s=times)
        if name == "loop":
            reference = out
        else:
            worst[name] = max(abs(out[q][k] / getattr(reference[k], q) - 1) for k in range(len(A))
                              for q in ("modulus", "max_stress", "strain_at_failure"))
    result = dict(size=args.size, runs=len(A), particles=int(packing.positions.shape[0]), **timings,
                  cg_iteration=cg_iteration_per_row(packing, A, B, stf),
                  speedup_per_run={n: timings["loop"]["median_s"] / timings[n]["median_s"]
                                   for n in ("sweep", "sweep_vmapped")},
                  largest_relative_difference=worst)
    print(json.dumps(result, indent=1))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "sweep_throughput.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
