"""What a virtual test is run with, besides the packing and the binder: two frozen configurations.

``BondModel`` describes the physics between the particles: which pairs are bonded, how wide a
bridge is, how it is strained, how overlapping surfaces repel, and whether bond failure is hard
or smooth. ``LoadControl`` describes how the test is driven: the solver, its options, where
loading stops and what counts as failure. Both are plain frozen dataclasses, checked when made;
``tension``/``bending`` take them whole (``model=``, ``control=``) or field by field as keywords.

``rn`` and ``rb`` are the model's continuous parameters: they may be JAX values (under
``jax.grad`` with ``smooth``), the other fields are static structure.
"""
from __future__ import annotations

import dataclasses

from coatjax import _validate
from coatjax import smooth as smooth_lib

COMPRESSION_LAWS = ("bridge", "literal")
STRAIN_DEFINITIONS = ("gap", "center")
SOLVERS = ("quasistatic", "dynamics")


@dataclasses.dataclass(frozen=True)
class BondModel:
    """Bridges and contacts between pigment particles.

    Attributes:
      rn: bond criterion: pairs whose initial surface gap is below ``rn`` mean radii are bonded
        (0 < rn <= 10); for unequal particles, ``rn`` radii of the smaller one
        (``bonds.pair_size``).
      rb: bridge radius in mean radii; a bridge's cross-section is ``pi (rb r_mean)^2``
        (0 < rb <= 2); for unequal particles ``pi (rb min(r_i, r_j))^2``.
      C: overlap stiffness in MPa * length^2, the force at an overlap of one mean radius
        (``bonds.contact_energy``); None (default) follows the binder, ``1e3 A B pi Rb^2``
        (``CONTACT_FACTOR``). With ``compression="literal"``, the paper's ``F = C eps``.
      contact: whether overlapping surfaces repel, bonded or not (a fixed list of candidate
        pairs found at set-up). ``False`` leaves the contact term out of the compiled program; a
        warning says if surfaces overlapped before failure all the same.
      compression: ``"bridge"``: a compressed bridge resists with the binder's modulus ``A B``
        and overlaps repel with ``C``; ``"literal"``: the paper's ``F = C eps`` for every
        neighbour pair closer than its initial gap, broken bonds included.
      strain: the bridge's local strain: ``"gap"``, ``(h - h0) / h0`` on the surface gap ``h``;
        ``"center"``, ``(d - d0) / d0`` on the centre distance ``d`` (``bonds.bond_strain``).
      smooth: None for the hard model (bridges break at ``stf``); a relative width in
        (0, 0.5] for the smooth surrogate model (``coatjax.smooth``), whose figures
        ``jax.grad`` differentiates to the binder's fields, ``rn`` and ``rb``.
    """

    rn: float = 1.0
    rb: float = 1.0
    C: float | None = None
    contact: bool = True
    compression: str = "bridge"
    strain: str = "gap"
    smooth: float | None = None

    def __post_init__(self):
        _validate.positive("rn", self.rn, upper=10.0)
        _validate.positive("rb", self.rb, upper=2.0)
        if self.C is not None:
            _validate.positive("C", self.C, upper=1e15)
        _validate.boolean("contact", self.contact)
        _validate.choice("compression", self.compression, COMPRESSION_LAWS)
        _validate.choice("strain", self.strain, STRAIN_DEFINITIONS)
        width = smooth_lib.check_width(self.smooth)
        if width is not None and self.compression != "bridge":
            raise ValueError("smooth requires compression='bridge' (the literal law has no smooth surrogate)")
        object.__setattr__(self, "smooth", width)


# Overlap stiffness C as a multiple of a bridge's tensile stiffness A B pi Rb^2 when C is None:
# figures move by under 1 % beyond it (``benchmarks/contact_convergence.py``).
CONTACT_FACTOR = 1e3


@dataclasses.dataclass(frozen=True)
class LoadControl:
    """How a virtual test is driven and when it ends.

    Attributes:
      solver: ``"quasistatic"`` (default: equilibrium at every load step) or ``"dynamics"``
        (damped explicit integration, the hard model only).
      solver_options: a ``QuasiStatic`` or ``Dynamics`` matching ``solver``; None takes the
        solver's defaults (with ``smooth``, ``quasistatic.SMOOTH``).
      max_strain: stop loading at this sample strain (fraction, 0 < max_strain <= 10); None
        loads to 100x the strain of the first break predicted by the initial tangent.
      failure_drop: the sample has failed once the stress falls to this fraction of the peak
        (0 < failure_drop <= 0.99).
      frames: also keep the sample at every point of the curve (``TestResult.frames``: positions
        and bond states, N x dim + 3 M floats a point; what ``to_vtk`` writes as a series). The
        quasi-static solver only.
    """

    solver: str = "quasistatic"
    solver_options: object = None
    max_strain: float | None = None
    failure_drop: float = 0.5
    frames: bool = False

    def __post_init__(self):
        _validate.choice("solver", self.solver, SOLVERS)
        _validate.boolean("frames", self.frames)
        if self.frames and self.solver != "quasistatic":
            raise ValueError("frames needs solver='quasistatic' (the dynamics solver keeps no states between steps)")
        _validate.positive("failure_drop", self.failure_drop, upper=0.99)
        if self.max_strain is not None:
            _validate.positive("max_strain", self.max_strain, upper=10.0)
        if self.solver_options is not None:
            from coatjax.solvers.quasistatic import QuasiStatic

            wanted = QuasiStatic if self.solver == "quasistatic" else _dynamics_options()
            if not isinstance(self.solver_options, wanted):
                raise ValueError(f"solver_options must be a {wanted.__module__}.{wanted.__name__} for "
                                 f"solver={self.solver!r} (or None for its defaults), got "
                                 f"{type(self.solver_options).__name__}")


def _dynamics_options():
    from coatjax.solvers.dynamics import Dynamics

    return Dynamics


MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(BondModel))
CONTROL_FIELDS = tuple(f.name for f in dataclasses.fields(LoadControl))


def configure(model=None, control=None, **options):
    """``(BondModel, LoadControl)`` from whole configurations and single fields: each keyword
    is a field of one of them and replaces that field (a ``ValueError`` names any other).
    ``None`` values of ``rn`` and ``rb`` mean "as in ``model``"."""
    if model is not None and not isinstance(model, BondModel):
        raise ValueError(f"model must be a coatjax.BondModel, got {type(model).__name__}")
    if control is not None and not isinstance(control, LoadControl):
        raise ValueError(f"control must be a coatjax.LoadControl, got {type(control).__name__}")
    unknown = sorted(set(options) - set(MODEL_FIELDS) - set(CONTROL_FIELDS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; allowed: {sorted(MODEL_FIELDS + CONTROL_FIELDS)}")
    for name in ("rn", "rb"):
        if name in options and options[name] is None:
            del options[name]
    model_kw = {k: v for k, v in options.items() if k in MODEL_FIELDS}
    control_kw = {k: v for k, v in options.items() if k in CONTROL_FIELDS}
    model = dataclasses.replace(model, **model_kw) if model is not None else BondModel(**model_kw)
    control = dataclasses.replace(control, **control_kw) if control is not None else LoadControl(**control_kw)
    if model.smooth is not None and control.solver != "quasistatic":
        raise ValueError("smooth requires solver='quasistatic'")
    return model, control
