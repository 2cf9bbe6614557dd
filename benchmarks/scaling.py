"""Cost per particle per step from 10^3 to 10^6 particles, and the bond update rate against memory bandwidth.

Synthetic 3D scenes, not jammed packings (``cj.pack`` takes 16 min at 10^5 particles and far
longer at 10^6): a simple cubic lattice of unit spheres (radius 1) with centre spacing 2.05
(surface gaps 0.05), jittered by up to 0.01 per coordinate (fixed seed), in a cube of
``round(N^(1/3))`` particles a side. With ``rn = 1`` (gap below one radius) each particle bonds
to its 6 face and 12 edge neighbours (the edge gap is 2.05 sqrt 2 - 2 = 0.90), so about 9 bonds
per particle (fewer at the surfaces).
The scene is built by ``scene.build_scene`` as a tension test (``tension_setup``, grip 5,
``rn = rb = 1``, ``Structure(dim=3, contact=False)``, Zhu 58 % binder); its bond search is
jax-md's neighbour list (``neighbours.pairs_within_gap``), or with ``--search kdtree`` (also the
automatic retry when a size fails) a ``scipy.spatial.cKDTree`` stand-in with the same result.

Each size runs in its own subprocess, so that its peak resident memory (``ru_maxrss``) is its
own. After compilation, the median of several repeats (fewer at large N), each ended by
``jax.block_until_ready``, of:

- ``gradient``: the jitted ``jax.grad(scene.energy)`` at a uniformly stretched state (every
  x-bond at 10 % of the binder's failure strain),
- ``hvp``: one exact Hessian-vector product, ``newton.pair_hessian(x, alive, scene).matvec(v)``
  (pair blocks built and applied, one program),
- ``matvec``: the product alone on prebuilt blocks,
- ``blocks``: building the blocks alone,
- optionally (``--equilibrium-upto``) one Newton equilibrium at that state
  (``quasistatic._equilibrium``, as ``specialisation.py``).

Reported per size: particles, bonds (real; the arrays hold the padded capacity), bonds per
particle, set-up time (lattice, bond search, the rest of ``build_scene``; the search includes
compiling jax-md's neighbour list), compile time, each kernel's time per call, per particle and
per bond (ns), and peak RSS after import, after set-up and at the end.

Bandwidth: the matvec's compulsory memory traffic is counted per bond slot (printed): the two
indices, the block (``n``: dim floats, ``k``, ``f/d``), the gathers ``v[i]``, ``v[j]`` and the
scatter-adds into ``i`` and ``j``, plus the zeroed output per particle. A scatter-add reads and
writes its target, so two counts are given: ``min`` (each scatter counted once, as a write) and
``rmw`` (read and write). Bytes over the matvec time is the achieved rate; it is compared with a
STREAM-like bandwidth measured here with NumPy on 1 GB float64 arrays (copy ``b[:] = a``:
16 B per element; triad ``a = b + s c``: 24 B per element; median of 5), and the ratio
achieved / stream-copy is printed. Counts assume every byte comes once from memory; at small N
the arrays fit in cache and the ratio can exceed 1.

Writes ``scaling.json``, ``scaling.csv`` and (with matplotlib) ``scaling.png`` to ``--out``.
Usage: ``python benchmarks/scaling.py --out runs/bench --sizes 1e3 1e4 1e5 1e6``.
"""
import argparse
import csv
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SPACING, JITTER, SEED, GRIP = 2.05, 0.01, 0, 5.0
KERNELS = ("gradient", "hvp", "matvec", "blocks", "equilibrium")


