"""A held-out twin on ensembles: fit A, B and rn jointly by gradient to a coating's mean figures.

The truth is the hard model's ensemble mean over packings of seeds ``--truth-seeds`` (tension
and bending ``--quantities`` of ``--binder`` at ``--rn``, by default modulus and peak, sigma
``--sigma`` relative); the fit runs on other seeds (``--fit-seeds``), so what it can recover is
the ensemble mean, not a realisation. ``fitting.calibrate`` starts ``--start-factor`` off in A
and B (A times it, B divided by it) and ``--rn-offset`` off in rn, with ``residuals="hard"``
(hard residuals, smooth Jacobian of width ``--smooth``). Prints the errors, the sample-runs
(every packing run counts) and the wall time, and writes ``NAME.json`` to ``--out`` (``--name``,
default ``twin_ensemble``). The same targets are also fitted, from the same start and on the
same packings, by ``fitting.profile_rn`` (A and B fitted to the tension modulus and peak at each
rn Brent's search tries in ``--bounds``) and by scipy's Nelder-Mead on the same loss
(``--methods`` picks which), so that the three can be compared in sample-runs and time. For the
gradient fit and Nelder-Mead the file also holds their paths: after every evaluation
(Nelder-Mead) or at every accepted step (the gradient fit), the sample-runs and seconds so far
and the point a user who stopped there would get, and the first of them within
``--tolerance`` of the truth in every parameter.

Usage: ``python benchmarks/twin_ensemble.py --out docs/results``; in 3D, for example
``python benchmarks/twin_ensemble.py --size 40x6x6 --truth-seeds 100 108 --name twin_ensemble_3d``.
"""
import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np

import coatjax as cj
from coatjax import io
from fitting import Space, Target, calibrate, profile_rn
from fitting import loss as loss_lib
from fitting.calibrate import ensemble_rn_range
from fitting.loss import ensemble_figures
from fitting.targets import QUANTITIES


def nelder_mead(targets, packings, init, *, stf, maxfev, on_eval=None):
    """scipy's Nelder-Mead on the loss ``calibrate`` minimises with ``residuals="hard"``
    (``fitting.loss.residuals`` of the hard model's ensemble means, the sigmas widened by the
    ensemble's standard errors at the start), over ``(log A, log B, rn)``. Returns ``(params,
    sample-runs, loss, trajectory)``; the start's spread is counted in the sample-runs. The
    trajectory holds, after every evaluation, the sample-runs and seconds so far and the best
    point found so far (what a user who stopped the search there would get); ``on_eval(trajectory)``
    is called after each, so that a long search can be written out as it goes."""
    from scipy.optimize import minimize

    t0 = time.perf_counter()
    space, stf = Space(ensemble_rn_range(packings)), {"": stf}
    _, _, spread, runs = loss_lib.predict(targets, packings, space, space.to_z(init), stf=stf, smooth=None)
    runs, trajectory, best = [runs], [], [np.inf, None]

    def loss(z):
        params = dict(A=float(np.exp(z[0])), B=float(np.exp(z[1])), rn=float(z[2]))
        if not space.rn_range[0] < params["rn"] < space.rn_range[1]:
            return np.inf
        r, _, n = loss_lib.residuals(targets, packings, space, space.to_z(params), stf=stf, smooth=None,
                                     spread=spread)
        runs[0] += n
        value = 0.5 * float(r @ r)
        if value < best[0]:
            best[:] = value, params
        trajectory.append(dict(sample_runs=runs[0], seconds=time.perf_counter() - t0, loss=best[0], params=best[1]))
        if on_eval is not None:
            on_eval(trajectory)
        return value

    z0 = np.array([np.log(init["A"]), np.log(init["B"]), init["rn"]])
    # The simplex's first steps: a factor 1.25 in A and B, 0.05 radii in rn (scipy's default 5 %
    # steps would start it at a scale where the hard model's loss is flat or jumps).
    simplex = np.vstack([z0, z0 + [np.log(1.25), 0, 0], z0 + [0, np.log(1.25), 0], z0 + [0, 0, 0.05]])
    res = minimize(loss, z0, method="Nelder-Mead",
                   options=dict(maxfev=maxfev, xatol=1e-3, fatol=1e-3, initial_simplex=simplex))
    params = dict(A=float(np.exp(res.x[0])), B=float(np.exp(res.x[1])), rn=float(res.x[2]))
    return params, runs[0], float(res.fun), trajectory


