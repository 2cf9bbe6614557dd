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
from coatjax import bonds as bonds_lib
from coatjax import gradients
from coatjax import smooth as smooth_lib
from coatjax import scene as scene_lib
from coatjax import summary
from coatjax.binder import Binder
from coatjax.result import TestResult
from coatjax.solvers import quasistatic, sensitivity

SOLVERS = ("quasistatic", "dynamics")
# Default overlap stiffness C as a multiple of a bridge's tensile stiffness A B pi Rb^2.
# (See the convergence study in README: results change by < 1 % beyond this.)
CONTACT_FACTOR = 1e3


@dataclasses.dataclass(frozen=True)
class Setup:
    """Boundary conditions of one virtual test on one packing (NumPy arrays).

    Attributes:
      prescribed: (N, dim) bool. drive: (N, dim) displacement per unit ``u``.
      support: (N,) bool one-sided supports. strain_per_u: sample strain per unit ``u``.
      stress_per_load: stress per unit load (MPa per MPa * length^2). geometry: JSON-able
        description (gauge length, span, areas ...) for the result.
    """

    prescribed: np.ndarray
    drive: np.ndarray
    support: np.ndarray
    strain_per_u: float
    stress_per_load: float
    geometry: dict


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


def run_test(name, make_setup, packing, binder, *, rn, rb, C, contact, compression, strain, solver,
             solver_options, max_strain, progress, failure_drop, extra_options, smooth=None,
             derivatives=False) -> TestResult:
    """Check the inputs, build the scene, load it to failure and summarise.

    ``smooth``: None for the hard model, else the surrogates' relative width (``coatjax.smooth``).
    Traced binder fields, ``rn`` or ``rb`` (inside ``jax.grad``/``jit``) need ``smooth`` and give a
    result whose summary figures are differentiable JAX scalars (``coatjax.gradients``).
    ``derivatives``: with ``smooth``, also put the Jacobian of the summary figures in
    ``info["jacobian"]``.
    """
    t_start = time.perf_counter()
    kwargs = dict(rn=rn, rb=rb, C=C, contact=contact, compression=compression, strain=strain, solver=solver,
                  solver_options=solver_options, max_strain=max_strain, failure_drop=failure_drop,
                  extra_options=extra_options, smooth=smooth)
    if smooth is not None and gradients.is_traced(binder.A, binder.B, binder.stf, rn, rb):
        check_width_and_law(smooth, compression, solver)
        rerun = lambda b, rn_, rb_, derivatives_: run_test(name, make_setup, packing, b, **dict(
            kwargs, rn=rn_, rb=rb_, progress=progress, derivatives=derivatives_))
        return gradients.traced_result(name, rerun, binder, rn, rb)
    job = prepare(name, make_setup, packing, binder, derivatives=derivatives, **kwargs)
    return job.finish(job.solve(progress), t_start)


def check_width_and_law(smooth, compression, solver):
    width = smooth_lib.check_width(smooth)
    if width is not None:
        if compression != "bridge":
            raise ValueError("smooth requires compression='bridge' (the literal law has no smooth surrogate)")
        if solver != "quasistatic":
            raise ValueError("smooth requires solver='quasistatic'")
    return width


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
    used: dict
    x: np.ndarray
    radii: np.ndarray

    @property
    def label(self) -> str:
        return f"{self.name} {self.x.shape[1]}D"

    def solve(self, progress=False):
        """The load path, from the solver the job names."""
        kw = dict(u_max=self.u_max, failure_drop=self.failure_drop, progress=progress, label=self.label)
        if self.width is not None:
            b = self.binder
            theta = (float(b.A), float(b.B), float(b.stf), self.used["rn"], self.used["rb"])
            return sensitivity.run(self.scene, theta, self.options, contact_factor=self.contact_factor,
                                   derivatives=self.derivatives, **kw)
        if self.solver == "quasistatic":
            return quasistatic.run(self.scene, self.options, **kw)
        from coatjax.solvers import dynamics

        return dynamics.run(self.scene, self.options, **kw)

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
        _check_overlaps(scene, path, self.contact, fail_strain / setup.strain_per_u if failed else np.inf)
        alive = path.alive if width is None else path.weights * np.asarray(
            smooth_lib.survival(path.kappa, float(self.binder.stf), width))
        real = np.asarray(scene.bond_mask) > 0  # the bonds, not the padded slots (``scene.build_scene``)
        n_bonds = int(real.sum())
        broken = int(path.broken[-1]) if width is None else int(np.sum((alive <= 0) & (path.weights > 0)))
        info = dict(particles=int(x.shape[0]), bonds=n_bonds, bonds_per_particle=2.0 * n_bonds / x.shape[0],
                    contact_pairs=int(np.sum(np.asarray(scene.contact_mask) > 0)), broken=broken,
                    force_balance_error=balance, C=self.used["C"], geometry=setup.geometry, solver_stats=path.stats)
        if jacobian is not None:
            info["jacobian"] = jacobian
        return TestResult(
            test=self.name, strain=strain_curve, stress=stress_curve,
            modulus=modulus, max_stress=peak, strain_at_failure=fail_strain, failed=failed,
            options=self.used, run_time=time.perf_counter() - t_start, info=info,
            positions=path.x, reference_positions=x, radii=self.radii,
            bonds=np.stack([np.asarray(scene.bond_i), np.asarray(scene.bond_j)], axis=1)[real],
            alive=np.asarray(alive)[real],
        )


