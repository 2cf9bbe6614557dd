"""Peer check: the same bonded 3D tension test in LAMMPS, side by side with coatjax.

LAMMPS as packaged by Debian (``apt install lammps python3-lammps``: LAMMPS 7 Jan 2022) has no
BPM package and no per-bond rest length, and ``fix bond/break`` takes one bond type per
instance. So:

- Bonds are grouped by their initial gap ``h0`` into ``--types`` bond types (bins of equal
  count in ``log h0``), each a ``bond_style table`` of eq. (1) with the bridge in compression
  (``coatjax.bonds.bond_force``) at the group's median ``h0``. A bond whose own gap differs from
  its group's starts pre-strained by ``(h0 - h0_group) / h0_group``; the script prints the largest
  and rms of that, and the figures converge as ``--types`` grows.
- Overlap contacts are a ``pair_style table`` of ``coatjax.bonds.contact_energy`` between all
  pairs (``special_bonds lj 1 1 1``: bonded pairs too, as in coatjax).
- Loading is quasi-static, driven from Python like coatjax's: displacement steps of the moving
  grip (``displace_atoms``), equilibrium by LAMMPS's ``minimize`` with ``min_style fire`` and both
  grips held (``fix setforce``, whose sum is the grip force), bonds past ``stf`` deleted
  (``delete_bonds``) and the state re-minimised until none fails, steps sized so no intact bond's
  strain grows by more than ``step * stf``, and a step that overshoots a bond's failure cut back
  by a secant estimate (to ``break_tol * stf``).
- FIRE, not LAMMPS's conjugate gradients: a table's energy and force are separate splines, and
  the CG line searches, which compare energies, stalled on that mismatch ("linesearch alpha is
  zero" in 7 700 of 7 781 minimisations of a 24 x 6 x 6 scene, against 0 with FIRE, which uses
  forces only).
- coatjax runs twice: on the true gaps (its defaults) and on the grouped gaps (``grouped_gaps``),
  so the LAMMPS figures are compared with the same model and the grouping's own effect is shown
  apart.
- Modulus: the secant over a first step of sample strain 1e-8 (the bonds' strain stays below
  1e-5, where eq. (1)'s curvature changes the slope by less than 1e-4).

Writes
``lammps_peer.json`` (figures, times, agreement) and ``lammps_peer.png`` (both curves) to
``--out``. Without LAMMPS installed it says so and exits.
Usage: ``python benchmarks/lammps_peer.py --out docs/results [--size 82x10x10 --binder zhu-38]``.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import coatjax as cj
from coatjax import scene as scene_lib
from coatjax import bonds as bonds_lib
from coatjax.tension import tension_setup

LAMMPS_PYTHON = "/usr/lib/python3/dist-packages"  # Debian's python3-lammps


def lammps_available() -> bool:
    """Whether Debian's LAMMPS library and Python module are installed (without loading them)."""
    import ctypes.util

    return ctypes.util.find_library("lammps") is not None and Path(LAMMPS_PYTHON, "lammps", "core.py").exists()


def load_lammps():
    """Debian's ``lammps`` Python module, or None. Its loader asks for ``liblammps.so``, which
    only the -dev package links; the runtime package has ``liblammps.so.0``, so point it there."""
    try:
        ctypes.CDLL("liblammps.so.0", mode=ctypes.RTLD_GLOBAL)
    except OSError:
        return None
    sys.path.append(LAMMPS_PYTHON)
    try:
        import lammps
        import lammps.core as core
    except ImportError:
        return None
    finally:
        sys.path.remove(LAMMPS_PYTHON)
    cdll = core.CDLL
    core.CDLL = lambda path, mode=0: cdll("liblammps.so.0" if path.endswith("liblammps.so") else path, mode)
    return lammps


def bridge_table(h, h0, A, B, area):
    """Energy and force of one bridge at surface gaps ``h``, as LAMMPS tables them: coatjax's
    ``bonds.bond_energy`` (``dU/dh = F``) and LAMMPS's force column ``-dE/dr``, the negative of
    ``bonds.bond_force`` (positive pulls together)."""
    eps = (h - h0) / h0
    return np.asarray(bonds_lib.bond_energy(eps, h0, A, B, area)), -np.asarray(bonds_lib.bond_force(eps, A, B, area))


def contact_table(r, reach, C, r_mean):
    """Overlap repulsion (``bonds.contact_energy``) at centre distances ``r`` and its force
    ``C (reach - r) / r_mean``."""
    return np.asarray(bonds_lib.contact_energy(r - reach, C, r_mean)), C * np.maximum(reach - r, 0.0) / r_mean


