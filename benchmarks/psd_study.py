"""Does a size distribution raise the peak stress? The Table 1 binders on equal spheres and on a PSD.

The reference paper under-predicts the coatings' maximum stress and names the equal spheres as the
likely cause. This study runs every Table 1 binder in 3D tension and three-point bending at
rn = rb = 1 on two kinds of packing at the same PVC (0.63) and box, seeds ``--seeds``:

- equal spheres (radius 1, ``cj.pack`` as the paper's study uses it);
- ``PSD.lognormal(d50=2, gsd=1.5, tails=0.05)``: the volume-weighted median particle has the
  equal spheres' radius, so only the spread differs. A fine ground calcium carbonate coating
  pigment has a volume gsd of about 1.6 to 2 (e.g. 90 % finer than 2 um with a d50 near
  0.8 um gives about 2); 1.5, without the finest and coarsest 5 % of the volume, is the narrow
  end of that range, chosen so that a sample holds at most about twice the equal spheres' count
  (the fines' number grows fast with the gsd) and a 3D box of 8 radii still holds the coarsest
  particle twice over. No measured PSD is in the project.

The 3D box is ``--size-3d`` (default 60 x 10 x 10 radii: about 900 equal spheres and 1 400 of
the PSD; the paper's study uses 100 x 10 x 10).

A second part asks whether the PSD reduces the 2D size-to-size scatter of the modulus: 2D tension
with ``--binder-2d`` on 60 x 12 and 120 x 20 boxes, seeds ``--seeds-2d``, both kinds.

Writes to ``--out`` (rewritten after every run; ``--resume`` keeps the runs it holds):
``psd_study.csv`` (one row per run) and ``psd_study.json`` (the settings, the PSD/equal ratios per
binder and test, the 2D scatter, the machine, wall times), and ``--figure`` (default
``docs/psd_study.png``).

Usage: ``python benchmarks/psd_study.py --out docs/results``.
"""
import argparse
import csv
import json
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj
from coatjax import io

PVC = 0.63
PSD_ARGS = dict(d50=2.0, gsd=1.5, tails=0.05)
COLUMNS = ("part", "kind", "binder", "source", "latex", "dim", "size", "test", "seed", "particles", "bonds",
           "modulus", "max_stress", "strain_at_failure", "failed", "valid", "run_time", "binder_E", "binder_A",
           "binder_stf")
FIGURES = ("modulus", "max_stress", "strain_at_failure")


def _key(row):
    return (row["part"], row["kind"], row["binder"], row["size"], row["test"], int(row["seed"]))


def _read(path):
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k in ("modulus", "max_stress", "strain_at_failure", "run_time", "binder_E", "binder_A", "binder_stf",
                  "latex"):
            r[k] = float(r[k])
        r["seed"], r["dim"] = int(r["seed"]), int(r["dim"])
    return [r for r in rows if np.isfinite(r["modulus"])]


def plan(seeds, seeds_2d, binder_2d, size_3d):
    runs = []
    for seed in seeds:
        for kind in ("equal", "psd"):
            for row in cj.binder_table():
                name = f"{row['source']}-{row['latex_wt_pct']:g}"
                for test in ("tension", "bending"):
                    runs.append(("3d", kind, name, size_3d, test, seed))
    for size in ((60.0, 12.0), (120.0, 20.0)):
        for seed in seeds_2d:
            for kind in ("equal", "psd"):
                runs.append(("2d", kind, binder_2d, size, "tension", seed))
    return runs


def ratios(rows):
    """Per binder and test: the PSD's seed-mean figure over the equal spheres'."""
    out = []
    for test in ("tension", "bending"):
        for row in cj.binder_table():
            name = f"{row['source']}-{row['latex_wt_pct']:g}"
            sel = {k: [r for r in rows if r["part"] == "3d" and r["kind"] == k and r["binder"] == name
                       and r["test"] == test] for k in ("equal", "psd")}
            if not sel["equal"] or not sel["psd"]:
                continue
            entry = dict(binder=name, test=test, seeds=min(len(sel["equal"]), len(sel["psd"])))
            for f in FIGURES:
                entry[f + "_ratio"] = float(np.mean([r[f] for r in sel["psd"]]) / np.mean([r[f] for r in sel["equal"]]))
            out.append(entry)
    return out


def scatter_2d(rows):
    """2D modulus per kind and size: mean, spread over seeds, and the large-to-small ratio."""
    out = {}
    for kind in ("equal", "psd"):
        by = {}
        for r in rows:
            if r["part"] == "2d" and r["kind"] == kind:
                by.setdefault(r["size"], []).append(r["modulus"] / r["binder_E"])
        stats = {size: dict(mean=float(np.mean(v)), min=float(np.min(v)), max=float(np.max(v)), seeds=len(v),
                            cv=float(np.std(v, ddof=1) / np.mean(v)) if len(v) > 1 else None)
                 for size, v in sorted(by.items())}
        everything = [x for v in by.values() for x in v]
        out[kind] = dict(modulus_over_film_E=stats,
                         range=[float(min(everything)), float(max(everything))] if everything else None)
    return out