def prepare(name, make_setup, packing, binder, *, rn, rb, C, contact, compression, strain, solver,
            solver_options, max_strain, failure_drop, extra_options, smooth=None, derivatives=False,
            capacity=None) -> Job:
    """Check every input (a ``ValueError`` naming the parameter and its range) and assemble the
    test's scene. ``capacity``: bond array length (``scene.build_scene``)."""
    width = check_width_and_law(smooth, compression, solver)
    x, radii, box = check_packing(packing)
    if not isinstance(binder, Binder):
        raise ValueError(f"binder must be a coatjax.Binder, got {type(binder).__name__}")
    if gradients.is_traced(binder.A, binder.B, binder.stf, rn, rb):
        raise ValueError("differentiating the hard model gives zero or undefined gradients: pass smooth= "
                         "(a relative width, e.g. 0.05) to tension/bending under jax.grad or jit")
    _validate.positive("rn", rn, upper=10.0)
    _validate.positive("rb", rb, upper=2.0)
    _validate.choice("compression", compression, scene_lib.COMPRESSION_LAWS)
    _validate.choice("strain", strain, bonds_lib.STRAIN_DEFINITIONS)
    _validate.choice("solver", solver, SOLVERS)
    _validate.positive("failure_drop", failure_drop, upper=0.99)
    if max_strain is not None:
        _validate.positive("max_strain", max_strain, upper=10.0)
    r_mean = float(radii.mean())
    area = np.pi * (float(rb) * r_mean) ** 2
    contact_factor = CONTACT_FACTOR if C is None else None
    if C is None:
        C = CONTACT_FACTOR * float(binder.A) * float(binder.B) * area
    _validate.positive("C", C, upper=1e15)

    setup = make_setup(x, radii, box)
    structure = scene_lib.Structure(dim=x.shape[1], contact=bool(contact), compression=compression, strain=strain,
                                    smooth=width is not None)
    scene = scene_lib.build_scene(packing, binder, rn=float(rn), rb=float(rb), C=C, prescribed=setup.prescribed,
                                  drive=setup.drive, support=setup.support, structure=structure, width=width or 0.0,
                                  capacity=capacity)
    if not np.any(np.asarray(scene.bond_mask) > 0):
        raise ValueError(f"rn={rn} bonds no pair of this packing; rn must exceed the smallest gap "
                         f"({_smallest_gap(x, radii, box) / r_mean:.3g} mean radii)")
    if width is not None:
        options = solver_options or quasistatic.SMOOTH
        if getattr(options, "dtype", "float64") != "float64":
            raise ValueError("smooth requires solver_options.dtype='float64' (its derivatives need the "
                             "equilibria to far below float32's round-off)")
    elif solver == "quasistatic":
        options = solver_options or quasistatic.QuasiStatic()
    else:
        from coatjax.solvers import dynamics

        options = solver_options or dynamics.Dynamics()
    used = dict(rn=float(rn), rb=float(rb), C=float(C), contact=bool(contact), compression=compression,
                strain=strain, solver=solver, solver_options=dataclasses.asdict(options),
                max_strain=max_strain, failure_drop=failure_drop, smooth=width, **extra_options)
    return Job(name=name, scene=scene, setup=setup, binder=binder, width=width, options=options, solver=solver,
               u_max=None if max_strain is None else max_strain / setup.strain_per_u, failure_drop=failure_drop,
               contact=bool(contact), contact_factor=contact_factor, derivatives=derivatives, used=used, x=x,
               radii=radii)


def _smallest_gap(x, radii, box):
    _, _, h = bonds_lib.pairs_within_gap(x, radii, box, 4.0 * float(radii.max()))
    return float(h.min()) if h.size else float("inf")


def _balance_error(path) -> float:
    """Largest ``|load + counter| / |load|`` up to the peak (0 at perfect balance). Past the peak
    the load tends to zero and the ratio says nothing."""
    upto = int(np.argmax(path.load)) + 1
    path = dataclasses.replace(path, load=path.load[:upto], counter=path.counter[:upto])
    loaded = np.abs(path.load) > 1e-6 * max(np.max(np.abs(path.load)), 1e-300)
    if not loaded.any():
        return 0.0
    return float(np.max(np.abs(path.load[loaded] + path.counter[loaded]) / np.abs(path.load[loaded])))


def _check_overlaps(scene, path, contact, u_failed):
    """Warn if surfaces overlapped before failure where nothing was there to repel them."""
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
        i, j = _overlapping_pairs(x, np.asarray(scene.radii), finite)
        known = set(zip(np.asarray(scene.contact_i).tolist(), np.asarray(scene.contact_j).tolist()))
        if any(pair not in known for pair in zip(i.tolist(), j.tolist())):
            warnings.warn("surfaces overlap that were not contact candidates at set-up: particles moved "
                          "further than the contact skin", RuntimeWarning, stacklevel=3)
        return
    first = path.stats.get("first_overlap_u")
    if scene.structure.compression == "bridge" and first is not None and first <= u_failed:
        warnings.warn(f"bonded surfaces overlapped at u={first:.3g}, before the sample failed, in a scene "
                      "without contact repulsion: pass contact=True", RuntimeWarning, stacklevel=3)


def _overlapping_pairs(x, radii, keep=None):
    """``(i, j)``, ``i < j``, of the pairs whose surfaces overlap at ``x`` (NumPy), among the
    particles where ``keep`` is true (default all).

    A k-d tree on the host, not ``bonds.pairs_within_gap``: a jax-md cell list sized to the final,
    deformed sample would compile anew for nearly every run (its shapes follow the positions).
    """
    from scipy.spatial import cKDTree  # a dependency of jax

    index = np.arange(x.shape[0]) if keep is None else np.flatnonzero(keep)
    pairs = cKDTree(x[index]).query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    i, j = index[pairs.min(axis=1)], index[pairs.max(axis=1)]
    overlap = np.linalg.norm(x[j] - x[i], axis=1) < radii[i] + radii[j]
    return i[overlap], j[overlap]
