"""Speed of this checkout against another one, alternated in one run, on the speed-target scenes.

Scenes (seed 0, pvc 0.63, binder zhu-77, rn = rb = 1, default solver options): ``3d-tension``
(3D 100 x 10 x 10 tension) and ``2d-bending`` (2D 300 x 30 bending), the speed targets of
benchmarks/speed_targets.py, and ``small`` (2D 60 x 12 tension, for trying the script out).
Each timed sample is a fresh subprocess whose PYTHONPATH is the checkout's root (its coatjax
import is checked): it packs the sample, runs the scene once to compile, then times ``--runs``
runs and reports their median and the figures. The subprocesses alternate this, other, this,
other ... for ``--repeat`` rounds. Printed per scene: each round's medians and their ratio
(this / other), the median ratio, and the relative differences of modulus and max_stress.
Writes JSON (``--out``) with the command, both commits and the machine (nproc, CPU model).

Usage: python benchmarks/alternate.py --against OTHER_CHECKOUT [--repeat 3] [--runs 3]
       [--scenes 3d-tension 2d-bending] [--out docs/results/alternate.json]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
# name: (dim, size, test)
SCENES = {"3d-tension": (3, (100, 10, 10), "tension"), "2d-bending": (2, (300, 30), "bending"),
          "small": (2, (60, 12), "tension"), "3d-mid": (3, (50, 8, 8), "tension")}
BINDER = "zhu-77"


def worker(scene, runs, root):
    """Run in the subprocess: compile once, time ``runs`` runs; print one JSON line."""
    import coatjax as cj

    if not Path(cj.__file__).resolve().is_relative_to(Path(root).resolve()):
        sys.exit(f"coatjax imported from {cj.__file__}, not from {root}")
    dim, size, test = SCENES[scene]
    packing = cj.pack(dim, size, pvc=0.63, seed=0)
    run = lambda: getattr(cj, test)(packing, cj.parse_binder(BINDER))
    t0 = time.perf_counter()
    res = run()
    first = time.perf_counter() - t0
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    print(json.dumps(dict(coatjax_file=cj.__file__, first_s=first, times_s=times, median_s=statistics.median(times),
                          modulus=float(res.modulus), max_stress=float(res.max_stress),
                          strain_at_failure=float(res.strain_at_failure))))


def sample(root, scene, runs):
    env = dict(os.environ, PYTHONPATH=str(root))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", scene, "--runs", str(runs), "--root", str(root)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    if proc.returncode:
        sys.exit(f"worker failed in {root}:\n{proc.stderr[-3000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]), process_s=time.perf_counter() - t0)


def commit(root):
    git = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True).stdout
    return dict(root=str(root), commit=git("rev-parse", "HEAD").strip(),
                uncommitted=[line.rstrip() for line in git("status", "--porcelain").splitlines()])


def machine():
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown")
    return dict(nproc=os.cpu_count(), cpu=cpu, load_average=os.getloadavg())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--against", type=Path, help="root of the other checkout")
    ap.add_argument("--repeat", type=int, default=3, help="rounds of (this, other) subprocesses (default 3)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per subprocess after compiling (default 3)")
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=["3d-tension", "2d-bending"],
                    help="scenes (default: the speed targets 3d-tension 2d-bending)")
    ap.add_argument("--out", type=Path, default=Path("docs/results/alternate.json"), help="JSON to write")
    ap.add_argument("--worker", choices=list(SCENES), help=argparse.SUPPRESS)
    ap.add_argument("--root", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args.worker, args.runs, args.root)
    if args.against is None:
        ap.error("--against is required")
    roots = dict(this=HERE, other=args.against.resolve())
    record = dict(command=" ".join([sys.executable, *sys.argv]), this=commit(roots["this"]),
                  other=commit(roots["other"]), machine=machine(), runs=args.runs, scenes={})
    print(f"this: {roots['this']} at {record['this']['commit'][:10]}; other: {roots['other']} at "
          f"{record['other']['commit'][:10]}; {record['machine']['nproc']} x {record['machine']['cpu']}")
    for scene in args.scenes:
        t_scene = time.perf_counter()
        rounds = []
        for i in range(args.repeat):
            r = {side: sample(roots[side], scene, args.runs) for side in ("this", "other")}
            r["ratio"] = r["this"]["median_s"] / r["other"]["median_s"]
            r["relative_difference"] = {q: r["this"][q] / r["other"][q] - 1 for q in ("modulus", "max_stress")}
            rounds.append(r)
            print(f"{scene} round {i + 1}: this {r['this']['median_s']:.2f} s {[round(t, 2) for t in r['this']['times_s']]},"
                  f" other {r['other']['median_s']:.2f} s {[round(t, 2) for t in r['other']['times_s']]}, ratio "
                  f"{r['ratio']:.3f}; first runs {r['this']['first_s']:.1f} / {r['other']['first_s']:.1f} s; "
                  f"modulus {r['relative_difference']['modulus']:+.1e}, max stress "
                  f"{r['relative_difference']['max_stress']:+.1e}", flush=True)
        summary = dict(this_median_s=statistics.median(r["this"]["median_s"] for r in rounds),
                       other_median_s=statistics.median(r["other"]["median_s"] for r in rounds),
                       median_ratio=statistics.median(r["ratio"] for r in rounds),
                       max_relative_difference=max(abs(d) for r in rounds for d in r["relative_difference"].values()),
                       wall_s=time.perf_counter() - t_scene)
        record["scenes"][scene] = dict(dim=SCENES[scene][0], size=list(SCENES[scene][1]), test=SCENES[scene][2],
                                       rounds=rounds, **summary)
        print(f"{scene}: this {summary['this_median_s']:.2f} s, other {summary['other_median_s']:.2f} s, median ratio "
              f"{summary['median_ratio']:.3f} over {args.repeat} rounds; largest figure difference "
              f"{summary['max_relative_difference']:.1e}; {summary['wall_s']:.0f} s in all", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