@contextlib.contextmanager
def timed_evaluations(evaluations):
    """Within the block, every ``fitting.loss.predict`` call (one evaluation of an ensemble)
    appends ``{"sample_runs", "seconds", "params"}`` to ``evaluations``: the sample-runs and
    seconds so far and the point it evaluated."""
    predict, t0, runs = loss_lib.predict, time.perf_counter(), [0]

    def recorded(targets, packing, space, z, **options):
        out = predict(targets, packing, space, z, **options)
        runs[0] += out[-1]
        evaluations.append(dict(sample_runs=runs[0], seconds=time.perf_counter() - t0, params=space.to_params(z)))
        return out

    with mock.patch.object(loss_lib, "predict", recorded):
        yield evaluations


def accepted_trajectory(evaluations, params_history):
    """A fit's path as a user who stopped it would see it: for each point it accepted
    (``params_history``), the sample-runs and seconds at its first evaluation."""
    first = {}
    for entry in evaluations:
        first.setdefault(json.dumps(entry["params"], sort_keys=True), entry)
    return [dict(first[key], params=params) for params in params_history
            if (key := json.dumps(params, sort_keys=True)) in first]


def first_within(trajectory, truth, tolerance):
    """The first entry of a trajectory whose best point is within ``tolerance`` (relative) of the
    truth in every parameter, as ``{"sample_runs", "seconds"}``; None where none is."""
    for entry in trajectory:
        if entry["params"] and all(abs(entry["params"][k] / truth[k] - 1) < tolerance for k in truth):
            return dict(sample_runs=entry["sample_runs"], seconds=entry["seconds"])
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="40x10")
    ap.add_argument("--binder", default="zhu-58")
    ap.add_argument("--rn", type=float, default=1.1)
    ap.add_argument("--truth-seeds", type=int, nargs=2, default=[100, 116], help="range of the truth's seeds")
    ap.add_argument("--fit-seeds", type=int, nargs=2, default=[0, 4], help="range of the fit's seeds")
    ap.add_argument("--sigma", type=float, default=0.02)
    ap.add_argument("--quantities", nargs="+", default=["modulus", "max_stress"],
                    choices=["modulus", "max_stress", "strain_at_failure"], help="figures of each test fitted")
    ap.add_argument("--start-factor", type=float, default=2.0)
    ap.add_argument("--rn-offset", type=float, default=-0.2)
    ap.add_argument("--smooth", type=float, default=0.1)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--methods", nargs="+", default=["gradient", "profile", "nelder-mead"],
                    choices=["gradient", "profile", "nelder-mead"])
    ap.add_argument("--bounds", type=float, nargs=2, default=[0.8, 1.4], help="profile_rn's bracket of rn")
    ap.add_argument("--maxfev", type=int, default=200, help="Nelder-Mead's evaluations at most")
    ap.add_argument("--tolerance", type=float, default=0.05,
                    help="relative error in every parameter at which a method's path counts as arrived")
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    ap.add_argument("--name", default="twin_ensemble", help="the result file's name, without .json")
    args = ap.parse_args(argv)
    size = tuple(float(s) for s in args.size.split("x"))
    binder = cj.parse_binder(args.binder)
    truth = dict(A=float(binder.A), B=float(binder.B), rn=args.rn)
    t0 = time.perf_counter()
    held_out = [cj.pack(len(size), size, seed=s) for s in range(*args.truth_seeds)]
    fitted_on = [cj.pack(len(size), size, seed=s) for s in range(*args.fit_seeds)]
    t_pack = time.perf_counter() - t0
    targets = []
    for test in ("tension", "bending"):
        value, _, spread, _ = ensemble_figures(test, held_out, truth, stf=binder.stf, smooth=None)
        targets += [Target(test, q, float(value[QUANTITIES.index(q)]), args.sigma * abs(float(value[QUANTITIES.index(q)])),
                           source=f"hard model, seeds {args.truth_seeds}") for q in args.quantities]
    init = dict(A=truth["A"] * args.start_factor, B=truth["B"] / args.start_factor, rn=truth["rn"] + args.rn_offset)
    out = dict(command="python benchmarks/twin_ensemble.py " + " ".join(sys.argv[1:] if argv is None else argv),
               size=args.size, binder=args.binder, truth=truth, init=init, truth_seeds=args.truth_seeds,
               fit_seeds=args.fit_seeds, sigma=args.sigma, quantities=args.quantities,
               particles=[int(p.positions.shape[0]) for p in fitted_on], smooth=args.smooth, targets=[t.__dict__ for t in targets],
               pack_seconds=t_pack, methods={})
    print(f"truth {truth}, start {init}")

    def save(out):
        io.write_json(out, args.out / f"{args.name}.json")  # whole or not at all
    for method in args.methods:
        t1 = time.perf_counter()
        if method == "gradient":
            with timed_evaluations([]) as evaluations:
                fit = calibrate(targets, fitted_on, stf=binder.stf, init=init, smooth=args.smooth, residuals="hard",
                                steps=args.steps, progress=False)
            params, runs, loss = fit.params, fit.simulations, fit.loss_history[-1]
            trajectory = accepted_trajectory(evaluations, fit.params_history)
            extra = dict(uncertainty=fit.uncertainty, identifiable=fit.identifiable, converged=fit.converged,
                         reason=fit.reason, loss_history=fit.loss_history, params_history=fit.params_history,
                         residuals=np.asarray(fit.residuals).tolist(), spread=np.asarray(fit.spread).tolist(),
                         evaluations=len(evaluations), trajectory=trajectory,
                         within=first_within(trajectory, truth, args.tolerance), tolerance=args.tolerance,
                         fitted_point=trajectory[-1] if trajectory else None)
        elif method == "profile":
            prof = profile_rn(targets, fitted_on, stf=binder.stf, init=dict(A=init["A"], B=init["B"]),
                              inner=[t for t in targets if t.test == "tension" and t.quantity in ("modulus", "max_stress")], bounds=tuple(args.bounds), xtol=0.02, residuals="hard",
                              smooth=args.smooth, progress=False)
            params, runs, loss = prof.fit.params, prof.fit.simulations, prof.fit.loss_history[-1]
            extra = dict(uncertainty=prof.fit.uncertainty, rn_tried=prof.rn, profile_loss=prof.loss)
        else:
            def write_partial(trajectory):
                # A long search is written as it goes, so that a stopped one still shows its path.
                if len(trajectory) % 5 == 0:
                    out["methods"]["nelder-mead (running)"] = dict(maxfev=args.maxfev, trajectory=trajectory)
                    save(out)
            params, runs, loss, trajectory = nelder_mead(targets, fitted_on, init, stf=binder.stf,
                                                         maxfev=args.maxfev, on_eval=write_partial)
            out["methods"].pop("nelder-mead (running)", None)
            extra = dict(maxfev=args.maxfev, evaluations=len(trajectory), trajectory=trajectory,
                         within=first_within(trajectory, truth, args.tolerance), tolerance=args.tolerance)
        seconds = time.perf_counter() - t1
        errors = {k: params[k] / truth[k] - 1 for k in truth}
        out["methods"][method] = dict(params=params, errors=errors, sample_runs=runs, seconds=seconds, loss=loss,
                                      **extra)
        print(f"{method}: " + ", ".join(f"{k} {params[k]:.4g} ({100 * e:+.2f} %)" for k, e in errors.items())
              + f"; loss {loss:.3g}; {runs} sample-runs in {seconds:.0f} s")
        save(out)


if __name__ == "__main__":
    main()
