"""The smooth surrogate against the hard model as the width shrinks (default 2D 40x10, Zhu 58 %, tension).

Prints and writes ``smooth_convergence.csv`` (in ``--out``): modulus, max stress and strain at
failure of the hard model and of the smooth model at each width, their relative errors and the
run times. Usage: ``python benchmarks/smooth_convergence.py --out runs/bench``; the 3D figures in
README: ``--size 40x6x6 --test bending --widths 0.05 0.02 0.005`` (and ``--test tension
--widths 0.01``, and ``--pvc 0.63 --widths 0.05 0.02 0.01 0.005``).
"""
import argparse
import csv
import time
from pathlib import Path

import coatjax as cj

from coatjax.summary import FIGURES


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--widths", type=float, nargs="+", default=[0.2, 0.1, 0.05, 0.02])
    parser.add_argument("--size", default="40x10")
    parser.add_argument("--test", default="tension", choices=("tension", "bending"))
    parser.add_argument("--pvc", type=float, default=None, help="PVC of the packing (default: as packed)")
    args = parser.parse_args()
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(dim=len(size), size=size, seed=0, **({} if args.pvc is None else dict(pvc=args.pvc)))
    run = getattr(cj, args.test)
    binder = cj.binder_from_table("zhu", 58)
    rows = []
    for width in [None, *args.widths]:
        t = time.perf_counter()
        res = run(packing, binder, smooth=width)
        rows.append(dict(width=width, seconds=time.perf_counter() - t, **{q: getattr(res, q) for q in FIGURES}))
    hard = rows[0]
    for row in rows:
        for q in FIGURES:
            row[f"{q}_error"] = row[q] / hard[q] - 1.0
        print(", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "smooth_convergence.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


if __name__ == "__main__":
    main()