def _rss_mb():
    """Peak resident memory of this process (MiB): ``VmHWM``, which, unlike ``ru_maxrss``, starts
    afresh at ``execve`` (``ru_maxrss`` keeps the parent's peak at the fork); ``ru_maxrss`` where
    ``/proc`` is missing."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _repeats(n, base):
    return max(3, int(round(base / max(1.0, (n / 1e3) ** 0.5))))


def lattice(n_target):
    """Simple cubic lattice of ``side^3 ~ n_target`` unit spheres, spacing 2.05, jittered."""
    side = max(4, int(round(n_target ** (1.0 / 3.0))))
    return lattice_of((side, side, side))


def lattice_of(shape):
    """``(positions, radii, box)`` of a simple cubic lattice of ``shape`` (3 counts) unit spheres,
    spacing 2.05, each coordinate jittered by up to 0.01 (seed ``SEED``)."""
    g = [(np.arange(s) + 0.5) * SPACING for s in shape]
    x = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
    x += np.random.default_rng(SEED).uniform(-JITTER, JITTER, x.shape)
    return x, np.ones(x.shape[0]), np.asarray(shape, float) * SPACING


def kdtree_pairs_within_gap(positions, radii, box, max_gap, period=None):
    """Drop-in for ``neighbours.pairs_within_gap`` (same sorted ``(i, j, h)``) with a scipy k-d tree,
    in free space (the scaling lattices have no periodic width)."""
    from scipy.spatial import cKDTree

    if period is not None:
        raise ValueError("kdtree_pairs_within_gap searches free space only")
    positions, radii = np.asarray(positions, float), np.asarray(radii, float)
    pairs = cKDTree(positions).query_pairs(2.0 * radii.max() + max_gap, output_type="ndarray")
    lo, hi = pairs.min(axis=1).astype(np.int32), pairs.max(axis=1).astype(np.int32)  # as jax-md
    h = np.linalg.norm(positions[hi] - positions[lo], axis=1) - radii[lo] - radii[hi]
    sel = h < max_gap
    order = np.lexsort((hi[sel], lo[sel]))
    return lo[sel][order], hi[sel][order], h[sel][order]


def matvec_bytes(n, m, dim, index_bytes, float_bytes=8):
    """Compulsory bytes of one pair-block matvec over ``m`` bond slots and ``n`` particles."""
    per_bond = dict(indices=2 * index_bytes, block=(dim + 2) * float_bytes, gather=2 * dim * float_bytes,
                    scatter_write=2 * dim * float_bytes)
    per_bond_min = sum(per_bond.values())
    per_bond_rmw = per_bond_min + 2 * dim * float_bytes  # scatter targets read as well
    per_particle = dim * float_bytes  # zeroed output
    return dict(per_bond=per_bond, per_bond_min=per_bond_min, per_bond_rmw=per_bond_rmw,
                per_particle=per_particle, total_min=m * per_bond_min + n * per_particle,
                total_rmw=m * per_bond_rmw + n * per_particle)


def stream_bandwidth(gigabytes=1.0, repeat=5):
    """STREAM-like copy and triad bandwidth (GB/s, 1e9 B) with NumPy on ``gigabytes``-sized arrays."""
    n = int(gigabytes * 1e9 / 8)
    a, b = np.random.default_rng(0).random(n), np.empty(n)
    c = np.ones(n)
    copy, triad = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        np.copyto(b, a)
        copy.append(time.perf_counter() - t)
        t = time.perf_counter()
        np.multiply(c, 3.0, out=a)
        np.add(a, b, out=a)  # a = b + 3 c in two passes: 5 streams counted as 3 (a lower bound)
        triad.append(time.perf_counter() - t)
    del a, b, c
    return dict(array_gb=gigabytes, copy_gbs=16 * n / statistics.median(copy) / 1e9,
                triad_gbs=24 * n / statistics.median(triad) / 1e9,
                copy_s=statistics.median(copy), triad_s=statistics.median(triad))


def _median_time(fn, repeat):
    import jax

    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def child(n_target, search, repeat_base, equilibrium_upto):
    """Set up and time one size in this process; returns a dict."""
    rss_start = _rss_mb()
    import jax
    import jax.numpy as jnp

    import coatjax as cj
    from coatjax import neighbours
    from coatjax import scene as scene_lib
    from coatjax.solvers import newton, quasistatic
    from coatjax.tension import tension_setup

    out = dict(target=n_target, search=search, rss_start_mb=rss_start, rss_import_mb=_rss_mb(),
               backend=jax.default_backend(), devices=str(jax.devices()))
    t0 = time.perf_counter()
    x, r, box = lattice(n_target)
    packing = cj.Packing(x, r, box)
    out["lattice_s"] = time.perf_counter() - t0

    search_fn = kdtree_pairs_within_gap if search == "kdtree" else neighbours.pairs_within_gap
    spent = {}

    def timed_search(*args, **kwargs):
        t = time.perf_counter()
        res = search_fn(*args, **kwargs)
        spent["search_s"] = time.perf_counter() - t
        return res

    neighbours.pairs_within_gap = timed_search  # this process only: build_scene looks it up at call time
    binder = cj.binder_from_table("zhu", 58)
    t0 = time.perf_counter()
    setup = tension_setup(x, r, box, GRIP)
    area = np.pi * float(r.mean()) ** 2
    scene = scene_lib.build_scene(packing, binder, rn=1.0, rb=1.0, C=1e3 * binder.A * binder.B * area,
                                  prescribed=setup.prescribed, drive=setup.drive, support=setup.support,
                                  structure=scene_lib.Structure(dim=3, contact=False))
    jax.block_until_ready(scene)
    out["build_scene_s"] = time.perf_counter() - t0
    out["search_s"] = spent.get("search_s")
    out["setup_s"] = out["lattice_s"] + out["build_scene_s"]
    n, m_cap, m = scene.n, int(scene.bond_i.shape[0]), scene.n_bonds
    out.update(particles=n, bonds=m, bond_slots=m_cap, bonds_per_particle=m / n, rss_setup_mb=_rss_mb(),
               index_dtype=str(scene.bond_i.dtype), scene_mb=sum(a.nbytes for a in jax.tree_util.tree_leaves(scene)) / 2**20)
    del packing

    # Uniform stretch along x: a nearest x-gap (0.05) opens by 10 % of the failure strain.
    e = 0.1 * float(binder.stf) * (SPACING - 2.0) / SPACING
    x_st = jnp.zeros_like(scene.x0).at[:, 0].set(e * scene.x0[:, 0])  # displacements
    alive = jnp.ones(m_cap)
    v = jnp.asarray(np.random.default_rng(1).standard_normal(x.shape))
    del x, r

    grad = jax.jit(jax.grad(scene_lib.energy))
    hvp = jax.jit(lambda y, a, s, w: newton.pair_hessian(y, a, s).matvec(w))
    build = jax.jit(newton.pair_hessian)
    apply = jax.jit(lambda h, w: h.matvec(w))
    repeat = _repeats(n, repeat_base)
    blocks = None
    calls = dict(gradient=lambda: grad(x_st, alive, scene), hvp=lambda: hvp(x_st, alive, scene, v),
                 blocks=lambda: build(x_st, alive, scene), matvec=lambda: apply(blocks, v))
    if n <= equilibrium_upto:
        free = jnp.asarray(1.0 - np.asarray(scene.prescribed, float))
        tol = 1e-6 * float(scene.A * scene.area)
        calls["equilibrium"] = lambda: quasistatic._equilibrium(x_st, free, alive, scene, tol, 1e-2)[0]
    out["repeat"] = repeat
    for name in ("blocks", "matvec", "gradient", "hvp", "equilibrium"):
        if name not in calls:
            continue
        t0 = time.perf_counter()
        res = jax.block_until_ready(calls[name]())  # compile (and first run)
        out[f"{name}_compile_s"] = time.perf_counter() - t0
        if name == "blocks":
            blocks = res
        reps = max(3, repeat // 10) if name == "equilibrium" else repeat
        med, times = _median_time(calls[name], reps)
        out[f"{name}_s"], out[f"{name}_min_s"], out[f"{name}_max_s"] = med, min(times), max(times)
        out[f"{name}_ns_per_particle"] = 1e9 * med / n
        out[f"{name}_ns_per_bond"] = 1e9 * med / m
        del res
    ib = np.dtype(scene.bond_i.dtype).itemsize
    traffic = matvec_bytes(n, m_cap, 3, ib)
    out["matvec_bytes"] = traffic
    out["matvec_gbs_min"] = traffic["total_min"] / out["matvec_s"] / 1e9
    out["matvec_gbs_rmw"] = traffic["total_rmw"] / out["matvec_s"] / 1e9
    out["matvec_bonds_per_s"] = m / out["matvec_s"]
    out["rss_peak_mb"] = _rss_mb()
    return out


def run_child(script, arguments, timeout, env=None):
    """Run ``script`` with ``arguments`` in a fresh Python process (environment ``env``, else this
    one's) that writes one JSON result to the path passed after them: ``(result or None, exit code
    or "timeout", stderr's tail, seconds)``."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, script, *arguments, path], timeout=timeout, capture_output=True,
                              text=True, env=env)
        rc, tail = proc.returncode, (proc.stderr or "")[-1500:]
    except subprocess.TimeoutExpired:
        rc, tail = "timeout", f"over {timeout} s"
    wall = time.perf_counter() - t0
    result = json.loads(Path(path).read_text()) if rc == 0 else None
    os.unlink(path)
    return result, rc, tail, wall


