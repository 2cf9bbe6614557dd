"""The figures a refactor must keep: fixed seed-0 scenes at default options, compared with a baseline.

Each scene is packed with ``cj.pack(dim, size, pvc=0.63, seed=0)`` and loaded with the Table 1
binder zhu-77 (Zhu 77 % latex, the binder of ``coatjax example``, the README and the speed
targets) at rn = rb = 1 unless the scene says otherwise, with the solver's default options.
Recorded per scene: modulus (MPa), max_stress (MPa), strain_at_failure, failed, bonds, broken
bonds, the run time (seconds, compilation included), the packing time and the warnings raised.
The smooth-model scene leaves out the bond counts.

The JSON written (``--out``, default docs/results/answers.json) holds the scenes, the figures,
the git commit of the coatjax imported (with its path and uncommitted files) and the command.
``--against FILE`` compares the figures with another such file and exits with status 1 if
modulus or max_stress differ by more than 2e-3 relative, or strain_at_failure by more than 3 %.

This checkout:   python benchmarks/answers.py [--scenes NAME ...] [--against FILE]
Another one:     cd OTHER && PYTHONPATH=OTHER python THIS/benchmarks/answers.py \\
                     --out THIS/docs/results/answers_main.json
"""
import argparse
import json
import math
import subprocess
import sys
import time
import warnings
from pathlib import Path

import coatjax as cj

BINDER = "zhu-77"
PVC = 0.63
# name: (dim, size, test, keyword arguments of the test)
SCENES = {
    "2d-60x12-tension": (2, (60, 12), "tension", {}),
    "2d-60x12-bending": (2, (60, 12), "bending", {}),
    "2d-40x10-tension-rn1.4": (2, (40, 10), "tension", {"rn": 1.4}),
    "3d-30x6x6-tension": (3, (30, 6, 6), "tension", {}),
    "3d-40x6x6-bending": (3, (40, 6, 6), "bending", {}),
    "2d-60x12-tension-smooth0.05": (2, (60, 12), "tension", {"smooth": 0.05}),
}
FIGURES = ("modulus", "max_stress", "strain_at_failure")
TOLERANCE = {"modulus": 2e-3, "max_stress": 2e-3, "strain_at_failure": 3e-2}


def code_version():
    """Path, git commit and uncommitted files of the imported coatjax."""
    root = Path(cj.__file__).resolve().parent.parent
    git = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True).stdout
    dirty = [line.rstrip() for line in git("status", "--porcelain").splitlines()]
    return dict(coatjax_file=str(Path(cj.__file__).resolve()), root=str(root), commit=git("rev-parse", "HEAD").strip(),
                uncommitted=dirty)


def run_scene(name):
    dim, size, test, kwargs = SCENES[name]
    t0 = time.perf_counter()
    packing = cj.pack(dim, size, pvc=PVC, seed=0)
    pack_s = time.perf_counter() - t0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = getattr(cj, test)(packing, cj.parse_binder(BINDER), **kwargs)
    out = dict(modulus=float(res.modulus), max_stress=float(res.max_stress),
               strain_at_failure=float(res.strain_at_failure), failed=bool(res.failed))
    if "smooth" not in kwargs:
        out.update(bonds=int(res.info["bonds"]), broken=int(res.info["broken"]))
    out.update(run_time_s=float(res.run_time), pack_s=pack_s, warnings=[str(w.message) for w in caught])
    return out


def relative(a, b):
    if math.isnan(a) and math.isnan(b):
        return 0.0
    return a / b - 1.0 if b != 0 else (0.0 if a == 0 else math.inf)


def compare(mine, other):
    """Print a table of relative differences (this / other - 1); return whether all are in tolerance."""
    ok = True
    print(f"\n{'scene':30s} {'modulus':>10s} {'max_stress':>11s} {'strain_fail':>11s}  {'bonds':>11s} "
          f"{'broken':>9s} {'failed':>11s} {'time':>6s}")
    for name, a in mine.items():
        b = other.get(name)
        if b is None:
            print(f"{name:30s} not in the other file")
            continue
        rel = {q: relative(a[q], b[q]) for q in FIGURES}
        bad = [q for q in FIGURES if not abs(rel[q]) <= TOLERANCE[q]]
        ok &= not bad
        pair = lambda k: f"{a.get(k, '-')}/{b.get(k, '-')}"
        print(f"{name:30s} {rel['modulus']:+10.1e} {rel['max_stress']:+11.1e} {rel['strain_at_failure']:+11.1e}  "
              f"{pair('bonds'):>11s} {pair('broken'):>9s} {pair('failed'):>11s} "
              f"{a['run_time_s'] / b['run_time_s']:5.2f}x" + (f"  OUT OF TOLERANCE: {', '.join(bad)}" if bad else ""))
    print(f"tolerances: {TOLERANCE}; bonds, broken and failed: this/other; time: this/other, "
          "compilation included (so it depends on the scenes run before)")
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--out", type=Path, default=Path("docs/results/answers.json"), help="JSON to write")
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES), help="scenes to run (default all)")
    ap.add_argument("--against", type=Path, help="answers JSON to compare with; exit 1 if out of tolerance")
    args = ap.parse_args()
    version = code_version()
    print(f"coatjax: {version['coatjax_file']} at {version['commit']}"
          + (f" with {len(version['uncommitted'])} uncommitted or untracked files" if version["uncommitted"] else ""))
    results = {}
    for name in args.scenes:
        r = results[name] = run_scene(name)
        extra = f", {r['broken']} of {r['bonds']} bonds broken" if "bonds" in r else ""
        print(f"{name:30s} modulus {r['modulus']:.7g} MPa, max stress {r['max_stress']:.7g} MPa, strain at failure "
              f"{r['strain_at_failure']:.7g}, failed {r['failed']}{extra}; {r['run_time_s']:.1f} s "
              f"(+{r['pack_s']:.1f} s packing)"
              + "".join(f"\n    warning: {w}" for w in r["warnings"]), flush=True)
    record = dict(command=" ".join([sys.executable, *sys.argv]), cwd=str(Path.cwd()), **version, binder=BINDER,
                  pvc=PVC, seed=0, scenes={n: dict(dim=SCENES[n][0], size=list(SCENES[n][1]), test=SCENES[n][2],
                                                   **SCENES[n][3]) for n in args.scenes}, results=results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out}")
    if args.against:
        other = json.loads(args.against.read_text())
        print(f"against {args.against}: commit {other.get('commit')}")
        if not compare(results, other["results"]):
            print("FAIL: figures out of tolerance")
            sys.exit(1)
        print("all figures within tolerance")


if __name__ == "__main__":
    main()
