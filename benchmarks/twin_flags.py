"""A fit that knows when it failed: a held-out twin that either recovers the truth or says so.

The twin: one 2D packing (``--size``, ``--seed``), targets the hard model's tension modulus, peak
and failure strain at ``--truth`` (A MPa, B, rn), sigma ``--sigma`` relative; ``calibrate`` with
A, B and rn free from ``--start``, once with ``residuals="smooth"`` (the defaults a user starts
with) and once with ``residuals="hard"``. For each fit it records the parameters, their errors
and uncertainties, ``converged``, ``reason`` and ``identifiable``, and its verdict: *recovered*
(every parameter within ``--within`` of the truth), *reported* (not recovered, and the fit says
so: ``converged`` False or a parameter flagged not identifiable) or *silent* (not recovered,
and returned like a good fit: what must not happen). Writes ``twin_flags.json`` to ``--out``.

Usage: ``python benchmarks/twin_flags.py --out docs/results`` (about 10 min on 2 cores).
"""
import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import coatjax as cj
from fitting import Target, calibrate
from fitting.loss import simulate
from fitting.targets import QUANTITIES


def verdict(fit, truth, within):
    """``"recovered"``, ``"reported"`` or ``"silent"`` (see the module's docstring)."""
    if all(abs(fit.params[k] / truth[k] - 1) <= within for k in truth):
        return "recovered"
    return "reported" if not fit.converged or not all(fit.identifiable.values()) else "silent"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="60x12")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--stf", type=float, default=0.41)
    ap.add_argument("--truth", type=float, nargs=3, default=[6.5, 14.0, 1.15], metavar=("A", "B", "RN"))
    ap.add_argument("--start", type=float, nargs=3, default=[3.0, 30.0, 0.9], metavar=("A", "B", "RN"))
    ap.add_argument("--sigma", type=float, default=0.02)
    ap.add_argument("--within", type=float, default=0.05)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    args = ap.parse_args(argv)
    size = tuple(float(s) for s in args.size.split("x"))
    packing = cj.pack(len(size), size, seed=args.seed)
    truth = dict(zip(("A", "B", "rn"), args.truth))
    init = dict(zip(("A", "B", "rn"), args.start))
    values, _, _ = simulate("tension", packing, truth, stf=args.stf, smooth=None)
    targets = [Target("tension", q, float(v), args.sigma * abs(float(v)), source="hard model")
               for q, v in zip(QUANTITIES, values)]
    out = dict(command="python benchmarks/twin_flags.py " + " ".join(sys.argv[1:] if argv is None else argv),
               size=args.size, seed=args.seed, particles=int(packing.positions.shape[0]), stf=args.stf, truth=truth,
               init=init, sigma=args.sigma, within=args.within, targets=[t.__dict__ for t in targets], fits={})
    for residuals in ("smooth", "hard"):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            fit = calibrate(targets, packing, stf=args.stf, init=init, residuals=residuals, smooth=0.05 if residuals ==
                            "smooth" else 0.1, steps=args.steps, progress=False)
        seconds = time.perf_counter() - t0
        entry = dict(params=fit.params, errors={k: fit.params[k] / truth[k] - 1 for k in truth},
                     uncertainty=fit.uncertainty, converged=fit.converged, reason=fit.reason,
                     identifiable=fit.identifiable, simulations=fit.simulations, seconds=seconds,
                     loss=fit.loss_history[-1], verdict=verdict(fit, truth, args.within),
                     warnings=sorted({str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)}))
        out["fits"][residuals] = entry
        print(f"residuals={residuals}: " + ", ".join(f"{k} {fit.params[k]:.4g} ({100 * e:+.1f} %)"
                                                     for k, e in entry["errors"].items())
              + f"; converged {fit.converged} ({fit.reason}); identifiable {fit.identifiable}; "
              f"{fit.simulations} simulations in {seconds:.0f} s: {entry['verdict']}")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "twin_flags.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
