"""How the results depend on the overlap stiffness C, and on the paper's literal compression law.

For the default law (bridges resist compression with the binder's modulus; only overlapping
surfaces feel C), bending results converge as C grows; the default C = CONTACT_FACTOR * A B pi
Rb^2 is set where they have (within 1 %). For the literal law (F = C eps for every pair closer
than its initial gap) the modulus keeps climbing with C: the paper's "C does not matter" holds
only for the default law.

    python benchmarks/contact_convergence.py [--out runs/bench] [--size 60x12]

Writes contact_convergence.csv beside a printed table.
"""
from __future__ import annotations

import argparse
import csv
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj
from coatjax.model import CONTACT_FACTOR


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench")
    ap.add_argument("--size", default="60x12")
    ap.add_argument("--binder", default="zhu-58")
    args = ap.parse_args(argv)
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(len(size), size, pvc=0.63, seed=0)
    binder = cj.parse_binder(args.binder)
    bridge = binder.A * binder.B * np.pi * packing.mean_radius**2
    rows = []
    for law, test, factors in (("bridge", "bending", (1e0, 1e1, 1e2, CONTACT_FACTOR, 1e4, 1e5)),
                               ("literal", "tension", (1e0, 1e1, 1e2, 1e3))):
        for factor in factors:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                res = getattr(cj, test)(packing, binder, C=factor * bridge, compression=law)
            rows.append(dict(law=law, test=test, C_over_piABrb2=factor, modulus=res.modulus,
                             modulus_over_binder_E=res.modulus / binder.E, max_stress=res.max_stress,
                             strain_at_failure=res.strain_at_failure, seconds=time.perf_counter() - t0))
            print(" ".join(f"{k}={v:.5g}" if isinstance(v, float) else f"{k}={v}" for k, v in rows[-1].items()),
                  flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "contact_convergence.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader(), w.writerows(rows)
    print(f"wrote {out / 'contact_convergence.csv'}")


if __name__ == "__main__":
    main()
