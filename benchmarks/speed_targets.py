"""The speed targets: 3D tension of 100 x 10 x 10 radii and 2D bending of 300 x 30 to failure,
and the numpy damped-dynamics peer's scene (3D 82 x 10 x 10, 1 253 spheres, the stiffest binder).

For each scene (rn = rb = 1, seed 0) and each variant of the quasi-static solver (``direct``: CG
preconditioned by a reused sparse LU; ``iterative``: the two-level preconditioner; ``float32``:
the direct one in float32), the first run (compilation included) and the median of
``--repeat`` later runs (one for the slow iterative variant), with the solver's counters, all
at the solver's default tolerances. Writes ``speed_targets.json`` to ``--out``.
Usage: ``python benchmarks/speed_targets.py --out runs/bench [--repeat 3]``.
"""
import argparse
import json
from pathlib import Path

import coatjax as cj
from coatjax.bench import timed
from coatjax.solvers.quasistatic import QuasiStatic

VARIANTS = {"direct": QuasiStatic(linear_solver="direct"), "iterative": QuasiStatic(linear_solver="iterative"),
            "float32": QuasiStatic(linear_solver="direct", dtype="float32")}
# name: (dim, size, test, binder (source, latex %), variants)
SCENES = {"3D 100x10x10 tension": (3, (100, 10, 10), "tension", ("zhu", 77), ("direct", "float32", "iterative")),
          "2D 300x30 bending": (2, (300, 30), "bending", ("zhu", 77), ("direct", "float32", "iterative")),
          "3D 82x10x10 tension, zhu-38 (numpy peer's scene)": (3, (82, 10, 10), "tension", ("zhu", 38),
                                                               ("direct", "float32"))}


def measure(dim, size, test, binder, options, repeat):
    packing = cj.pack(dim, size, pvc=0.63, seed=0)
    binder = cj.binder_from_table(*binder)
    run = lambda: getattr(cj, test)(packing, binder, rn=1.0, rb=1.0, solver_options=options)
    res, timings = timed(run, repeat)
    stats = res.info["solver_stats"]
    return dict(**timings, modulus=res.modulus,
                max_stress=res.max_stress, strain_at_failure=res.strain_at_failure, particles=res.info["particles"],
                bonds=res.info["bonds"], force_balance_error=res.info["force_balance_error"],
                **{k: stats[k] for k in ("minimisations", "newton_steps", "cg_steps", "force_tol")})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, (dim, size, test, binder, variants) in SCENES.items():
        for variant in variants:
            r = measure(dim, size, test, binder, VARIANTS[variant], 1 if variant == "iterative" else args.repeat)
            out.setdefault(name, {})[variant] = r
            print(f"{name}: {variant:9s} first {r['first_s']:6.1f} s, then {r['median_s']:6.1f} s "
                  f"{[round(t, 2) for t in r['times_s']]}; {r['minimisations']} equilibria, {r['newton_steps']} Newton "
                  f"steps, {r['cg_steps']} CG iterations; modulus {r['modulus']:.7g} MPa, max stress "
                  f"{r['max_stress']:.7g} MPa, strain at failure {r['strain_at_failure']:.7g}", flush=True)
        base = out[name]["direct"]
        for variant in variants[1:]:
            r = out[name][variant]
            errors = ", ".join(f"{q} {r[q] / base[q] - 1:+.1e}" for q in ("modulus", "max_stress", "strain_at_failure"))
            print(f"{name}: {variant} / direct: {r['median_s'] / base['median_s']:.2f}x the time; {errors}", flush=True)
        (args.out / "speed_targets.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
