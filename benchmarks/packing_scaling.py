"""Cost of ``cj.pack`` against the number of particles: time, FIRE steps, peak memory, and the
statistics of what it makes.

Families (seed ``--seed``, default gap 0.005, each size in its own process so that its peak
resident memory is its own):

- ``3d``: cubes of side ``s`` radii (``--cubes``), about 0.153 s^3 equal spheres;
- ``2d``: squares of side ``s`` radii (``--squares``), about 0.277 s^2 equal discs;
- ``3d-psd``: cubes (``--psd-cubes``) of ``PSD.lognormal(d50=2, gsd=1.5, tails=0.05)`` (the PSD
  study's distribution), about twice the equal spheres' count.

Per size: ``pack_s`` (wall time of ``cj.pack`` in a fresh process, loading its compiled kernels
included), ``relaxations`` and ``fire_steps`` (all FIRE steps of the jamming), ``us_per_step``
(microseconds per particle per FIRE step: ``pack_s / (n fire_steps)``), ``rss_peak_mb``, and the
packing's statistics from ``packing_report`` at rn = 1: volume (area) fraction, bonds per
particle, the isolated fraction and the 1, 5 and 50 % quantiles of the bonded gaps (in units of
the mean radius).

``--against OTHER_CHECKOUT`` also packs the sizes of at most ``--against-max`` particles with
that checkout's coatjax (its root on PYTHONPATH, the import checked), alternated with this one
(this, other, this, other ...) for ``--repeat`` rounds, and reports the median time ratio and
whether the two packings are the same to the last bit. The default sizes take about 45 minutes
on two cores, most of it the two 10^5-particle packings (16 and 18 min).

Writes ``packing_scaling.json`` (the command, the machine, the rows, the alternation; rewritten
after every size, and ``--resume`` keeps the sizes it holds), ``packing_scaling.csv`` (one row
per size and checkout) and ``packing_scaling.png`` to ``--out``.

Usage: ``python benchmarks/packing_scaling.py --out docs/results [--against ../old_main]``.
"""
import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import scaling  # noqa: E402  (the memory probe and the subprocess runner)

FAMILIES = ("3d", "2d", "3d-psd")
DEFAULTS = {"3d": [20, 40, 60, 86], "2d": [60, 190, 600], "3d-psd": [20, 40]}
PSD_ARGS = dict(d50=2.0, gsd=1.5, tails=0.05)
COLUMNS = ("family", "size", "checkout", "particles", "pack_s", "relaxations", "fire_steps", "us_per_step",
           "rss_peak_mb", "volume_fraction", "bonds_per_particle", "isolated_fraction", "gap_p01", "gap_p05",
           "gap_p50", "digest")


def box_of(family, side):
    return (float(side),) * (2 if family == "2d" else 3)


def child(family, side, seed, root):
    """Pack one size in this process; returns a dict (see the module docstring)."""
    import numpy as np

    import coatjax as cj
    from coatjax import packing as packing_lib

    if not Path(cj.__file__).resolve().is_relative_to(Path(root).resolve()):
        sys.exit(f"coatjax imported from {cj.__file__}, not from {root}")
    steps = []
    relax = packing_lib._Relaxer.relax

    def counted(self, *args, **kwargs):
        R, n_steps = relax(self, *args, **kwargs)
        steps.append(n_steps)
        return R, n_steps

    box = box_of(family, side)
    psd = cj.PSD.lognormal(**PSD_ARGS) if family == "3d-psd" else None
    packing_lib._Relaxer.relax = counted  # while this packing is made: the count of FIRE steps
    try:
        t0 = time.perf_counter()
        p = cj.pack(len(box), box, seed=seed, psd=psd)
        pack_s = time.perf_counter() - t0
    finally:
        packing_lib._Relaxer.relax = relax
    report = cj.packing_report(p, rn=1.0)
    gap = report["gap"]
    unit = p.mean_radius
    digest = hashlib.sha256(np.ascontiguousarray(p.positions).tobytes() + np.ascontiguousarray(p.radii).tobytes())
    fire_steps = int(sum(steps))
    return dict(family=family, size=side, particles=p.n, pack_s=pack_s, relaxations=len(steps),
                fire_steps=fire_steps, us_per_step=1e6 * pack_s / (p.n * max(fire_steps, 1)),
                rss_peak_mb=scaling._rss_mb(), volume_fraction=report["volume_fraction"],
                bonds_per_particle=report["bonds_per_particle"], isolated_fraction=report["isolated_fraction"],
                gap_p01=gap["p01"] / unit, gap_p05=gap["p05"] / unit, gap_p50=gap["p50"] / unit,
                digest=digest.hexdigest()[:16])


