"""The host linear solvers against sample size: CG iterations, time and memory per particle of a
Newton direction with the direct factor and with algebraic multigrid.

Scenes are ``scaling.py``'s jittered simple cubic lattices (unit spheres, centre spacing 2.05,
about 9 bonds per particle at ``rn = 1``), built as a tension test (Zhu 58 % binder), in two
families:

- ``cube``: ``s x s x s`` particles, the shape whose band grows fastest (as ``s^2``);
- ``bar``: ``L x 10 x 10`` particles, a coating sample's shape, whose band stays narrow.

The system is a Newton step's: ``H_ff p = -g_f`` at a uniform stretch (every x-bond at 10 % of
the failure strain) with 5 % of the bonds broken at random (seed 2), so that the network is
damaged as in a run. For each preconditioner of ``direct.HostSolver`` (``factor``: banded
Cholesky or SuperLU, ``factorise``; ``amg``: ``direct.AlgebraicMultigrid``), in its own
subprocess (so that its peak resident memory is its own):

- ``setup_s``: the first solve's time less a reused solve's (assembly and factor or hierarchy),
  after a throwaway solve has compiled the kernels; ``pattern_s``: the run's sparsity pattern;
- ``iterations``, ``solve_s``: CG iterations and time of one solve at ``cg_rtol`` 1e-2 (the
  Newton steps' tolerance) with the preconditioner kept, median of 3;
- ``iterations_tight``: iterations to a relative residual of 1e-6;
- ``rss_peak_mb``: peak resident memory of the process.

The factor is skipped where its band would hold more than ``--band-max`` entries (and would be
SuperLU's, whose fill in a cube grows faster still) unless ``--factor-always``.

Writes ``solver_scaling.json``, ``solver_scaling.csv`` and ``solver_scaling.png`` to ``--out``.
Usage: ``python benchmarks/solver_scaling.py --out docs/results``.
"""
import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scaling  # noqa: E402  (the lattice, the k-d tree search and the memory probe)

FAMILIES = {"cube": lambda s: (s, s, s), "bar": lambda s: (s, 10, 10)}
DEFAULT_SIDES = {"cube": [10, 16, 22, 30, 46], "bar": [10, 100, 1000]}
BROKEN, BROKEN_SEED = 0.05, 2


