"""How rough is the fitting loss along rn, for one packing and for ensembles of packings?

For each sample size, packings of seeds 0 to ``--seeds - 1`` are loaded in tension at every rn of
a fine grid (``--lo`` to ``--hi`` step ``--step``) with A, B and stf of ``--binder`` held, by the
hard model and (on the first size, the first ``--smooth-seeds`` packings) by the smooth surrogate
of each width ``--smooth``. The targets are the hard model's mean modulus and peak at ``--truth``
over held-out packings (seeds ``--truth-seeds``, none of them in an ensemble), sigma ``--sigma``
relative each: what an ensemble can meet is the coating's mean, not its own. The loss along rn
of an ensemble of ``n`` packings is ``sum r^2 / 2`` with ``r = (mean_n - target) / sqrt(sigma^2 +
sem_n^2)``, as ``fitting.calibrate`` forms it (``sem_n``: the ensemble's standard error at that
rn). The smooth model's bias: the largest relative difference, over the grid, of its ensemble
mean from the hard model's on the same packings.

Printed and written (``rn_smoothness.json``) per size, model and ensemble size: the number of
local minima of the loss on the grid, the rn of its lowest point, and the roughness, the rms of
the loss's second differences on the grid over the rms of its second differences at a fit
step's scale (``--coarse``, radii): about 1 where the loss is as smooth at the grid as at a fit
step, large where the grid sees jumps that a fit step does not. ``rn_smoothness.png``: the
loss curves. Usage: ``python benchmarks/rn_smoothness.py --out docs/results --figure docs``.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import coatjax as cj


def figures(packings, binder, rns, smooth=None):
    """(len(packings), len(rns), 2) modulus and peak of every packing at every rn."""
    out = np.zeros((len(packings), len(rns), 2))
    for i, packing in enumerate(packings):
        if smooth is None:
            t = cj.sweep("tension", packing, A=binder.A, B=binder.B, stf=binder.stf, rn=list(rns), progress=False)
            out[i] = np.stack([t["modulus"], t["max_stress"]], axis=1)
        else:
            for j, rn in enumerate(rns):
                res = cj.tension(packing, binder, rn=float(rn), smooth=smooth)
                out[i, j] = res.modulus, res.max_stress
    return out


def loss_curve(values, target, sigma):
    """The loss along rn of the ensemble ``values`` (n, R, 2), as ``fitting.calibrate`` forms it."""
    n = values.shape[0]
    mean = values.mean(axis=0)
    sem = values.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros_like(mean)
    r = (mean - target) / np.sqrt((sigma * target) ** 2 + sem**2)
    return 0.5 * np.sum(r**2, axis=1)


def roughness(rns, loss, coarse):
    """rms of the second differences on the grid over the rms of those at ``coarse`` spacing,
    both as curvatures (divided by the squared spacing)."""
    h = rns[1] - rns[0]
    k = max(int(round(coarse / h)), 1)
    fine = np.diff(loss, 2) / h**2
    wide = (loss[2 * k:] - 2 * loss[k:-k] + loss[:-2 * k]) / (k * h) ** 2
    return float(np.sqrt(np.mean(fine**2)) / max(np.sqrt(np.mean(wide**2)), 1e-300))


def summary(rns, loss, coarse):
    interior = (loss[1:-1] < loss[:-2]) & (loss[1:-1] < loss[2:])
    return dict(local_minima=int(interior.sum()), best_rn=float(rns[int(np.argmin(loss))]),
                roughness=roughness(rns, loss, coarse), loss=loss.tolist())


def curve_sets(entry):
    """``(label, {ensemble size: summary})`` of the hard model and of each smooth width."""
    return [("hard", entry["hard"])] + [(f"smooth w={float(w):g}", c) for w, c in entry["smooth"].items()]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["40x10", "80x16"], help="2D or 3D box sizes, e.g. 40x10")
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--ensembles", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--binder", default="zhu-58")
    ap.add_argument("--lo", type=float, default=0.9)
    ap.add_argument("--hi", type=float, default=1.1)
    ap.add_argument("--step", type=float, default=0.005)
    ap.add_argument("--truth", type=float, default=1.0)
    ap.add_argument("--sigma", type=float, default=0.02)
    ap.add_argument("--coarse", type=float, default=0.05, help="a fit step's scale in rn (mean radii)")
    ap.add_argument("--truth-seeds", type=int, nargs=2, default=[100, 116], help="range of the targets' seeds")
    ap.add_argument("--smooth", type=float, nargs="+", default=[0.05, 0.1], help="surrogate widths")
    ap.add_argument("--smooth-seeds", type=int, default=4)
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    ap.add_argument("--figure", type=Path, default=Path("docs"))
    args = ap.parse_args(argv)
    binder = cj.parse_binder(args.binder)
    rns = np.round(np.arange(args.lo, args.hi + 0.5 * args.step, args.step), 10)
    if args.truth not in rns:
        raise SystemExit(f"--truth {args.truth} must lie on the rn grid")
    t_all = time.perf_counter()
    result = dict(command="python benchmarks/rn_smoothness.py " + " ".join(sys.argv[1:] if argv is None else argv),
                  binder=args.binder, rn=rns.tolist(), truth=args.truth, truth_seeds=args.truth_seeds,
                  sigma=args.sigma, coarse=args.coarse, smooth=args.smooth, seeds=args.seeds, sizes={})
    for index, size_text in enumerate(args.sizes):
        size = tuple(float(s) for s in size_text.split("x"))
        t0 = time.perf_counter()
        packings = [cj.pack(len(size), size, seed=s) for s in range(args.seeds)]
        held_out = [cj.pack(len(size), size, seed=s) for s in range(*args.truth_seeds)]
        target = figures(held_out, binder, [args.truth]).mean(axis=0)[0]
        hard = figures(packings, binder, rns)
        entry = dict(particles=int(packings[0].n), target=target.tolist(), hard={}, smooth={}, bias={})
        for n in args.ensembles:
            entry["hard"][n] = summary(rns, loss_curve(hard[:n], target, args.sigma), args.coarse)
        for width in args.smooth if index == 0 and args.smooth_seeds else ():
            soft = figures(packings[:args.smooth_seeds], binder, rns, smooth=width)
            entry["smooth"][width] = {n: summary(rns, loss_curve(soft[:n], target, args.sigma), args.coarse)
                                      for n in args.ensembles if n <= args.smooth_seeds}
            same = hard[:args.smooth_seeds].mean(axis=0)
            entry["bias"][width] = np.abs(soft.mean(axis=0) / same - 1).max(axis=0).tolist()
        entry["seconds"] = time.perf_counter() - t0
        result["sizes"][size_text] = entry
        for model, curves in curve_sets(entry):
            for n, s in curves.items():
                print(f"{size_text} {model:12s} ensemble {n:2d}: {s['local_minima']} local minima, lowest at rn "
                      f"{s['best_rn']:.3f}, roughness {s['roughness']:.3g}")
        for width, (modulus, peak) in entry["bias"].items():
            print(f"{size_text} smooth w={width:g} against hard, same packings: modulus within {100 * modulus:.2g} %, "
                  f"peak within {100 * peak:.2g} %")
    result["seconds"] = time.perf_counter() - t_all
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "rn_smoothness.json").write_text(json.dumps(result, indent=1))
    plot(result, args.figure / "rn_smoothness.png")
    print(f"wrote {args.out / 'rn_smoothness.json'} and {args.figure / 'rn_smoothness.png'} "
          f"({result['seconds']:.0f} s)")


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(result["sizes"])
    fig, axes = plt.subplots(1, len(sizes), figsize=(5.5 * len(sizes), 4), squeeze=False)
    for ax, size in zip(axes[0], sizes):
        entry = result["sizes"][size]
        for model, curves in curve_sets(entry):
            for n, s in curves.items():
                ax.semilogy(result["rn"], np.maximum(s["loss"], 1e-6), "-" if model == "hard" else "--", marker=".",
                            ms=3, label=f"{model}, {n} packing{'s' if int(n) > 1 else ''}")
        ax.axvline(result["truth"], color="0.6", lw=0.8)
        ax.set_title(f"{size.count('x') + 1}D {size} tension, {result['binder']} ({entry['particles']} particles), "
                     f"targets: seeds {result['truth_seeds'][0]}-{result['truth_seeds'][1] - 1}", fontsize=9)
        ax.set_xlabel("rn (mean radii)")
        ax.set_ylabel("loss sum r^2/2 (modulus, peak; sigma "
                      f"{100 * result['sigma']:g} %)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