def figure(rows, path, size_3d):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"modulus": "modulus (MPa)", "max_stress": "max stress (MPa)", "strain_at_failure": "strain at failure"}
    fig, axes = plt.subplots(3, 2, figsize=(10, 10), sharex=True)
    for col, test in enumerate(("tension", "bending")):
        for row_i, f in enumerate(FIGURES):
            ax = axes[row_i, col]
            for source, marker, line in (("zhu", "o", "-"), ("najafi", "s", "--")):
                for kind, color in (("equal", "tab:blue"), ("psd", "tab:red")):
                    sel = [r for r in rows if r["part"] == "3d" and r["kind"] == kind and r["source"] == source
                           and r["test"] == test]
                    latex = sorted({r["latex"] for r in sel})
                    if not latex:
                        continue
                    values = [[r[f] for r in sel if r["latex"] == x] for x in latex]
                    ax.errorbar(latex, [np.mean(v) for v in values],
                                yerr=[np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in values], marker=marker,
                                ls=line, color=color, capsize=3,
                                label=f"{source}, {'equal spheres' if kind == 'equal' else 'PSD gsd 1.5'}")
            ax.set_yscale("log")
            ax.set_ylabel(labels[f])
            if row_i == 0:
                ax.set_title(f"3D {test}")
            if row_i == 2:
                ax.set_xlabel("latex content (wt %)")
    axes[0, 0].legend(fontsize=8)
    seeds = sorted({r["seed"] for r in rows if r["part"] == "3d"})
    fig.suptitle(f"Table 1 binders, 3D {'x'.join(f'{s:g}' for s in size_3d)}, PVC {PVC:g}, rn = rb = 1, seeds {', '.join(map(str, seeds))}: "
                 "equal spheres and a lognormal PSD (d50 = 2 radii, gsd 1.5)", fontsize=10)
    fig.tight_layout()
    with io.atomic(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--size-3d", default="60x10x10", help="the 3D box, radii (default 60x10x10)")
    ap.add_argument("--seeds-2d", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--binder-2d", default="zhu-58")
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    ap.add_argument("--figure", type=Path, default=Path("docs/psd_study.png"))
    ap.add_argument("--resume", action="store_true", help="keep the runs saved in --out and run the rest")
    args = ap.parse_args(argv)
    size_3d = tuple(float(v) for v in args.size_3d.split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = args.out / "psd_study.csv", args.out / "psd_study.json"
    psd = cj.PSD.lognormal(**PSD_ARGS)
    rows = _read(csv_path) if args.resume else []
    done = {_key(r) for r in rows}
    todo = [r for r in plan(args.seeds, args.seeds_2d, args.binder_2d, size_3d)
            if (r[0], r[1], r[2], "x".join(f"{s:g}" for s in r[3]), r[4], r[5]) not in done]
    t_start, pack_times, packings = time.perf_counter(), {}, {}
    for k, (part, kind, name, size, test, seed) in enumerate(todo):
        key = (kind, size, seed)
        if key not in packings:
            t0 = time.perf_counter()
            packings[key] = cj.pack(len(size), size, pvc=PVC, seed=seed, psd=psd if kind == "psd" else None)
            pack_times[f"{kind} {'x'.join(f'{s:g}' for s in size)} seed {seed}"] = time.perf_counter() - t0
        packing = packings[key]
        binder = cj.parse_binder(name)
        run = cj.tension if test == "tension" else cj.bending
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            result = run(packing, binder)
        source, _, latex = name.partition("-")
        rows.append(dict(part=part, kind=kind, binder=name, source=source, latex=float(latex), dim=len(size),
                         size="x".join(f"{s:g}" for s in size), test=test, seed=seed, particles=packing.n,
                         bonds=result.info["bonds"], modulus=result.modulus, max_stress=result.max_stress,
                         strain_at_failure=result.strain_at_failure, failed=bool(result.failed),
                         valid=bool(result.valid), run_time=result.run_time, binder_E=binder.E, binder_A=binder.A,
                         binder_stf=binder.stf))
        io.write_rows_csv(rows, csv_path, COLUMNS)
        print(f"[{k + 1}/{len(todo)}] {part} {kind:5s} {name:10s} {test:8s} seed {seed}: {packing.n} particles, "
              f"E {result.modulus:.4g} MPa, peak {result.max_stress:.4g} MPa, eps_f {result.strain_at_failure:.3g}, "
              f"{result.run_time:.1f} s", flush=True)
    report = dict(
        command="python benchmarks/psd_study.py --out docs/results", psd=dict(PSD_ARGS, kind="lognormal"), pvc=PVC,
        sizes={"3d": list(size_3d), "2d": [[60, 12], [120, 20]]}, seeds=args.seeds, seeds_2d=args.seeds_2d,
        binder_2d=args.binder_2d, runs=len(rows), invalid=sum(1 for r in rows if str(r["valid"]) != "True"),
        ratios=ratios(rows), scatter_2d=scatter_2d(rows),
        particles={f"{r['kind']} {r['size']} seed {r['seed']}": int(r["particles"]) for r in rows},
        wall_time_s=time.perf_counter() - t_start, pack_time_s=pack_times,
        run_time_total_s=float(sum(r["run_time"] for r in rows)),
        machine=dict(platform=platform.platform(), python=platform.python_version(), cpus=os.cpu_count()))
    io.write_json(report, json_path)
    figure(rows, args.figure, size_3d)
    for entry in report["ratios"]:
        print(f"{entry['test']:8s} {entry['binder']:10s} PSD/equal: modulus {entry['modulus_ratio']:.3f}, max stress "
              f"{entry['max_stress_ratio']:.3f}, strain at failure {entry['strain_at_failure_ratio']:.3f}")
    print(json.dumps(report["scatter_2d"], indent=1))
    print(f"wrote {csv_path}, {json_path}, {args.figure}")


if __name__ == "__main__":
    main()
