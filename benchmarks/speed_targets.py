"""Issue 4's speed targets: 3D tension of 100 x 10 x 10 radii and 2D bending of 300 x 30 to failure.

For each scene (Zhu 77 %, rn = rb = 1, seed 0) and each linear solver of the quasi-static solver
(``direct``: CG preconditioned by a reused sparse LU; ``iterative``: the two-level
preconditioner), the first run (compilation included) and the median of ``--repeat`` later runs,
with the solver's counters. Writes ``speed_targets.json`` to ``--out``.
Usage: ``python benchmarks/speed_targets.py --out runs/bench [--repeat 3]``.
"""
import argparse
import json
import statistics
import time
from pathlib import Path

import coatjax as cj
from coatjax.solvers.quasistatic import QuasiStatic

SCENES = {"3D 100x10x10 tension": (3, (100, 10, 10), "tension"), "2D 300x30 bending": (2, (300, 30), "bending")}


def measure(dim, size, test, solver, repeat):
    packing = cj.pack(dim, size, pvc=0.63, seed=0)
    binder = cj.binder_from_table("zhu", 77)
    run = lambda: getattr(cj, test)(packing, binder, rn=1.0, rb=1.0,
                                    solver_options=QuasiStatic(linear_solver=solver))
    t0 = time.perf_counter()
    first = run()
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = run()
        times.append(time.perf_counter() - t0)
    stats = res.info["solver_stats"]
    return dict(first_s=first_s, median_s=statistics.median(times), times_s=times, modulus=res.modulus,
                max_stress=res.max_stress, strain_at_failure=res.strain_at_failure,
                particles=res.info["particles"], **{k: stats[k] for k in ("minimisations", "newton_steps", "cg_steps")})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, (dim, size, test) in SCENES.items():
        for solver in ("direct", "iterative"):
            r = measure(dim, size, test, solver, args.repeat if solver == "direct" else 1)
            out.setdefault(name, {})[solver] = r
            print(f"{name:22s} {solver:9s} first {r['first_s']:6.1f} s, then {r['median_s']:6.1f} s; "
                  f"{r['minimisations']} equilibria, {r['newton_steps']} Newton steps, {r['cg_steps']} CG iterations; "
                  f"max stress {r['max_stress']:.6g} MPa, strain at failure {r['strain_at_failure']:.6g}", flush=True)
        d, i = out[name]["direct"], out[name]["iterative"]
        print(f"{name:22s} iterative / direct: {i['median_s'] / d['median_s']:.2f}x", flush=True)
    (args.out / "speed_targets.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
