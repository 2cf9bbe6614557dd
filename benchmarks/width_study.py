"""How wide must a 3D sample be? Figures against width, with free side faces and with a periodic width.

A coating layer is far wider than any sample; a sample's two free side faces (z) are where it was
cut out. This study runs 3D tension and three-point bending of ``--length`` x ``--thickness`` x W
boxes for every width W of ``--widths``, seeds ``--seeds``, a stiff and a soft Table 1 binder
(``--binders``), each packing twice: as a bar with free side faces and with ``periodic_width=True``
(the width periodic, ``coatjax.tension``). rn = rb = 1, PVC 0.63, the tests' default grips,
supports and zone.

For each binder, test, figure and side condition it reports the seed-mean figure at every width
over the widest sample's *with the periodic width* (the estimate of the infinitely wide layer),
its spread over seeds, and the narrowest width from which every wider one is within
``--tolerance`` (5 %) of it (that reference itself left out); and at every width the free sample's figure over the periodic one's
on the same packing (the cost of the side faces, without the packings' scatter).

Writes to ``--out`` (rewritten after every run; ``--resume`` keeps the runs it holds):
``width_study.csv`` (one row per run), ``width_study.json`` (settings, ratios, the narrowest
widths, machine; ``runs_s`` the runs' own times, ``wall_s`` and ``pack_s`` this invocation's) and
``width_study.png``.

Usage: ``python benchmarks/width_study.py --out docs/results``.
"""
import argparse
import csv
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import coatjax as cj
from coatjax import io

PVC = 0.63
COLUMNS = ("binder", "test", "width", "periodic", "seed", "particles", "bonds", "modulus", "max_stress",
           "strain_at_failure", "failed", "valid", "run_time", "binder_E")
FIGURES = ("modulus", "max_stress", "strain_at_failure")
LABELS = {"modulus": "modulus / film E", "max_stress": "max stress / film A", "strain_at_failure": "strain at failure"}


def _key(row):
    return (row["binder"], row["test"], float(row["width"]), str(row["periodic"]) == "True", int(row["seed"]))


def _read(path):
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k in ("width", "modulus", "max_stress", "strain_at_failure", "run_time", "binder_E"):
            r[k] = float(r[k])
        r["seed"], r["periodic"] = int(r["seed"]), r["periodic"] == "True"
        r["failed"], r["valid"] = r["failed"] == "True", r["valid"] == "True"
        r["particles"], r["bonds"] = int(r["particles"]), int(r["bonds"])
    return rows


def convergence(rows, tolerance):
    """Per binder, test, figure and side condition: the seed-mean figure at each width over the
    widest periodic sample's, and the narrowest width from which every wider one is within
    ``tolerance`` of it. The widest periodic sample is the reference itself, so for the periodic
    runs the scan starts at the width below it; None where that (or, free, the widest) is not
    within."""
    out = []
    for binder in sorted({r["binder"] for r in rows}):
        for test in ("tension", "bending"):
            sel = [r for r in rows if r["binder"] == binder and r["test"] == test]
            widths = sorted({r["width"] for r in sel})
            if not widths:
                continue
            mean = {(w, p, f): np.mean([r[f] for r in sel if r["width"] == w and r["periodic"] == p] or [np.nan])
                    for w in widths for p in (False, True) for f in FIGURES}
            for f in FIGURES:
                reference = mean[(widths[-1], True, f)]
                for periodic in (False, True):
                    ratio = [float(mean[(w, periodic, f)] / reference) for w in widths]
                    within = None
                    for k in range(len(widths) - 1 - int(periodic), -1, -1):
                        if not abs(ratio[k] - 1.0) <= tolerance:
                            break
                        within = widths[k]
                    values = [[r[f] for r in sel if r["width"] == w and r["periodic"] == periodic] for w in widths]
                    spread = [float(np.ptp(v) / np.mean(v)) if len(v) > 1 else None for v in values]
                    out.append(dict(binder=binder, test=test, figure=f, periodic=periodic, widths=widths, ratio=ratio,
                                    within=within, reference=float(reference), spread=spread,
                                    seeds=min(sum(1 for r in sel if r["width"] == w and r["periodic"] == periodic)
                                              for w in widths)))
    return out


def side_faces(rows):
    """Per binder, test and figure: at each width, the free sample's figure over the periodic
    one's *on the same packing* (mean, smallest and largest over seeds). A paired ratio: the
    packings' own scatter, which both runs share, drops out of it."""
    out = []
    for binder in sorted({r["binder"] for r in rows}):
        for test in ("tension", "bending"):
            runs = {(r["width"], r["seed"], r["periodic"]): r for r in rows if r["binder"] == binder and r["test"] == test}
            pairs = sorted({(w, s) for (w, s, _) in runs if (w, s, False) in runs and (w, s, True) in runs})
            widths = sorted({w for w, _ in pairs})
            if not widths:
                continue
            for f in FIGURES:
                ratios = [[runs[(w, s, False)][f] / runs[(w, s, True)][f] for ww, s in pairs if ww == w] for w in widths]
                out.append(dict(binder=binder, test=test, figure=f, widths=widths,
                                mean=[float(np.mean(v)) for v in ratios], min=[float(np.min(v)) for v in ratios],
                                max=[float(np.max(v)) for v in ratios], seeds=[len(v) for v in ratios]))
    return out