def run_size(n_target, args):
    """One size in a fresh subprocess (retried with the k-d tree search if the first try fails)."""
    searches = [args.search] + (["kdtree"] if args.search == "jaxmd" else [])
    failures = []
    for search in searches:
        res, rc, tail, wall = run_child(__file__, ["--child", str(n_target), "--search", search, "--repeat",
                                                   str(args.repeat), "--equilibrium-upto",
                                                   str(args.equilibrium_upto), "--child-json"], args.timeout)
        if res is not None:
            res["child_wall_s"], res["failures"] = wall, failures
            return res
        failures.append(dict(search=search, rc=rc, wall_s=wall, tail=tail))
        print(f"  N~{n_target:g} with search={search} failed (rc={rc}, {wall:.0f} s): {tail[-400:]}", flush=True)
    return dict(target=n_target, failed=True, failures=failures)


COLUMNS = [("particles", "N", "{:>8d}"), ("bonds_per_particle", "b/p", "{:5.2f}"), ("setup_s", "setup s", "{:8.2f}"),
           ("search_s", "search s", "{:8.2f}"), ("gradient_ns_per_particle", "grad ns/p", "{:9.1f}"),
           ("hvp_ns_per_particle", "hvp ns/p", "{:9.1f}"), ("matvec_ns_per_particle", "mv ns/p", "{:8.1f}"),
           ("blocks_ns_per_particle", "blk ns/p", "{:8.1f}"), ("gradient_ns_per_bond", "grad ns/b", "{:9.2f}"),
           ("hvp_ns_per_bond", "hvp ns/b", "{:8.2f}"), ("matvec_ns_per_bond", "mv ns/b", "{:7.2f}"),
           ("equilibrium_s", "eq s", "{:7.3f}"), ("matvec_gbs_min", "mv GB/s", "{:7.2f}"),
           ("ratio_min", "mv/stream", "{:9.2f}"), ("rss_setup_mb", "RSS set MB", "{:10.0f}"),
           ("rss_peak_mb", "RSS peak MB", "{:11.0f}")]


