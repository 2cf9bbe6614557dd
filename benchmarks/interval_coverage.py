"""How often the truth lies inside ``calibrate``'s 95 % intervals: repeated noisy twins on ensembles.

The truth is the ensemble mean of the tension and bending modulus and peak of ``--binder`` at rn
``--rn`` over packings of seeds ``--truth-seeds``, made by the model the fits take their residuals
from (``--residuals``: the hard model, as recommended for peaks, or the smooth one of width
``--smooth``). Each of ``--replicates`` twins draws its targets as ``truth * (1 + sigma * N(0,
1))`` (sigma ``--sigma`` relative, a fresh draw per twin) and fits A, B and rn on an ensemble of
its own: ``--ensemble`` packings drawn at random, without repeats, from the pool of seeds
``--fit-pool``. So the sampling error of the fit's ensemble mean, which ``calibrate`` adds to the
sigmas (``Fit.spread``), is drawn again in every twin, as the noise is; a pool (rather than new
packings per twin) keeps the compiled programs of its packings (each new packing compiles its
own), at the cost of some overlap between twins' ensembles. The truth's own ensemble is finite
too: its standard error is added to each target's sigma, as a measurement's would be. Each fit
starts from the truth, so what is checked is the interval at the optimum, not the way there.

A's and B's intervals are ``calibrate``'s linear ones, ``fitted -+ 1.96 * uncertainty``; rn's is
``rn_interval``'s, from the profile of the loss by the model the residuals come from, and the
linear one is counted beside it (``rn (linear)``). Per parameter, the count of twins whose
interval holds the truth, the binomial 95 % range of that count for intervals that are right (so
a count outside it says the intervals are too narrow or too wide), the median relative
half-width and the fits that did not converge are printed and written to
``interval_coverage.json`` in ``--out``.

The file is rewritten after every twin; ``--resume`` keeps the twins it holds and fits the rest.

Usage: ``python benchmarks/interval_coverage.py --out docs/results``.
"""
import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy import stats

import coatjax as cj
from coatjax import io
from fitting import Target, calibrate, rn_interval
from fitting.loss import ensemble_figures
from fitting.targets import QUANTITIES as FIGURES

