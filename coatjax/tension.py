"""Uniaxial tension: one grip held, the other pulled along x.

The particles with ``x < grip`` are held fixed; those with ``x > box_x - grip`` are displaced by
``u`` in +x (their other components held). Stress is the x-force the moving grip needs,
divided by ``box_y * box_z`` (3D) or ``box_y`` times one mean diameter (2D: a monolayer one
particle deep). With ``periodic_width`` the width ``box_z`` is one period of a wider layer.
Strain is ``u / L`` with the gauge length ``L`` the initial x-distance between the innermost
particle centres of the two grips.
"""
from __future__ import annotations

import numpy as np

from coatjax import _validate
from coatjax.loading import Setup, run_test, width_period
from coatjax.model import configure

# Width of each grip zone (packing length units).
GRIP = 5.0


def tension_setup(x, radii, box, grip: float, *, periodic_width: bool = False) -> Setup:
    """Boundary conditions of the tension test on a packing (positions ``x``), with a periodic
    width or not (``loading.width_period``)."""
    _validate.positive("grip", grip, upper=float(box[0]) / 2)
    period = width_period(box, periodic_width)
    left, right = x[:, 0] < grip, x[:, 0] > box[0] - grip
    if not left.any() or not right.any() or (left & right).any():
        raise ValueError(f"grip={grip} must leave particles in both grips and a gauge between them; "
                         f"allowed range: a few radii up to well below box_x/2 = {box[0] / 2:g}")
    gauge = float(x[right, 0].min() - x[left, 0].max())
    if gauge < 4.0 * radii.mean():
        raise ValueError(f"the sample (box_x={box[0]:g}) is too short for grip={grip}: the gauge length "
                         f"{gauge:.3g} must be at least two mean diameters; use a smaller grip or a longer sample")
    prescribed = np.zeros(x.shape, bool)
    prescribed[left | right] = True
    drive = np.zeros(x.shape)
    drive[right, 0] = 1.0
    dim = x.shape[1]
    depth = float(box[2]) if dim == 3 else 2.0 * float(radii.mean())
    area = float(box[1]) * depth
    return Setup(prescribed=prescribed, drive=drive, support=np.zeros(x.shape[0], bool),
                 strain_per_u=1.0 / gauge, stress_per_load=1.0 / area, period=period,
                 geometry=dict(gauge_length=gauge, cross_section=area, grip=float(grip),
                               periodic_width=bool(periodic_width),
                               fixed_particles=int(left.sum()), moving_particles=int(right.sum())))


def tension(packing, binder, rn=None, rb=None, *, grip=GRIP, periodic_width=False, model=None, control=None,
            progress=False, **options):
    """Uniaxial tension test of a coating layer to failure.

    Args:
      packing: a ``Packing`` (lengths in its own unit; x is the tension axis).
      binder: a ``Binder`` (A in MPa, B, stf as a fraction).
      rn: bond criterion in mean radii (``BondModel.rn``; default 1.0, or ``model``'s).
      rb: bridge radius in mean radii (``BondModel.rb``; default 1.0, or ``model``'s).
      grip: width of each grip zone, in the packing's length unit.
      periodic_width: treat the width (z, 3D only) as periodic with length ``box_z``: bonds join
        the particles across the two side faces, so the sample stands for a strip of an
        infinitely wide layer held at its width (plane strain along z), not a bar with two free
        side faces. The packing must be periodic along z (``coatjax.pack``'s are), and ``box_z``
        at least twice the pair search's reach: ``rn`` at most ``scene.widest_rn`` (for equal
        spheres ``box_z >= 2 (2 + rn)`` mean radii, ``rn (1 + smooth)`` with ``smooth``).
      model: a ``BondModel`` (bridges and contacts); default ``BondModel()``.
      control: a ``LoadControl`` (solver, its options, ``max_strain``, ``failure_drop``).
      progress: show a progress bar.
      options: any field of ``BondModel`` (``C``, ``contact``, ``compression``, ``strain``,
        ``smooth``) or ``LoadControl`` (``solver``, ``solver_options``, ``max_strain``,
        ``failure_drop``), replacing that field of ``model`` or ``control``. In 3D tension,
        damaged regions rearrange and broken neighbours overlap, so ``contact`` stays on by default.

    With ``smooth`` (a relative width), ``jax.grad`` differentiates the summary figures with
    respect to the ``Binder``'s fields, ``rn`` and ``rb`` passed as JAX values
    (``coatjax.gradients``).

    Returns:
      ``TestResult`` with ``strain``, ``stress`` (MPa), ``modulus`` (MPa, the exact initial tangent),
      ``max_stress`` (MPa, the peak), ``strain_at_failure`` (fraction), ``to_dict()``.
    """
    _validate.positive("grip", grip)
    _validate.boolean("periodic_width", periodic_width)
    model, control = configure(model, control, rn=rn, rb=rb, **options)
    return run_test("tension", lambda x, r, box: tension_setup(x, r, box, grip, periodic_width=periodic_width),
                    packing, binder, model, control,
                    extra_options=dict(grip=float(grip), periodic_width=bool(periodic_width)), progress=progress)
