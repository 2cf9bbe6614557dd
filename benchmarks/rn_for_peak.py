"""Which bonding distance rn makes the model's peak stress a given factor higher? (The paper's
model under-predicts peak stress at rn = 1.)

With A and B from Table 1 held, ``fitting.calibrate`` fits rn alone to a tension peak ``--factor``
times the hard model's at rn = 1, then the hard model is rerun at the fitted rn to show what the
larger rn does to the modulus and the failure strain. Prints the figures and writes
``rn_for_peak.json`` to ``--out``. Usage: ``python benchmarks/rn_for_peak.py --out runs/bench``.
"""
import argparse
import json
import time
from pathlib import Path

import coatjax as cj
from fitting import Target, calibrate

from coatjax.summary import FIGURES


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--size", default="40x10")
    parser.add_argument("--binder", default="zhu-58")
    parser.add_argument("--factor", type=float, default=1.3)
    parser.add_argument("--smooth", type=float, default=0.05)
    args = parser.parse_args()
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(dim=len(size), size=size, seed=0)
    binder = cj.parse_binder(args.binder)
    base = cj.tension(packing, binder)
    target = Target("tension", "max_stress", args.factor * base.max_stress, 0.01 * args.factor * base.max_stress,
                    source=f"{args.factor} x the hard model's peak at rn = 1")
    t = time.perf_counter()
    fit = calibrate([target], packing, stf=binder.stf, init=dict(A=binder.A, B=binder.B, rn=1.0), fixed=("A", "B"),
                    smooth=args.smooth, steps=15)
    seconds = time.perf_counter() - t
    after = cj.tension(packing, binder, rn=fit.params["rn"])
    out = dict(size=args.size, binder=args.binder, factor=args.factor, smooth=args.smooth, rn=fit.params["rn"],
               rn_sigma=fit.uncertainty["rn"], simulations=fit.simulations, fit_seconds=seconds,
               rn1={q: getattr(base, q) for q in FIGURES}, fitted={q: getattr(after, q) for q in FIGURES},
               ratio={q: getattr(after, q) / getattr(base, q) for q in FIGURES})
    print(json.dumps(out, indent=1))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "rn_for_peak.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