def child(family, side, preconditioner):
    """Build one scene and time one preconditioner on its Newton system; returns a dict."""
    import jax
    import jax.numpy as jnp

    import coatjax as cj
    from coatjax import neighbours
    from coatjax import scene as scene_lib
    from coatjax.solvers import direct, newton
    from coatjax.tension import tension_setup

    neighbours.pairs_within_gap = scaling.kdtree_pairs_within_gap  # this process only
    shape = FAMILIES[family](side)
    out = dict(family=family, side=side, shape=list(shape), preconditioner=preconditioner)
    t0 = time.perf_counter()
    x, r, box = scaling.lattice_of(shape)
    binder = cj.binder_from_table("zhu", 58)
    setup = tension_setup(x, r, box, scaling.GRIP)
    scene = scene_lib.build_scene(cj.Packing(x, r, box), binder, rn=1.0, rb=1.0,
                                  C=1e3 * binder.A * binder.B * np.pi, prescribed=setup.prescribed,
                                  drive=setup.drive, support=setup.support,
                                  structure=scene_lib.Structure(dim=3, contact=False))
    e = 0.1 * float(binder.stf) * (scaling.SPACING - 2.0) / scaling.SPACING
    x_st = jnp.zeros_like(scene.x0).at[:, 0].set(e * scene.x0[:, 0])
    alive = jnp.asarray(scene.bond_mask, float) * (
        np.random.default_rng(BROKEN_SEED).random(scene.bond_mask.shape) > BROKEN)
    hessian = newton.pair_hessian(x_st, alive, scene)
    free = np.broadcast_to(1.0 - np.asarray(scene.prescribed, float).reshape(len(x), -1), x.shape).copy()
    b = -np.asarray(jax.grad(scene_lib.energy)(x_st, alive, scene)) * free
    i, j, terms = np.asarray(hessian.i), np.asarray(hessian.j), np.asarray(hessian.terms())
    out["scene_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pattern = direct._Pattern(i, j, *free.shape)
    out["pattern_s"] = time.perf_counter() - t0
    out.update(particles=int(scene.n), bonds=int(scene.n_bonds), components=pattern.size,
               bandwidth=pattern.bandwidth, band_entries=(pattern.bandwidth + 1) * pattern.size,
               matrix_entries=int(pattern.indices.size), banded=bool(pattern.banded))
    del x_st, scene
    out["rss_scene_mb"] = scaling._rss_mb()

    # Compiled kernels and imports warmed on a throwaway solver; both take the pattern made above.
    warm, solver = (direct.HostSolver(preconditioner, positions=x) for _ in range(2))
    warm.pattern = solver.pattern = pattern
    warm.solve_terms(i, j, terms, free, b, 0.5, 1)
    del warm
    with solver:
        t0 = time.perf_counter()
        _, its = solver.solve_terms(i, j, terms, free, b, 1e-2, 10_000)
        first = time.perf_counter() - t0
        solver.stale = False
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            _, its = solver.solve_terms(i, j, terms, free, b, 1e-2, 10_000)
            times.append(time.perf_counter() - t0)
            solver.stale = False
        t0 = time.perf_counter()
        _, its_tight = solver.solve_terms(i, j, terms, free, b, 1e-6, 10_000)
        out["solve_tight_s"] = time.perf_counter() - t0
        out["uses"] = "amg" if preconditioner == "amg" else ("band" if solver.pattern.banded else "superlu")
    out.update(first_solve_s=first, solve_s=statistics.median(times), iterations=int(its),
               iterations_tight=int(its_tight))
    out["setup_s"] = first - out["solve_s"]
    n = out["particles"]
    out.update(setup_us_per_particle=1e6 * out["setup_s"] / n, solve_us_per_particle=1e6 * out["solve_s"] / n,
               rss_peak_mb=scaling._rss_mb())
    out["kb_per_particle"] = 1024 * (out["rss_peak_mb"] - out["rss_scene_mb"]) / n
    return out


def run_one(family, side, preconditioner, timeout):
    res, rc, tail, wall = scaling.run_child(__file__, ["--child", family, str(side), preconditioner], timeout)
    if res is None:
        return dict(family=family, side=side, preconditioner=preconditioner, failed=True, rc=rc, tail=tail[-800:],
                    wall_s=wall)
    res["wall_s"] = wall
    return res


COLUMNS = ("family", "shape", "particles", "preconditioner", "uses", "bandwidth", "iterations", "iterations_tight",
           "setup_s", "solve_s", "setup_us_per_particle", "solve_us_per_particle", "rss_peak_mb", "kb_per_particle",
           "wall_s", "failed")


def line(r):
    if r.get("failed") or r.get("skipped"):
        why = r.get("skipped") or f"failed (rc {r['rc']}, {r['wall_s']:.0f} s)"
        return f"{r['family']:>4} {r['side']:>5} {r['preconditioner']:>6}  {why}"
    return (f"{r['family']:>4} {'x'.join(map(str, r['shape'])):>12} {r['particles']:>8} {r['preconditioner']:>6} "
            f"{r['uses']:>7} bw {r['bandwidth']:>6} its {r['iterations']:>3} ({r['iterations_tight']:>3} to 1e-6) "
            f"set-up {r['setup_s']:8.3f} s solve {r['solve_s']:8.4f} s = {r['solve_us_per_particle']:6.2f} us/particle "
            f"peak {r['rss_peak_mb']:7.0f} MB ({r['kb_per_particle']:5.2f} kB/particle)")


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in results if not r.get("failed") and not r.get("skipped")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    styles = {("cube", "factor"): "s-", ("cube", "amg"): "o-", ("bar", "factor"): "s--", ("bar", "amg"): "o--"}
    for (family, pre), style in styles.items():
        pts = sorted((r["particles"], r) for r in ok if r["family"] == family and r["preconditioner"] == pre)
        if not pts:
            continue
        n = [p for p, _ in pts]
        label = f"{family}, {pre}"
        axes[0].semilogx(n, [r["iterations"] for _, r in pts], style, label=label)
        axes[1].loglog(n, [r["solve_us_per_particle"] for _, r in pts], style, label=label)
        axes[2].loglog(n, [r["setup_us_per_particle"] for _, r in pts], style, label=label)
    for ax, title in zip(axes, ("CG iterations per Newton direction (rtol 1e-2)",
                                "solve time per particle (us)", "set-up time per particle (us)")):
        ax.set_xlabel("particles")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.suptitle("Host linear solvers on 3D lattices (rn = 1, 5 % of bonds broken), 2-core CPU", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--cube", nargs="*", type=int, default=DEFAULT_SIDES["cube"], help="cube sides (particles)")
    parser.add_argument("--bar", nargs="*", type=int, default=DEFAULT_SIDES["bar"], help="bar lengths (x 10 x 10)")
    parser.add_argument("--band-max", type=float, default=3e8, help="largest band (entries) the factor is tried on")
    parser.add_argument("--factor-always", action="store_true")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds allowed per run")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        family, side, pre, path = args.child
        Path(path).write_text(json.dumps(child(family, int(side), pre)))
        return

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for family, sides in (("cube", args.cube), ("bar", args.bar)):
        for side in sides:
            shape = FAMILIES[family](side)
            n = int(np.prod(shape))
            # A band is about 3.1 x (the particles of a cross-section) components wide (22^3: 1 520).
            band = 3.1 * n / max(shape) * 3 * n
            for pre in ("factor", "amg"):
                if pre == "factor" and band > args.band_max and not args.factor_always:
                    r = dict(family=family, side=side, preconditioner=pre,
                             skipped=f"skipped: a band of about {band:.1e} entries")
                else:
                    r = run_one(family, side, pre, args.timeout)
                results.append(r)
                print(line(r), flush=True)
    meta = dict(command="python benchmarks/solver_scaling.py " + " ".join(sys.argv[1:]), cpus=os.cpu_count(),
                broken=BROKEN, cg_rtol=1e-2)
    from coatjax import io

    io.write_json(dict(meta=meta, results=results), out / "solver_scaling.json")
    io.write_rows_csv([{k: ("x".join(map(str, r[k])) if k == "shape" and k in r else r.get(k)) for k in COLUMNS}
                       for r in results], out / "solver_scaling.csv", COLUMNS)
    plot(results, out / "solver_scaling.png")
    print(f"wrote {out / 'solver_scaling.json'}, .csv and .png")


if __name__ == "__main__":
    main()
