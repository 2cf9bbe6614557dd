"""What the tension and bending tests share: input checks, scene assembly, solver, result.

A test module supplies a ``Setup``: which displacement components it prescribes, how they move
per unit load displacement ``u``, which particles sit on one-sided supports, and how ``u`` and
the load convert to strain and stress. Everything else is here, once.
"""
from __future__ import annotations

import dataclasses
import time
import warnings

import numpy as np

from coatjax import _validate
from coatjax import bonds
from coatjax import gradients
from coatjax import neighbours
from coatjax import scene as scene_lib
from coatjax import summary
from coatjax.binder import Binder
from coatjax.model import CONTACT_FACTOR, BondModel, LoadControl
from coatjax.result import Frame, TestResult
from coatjax.solvers import quasistatic, sensitivity

@dataclasses.dataclass(frozen=True)
class Setup:
    """Boundary conditions of one virtual test on one packing (NumPy arrays).

    Attributes:
      prescribed: (N, dim) bool. drive: (N, dim) displacement per unit ``u``.
      support: (N,) bool one-sided supports. strain_per_u: sample strain per unit ``u``.
      stress_per_load: stress per unit load (MPa per MPa * length^2). geometry: JSON-able
        description (gauge length, span, areas ...) for the result.
      period: None for a sample in free space, or (dim,) lengths (packing length), > 0 along a
        periodic axis (``scene.build_scene``; ``width_period`` below).
    """

    prescribed: np.ndarray
    drive: np.ndarray
    support: np.ndarray
    strain_per_u: float
    stress_per_load: float
    geometry: dict
    period: np.ndarray | None = None


def width_period(box, periodic: bool):
    """The ``Setup.period`` of a test: None, or with ``periodic`` the width (z, axis 2) of a 3D
    sample periodic with length ``box_z``, its length and thickness keeping their free faces.

    The period is fixed: the sample stands for a strip of a layer that is infinitely wide and
    does not change its width (plane strain along z); free side faces instead let a sample
    contract across its width."""
    _validate.boolean("periodic_width", periodic)
    if not periodic:
        return None
    if len(box) != 3:
        raise ValueError("periodic_width needs a 3D packing: a 2D monolayer has no width axis (its depth is one "
                         "particle)")
    return np.array([0.0, 0.0, float(box[2])])


