"""What leaving unneeded physics out of a scene's program saves (tension, Zhu 58 %).

The scene's ``Structure`` (dimension, contact term, smooth damage law) is static, so each
variant below compiles its own program with only its terms. For every variant, the median time
of the jitted energy gradient, of one exact Hessian-vector product (pair blocks built and
applied) and of one Newton equilibrium at a small load, after compilation:

- ``tension``: no contact term, hard bonds (what a tension run needs before anything overlaps),
- ``+contact``: the overlap repulsion over the fixed candidate list added,
- ``do-everything``: contact and the smooth damage law (history strains, survival) together.

Also the modulus alone (``initial_tangent``: one linear solve, no loading, no failure
bookkeeping) against a whole run to failure. Writes ``specialisation.json`` to ``--out``.
Usage: ``python benchmarks/specialisation.py --out runs/bench``.
"""
import argparse
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import coatjax as cj
from coatjax import scene as scene_lib
from coatjax.solvers import newton, quasistatic
from coatjax.tension import tension_setup

VARIANTS = {"tension": dict(contact=False, smooth=False), "+contact": dict(contact=True, smooth=False),
            "do-everything": dict(contact=True, smooth=True)}


def _median_time(fn, repeat):
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def scene_for(packing, binder, dim, contact, smooth):
    x, r, box = (np.asarray(a) for a in (packing.positions, packing.radii, packing.box))
    setup = tension_setup(x, r, box, 5.0)
    structure = scene_lib.Structure(dim=dim, contact=contact, smooth=smooth)
    area = np.pi * float(r.mean()) ** 2
    return scene_lib.build_scene(packing, binder, rn=1.0, rb=1.0, C=1e3 * binder.A * binder.B * area,
                                 prescribed=setup.prescribed, drive=setup.drive, support=setup.support,
                                 structure=structure, width=0.05 if smooth else 0.0)


def measure(size, repeat):
    dim = len(size)
    packing = cj.pack(dim, size, seed=0)
    binder = cj.binder_from_table("zhu", 58)
    out = dict(size="x".join(f"{s:g}" for s in size), particles=int(packing.positions.shape[0]))
    for name, flags in VARIANTS.items():
        scene = scene_for(packing, binder, dim, **flags)
        alive = jnp.ones(scene.bond_i.shape)
        free = jnp.asarray(1.0 - np.asarray(scene.prescribed, float))
        u = 0.1 * float(binder.stf) * float(jnp.min(scene.h0))  # a small load: every bond stretched a little
        x = u * scene.drive  # displacements
        grad = jax.jit(jax.grad(scene_lib.energy))
        hvp = jax.jit(lambda y, v, s: newton.pair_hessian(y, alive, s).matvec(v))
        eq = lambda: quasistatic._equilibrium(x, free, alive, scene, 1e-6 * float(scene.A * scene.area), 1e-2)[0]
        v = jnp.ones_like(x)
        out[name] = dict(gradient_us=1e6 * _median_time(lambda: grad(x, alive, scene), repeat),
                         hessian_matvec_us=1e6 * _median_time(lambda: hvp(x, v, scene), repeat),
                         equilibrium_ms=1e3 * _median_time(eq, max(3, repeat // 10)),
                         contact_pairs=int(scene.contact_i.shape[0]), bonds=int(scene.bond_i.shape[0]))
    base = out["tension"]
    for name in VARIANTS:
        out[name]["time_over_tension"] = {k: out[name][k] / base[k] for k in ("gradient_us", "hessian_matvec_us",
                                                                               "equilibrium_ms")}
    # The modulus alone against a whole run to failure (default options).
    scene = scene_for(packing, binder, dim, contact=False, smooth=False)
    free, held = 1.0 - np.asarray(scene.prescribed, float), np.asarray(scene.support)
    quasistatic.initial_tangent(scene, free, held)
    t0 = time.perf_counter()
    quasistatic.initial_tangent(scene, free, held)
    modulus_s = time.perf_counter() - t0
    cj.tension(packing, binder, contact=False)
    t0 = time.perf_counter()
    cj.tension(packing, binder, contact=False)
    out["modulus_only_s"], out["run_to_failure_s"] = modulus_s, time.perf_counter() - t0
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--repeat", type=int, default=50)
    args = parser.parse_args()
    results = [measure((60.0, 12.0), args.repeat), measure((40.0, 8.0, 8.0), args.repeat)]
    print(json.dumps(results, indent=1))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "specialisation.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