def table(results):
    head = " ".join(f"{h:>{len(fmt.format(1 if 'd' in fmt else 1.0))}}" for _, h, fmt in COLUMNS)
    lines = [head]
    for r in results:
        if r.get("failed"):
            lines.append(f"{r['target']:>8.0f} did not complete: " + "; ".join(f"{f['search']}: rc={f['rc']}"
                                                                                for f in r["failures"]))
            continue
        cells = []
        for key, h, fmt in COLUMNS:
            width = len(fmt.format(1 if "d" in fmt else 1.0))
            cells.append(fmt.format(r[key]) if r.get(key) is not None else f"{'-':>{width}}")
        lines.append(" ".join(cells))
    return "\n".join(lines)


def plot(results, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    ok = [r for r in results if not r.get("failed")]
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, label in (("gradient", "energy gradient"), ("hvp", "HVP (blocks + matvec)"), ("matvec", "matvec alone"),
                        ("equilibrium", "Newton equilibrium")):
        pts = [(r["particles"], r[f"{name}_ns_per_particle"]) for r in ok if r.get(f"{name}_s") is not None]
        if pts:
            ax.loglog(*zip(*pts), "o-", label=label)
    ax.set_xlabel("particles N")
    ax.set_ylabel("time per particle per call (ns)")
    ax.set_title("coatjax 3D lattice, rn = 1, float64, CPU (shared machine)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return True


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--sizes", nargs="+", type=float, default=[1e3, 1e4, 1e5, 1e6])
    parser.add_argument("--repeat", type=int, default=30, help="repeats at 1e3 particles (fewer, >= 3, above)")
    parser.add_argument("--search", choices=("jaxmd", "kdtree"), default="jaxmd")
    parser.add_argument("--equilibrium-upto", type=float, default=0,
                        help="also time one Newton equilibrium up to this many particles (0: never)")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds allowed per size")
    parser.add_argument("--stream-gb", type=float, default=1.0)
    parser.add_argument("--child", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--child-json", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        res = child(args.child, args.search, args.repeat, args.equilibrium_upto)
        Path(args.child_json).write_text(json.dumps(res))
        return

    results = []
    for n in args.sizes:
        print(f"N ~ {n:g} ...", flush=True)
        r = run_size(n, args)
        if not r.get("failed"):
            print(f"  N={r['particles']}, {r['bonds']} bonds, set-up {r['setup_s']:.1f} s, matvec "
                  f"{1e3 * r['matvec_s']:.3f} ms, peak RSS {r['rss_peak_mb']:.0f} MB", flush=True)
        results.append(r)
        if r.get("failed"):
            break  # larger sizes will not fit either
    # After the sizes, so that the parent's 1 GB arrays are not in the children's memory.
    print(f"STREAM-like bandwidth (NumPy, {args.stream_gb:g} GB arrays, median of 5) ...", flush=True)
    stream = stream_bandwidth(args.stream_gb)
    ok = [r for r in results if not r.get("failed")]
    for r in ok:
        r["ratio_min"] = r["matvec_gbs_min"] / stream["copy_gbs"]
        r["ratio_rmw"] = r["matvec_gbs_rmw"] / stream["copy_gbs"]
    if ok:
        t = ok[-1]["matvec_bytes"]
        print(f"\nmatvec bytes per bond slot ({ok[-1]['index_dtype']} indices, float64): "
              + ", ".join(f"{k} {v}" for k, v in t["per_bond"].items())
              + f" = {t['per_bond_min']} (min; {t['per_bond_rmw']} with scatter read-modify-write), "
              f"+ {t['per_particle']} per particle (zeroed output)")
    print(f"stream copy {stream['copy_gbs']:.2f} GB/s, triad {stream['triad_gbs']:.2f} GB/s\n")
    print(table(results))
    for r in ok:
        print(f"N={r['particles']:>8d}: matvec {r['matvec_gbs_min']:.2f} GB/s (min count), "
              f"{r['matvec_gbs_rmw']:.2f} GB/s (rmw count); achieved/stream-copy = {r['ratio_min']:.3f} "
              f"(min), {r['ratio_rmw']:.3f} (rmw); {r['matvec_bonds_per_s'] / 1e6:.1f} M bond updates/s")
    print("note: timings on a shared, noisy machine; see each kernel's min/max in scaling.json")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(stream=stream, spacing=SPACING, jitter=JITTER, seed=SEED, grip=GRIP, cpus=os.cpu_count(),
                load_average=os.getloadavg(), python=sys.version.split()[0])
    (out / "scaling.json").write_text(json.dumps(dict(meta=meta, results=results), indent=1))
    keys = ["target", "particles", "bonds", "bond_slots", "bonds_per_particle", "search", "lattice_s", "search_s",
            "build_scene_s", "setup_s", "repeat"]
    for k in KERNELS:
        keys += [f"{k}_compile_s", f"{k}_s", f"{k}_min_s", f"{k}_max_s", f"{k}_ns_per_particle", f"{k}_ns_per_bond"]
    keys += ["matvec_gbs_min", "matvec_gbs_rmw", "ratio_min", "ratio_rmw", "matvec_bonds_per_s", "rss_import_mb",
             "rss_setup_mb", "rss_peak_mb", "scene_mb", "failed"]
    with open(out / "scaling.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in results:
            w.writerow(r)
    if plot(results, out / "scaling.png"):
        print(f"wrote {out / 'scaling.json'}, {out / 'scaling.csv'}, {out / 'scaling.png'}")
    else:
        print(f"wrote {out / 'scaling.json'}, {out / 'scaling.csv'} (no matplotlib: no plot)")


if __name__ == "__main__":
    main()
