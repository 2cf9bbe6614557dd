"""Cost of the smooth model's gradient against one forward run (2D tension, Zhu 58 %).

Runs the smooth model without and with forward sensitivities (after a warm-up run of each, so
compilation is excluded), and ``jax.grad`` of the peak stress through ``cj.tension``; prints the
medians of ``--repeat`` runs and writes ``gradient_cost.json`` to ``--out``. The memory the
sensitivities add is ``P x M`` floats of history tangents (P = 5 parameters, M bonds).
Usage: ``python benchmarks/gradient_cost.py --out runs/bench``.
"""
import argparse
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import coatjax as cj


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--size", default="40x10")
    parser.add_argument("--smooth", type=float, default=0.05)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(dim=len(size), size=size, seed=0)
    binder = cj.binder_from_table("zhu", 58)

    def forward():
        return cj.tension(packing, binder, smooth=args.smooth).max_stress

    def gradient():
        f = lambda A, B, rn: cj.tension(packing, cj.Binder(A, B, binder.stf), rn=rn, smooth=args.smooth).max_stress
        return jax.grad(f, argnums=(0, 1, 2))(jnp.float64(binder.A), jnp.float64(binder.B), jnp.float64(1.0))

    times = {}
    for name, fn in (("forward", forward), ("gradient", gradient)):
        fn()  # compile
        runs = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            fn()
            runs.append(time.perf_counter() - t)
        times[name] = statistics.median(runs)
    res = cj.tension(packing, binder, smooth=args.smooth)
    out = dict(size=args.size, smooth=args.smooth, forward_seconds=times["forward"],
               gradient_seconds=times["gradient"], ratio=times["gradient"] / times["forward"],
               bonds=res.info["bonds"], particles=res.info["particles"],
               sensitivity_memory_bytes=5 * res.info["bonds"] * 8)
    print(json.dumps(out, indent=1))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "gradient_cost.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