def check_packing(packing):
    """The packing's arrays, checked (users may pass any object with these fields)."""
    try:
        x = np.asarray(packing.positions, dtype=float)
        r = np.asarray(packing.radii, dtype=float)
        box = np.asarray(packing.box, dtype=float)
    except AttributeError:
        raise ValueError("packing must be a coatjax.Packing (positions, radii, box)") from None
    if x.ndim != 2 or x.shape[1] not in (2, 3) or r.shape != (x.shape[0],) or box.shape != (x.shape[1],):
        raise ValueError(f"packing must have positions (N, 2 or 3), radii (N,), box (dim,); got "
                         f"{x.shape}, {r.shape}, {box.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r)) and np.all(np.isfinite(box))):
        raise ValueError("packing positions, radii and box must be finite (no NaN or inf)")
    if np.any(r <= 0) or np.any(box <= 0):
        raise ValueError("packing radii and box must be > 0")
    if np.any(x < 0) or np.any(x >= box):
        raise ValueError("packing positions must lie inside [0, box)")
    if x.shape[0] < 2:
        raise ValueError("packing must hold at least 2 particles")
    return x, r, box


def run_test(name, make_setup, packing, binder, model: BondModel, control: LoadControl, *, extra_options,
             progress=False, derivatives=False) -> TestResult:
    """Check the inputs, build the scene, load it to failure and summarise.

    ``model.smooth``: None for the hard model, else the surrogates' relative width
    (``coatjax.smooth``). Traced binder fields, ``model.rn`` or ``model.rb`` (inside
    ``jax.grad``/``jit``) need ``smooth`` and give a result whose summary figures are
    differentiable JAX scalars (``coatjax.gradients``). ``derivatives``: with ``smooth``, also
    put the Jacobian of the summary figures in ``info["jacobian"]``.
    """
    t_start = time.perf_counter()
    _validate.boolean("progress", progress)
    if model.smooth is not None and gradients.is_traced(binder.A, binder.B, binder.stf, model.rn, model.rb):
        def rerun(b, rn, rb, derivatives):
            concrete = dataclasses.replace(model, rn=rn, rb=rb)
            return run_test(name, make_setup, packing, b, concrete, control, extra_options=extra_options,
                            progress=progress, derivatives=derivatives)

        # The set-up is checked here, on concrete values: inside the traced run's host callback a
        # bad packing or geometry would surface as a JAX runtime error around the ValueError.
        make_setup(*check_packing(packing))
        return gradients.traced_result(name, rerun, binder, model.rn, model.rb)
    job = prepare(name, make_setup, packing, binder, model, control, extra_options=extra_options,
                  derivatives=derivatives)
    return job.finish(job.solve(progress), t_start)


@dataclasses.dataclass(frozen=True)
class Job:
    """One virtual test, checked and assembled, ready to solve (``solve``) and summarise
    (``finish``). ``options`` are the solver's options; ``used`` what the result reports."""

    name: str
    scene: scene_lib.Scene
    setup: Setup
    binder: Binder
    width: float | None
    options: object
    solver: str
    u_max: float | None
    failure_drop: float
    contact: bool
    contact_factor: float | None
    derivatives: bool
    frames: bool
    used: dict
    x: np.ndarray
    radii: np.ndarray

    @property
    def label(self) -> str:
        return f"{self.name} {self.x.shape[1]}D"

    def solve(self, progress=False):
        """The load path, from the solver the job names."""
        kw = dict(u_max=self.u_max, failure_drop=self.failure_drop, progress=progress, label=self.label,
                  scale=(self.setup.strain_per_u, self.setup.stress_per_load))
        if self.solver == "dynamics":
            from coatjax.solvers import dynamics

            return dynamics.run(self.scene, self.options, **kw)
        return quasistatic.run(self.scene, self.options, failure=self.failure, frames=self.frames, **kw)

    @property
    def failure(self):
        """The quasi-static driver's failure strategy: the hard model's breakage, or the smooth
        model's softening at this job's parameters."""
        if self.width is None:
            return quasistatic.Breakage()
        b = self.binder
        theta = (float(b.A), float(b.B), float(b.stf), self.used["rn"], self.used["rb"])
        return sensitivity.Softening(theta, contact_factor=self.contact_factor, derivatives=self.derivatives)

    def finish(self, path, t_start) -> TestResult:
        """The ``TestResult`` of a load path: curve, summary figures, diagnostics."""
        setup, scene, width, x = self.setup, self.scene, self.width, self.x
        strain_curve = path.u * setup.strain_per_u
        stress_curve = path.load * setup.stress_per_load
        modulus = float(path.tangent * setup.stress_per_load / setup.strain_per_u)
        jacobian = None
        if width is None:
            peak = summary.max_stress(stress_curve)
            fail_strain, failed = summary.strain_at_failure(strain_curve, stress_curve, self.failure_drop)
        else:
            (peak, fail_strain), dfigures = summary.smooth_figures(
                strain_curve, stress_curve, path.du * setup.strain_per_u, path.dload * setup.stress_per_load, width,
                self.failure_drop)
            failed = bool(path.stats["failed"])
            if self.derivatives:
                dmodulus = path.dtangent * setup.stress_per_load / setup.strain_per_u
                jacobian = dict(zip(summary.FIGURES, (dict(zip(sensitivity.PARAMS, map(float, row)))
                                                      for row in (dmodulus, *dfigures))))
        balance = _balance_error(path)
        missed = _check_overlaps(scene, path, self.contact, fail_strain / setup.strain_per_u if failed else np.inf,
                                 setup.period)
        problems = _problems(path.stats, balance, missed, stress_curve)
        alive = path.alive
        real = np.asarray(scene.bond_mask) > 0  # the bonds, not the padded slots (``scene.build_scene``)
        n_bonds = int(real.sum())
        broken = int(path.broken[-1])
        info = dict(particles=int(x.shape[0]), bonds=n_bonds, bonds_per_particle=2.0 * n_bonds / x.shape[0],
                    contact_pairs=int(np.sum(np.asarray(scene.contact_mask) > 0)), broken=broken,
                    force_balance_error=balance, C=self.used["C"], geometry=setup.geometry, solver_stats=path.stats)
        if jacobian is not None:
            info["jacobian"] = jacobian
        bond_strain, bond_force = _final_bonds(scene, path.x, np.asarray(alive)[real], real)
        frames = ()
        if path.frames is not None:
            if len(path.frames.positions) != len(strain_curve):
                raise RuntimeError(f"{len(path.frames.positions)} frames for {len(strain_curve)} curve points")
            frames = tuple(Frame(float(e), float(s), xk, ak[real], *_final_bonds(scene, xk, ak[real], real))
                           for e, s, xk, ak in zip(strain_curve, stress_curve, path.frames.positions, path.frames.alive))
        return TestResult(
            test=self.name, strain=strain_curve, stress=stress_curve,
            modulus=modulus, max_stress=peak, strain_at_failure=fail_strain, failed=failed,
            options=self.used, run_time=time.perf_counter() - t_start, info=info, problems=problems,
            positions=path.x, reference_positions=x, radii=self.radii,
            bonds=np.stack([np.asarray(scene.bond_i), np.asarray(scene.bond_j)], axis=1)[real],
            alive=np.asarray(alive)[real], bond_strain=bond_strain, bond_force=bond_force, frames=frames,
        )


def _final_bonds(scene, x, alive, real):
    """``(strain, force)`` of each real bond at positions ``x``: the model's local strain
    (``bonds.bond_strain``) and eq. (1)'s force (``bonds.bond_force``) times its state ``alive``.
    Evaluated over every slot of the scene's bond arrays, padding included, and then selected: their
    length is the scene's capacity, so runs that share a capacity share these programs too."""
    disp = np.asarray(x, np.float64) - np.asarray(scene.x0, np.float64)
    _, _, stretch = bonds.pair_stretch(disp, scene.bond_i, scene.bond_j, scene.sep0, scene.d0)
    strain = bonds.bond_strain(stretch, scene.h0, scene.d0, scene.structure.strain)
    force = bonds.bond_force(strain, scene.A, scene.B, scene.bond_area)
    return np.asarray(strain, np.float64)[real], np.asarray(force, np.float64)[real] * alive


def prepare(name, make_setup, packing, binder, model: BondModel, control: LoadControl, *, extra_options,
            derivatives=False, capacity=None) -> Job:
    """Check the packing and binder (a ``ValueError`` naming the parameter and its range) and
    assemble the test's scene. ``capacity``: bond array length (``scene.build_scene``)."""
    width = model.smooth
    x, radii, box = check_packing(packing)
    if not isinstance(binder, Binder):
        raise ValueError(f"binder must be a coatjax.Binder, got {type(binder).__name__}")
    if gradients.is_traced(binder.A, binder.B, binder.stf, model.rn, model.rb):
        raise ValueError("differentiating the hard model gives zero or undefined gradients: pass smooth= "
                         "(a relative width, e.g. 0.05) to tension/bending under jax.grad or jit")
    rn, rb = float(model.rn), float(model.rb)
    r_mean = float(radii.mean())
    area = np.pi * (rb * r_mean) ** 2
    contact_factor = CONTACT_FACTOR if model.C is None else None
    C = CONTACT_FACTOR * float(binder.A) * float(binder.B) * area if model.C is None else float(model.C)
    if model.C is None and not C <= 1e15:
        raise ValueError(f"the binder's modulus A*B = {float(binder.A) * float(binder.B):g} MPa makes the contact "
                         f"stiffness derived from it ({C:g}) exceed 1e15: A*B must be at most "
                         f"{1e15 / (CONTACT_FACTOR * area):g} MPa here, or set C")
    _validate.positive("C", C, upper=1e15)

    setup = make_setup(x, radii, box)
    structure = scene_lib.Structure(dim=x.shape[1], contact=bool(model.contact), compression=model.compression,
                                    strain=model.strain, smooth=width is not None)
    scene = scene_lib.build_scene(packing, binder, rn=rn, rb=rb, C=C, prescribed=setup.prescribed,
                                  drive=setup.drive, support=setup.support, structure=structure, width=width or 0.0,
                                  capacity=capacity, period=setup.period)
    if not np.any(np.asarray(scene.bond_mask) > 0):
        raise ValueError(f"rn={rn} bonds no pair of this packing; rn must exceed the smallest gap "
                         f"({bonds.smallest_gap(x, radii, box):.3g} mean radii)")
    options = control.solver_options
    if width is not None:
        options = options or quasistatic.SMOOTH
        if options.dtype != "float64":
            raise ValueError("smooth requires solver_options.dtype='float64' (its derivatives need the "
                             "equilibria to far below float32's round-off)")
    elif control.solver == "quasistatic":
        options = options or quasistatic.QuasiStatic()
    else:
        from coatjax.solvers import dynamics

        options = options or dynamics.Dynamics()
    used = dict(rn=rn, rb=rb, C=float(C), contact=bool(model.contact), compression=model.compression,
                strain=model.strain, solver=control.solver, solver_options=dataclasses.asdict(options),
                max_strain=control.max_strain, failure_drop=control.failure_drop, frames=control.frames, smooth=width,
                **extra_options)
    u_max = None if control.max_strain is None else control.max_strain / setup.strain_per_u
    return Job(name=name, scene=scene, setup=setup, binder=binder, width=width, options=options,
               solver=control.solver, u_max=u_max, failure_drop=control.failure_drop, contact=bool(model.contact),
               contact_factor=contact_factor, derivatives=derivatives, frames=control.frames, used=used, x=x,
               radii=radii)


def _balance_error(path) -> float:
    """Largest ``|load + counter| / |load|`` up to the peak (0 at perfect balance). Past the peak
    the load tends to zero and the ratio says nothing."""
    upto = int(np.argmax(path.load)) + 1
    path = dataclasses.replace(path, load=path.load[:upto], counter=path.counter[:upto])
    loaded = np.abs(path.load) > 1e-6 * max(np.max(np.abs(path.load)), 1e-300)
    if not loaded.any():
        return 0.0
    return float(np.max(np.abs(path.load[loaded] + path.counter[loaded]) / np.abs(path.load[loaded])))


# Largest relative mismatch of the two grips' forces up to the peak that a result may carry: the
# solver's own force tolerance keeps it near 1e-6 in tension and below 1e-3 in bending.
BALANCE_TOL = 0.01


def _problems(stats, balance, missed, stress=()) -> tuple:
    """Why a result cannot be trusted, in words (``TestResult.problems``); empty when it can.
    ``stress``: the curve's stresses, whose non-finite points mean the load path diverged."""
    problems = []
    lost = int(np.sum(~np.isfinite(np.asarray(stress, dtype=float))))
    if lost:
        problems.append(f"the load path diverged: {lost} of {np.size(stress)} curve points are not finite")
    # The quasi-static hard model counts the equilibria before failure apart; the other paths
    # count them all.
    unconverged = stats.get("unconverged_before_failure", stats.get("unconverged"))
    if unconverged:
        problems.append(f"{unconverged} of {stats['minimisations']} equilibria before failure stopped above the "
                        "force tolerance")
    if not balance <= BALANCE_TOL:
        problems.append(f"the grips do not balance: force-balance error {balance:.3g} up to the peak "
                        f"(at most {BALANCE_TOL:g})")
    if missed:
        problems.append("surfaces overlapped that the contact set-up did not search (particles moved further "
                        "than the contact skin)")
    return tuple(problems)


def _check_overlaps(scene, path, contact, u_failed, period=None) -> bool:
    """Warn if surfaces overlapped before failure where nothing was there to repel them; True
    where contacts were missed by the set-up's search."""
    if contact:
        # At failure, not at the end: past failure, fragments fly apart and what overlaps no longer
        # changes a result.
        x = path.x if path.x_failure is None else path.x_failure
        # A loose fragment past failure can drift without bound (no bond holds it); keep it out of
        # the k-d tree, whose squared distances would overflow, and say so.
        finite = np.all(np.abs(x) < 1e100, axis=1)
        if not finite.all():
            warnings.warn(f"{int((~finite).sum())} particles ended at diverged positions (loose fragments after "
                          "failure); the figures come from the curve before", RuntimeWarning, stacklevel=3)
        i, j = neighbours.overlapping_pairs(x, np.asarray(scene.radii), finite, period)
        known = set(zip(np.asarray(scene.contact_i).tolist(), np.asarray(scene.contact_j).tolist()))
        if any(pair not in known for pair in zip(i.tolist(), j.tolist())):
            warnings.warn("surfaces overlap that were not contact candidates at set-up: particles moved "
                          "further than the contact skin", RuntimeWarning, stacklevel=3)
            return True
        return False
    first = path.stats.get("first_overlap_u")
    if scene.structure.compression == "bridge" and first is not None and first <= u_failed:
        warnings.warn(f"bonded surfaces overlapped at u={first:.3g}, before the sample failed, in a scene "
                      "without contact repulsion: pass contact=True", RuntimeWarning, stacklevel=3)
    return False