def figure(rows, path, size):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    binders = sorted({r["binder"] for r in rows})
    fig, axes = plt.subplots(3, 2, figsize=(10, 10), sharex=True)
    for col, test in enumerate(("tension", "bending")):
        for row_i, f in enumerate(FIGURES):
            ax = axes[row_i, col]
            for binder, color in zip(binders, ("tab:blue", "tab:red", "tab:green")):
                binder_ = cj.parse_binder(binder)
                scale = {"modulus": binder_.E, "max_stress": binder_.A, "strain_at_failure": 1.0}[f]
                for periodic, line, marker in ((False, "--", "s"), (True, "-", "o")):
                    sel = [r for r in rows if r["binder"] == binder and r["test"] == test and r["periodic"] == periodic]
                    widths = sorted({r["width"] for r in sel})
                    if not widths:
                        continue
                    values = [[r[f] / scale for r in sel if r["width"] == w] for w in widths]
                    ax.errorbar(widths, [np.mean(v) for v in values],
                                yerr=[np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in values], color=color, ls=line,
                                marker=marker, capsize=3,
                                label=f"{binder}, {'periodic width' if periodic else 'free side faces'}")
            ax.set_ylabel(LABELS[f])
            if row_i == 0:
                ax.set_title(f"3D {test}")
            if row_i == 2:
                ax.set_xlabel("sample width (radii)")
    axes[0, 0].legend(fontsize=8)
    seeds = sorted({r["seed"] for r in rows})
    fig.suptitle(f"3D {size[0]:g} x {size[1]:g} x width, PVC {PVC:g}, rn = rb = 1, seeds {', '.join(map(str, seeds))}"
                 " (mean and spread over seeds)\nmodulus / film E is the same for every binder: at zero load every "
                 "force scales with A B", fontsize=10)
    fig.tight_layout()
    with io.atomic(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=60.0, help="sample length, radii (default 60)")
    ap.add_argument("--thickness", type=float, default=8.0, help="sample thickness, radii (default 8)")
    ap.add_argument("--widths", type=float, nargs="+", default=[7.0, 10.0, 14.0, 20.0, 28.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--binders", nargs="+", default=["zhu-38", "zhu-77"], help="Table 1 names (stiff, soft)")
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    ap.add_argument("--resume", action="store_true", help="keep the runs saved in --out and run the rest")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = args.out / "width_study.csv", args.out / "width_study.json"
    rows = _read(csv_path) if args.resume else []
    done = {_key(r) for r in rows}
    todo = [(b, t, w, p, s) for s in args.seeds for w in args.widths for b in args.binders
            for t in ("tension", "bending") for p in (False, True) if (b, t, w, p, s) not in done]
    t_start, pack_times, packings = time.perf_counter(), {}, {}
    for k, (name, test, width, periodic, seed) in enumerate(todo):
        size = (args.length, args.thickness, width)
        if (width, seed) not in packings:
            t0 = time.perf_counter()
            packings[(width, seed)] = cj.pack(3, size, pvc=PVC, seed=seed)
            pack_times[f"{'x'.join(f'{s:g}' for s in size)} seed {seed}"] = time.perf_counter() - t0
        packing, binder = packings[(width, seed)], cj.parse_binder(name)
        run = cj.tension if test == "tension" else cj.bending
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            result = run(packing, binder, periodic_width=periodic)
        rows.append(dict(binder=name, test=test, width=width, periodic=periodic, seed=seed, particles=packing.n,
                         bonds=result.info["bonds"], modulus=result.modulus, max_stress=result.max_stress,
                         strain_at_failure=result.strain_at_failure, failed=bool(result.failed),
                         valid=bool(result.valid), run_time=result.run_time, binder_E=binder.E))
        io.write_rows_csv(rows, csv_path, COLUMNS)
        print(f"[{k + 1}/{len(todo)}] {name} {test} width {width:g} {'periodic' if periodic else 'free'} seed {seed}: "
              f"E {result.modulus:.5g} MPa, peak {result.max_stress:.5g} MPa, failure {result.strain_at_failure:.4g} "
              f"({result.run_time:.1f} s)", flush=True)
    summary, faces = convergence(rows, args.tolerance), side_faces(rows)
    command = " ".join(["python benchmarks/width_study.py", *(sys.argv[1:] if argv is None else argv)])
    meta = dict(command=command, length=args.length,
                thickness=args.thickness, widths=args.widths, seeds=args.seeds, binders=args.binders, pvc=PVC,
                tolerance=args.tolerance, cpus=os.cpu_count(), machine=platform.machine(),
                python=platform.python_version(), wall_s=time.perf_counter() - t_start, pack_s=pack_times,
                runs_s=float(sum(r["run_time"] for r in rows)),
                runs=len(rows), invalid=sum(not r["valid"] for r in rows))
    io.write_json(dict(meta=meta, convergence=summary, side_faces=faces), json_path)
    figure(rows, args.out / "width_study.png", (args.length, args.thickness))
    for entry in summary:
        print(f"{entry['binder']} {entry['test']} {entry['figure']} {'periodic' if entry['periodic'] else 'free'}: "
              f"within {args.tolerance:.0%} from width {entry['within']}; ratios "
              + ", ".join(f"{w:g}: {r:.3f}" for w, r in zip(entry["widths"], entry["ratio"])))
    for entry in faces:
        print(f"{entry['binder']} {entry['test']} {entry['figure']} free / periodic, same packing: "
              + ", ".join(f"{w:g}: {m:.3f}" for w, m in zip(entry["widths"], entry["mean"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
