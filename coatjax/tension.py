"""Uniaxial tension: one grip held, the other pulled along x.

The particles with ``x < grip`` are held fixed; those with ``x > box_x - grip`` are displaced by
``u`` in +x (their other components held). Stress is the x-force the moving grip needs,
divided by ``box_y * box_z`` (3D) or ``box_y`` times one mean diameter (2D: a monolayer one
particle deep). Strain is ``u / L`` with the gauge length ``L`` the initial x-distance between
the innermost particle centres of the two grips.
"""
from __future__ import annotations

import numpy as np

from coatjax import _validate
from coatjax.loading import Setup, run_test


def tension_setup(x, radii, box, grip: float) -> Setup:
    """Boundary conditions of the tension test on a packing (positions ``x``)."""
    _validate.positive("grip", grip, upper=float(box[0]) / 2)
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
                 strain_per_u=1.0 / gauge, stress_per_load=1.0 / area,
                 geometry=dict(gauge_length=gauge, cross_section=area, grip=float(grip),
                               fixed_particles=int(left.sum()), moving_particles=int(right.sum())))


def tension(packing, binder, rn=1.0, rb=1.0, *, grip=5.0, C=None, contact=True, compression="bridge",
            strain="gap", solver="quasistatic", solver_options=None, max_strain=None, failure_drop=0.5,
            progress=False, smooth=None):
    """Uniaxial tension test of a coating layer to failure.

    Args:
      packing: a ``Packing`` (lengths in its own unit; x is the tension axis).
      binder: a ``Binder`` (A in MPa, B, stf as a fraction).
      rn: bond criterion: pairs with initial surface gap below ``rn`` mean radii are bonded.
      rb: bridge radius in mean radii (the bridge area is ``pi (rb r_mean)^2``).
      grip: width of each grip zone, in the packing's length unit.
      C: overlap stiffness in MPa * length^2 (force at an overlap of one mean radius); default
        ``1e3 * A * B * pi Rb^2``. With ``compression="literal"`` the paper's ``F = C eps``.
      contact: whether overlapping surfaces repel (a fixed candidate list, no search during the
        run). ``False`` leaves the contact term out of the compiled program; do so only where
        nothing overlaps before failure: a warning says if something did. In 3D tension, damaged
        regions rearrange and broken neighbours do overlap, so the default is on.
      compression: ``"bridge"`` (default) or ``"literal"``, see ``scene.Structure``.
      strain: ``"gap"`` (default) or ``"center"``, see ``bonds.bond_strain``.
      solver: ``"quasistatic"`` (default) or ``"dynamics"``; ``solver_options`` a
        ``QuasiStatic`` or ``Dynamics`` (default: theirs; with ``smooth``, ``quasistatic.SMOOTH``).
      max_strain: stop loading at this sample strain (default: 100x the strain of the first break
        predicted by the initial tangent).
      failure_drop: the sample has failed once stress falls to this fraction of the peak.
      progress: show a progress bar.
      smooth: None (default) for the hard model; a relative width in (0, 0.5] for the smooth
        surrogate model (``coatjax.smooth``: bond weight, bridge survival, soft peak and failure
        strain), which ``jax.grad`` differentiates with respect to the ``Binder``'s fields, ``rn``
        and ``rb`` passed as JAX values (``coatjax.gradients``).

    Returns:
      ``TestResult`` with ``strain``, ``stress`` (MPa), ``modulus`` (MPa, the exact initial tangent),
      ``max_stress`` (MPa, the peak), ``strain_at_failure`` (fraction), ``to_dict()``.
    """
    return run_test("tension", lambda x, r, box: tension_setup(x, r, box, grip), packing, binder, rn=rn, rb=rb,
                    C=C, contact=contact, compression=compression, strain=strain, solver=solver,
                    solver_options=solver_options, max_strain=max_strain, progress=progress,
                    failure_drop=failure_drop, extra_options=dict(grip=float(grip)), smooth=smooth)
