"""Parameter sets drawn over a wide prior: does every run return trustworthy figures, refuse with a
message, or say it is not valid?

Each set draws A and B log-uniformly over six decades (1e-2 to 1e4 MPa, 1e-2 to 1e4), stf
log-uniformly from 1e-3 to 5, rn from 0.3 to 2.5 and rb from 0.2 to 2 radii, PVC from 0.3 to 0.63,
the test (tension, bending), the dimension (2D 40 x 8, 3D 40 x 5 x 5), the packing seed (0 to 2)
and the model (hard, or smooth at width 0.1). Every run lands in one of four outcomes:

- ``valid``: it returned, ``result.valid``, with finite figures and a positive modulus;
- ``refused``: a ValueError whose message names a parameter;
- ``flagged``: it returned with ``result.valid`` False (``result.problems`` says why);
- ``unflagged``: anything else (a non-finite or non-positive modulus, or a non-finite peak or
  failure strain, marked valid; or an exception other than ValueError). There must be none.

Prints the counts and writes ``stress_inputs.json`` to ``--out`` (the counts, and each run's draw,
outcome and message; ``benchmarks/report.py`` counts the messages by kind). The test suite runs a
smaller draw of the same function (``tests/test_stress.py``).

Usage: ``python benchmarks/stress_inputs.py --sets 300 --out docs/results`` (``--resume`` goes on
from the runs saved there).
"""
import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj

SIZES = {2: (40.0, 8.0), 3: (40.0, 5.0, 5.0)}


def draw(rng, dims=(2, 3), models=("hard", "smooth")) -> dict:
    """One parameter set from the prior (the module's docstring)."""
    log = lambda lo, hi: float(10.0 ** rng.uniform(math.log10(lo), math.log10(hi)))
    return dict(A=log(1e-2, 1e4), B=log(1e-2, 1e4), stf=log(1e-3, 5.0), rn=float(rng.uniform(0.3, 2.5)),
                rb=float(rng.uniform(0.2, 2.0)), pvc=float(rng.uniform(0.3, 0.63)),
                test=str(rng.choice(["tension", "bending"])), dim=int(rng.choice(dims)), seed=int(rng.integers(0, 3)),
                model=str(rng.choice(models)))


def outcome(params, packing) -> dict:
    """Run one set on ``packing`` (its PVC applied); ``{"outcome", "message", "seconds"}``."""
    run = cj.tension if params["test"] == "tension" else cj.bending
    t0 = time.perf_counter()
    try:
        binder = cj.Binder(params["A"], params["B"], params["stf"])
        sample = cj.with_pvc(packing, params["pvc"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # what they say is in result.problems
            res = run(sample, binder, rn=params["rn"], rb=params["rb"],
                      smooth=0.1 if params["model"] == "smooth" else None)
    except ValueError as err:
        return dict(outcome="refused", message=str(err), seconds=time.perf_counter() - t0)
    except Exception as err:  # noqa: BLE001 - counted: there must be none
        return dict(outcome="unflagged", message=f"{type(err).__name__}: {err}", seconds=time.perf_counter() - t0)
    figures = (res.modulus, res.max_stress, res.strain_at_failure)
    sound = all(math.isfinite(f) for f in figures) and res.modulus > 0
    if not res.valid:
        kind, message = "flagged", "; ".join(res.problems)
    elif sound:
        kind, message = "valid", ""
    else:
        kind, message = "unflagged", f"valid with figures {figures}"
    return dict(outcome=kind, message=message, seconds=time.perf_counter() - t0,
                figures=[float(f) for f in figures], failed=bool(res.failed))


def stress(sets, seed=0, dims=(2, 3), models=("hard", "smooth"), progress=False, on_row=None, done=()) -> list:
    """``sets`` draws (``draw``) and their ``outcome``s, one packing per (dimension, seed);
    ``on_row(rows)`` after each. ``done``: rows of an earlier run of the same seed, kept where
    their draws are the ones this seed gives (the draws are a fixed sequence), so a stopped run
    goes on where it stopped."""
    import jax

    rng = np.random.default_rng(seed)
    packings, rows = {}, []
    for k in range(sets):
        if k < len(done):
            params = draw(rng, dims, models)
            if {n: done[k].get(n) for n in params} != params:
                raise ValueError(f"row {k} of the saved runs is not draw {k} of seed {seed}; resume another file")
            rows.append(done[k])
            continue
        if k and k % 25 == 0:
            # Every draw compiles programs of its own shapes, and each compiled CPU program holds
            # memory mappings: some hundred draws reach the kernel's limit on them (LLVM then
            # fails with "Cannot allocate memory"). Dropping the compiled programs keeps the
            # count bounded at the cost of compiling again what recurs.
            jax.clear_caches()
        params = draw(rng, dims, models)
        key = (params["dim"], params["seed"])
        if key not in packings:
            packings[key] = cj.pack(params["dim"], SIZES[params["dim"]], seed=params["seed"])
        rows.append(dict(params, **outcome(params, packings[key])))
        if progress:
            print(f"{k + 1}/{sets} {rows[-1]['outcome']:<9} {rows[-1]['seconds']:6.1f} s "
                  f"{ {n: params[n] for n in ('test', 'dim', 'model')} } {rows[-1]['message'][:100]}", flush=True)
        if on_row is not None:
            on_row(rows)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0, help="of the draws")
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    ap.add_argument("--resume", action="store_true", help="keep the runs saved in --out and draw the rest")
    args = ap.parse_args(argv)
    from coatjax import io

    path = args.out / "stress_inputs.json"
    done, before = [], 0.0
    if args.resume and path.exists():
        saved = json.loads(path.read_text())
        if saved.get("seed") != args.seed:
            raise SystemExit(f"{path} holds the draws of seed {saved.get('seed')}, not {args.seed}")
        done, before = saved["runs"][:args.sets], float(saved["seconds"])
        print(f"{path}: {len(done)} runs kept", flush=True)
    t0 = time.perf_counter() - before

    def save(rows):
        counts = {k: sum(r["outcome"] == k for r in rows) for k in ("valid", "refused", "flagged", "unflagged")}
        out = dict(command="python benchmarks/stress_inputs.py " + " ".join(
            a for a in (sys.argv[1:] if argv is None else argv) if a != "--resume"),
                   sets=len(rows), of=args.sets, seed=args.seed, seconds=time.perf_counter() - t0, counts=counts,
                   runs=rows)
        io.write_json(out, path)  # as it goes: a stopped run keeps its rows
        return out

    out = save(stress(args.sets, args.seed, progress=True, on_row=save, done=done))
    print(f"{args.sets} sets in {out['seconds']:.0f} s: " + ", ".join(f"{k} {v}" for k, v in out["counts"].items()))


if __name__ == "__main__":
    main()
