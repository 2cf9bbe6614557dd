"""Wall time and solver work of single full-size runs (the paper's sample sizes).

    python benchmarks/full_size.py [--out runs/bench] [--runs "300x30:zhu-77:tension" ...]

Prints one line per run and writes full_size.csv (seconds include compilation: each run is a
new scene shape, as it is for a user's first run).
"""
from __future__ import annotations

import argparse
import csv
import time
import warnings
from pathlib import Path

import coatjax as cj

DEFAULT_RUNS = ("300x30:zhu-77:tension", "300x30:zhu-77:bending", "100x10x10:zhu-77:tension")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench")
    ap.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS))
    args = ap.parse_args(argv)
    rows = []
    for spec in args.runs:
        size_text, binder_text, test = spec.split(":")
        size = tuple(float(v) for v in size_text.split("x"))
        t0 = time.perf_counter()
        packing = cj.pack(len(size), size, pvc=0.63, seed=0)
        t_pack = time.perf_counter() - t0
        binder = cj.parse_binder(binder_text)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            res = getattr(cj, test)(packing, binder)
        s = res.info["solver_stats"]
        rows.append(dict(size=size_text, binder=binder_text, test=test, particles=packing.n, bonds=res.info["bonds"],
                         pack_seconds=round(t_pack, 2), run_seconds=round(res.run_time, 2), modulus=res.modulus,
                         modulus_over_binder_E=res.modulus / binder.E, max_stress=res.max_stress,
                         strain_at_failure=res.strain_at_failure, failed=res.failed, steps=s["steps"],
                         minimisations=s["minimisations"], newton_steps=s["newton_steps"], cg_steps=s["cg_steps"],
                         broken=res.info["broken"], balance=res.info["force_balance_error"],
                         warnings=" | ".join(str(w.message) for w in caught)))
        print(rows[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "full_size.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader(), w.writerows(rows)


if __name__ == "__main__":
    main()
