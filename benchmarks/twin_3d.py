"""Twin experiment on a 3D packing: targets from the hard model at known A, B, rn, recovered by
``fitting.calibrate`` (smooth model) from a distant start, and which targets identify what.

1. Targets: the hard model's tension and bending modulus, peak stress and failure strain at
   ``--truth`` (default Zhu 58 %: A = 15.5 MPa, B = 29, rn = 1.0), sigma 2 % of each.
2. Identifiability map: the smooth model's Jacobian at the truth (one run per test), and for every
   combination of targets, the relative standard deviation of A, B and rn from the Gauss-Newton
   covariance with those targets, each parameter marked identifiable where it is below 0.5
   and the normal matrix is well conditioned.
3. Fits from A, B a factor 2 off (and rn = ``--start-rn`` where it is free): tension modulus +
   peak with rn held; tension, all three figures; tension + bending modulus and peak; tension's
   three figures + bending modulus; all six figures. ``--residuals hard`` (the default) fits the
   hard model (``calibrate(residuals="hard")``), ``smooth`` the surrogate; ``--staged`` first fits
   A and B to the tension modulus and peak at the start's rn, then all from there.

Prints and writes ``twin_3d.json`` to ``--out``. Usage: ``python benchmarks/twin_3d.py [--cases tension-peak]
[--no-map] [--smooth 0.05]`` (smooth width 0.01 and load step 0.1 by default).
"""
import argparse
import itertools
import json
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj
from coatjax.solvers.quasistatic import QuasiStatic
from coatjax.summary import FIGURES
from fitting import Target, calibrate
from fitting.loss import simulate


# The fits from a distant start: name -> (targets, parameters held).
CASES = {
    "tension-peak": ([("tension", "modulus"), ("tension", "max_stress")], ("rn",)),
    "tension-all": ([("tension", q) for q in FIGURES], ()),
    "tension+bending": ([(t, q) for t in ("tension", "bending") for q in ("modulus", "max_stress")], ()),
    "tension+bending-all": ([(t, q) for t in ("tension", "bending") for q in FIGURES], ()),
    # The smooth model's bending peak and failure strain do not converge to the hard model's in
    # 3D (README), its bending modulus does (the exact tangent): this pairing is unbiased.
    "tension+bending-modulus": ([("tension", q) for q in FIGURES] + [("bending", "modulus")], ()),
}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--size", default="40x6x6")
    parser.add_argument("--smooth", type=float, default=0.01)
    parser.add_argument("--step", type=float, default=0.1, help="load step of the smooth model (fraction of stf)")
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES), help="which fits to run")
    parser.add_argument("--no-map", action="store_true", help="skip the identifiability map")
    parser.add_argument("--start-rn", type=float, default=1.25, help="rn of the distant start")
    parser.add_argument("--staged", action="store_true",
                        help="fit A, B to the tension modulus and peak at the start's rn first, then all from there")
    parser.add_argument("--residuals", default="hard", choices=("smooth", "hard"),
                        help="fit the hard model (residuals from hard runs, Jacobian from smooth ones) or the surrogate")
    args = parser.parse_args()
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(3, size, seed=0)
    truth = dict(A=15.5, B=29.0, rn=1.0)
    stf = 0.41
    fit_options = dict(smooth=args.smooth, solver_options=QuasiStatic(step=args.step))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    warnings.simplefilter("ignore", RuntimeWarning)
    out = dict(size=args.size, particles=int(packing.positions.shape[0]), truth=truth, stf=stf, smooth=args.smooth,
               step=args.step)
    t0 = time.perf_counter()
    hard = {test: getattr(cj, test)(packing, cj.Binder(truth["A"], truth["B"], stf), rn=truth["rn"])
            for test in ("tension", "bending")}
    out["targets"] = {test: {q: getattr(r, q) for q in FIGURES} for test, r in hard.items()}
    out["hard_seconds"] = time.perf_counter() - t0
    print(json.dumps(out["targets"]), flush=True)
    targets = {(test, q): Target(test, q, getattr(r, q), 0.02 * abs(getattr(r, q)))
               for test, r in hard.items() for q in FIGURES}

    # 2. Identifiability map from the Jacobian at the truth.
    t0 = time.perf_counter()
    jac = {}
    for test in () if args.no_map else ("tension", "bending"):
        value, J, _ = simulate(test, packing, truth, stf=stf, **fit_options)
        out.setdefault("smooth_at_truth", {})[test] = dict(zip(FIGURES, map(float, value)))
        for k, q in enumerate(FIGURES):
            jac[(test, q)] = J[k] / targets[(test, q)].sigma
    out["jacobian_seconds"] = time.perf_counter() - t0
    scale = np.array([truth["A"], truth["B"], truth["rn"]])
    rows = []
    for n in range(1, 7):
        for combo in itertools.combinations(list(jac), n):
            J = np.array([jac[c] for c in combo]) * scale  # relative parameters
            normal = J.T @ J
            eig = np.linalg.eigvalsh(normal)
            rel = np.sqrt(np.maximum(np.diag(np.linalg.pinv(normal, rcond=1e-12)), 0))
            ok = eig.min() > 1e-8 * eig.max()
            rows.append(dict(targets=[f"{t}:{q}" for t, q in combo], relative_std=dict(zip("A B rn".split(),
                                                                                           rel.tolist())),
                             identifiable=[p for p, r in zip("A B rn".split(), rel) if ok and r < 0.5]))
    out["identifiability"] = rows
    for r in rows:
        if len(r["targets"]) <= 3 or len(r["identifiable"]) == 3:
            print(r["targets"], "->", r["identifiable"] or "nothing", {k: f"{v:.2g}" for k, v in r["relative_std"].items()},
                  flush=True)

    # 3. Fits from a distant start.
    start = dict(A=2 * truth["A"], B=0.5 * truth["B"], rn=args.start_rn)
    out["fits"] = []
    for name in args.cases:
        keys, fixed = CASES[name]
        t0 = time.perf_counter()
        init = dict(start, rn=truth["rn"]) if "rn" in fixed else start
        fit = lambda keys, init, fixed, tag: calibrate(
            [targets[k] for k in keys], packing, stf=stf, init=init, fixed=fixed, steps=15, residuals=args.residuals,
            save=Path(args.out) / f"twin_3d_{name}{tag}_{args.residuals}_state.json", progress=False, **fit_options)
        first = fit(CASES["tension-peak"][0], init, ("rn",), "-stage1") if args.staged and not fixed else None
        last = fit(keys, init if first is None else first.params, fixed, "")
        row = dict(case=name, residuals=args.residuals, staged=first is not None, start=init, params=last.params,
                   truth=truth, error={k: last.params[k] / truth[k] - 1 for k in truth}, uncertainty=last.uncertainty,
                   identifiable=last.identifiable, simulations=last.simulations + (first.simulations if first else 0),
                   loss=(first.loss_history if first else []) + last.loss_history, seconds=time.perf_counter() - t0)
        out["fits"].append(row)
        print(name, {k: f"{v:+.2%}" for k, v in row["error"].items()}, f"{row['simulations']} simulations",
              f"{row['seconds']:.0f} s", flush=True)
    (Path(args.out) / "twin_3d.json").write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