TARGETS = [("tension", "modulus"), ("tension", "max_stress"), ("bending", "modulus"), ("bending", "max_stress")]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="40x8")
    ap.add_argument("--binder", default="zhu-58")
    ap.add_argument("--rn", type=float, default=1.1)
    ap.add_argument("--truth-seeds", type=int, nargs=2, default=[100, 116], help="range of the truth's seeds")
    ap.add_argument("--fit-pool", type=int, nargs=2, default=[0, 16], help="range of the seeds the fits draw from")
    ap.add_argument("--ensemble", type=int, default=4, help="packings per fit, drawn from the pool")
    ap.add_argument("--residuals", choices=["hard", "smooth"], default="hard")
    ap.add_argument("--sigma", type=float, default=0.05)
    ap.add_argument("--smooth", type=float, default=0.1)
    ap.add_argument("--replicates", type=int, default=20)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise draws")
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    ap.add_argument("--resume", action="store_true", help="keep the twins saved in --out and fit the rest")
    args = ap.parse_args(argv)
    size = tuple(float(s) for s in args.size.split("x"))
    binder = cj.parse_binder(args.binder)
    truth = dict(A=float(binder.A), B=float(binder.B), rn=args.rn)
    dim = len(size)
    t0 = time.perf_counter()
    truth_packings = [cj.pack(dim, size, seed=s) for s in range(*args.truth_seeds)]
    pool = {s: cj.pack(dim, size, seed=s) for s in range(*args.fit_pool)}
    pack_seconds = time.perf_counter() - t0
    if set(range(*args.truth_seeds)) & set(pool):
        raise SystemExit(f"--fit-pool {args.fit_pool} and --truth-seeds {args.truth_seeds} overlap")
    if not 2 <= args.ensemble <= len(pool):
        raise SystemExit(f"--ensemble must be in [2, {len(pool)}] (the pool's size), got {args.ensemble}")
    truth_width = None if args.residuals == "hard" else args.smooth
    t0 = time.perf_counter()
    mean = {test: ensemble_figures(test, truth_packings, truth, stf=binder.stf, smooth=truth_width)
            for test in ("tension", "bending")}
    truth_seconds = time.perf_counter() - t0
    truth_values = np.array([mean[test][0][FIGURES.index(q)] for test, q in TARGETS])
    truth_error = np.array([mean[test][2][FIGURES.index(q)] for test, q in TARGETS])
    rng = np.random.default_rng(args.seed)
    setup = dict(size=args.size, binder=args.binder, truth=truth, truth_seeds=args.truth_seeds, fit_pool=args.fit_pool,
                 ensemble=args.ensemble, residuals=args.residuals, sigma=args.sigma, smooth=args.smooth, steps=args.steps,
                 noise_seed=args.seed, targets=[test + " " + q for test, q in TARGETS], rn_interval="profile")
    path = args.out / "interval_coverage.json"
    twins = []
    if args.resume and path.exists():
        saved = json.loads(path.read_text())
        if {k: saved.get(k) for k in setup} != json.loads(json.dumps(setup)):
            raise SystemExit(f"{path} holds twins of another set-up; pass another --out")
        twins = saved["twins"][:args.replicates]
        print(f"{path}: {len(twins)} twins kept", flush=True)

    def save():
        record = dict(command=" ".join(["python", *(a for a in sys.argv if a != "--resume")]), **setup,
                      replicates=args.replicates, truth_values=truth_values.tolist(), pack_seconds=pack_seconds,
                      truth_seconds=truth_seconds, truth_standard_error=truth_error.tolist(),
                      unconverged=sum(not t["converged"] for t in twins),
                      summary=coverage(twins, truth), twins=twins)
        io.write_json(record, path)  # after every twin: a stopped run keeps what it fitted
        return record

    for k in range(args.replicates):
        values = truth_values * (1 + args.sigma * rng.standard_normal(truth_values.size))
        seeds = sorted(int(s) for s in rng.choice(list(pool), size=args.ensemble, replace=False))
        if k < len(twins):  # the noise is a fixed sequence: a kept twin's draw is skipped
            continue
        targets = [Target(test, q, float(v), float(np.hypot(args.sigma * t, e)), source=f"twin {k}")
                   for (test, q), v, t, e in zip(TARGETS, values, truth_values, truth_error)]
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            fit = calibrate(targets, [pool[s] for s in seeds], stf=binder.stf, init=truth, steps=args.steps,
                            smooth=args.smooth, residuals=args.residuals, progress=False)
        seconds = time.perf_counter() - t1
        t1 = time.perf_counter()
        profile = rn_interval(fit, targets, [pool[s] for s in seeds], stf=binder.stf,
                              smooth=None if args.residuals == "hard" else args.smooth)
        interval_seconds = time.perf_counter() - t1
        intervals = {n: [fit.params[n] - 1.96 * fit.uncertainty[n], fit.params[n] + 1.96 * fit.uncertainty[n]]
                     for n in truth}
        intervals["rn (linear)"], intervals["rn"] = intervals["rn"], [profile.lo, profile.hi]
        covered = {n: bool(lo <= truth[n.split()[0]] <= hi) for n, (lo, hi) in intervals.items()}
        twins.append(dict(fit_seeds=seeds, params=fit.params, uncertainty=fit.uncertainty, intervals=intervals,
                          rn_open=list(profile.open), covered=covered, converged=fit.converged, reason=fit.reason,
                          sample_runs=fit.simulations, seconds=seconds, interval_sample_runs=profile.simulations,
                          interval_seconds=interval_seconds))
        save()
        print(f"twin {k + 1}/{args.replicates}: " + ", ".join(
            f"{n} {fit.params[n.split()[0]]:.4g} in [{lo:.4g}, {hi:.4g}] ({'in' if covered[n] else 'OUT'})"
            for n, (lo, hi) in intervals.items())
              + f"; {fit.simulations} sample-runs, {seconds:.0f} s{'' if fit.converged else ', not converged'}; "
                f"rn's interval {profile.simulations} sample-runs, {interval_seconds:.0f} s", flush=True)
    record = save()
    for name, s in record["summary"].items():
        print(f"{name}: truth inside the 95 % interval in {s['covered']} of {s['of']} twins (right intervals: "
              f"{s['expected_range'][0]} to {s['expected_range'][1]}); median half-width "
              f"{100 * s['median_half_width']:.1f} % of the truth")
    print(f"wrote {path}")


def coverage(twins, truth) -> dict:
    """Per parameter: the twins whose 95 % interval holds the truth, the range of that count that
    right intervals give in 95 % of such studies (binomial), and the median relative half-width
    (``twins``' ``intervals``, keyed ``"A"``, ``"B"``, ``"rn"`` and ``"rn (linear)"``)."""
    n = len(twins)
    expected = [int(stats.binom.ppf(0.025, n, 0.95)), int(stats.binom.ppf(0.975, n, 0.95))]
    names = list(twins[0]["intervals"]) if twins else []
    return {name: dict(covered=sum(t["covered"][name] for t in twins), of=n, expected_range=expected,
                       median_half_width=float(np.median([(t["intervals"][name][1] - t["intervals"][name][0])
                                                          / (2 * truth[name.split()[0]]) for t in twins])))
            for name in names}

if __name__ == "__main__":
    main()