def run(family, side, seed, root, timeout):
    """One size in a fresh process with ``root``'s coatjax first on the path."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root)] + os.environ.get("PYTHONPATH", "").split(os.pathsep)))
    result, rc, tail, wall = scaling.run_child(__file__, ["--child", family, str(side), str(seed), str(root)], timeout,
                                               env=env)
    if result is None:
        return dict(family=family, size=side, failed=True, rc=rc, tail=tail[-800:], wall_s=wall)
    return dict(result, wall_s=wall)


def commit_of(root):
    """``root``'s git commit, with ``-dirty`` if its tracked files differ from it (None outside git)."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "diff", "--quiet", "HEAD"]).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("-dirty" if dirty else "")


def line(r):
    if r.get("failed"):
        return f"{r['family']:>6} {r['size']:>5} {r.get('checkout', ''):>6}  failed ({r['rc']}, {r['wall_s']:.0f} s)"
    return (f"{r['family']:>6} {r['size']:>5} {r.get('checkout', ''):>6} {r['particles']:>8} particles "
            f"{r['pack_s']:8.1f} s  {r['relaxations']:>2} relaxations {r['fire_steps']:>6} steps "
            f"{r['us_per_step']:6.3f} us/particle/step  peak {r['rss_peak_mb']:6.0f} MB  phi {r['volume_fraction']:.4f} "
            f"bonds/particle {r['bonds_per_particle']:.3f}  gap p05 {r['gap_p05']:.4f}")


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for family, marker, color in zip(FAMILIES, "os^", ("C0", "C1", "C2")):
        for checkout, dash in (("this", "-"), ("other", ":")):
            pts = sorted((r["particles"], r) for r in rows
                         if r["family"] == family and r.get("checkout") == checkout and not r.get("failed"))
            if not pts:
                continue
            n = [p for p, _ in pts]
            label = family + ("" if checkout == "this" else " (other checkout)")
            axes[0].loglog(n, [r["pack_s"] for _, r in pts], marker + dash, color=color, label=label)
            axes[1].semilogx(n, [r["fire_steps"] for _, r in pts], marker + dash, color=color, label=label)
            axes[2].loglog(n, [r["rss_peak_mb"] for _, r in pts], marker + dash, color=color, label=label)
    for ax, title in zip(axes, ("time to pack (s)", "FIRE steps of the jamming", "peak memory (MB)")):
        ax.set_xlabel("particles")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.suptitle("cj.pack against size, one process per size, 2-core CPU", fontsize=10)
    fig.tight_layout()
    from coatjax import io

    with io.atomic(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def measure(family, side, args):
    """Pack one size with this checkout and, if asked, alternated with the other one: (rows,
    alternation entries)."""
    r = dict(run(family, side, args.seed, ROOT, args.timeout), checkout="this")
    rows = [r]
    print(line(r), flush=True)
    if args.against is None or r.get("failed") or r["particles"] > args.against_max:
        return rows, []
    times = {"this": [r["pack_s"]], "other": []}
    digests = {"this": {r["digest"]}, "other": set()}
    for k in range(args.repeat):  # this (above), other, this, other, ...: rounds of one each
        for checkout in ("other", "this") if k < args.repeat - 1 else ("other",):
            root = args.against if checkout == "other" else ROOT
            o = dict(run(family, side, args.seed, root, args.timeout), checkout=checkout)
            print(line(o), flush=True)
            if o.get("failed"):
                continue
            times[checkout].append(o["pack_s"])
            digests[checkout].add(o["digest"])
            if checkout == "other" and k == 0:
                rows.append(o)
    if not times["other"]:
        return rows, []
    ratios = [t / o for t, o in zip(times["this"], times["other"])]
    entry = dict(family=family, size=side, particles=r["particles"], this_s=times["this"], other_s=times["other"],
                 median_ratio=statistics.median(ratios),
                 same_packing=digests["this"] == digests["other"] and len(digests["this"]) == 1)
    print(f"  this / other: median {entry['median_ratio']:.3f} over {len(ratios)} rounds, same packing: "
          f"{entry['same_packing']}", flush=True)
    return rows, [entry]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench"))
    parser.add_argument("--cubes", nargs="*", type=int, default=DEFAULTS["3d"], help="3D cube sides (radii)")
    parser.add_argument("--squares", nargs="*", type=int, default=DEFAULTS["2d"], help="2D square sides (radii)")
    parser.add_argument("--psd-cubes", nargs="*", type=int, default=DEFAULTS["3d-psd"],
                        help="3D cube sides (the PSD's length unit) of the size-distribution family")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--against", type=Path, help="another checkout to alternate with")
    parser.add_argument("--against-max", type=int, default=15_000, help="largest packing (particles) to alternate")
    parser.add_argument("--repeat", type=int, default=3, help="alternation rounds")
    parser.add_argument("--timeout", type=float, default=7200, help="seconds allowed per packing")
    parser.add_argument("--resume", action="store_true",
                        help="keep the sizes of these lists that --out's JSON holds (same seed), run the others")
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        family, side, seed, root, path = args.child
        Path(path).write_text(json.dumps(child(family, int(side), int(seed), root)))
        return 0
    from coatjax import io

    sizes = {"3d": args.cubes, "2d": args.squares, "3d-psd": args.psd_cubes}
    path = args.out / "packing_scaling.json"
    kept = {"rows": [], "alternation": []}
    if args.resume and path.exists():
        kept = json.loads(path.read_text())
        if kept["meta"]["seed"] != args.seed:
            raise SystemExit(f"{path} holds seed {kept['meta']['seed']}, not --seed {args.seed}: nothing to resume")
    meta = dict(command="python benchmarks/packing_scaling.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                cpus=os.cpu_count(), machine=platform.processor() or platform.machine(), seed=args.seed,
                psd=PSD_ARGS, commit=commit_of(ROOT), against=str(args.against) if args.against else None,
                against_commit=commit_of(args.against) if args.against else None)
    rows, alternation = [], []
    for family in FAMILIES:
        for side in sizes[family]:
            same = lambda e: (e["family"], e["size"]) == (family, side)
            done = [r for r in kept["rows"] if same(r) and not r.get("failed")]
            if any(r["checkout"] == "this" for r in done):
                rows += done
                alternation += [a for a in kept["alternation"] if same(a)]
                continue
            new_rows, new_alternation = measure(family, side, args)
            rows += new_rows
            alternation += new_alternation
            # After every size: a run cut short keeps what it measured, for --resume.
            io.write_json(dict(meta=meta, rows=rows, alternation=alternation), path)
    io.write_json(dict(meta=meta, rows=rows, alternation=alternation), path)
    io.write_rows_csv([{k: r.get(k) for k in COLUMNS} for r in rows], args.out / "packing_scaling.csv", COLUMNS)
    plot(rows, args.out / "packing_scaling.png")
    print(f"wrote {path}, .csv and .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
