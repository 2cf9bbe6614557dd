"""The 3D twin with A, B and rn all free, fitted by ``fitting.profile_rn`` (benchmarks/twin_3d.py's
scene and targets).

Targets: the hard model's tension and bending modulus, peak stress and failure strain at the
truth (Zhu 58 %: A = 15.5 MPa, B = 29, rn = 1.0), sigma 2 % of each. The search runs over rn in
``--bounds`` (default 0.8 to 1.5 mean radii, to 0.02 wide, 9 evaluations at most: README's run) with, at each rn, A and B fitted to the tension modulus
and peak (``calibrate(residuals="hard")``, rn held: two figures, two unknowns) and the other four
figures evaluated there (``--inner all``: A and B fitted to all six); the first inner fit starts
from A = 31, B = 14.5.
Prints the profile and writes ``twin_profile.json`` (and the profile's plot) to ``--out``.
Usage: ``python benchmarks/twin_profile.py [--bounds 0.8 1.5] [--xtol 0.02] [--maxiter 9]``.
"""
import argparse
import json
import time
import warnings
from pathlib import Path

import coatjax as cj
from coatjax.solvers.quasistatic import QuasiStatic
from coatjax.summary import FIGURES
from fitting import Target, profile_rn
from fitting.loss import simulate


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--bounds", type=float, nargs=2, default=(0.8, 1.5))
    parser.add_argument("--xtol", type=float, default=0.02)
    parser.add_argument("--maxiter", type=int, default=9)
    parser.add_argument("--inner", default="tension", choices=("tension", "all"))
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    packing = cj.pack(3, (40., 6., 6.), seed=0)
    stf, truth = 0.41, dict(A=15.5, B=29.0, rn=1.0)
    T = {test: dict(zip(FIGURES, map(float, simulate(test, packing, truth, stf=stf, smooth=None)[0])))
         for test in ("tension", "bending")}
    targets = [Target(test, q, T[test][q], 0.02 * abs(T[test][q])) for test in T for q in FIGURES]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    prof = profile_rn(targets, packing, stf=stf, init=dict(A=2 * truth["A"], B=0.5 * truth["B"]),
                      inner=None if args.inner == "all" else targets[:2], bounds=args.bounds, xtol=args.xtol,
                      maxiter=args.maxiter, residuals="hard", tol=1e-3,
                      smooth=0.05, solver_options=QuasiStatic(step=0.1), save=out / f"twin_profile_{args.inner}_state.json",
                      resume=True)
    seconds = time.perf_counter() - t0
    fit = prof.fit
    row = dict(truth=truth, bounds=list(args.bounds), xtol=args.xtol, inner=args.inner, params=fit.params,
               error={k: fit.params[k] / truth[k] - 1 for k in truth}, uncertainty=fit.uncertainty,
               simulations=fit.simulations, seconds=seconds, loss=fit.loss_history[-1],
               profile=[dict(rn=x, loss=l, A=p["A"], B=p["B"], simulations=n)
                        for x, l, p, n in zip(prof.rn, prof.loss, prof.params, prof.simulations)])
    for p in row["profile"]:
        print(f"rn {p['rn']:.4f}  loss {p['loss']:10.4g}  A {p['A']:7.3f}  B {p['B']:7.3f}  sims {p['simulations']}")
    print({k: f"{v:+.2%}" for k, v in row["error"].items()}, f"{fit.simulations} simulations, {seconds:.0f} s")
    (out / "twin_profile.json").write_text(json.dumps(row, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    prof.plot()
    plt.axvline(truth["rn"], color="k", ls=":", label="truth")
    plt.savefig(out / "twin_profile.png", dpi=120)


if __name__ == "__main__":
    main()