def group_by_gap(h0, types):
    """Bins of (nearly) equal count in order of ``h0``, each at its median (in ``log h0``): ``(type per bond (1-based), median h0 per type)``."""
    order = np.argsort(h0)
    kind = np.empty(h0.size, dtype=int)
    for t, members in enumerate(np.array_split(order, min(types, h0.size))):
        kind[members] = t
    rep = np.array([np.exp(np.median(np.log(h0[kind == t]))) for t in range(kind.max() + 1)])
    return kind + 1, rep


def write_bond_tables(folder, rep, reach, A, B, area, stf, stretch, points=4001):
    """One ``bond_style table`` file ``T<k>.table`` per bond type (LAMMPS scans a file from the
    top for each ``bond_coeff``: one file of all types costs quadratic time), over centre
    distances from an overlap of a quarter of ``reach`` to a gap of ``h0 + stretch``; the points
    crowd round the rest gap, where the curvature of eq. (1) sets in."""
    for k, h0 in enumerate(rep, start=1):
        # Three abutting uniform grids (no near-duplicate points: they upset LAMMPS's splines).
        lo, a, b, hi = -0.25 * reach, 0.5 * h0, h0 * (1.5 + 3.0 * stf), h0 + stretch
        h = np.concatenate([np.linspace(lo, a, points // 4, endpoint=False), np.linspace(a, b, points // 2, endpoint=False),
                            np.linspace(b, hi, points // 4)])
        e, fr = bridge_table(h, h0, A, B, area)
        with open(Path(folder) / f"T{k}.table", "w") as f:
            f.write(f"# coatjax bridge, h0 = {h0:.17g}: eq. (1), bridge in compression (gap strain)\n")
            f.write(f"\nT{k}\nN {h.size} FP {-A * B * area / h0:.17g} 0 EQ {reach + h0:.17g}\n\n")
            f.writelines(f"{n} {reach + hh:.17g} {ee:.17g} {ff:.17g}\n" for n, (hh, ee, ff) in enumerate(zip(h, e, fr), 1))


def write_contact_table(path, reach, C, r_mean, points=2001):
    r = np.linspace(0.5 * reach, reach, points)
    e, fr = contact_table(r, reach, C, r_mean)
    with open(path, "w") as f:
        f.write("# coatjax overlap contact\n\nCONTACT\nN %d\n\n" % points)
        f.writelines(f"{n} {rr:.17g} {ee:.17g} {ff:.17g}\n" for n, (rr, ee, ff) in enumerate(zip(r, e, fr), 1))


def write_data(path, x, kind_atoms, i, j, bond_type, n_bond_types):
    lo, hi = x.min(axis=0) - 5.0, x.max(axis=0) + 5.0
    with open(path, "w") as f:
        f.write(f"coatjax packing\n\n{x.shape[0]} atoms\n{i.size} bonds\n3 atom types\n{n_bond_types} bond types\n")
        for a, name in enumerate("xyz"):
            f.write(f"{lo[a]:.17g} {hi[a]:.17g} {name}lo {name}hi\n")
        f.write("\nMasses\n\n1 1\n2 1\n3 1\n\nAtoms # bond\n\n")
        f.writelines(f"{n + 1} 1 {kind_atoms[n]} {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}\n" for n, p in enumerate(x))
        f.write("\nBonds\n\n")
        f.writelines(f"{n + 1} {t} {a + 1} {b + 1}\n" for n, (t, a, b) in enumerate(zip(bond_type, i, j)))


class LammpsTension:
    """The quasi-static tension test in a LAMMPS instance (library interface)."""

    def __init__(self, lammps, packing, binder, rn, rb, C, grip, types, stretch, table_points, workdir):
        x = np.asarray(packing.positions, float)
        radii = np.asarray(packing.radii, float)
        if np.ptp(radii) > 1e-12:
            raise ValueError("the peer needs equal radii (one contact table)")
        self.r_mean = float(radii.mean())
        reach = 2.0 * self.r_mean
        setup = tension_setup(x, radii, np.asarray(packing.box, float), grip)
        table = bonds_lib.find_bonds(x, radii, packing.box, rn)
        self.i, self.j, self.h0_own = table.i, table.j, table.h0
        kind, rep = group_by_gap(self.h0_own, types)
        self.type, self.h0 = kind, rep[kind - 1]  # the law LAMMPS applies to each bond
        self.prestrain = (self.h0_own - self.h0) / self.h0
        self.stf, self.reach = binder.stf, reach
        self.area = math.pi * (rb * self.r_mean) ** 2
        left = setup.prescribed[:, 0] & (setup.drive[:, 0] == 0)
        right = setup.drive[:, 0] == 1
        atom_kind = np.where(left, 2, np.where(right, 3, 1))
        self.strain_per_u, self.stress_per_load = setup.strain_per_u, setup.stress_per_load
        self.A = binder.A
        C = 1e3 * binder.A * binder.B * self.area if C is None else C
        self.C = C
        work = Path(workdir)
        t0 = time.perf_counter()
        write_data(work / "data.lmp", x, atom_kind, self.i, self.j, kind, rep.size)
        write_bond_tables(work, rep, reach, binder.A, binder.B, self.area, binder.stf, stretch)
        write_contact_table(work / "contact.table", reach, C, self.r_mean)
        lmp = lammps.lammps(cmdargs=["-screen", "none", "-log", str(work / "log.lammps"), "-nocite"])
        lmp.commands_string(f"""
            units lj
            atom_style bond
            boundary s s s
            atom_modify map array sort 0 0
            read_data {work / 'data.lmp'}
            bond_style table spline {table_points}
            pair_style table linear 2001
            pair_coeff * * {work / 'contact.table'} CONTACT {reach}
            special_bonds lj 1.0 1.0 1.0
            neighbor {0.3 * self.r_mean} bin
            neigh_modify every 1 delay 0 check yes
            comm_modify cutoff {2.0 * reach + stretch}
            group fixed type 2
            group moving type 3
            fix hold fixed setforce 0.0 0.0 0.0
            fix pull moving setforce 0.0 0.0 0.0
            min_style fire
            timestep {0.1 / math.sqrt(max(C / self.r_mean, binder.A * binder.B * self.area / self.h0.min()))}
            min_modify dmax {0.05 * self.r_mean}
            thermo_style custom step pe fnorm
            thermo 0
        """)
        lmp.commands_list([f"bond_coeff {k} {work / f'T{k}.table'} T{k}" for k in range(1, rep.size + 1)])
        self.setup_s = time.perf_counter() - t0
        self.lmp, self.lammps = lmp, lammps
        self.alive = np.ones(self.i.size, bool)
        self.minimisations = self.iterations = self.unconverged = 0

    def positions(self):
        return np.ctypeslib.as_array(self.lmp.gather_atoms("x", 1, 3)).reshape(-1, 3).copy()

    def set_positions(self, x):
        self.lmp.scatter_atoms("x", 1, 3, np.ascontiguousarray(x, float).ravel().ctypes.data_as(ctypes.POINTER(ctypes.c_double)))

    def strains(self, x):
        d = np.linalg.norm(x[self.j] - x[self.i], axis=1)
        return (d - self.reach - self.h0) / self.h0

    def equilibrate(self, ftol, max_iterations=20000):
        self.lmp.command(f"minimize 0.0 {ftol:.6g} {max_iterations} {10 * max_iterations}")
        self.minimisations += 1
        steps = int(self.lmp.get_thermo("step"))
        self.iterations += steps
        self.unconverged += steps >= max_iterations
        self.lmp.command("reset_timestep 0")
        pull = self.lmp.extract_fix("pull", self.lammps.LMP_STYLE_GLOBAL, self.lammps.LMP_TYPE_VECTOR, 0)
        hold = self.lmp.extract_fix("hold", self.lammps.LMP_STYLE_GLOBAL, self.lammps.LMP_TYPE_VECTOR, 0)
        return -pull, hold  # the load the device applies to the moving grip; the fixed grip's x-force

    def displace(self, du):
        self.lmp.command(f"displace_atoms moving move {du:.17g} 0 0 units box")

    def break_bonds(self, broken):
        for b in np.nonzero(broken)[0]:
            self.lmp.commands_list([f"group pair id {self.i[b] + 1} {self.j[b] + 1}",
                                    f"delete_bonds pair bond {self.type[b]} remove", "group pair delete"])
        self.alive &= ~broken

    def run(self, step=0.1, break_tol=0.002, force_tol=1e-6, failure_drop=0.5, stop_fraction=0.02, tail=1.2,
            max_steps=4000, progress=True):
        """Quasi-static loading to failure; returns the curve and the figures."""
        f_ref = self.A * self.area
        t0 = time.perf_counter()
        # The grouped gaps leave a pre-strain: relax it first; its load is the residual stress.
        load0, _ = self.equilibrate(1e-10 * f_ref, 200000)
        eps0 = self.strains(self.positions())
        u_probe = 1e-8 / self.strain_per_u
        self.displace(u_probe)
        load, _ = self.equilibrate(1e-10 * f_ref, 200000)
        modulus = (load - load0) * self.stress_per_load / 1e-8
        rate = np.abs(self.strains(self.positions()) - eps0).max() / u_probe  # bond strain per grip displacement
        u, us, loads, hold_err = u_probe, [0.0, u_probe], [load0, load], []
        du = step * self.stf / rate
        peak, u_fail = load, None
        for n in range(max_steps):
            x_prev = self.positions()
            eps_prev = self.strains(x_prev)
            for _ in range(8):  # cut back a step that overshoots the first failure
                self.displace(du)
                load, hold = self.equilibrate(force_tol * f_ref)
                eps = self.strains(self.positions())
                if not (self.alive & (eps > self.stf * (1 + break_tol))).any():
                    break
                k = np.argmax(np.where(self.alive, eps, -np.inf))
                frac = (self.stf * (1 + 0.5 * break_tol) - eps_prev[k]) / max(eps[k] - eps_prev[k], 1e-300)
                self.set_positions(x_prev)  # the moving grip included
                du = du * float(np.clip(frac, 0.05, 0.95))
            u += du
            us.append(u)
            loads.append(load)
            hold_err.append(abs(load - hold) / max(abs(load), 1e-300))
            peak = max(peak, load)
            grow = np.abs(eps - eps_prev)[self.alive].max() if self.alive.any() else 0.0
            while True:  # cascade at this u
                broken = self.alive & (eps > self.stf)
                if not broken.any():
                    break
                self.break_bonds(broken)
                load, hold = self.equilibrate(force_tol * f_ref)
                eps = self.strains(self.positions())
                us.append(u)
                loads.append(load)
            if progress and n % 20 == 0:
                print(f"  lammps step {n}: strain {u * self.strain_per_u:.4g}, stress {load * self.stress_per_load:.4g} MPa, "
                      f"{int((~self.alive).sum())} broken, {time.perf_counter() - t0:.0f} s", flush=True)
            if u_fail is None and peak > 0 and load <= failure_drop * peak:
                u_fail = u
            if u_fail is not None and (u >= tail * u_fail or load <= stop_fraction * peak):
                break
            du *= float(np.clip(step * self.stf / max(grow, 1e-300), 0.5, 2.0))
        strain = np.array(us) * self.strain_per_u
        stress = np.array(loads) * self.stress_per_load
        from coatjax import summary
        fs, failed = summary.strain_at_failure(strain, stress, failure_drop)
        return dict(modulus=modulus, residual_stress=load0 * self.stress_per_load, max_stress=summary.max_stress(stress), strain_at_failure=fs, failed=failed,
                    run_s=time.perf_counter() - t0, strain=strain, stress=stress, minimisations=self.minimisations,
                    iterations=self.iterations, unconverged=self.unconverged, broken=int((~self.alive).sum()),
                    grip_balance=float(np.median(hold_err)) if hold_err else math.nan)


@contextlib.contextmanager
def grouped_gaps(h0_group):
    """coatjax with each bond's rest gap replaced by its LAMMPS group's, so both codes solve one
    model: the surface gap ``h = d - r_i - r_j`` is kept, only the gap its strain is measured on
    changes (``scene.bond_gap``)."""
    build = scene_lib.build_scene

    def grouped(*args, **kwargs):
        scene = build(*args, **kwargs)
        h0, d0 = np.array(scene.h0), np.array(scene.d0)
        m = h0_group.size
        d0[:m] += h0_group - h0[:m]
        h0[:m] = h0_group
        return dataclasses.replace(scene, h0=jnp.asarray(h0), d0=jnp.asarray(d0))

    scene_lib.build_scene = grouped
    try:
        yield
    finally:
        scene_lib.build_scene = build


def timed_tension(packing, binder, repeat=2, **options):
    """coatjax's tension test (defaults unless ``options``): the result and the times of each run
    (the first compiles)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = cj.tension(packing, binder, **options)
        times.append(time.perf_counter() - t0)
    return res, times


def figures(res):
    return dict(modulus=res.modulus, max_stress=res.max_stress, strain_at_failure=res.strain_at_failure)


def relative(a, b):
    return {k: a[k] / b[k] - 1 if b[k] else math.nan for k in ("modulus", "max_stress", "strain_at_failure")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    ap.add_argument("--size", default="82x10x10")
    ap.add_argument("--binder", default="zhu-38")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--types", type=int, nargs="+", default=[200, 800], help="bond types (h0 groups) to run")
    ap.add_argument("--table-points", type=int, default=32768, help="LAMMPS's internal points per bond table")
    args = ap.parse_args()
    lammps = load_lammps()
    if lammps is None:
        print("LAMMPS not found: apt install lammps python3-lammps")
        return
    args.out.mkdir(parents=True, exist_ok=True)
    size = tuple(float(s) for s in args.size.split("x"))
    source, latex = args.binder.split("-")
    binder = cj.binder_from_table(source, float(latex))
    packing = cj.pack(3, size, pvc=0.63, seed=args.seed)
    res, times = timed_tension(packing, binder)
    report = dict(size=args.size, binder=args.binder, seed=args.seed, particles=int(packing.positions.shape[0]),
                  coatjax=dict(**figures(res), first_s=times[0], run_s=times[-1], bonds=res.info["bonds"]))
    curves = {"coatjax": (np.asarray(res.strain), np.asarray(res.stress))}
    print(f"coatjax: modulus {res.modulus:.6g} MPa, max stress {res.max_stress:.6g} MPa, strain at failure "
          f"{res.strain_at_failure:.6g}; {times[-1]:.1f} s after compilation ({times[0]:.1f} s first)", flush=True)
    # A bond may stretch by about the grip displacement before the check that breaks it.
    stretch = max(1.0, 2.0 * size[0] * res.strain_at_failure)
    for types in args.types:
        with tempfile.TemporaryDirectory() as work:
            peer = LammpsTension(lammps, packing, binder, 1.0, 1.0, None, 5.0, types, stretch, args.table_points, work)
            r = peer.run()
            peer.lmp.close()
        with grouped_gaps(peer.h0):
            # The default loading limit comes from the first break the initial tangent predicts,
            # which a pre-strained bond brings close to 0.
            same, same_times = timed_tension(packing, binder, repeat=1, max_strain=3.0 * res.strain_at_failure)
        curves[f"LAMMPS, {types} gap groups"] = (r.pop("strain"), r.pop("stress"))
        curves[f"coatjax, {types} gap groups"] = (np.asarray(same.strain), np.asarray(same.stress))
        r.update(setup_s=peer.setup_s, types=types, prestrain_max=float(np.abs(peer.prestrain).max()),
                 prestrain_rms=float(np.sqrt(np.mean(peer.prestrain**2))),
                 coatjax_same_model=dict(**figures(same), run_s=same_times[-1]),
                 relative_to_coatjax_same_model=relative(r, figures(same)),
                 grouping_error=relative(figures(same), report["coatjax"]))
        report[f"lammps_{types}"] = r
        agree = ", ".join(f"{k} {v:+.2%}" for k, v in r["relative_to_coatjax_same_model"].items())
        group = ", ".join(f"{k} {v:+.2%}" for k, v in r["grouping_error"].items())
        print(f"LAMMPS, {types} gap groups (pre-strain max {r['prestrain_max']:.2%}, rms {r['prestrain_rms']:.2%}): "
              f"modulus {r['modulus']:.6g} MPa, max stress {r['max_stress']:.6g} MPa, strain at failure "
              f"{r['strain_at_failure']:.6g}; {r['run_s']:.1f} s + {r['setup_s']:.1f} s set-up, "
              f"{r['minimisations']} minimisations ({r['unconverged']} stopped at the iteration limit), "
              f"{r['iterations']} FIRE iterations, grip balance {r['grip_balance']:.1e}\n"
              f"  coatjax on the same grouped model ({same_times[-1]:.1f} s): modulus {same.modulus:.6g} MPa, max "
              f"stress {same.max_stress:.6g} MPa, strain at failure {same.strain_at_failure:.6g}; LAMMPS against it: {agree}\n"
              f"  grouping's own effect (coatjax grouped against exact gaps): {group}", flush=True)
        (args.out / "lammps_peer.json").write_text(json.dumps(report, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, (e, s) in curves.items():
        ax.plot(e, s, label=name, lw=1.2, ls="--" if name.startswith("LAMMPS") else "-")
    ax.set_xlabel("strain")
    ax.set_ylabel("stress (MPa)")
    ax.set_title(f"3D {args.size} tension, {args.binder}, seed {args.seed}: coatjax and LAMMPS")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "lammps_peer.png", dpi=120)


if __name__ == "__main__":
    main()
