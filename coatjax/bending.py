"""Three-point bending: a pull-up zone in the middle, one-sided supports at the ends.

The particles with ``|x - box_x/2| < zone/2`` are displaced by ``D`` in +y (their other
components held). The particles with ``x < support`` or ``x > box_x - support`` may slide in x
(and z) and move down, but not up. Eq. (2) and (3) of the reference paper give

    stress = 3 P L / (2 b d^2),    strain = 6 D d / L^2,

with ``P`` the load on the pull-up zone, ``L`` the distance between the supports' centres
(``box_x - support``), ``d = box_y`` and ``b = box_z`` (3D) or one mean diameter (2D).
"""
from __future__ import annotations

import numpy as np

from coatjax import _validate
from coatjax.loading import Setup, run_test, width_period
from coatjax.model import configure

# Widths of each end support and of the pull-up zone (packing length units).
SUPPORT, ZONE = 5.0, 20.0


def bending_setup(x, radii, box, support: float, zone: float, *, periodic_width: bool = False) -> Setup:
    """Boundary conditions of the three-point bending test on a packing (positions ``x``), with a
    periodic width or not (``loading.width_period``)."""
    _validate.positive("support", support, upper=float(box[0]) / 4)
    _validate.positive("zone", zone, upper=float(box[0]) / 2)
    period = width_period(box, periodic_width)
    pull = np.abs(x[:, 0] - box[0] / 2) < zone / 2
    ends = (x[:, 0] < support) | (x[:, 0] > box[0] - support)
    if not pull.any():
        raise ValueError(f"zone={zone} holds no particle; it must be wider than the particle spacing")
    if not ends.any():
        raise ValueError(f"support={support} holds no particle; it must be wider than the particle spacing")
    if box[0] - support - zone < 4.0 * radii.mean():
        raise ValueError(f"the sample (box_x={box[0]:g}) is too short for support={support} and zone={zone}: "
                         "leave at least two diameters between the zones")
    prescribed = np.zeros(x.shape, bool)
    prescribed[pull] = True
    drive = np.zeros(x.shape)
    drive[pull, 1] = 1.0
    dim = x.shape[1]
    span, d = float(box[0] - support), float(box[1])
    b = float(box[2]) if dim == 3 else 2.0 * float(radii.mean())
    return Setup(prescribed=prescribed, drive=drive, support=ends & ~pull,
                 strain_per_u=6.0 * d / span**2, stress_per_load=3.0 * span / (2.0 * b * d**2), period=period,
                 geometry=dict(span=span, thickness=d, width=b, support=float(support), zone=float(zone),
                               periodic_width=bool(periodic_width),
                               pulled_particles=int(pull.sum()), supported_particles=int(ends.sum())))


def bending(packing, binder, rn=None, rb=None, *, support=SUPPORT, zone=ZONE, periodic_width=False, model=None,
            control=None, progress=False, **options):
    """Three-point bending test of a coating layer to failure.

    Arguments as for ``tension``, except: ``support`` is the width of each end zone and ``zone``
    the width of the pull-up zone (20 radii, as in the paper), both in the packing's length unit;
    ``periodic_width`` as for ``tension`` (the supports and the zone then run across a periodic
    width ``b``).
    ``contact`` is on by default since the side opposite the tensile face is compressed.

    Returns:
      ``TestResult``: flexural ``strain`` (eq. 3) and ``stress`` (eq. 2, MPa), ``modulus`` (the exact
      initial slope, ``L^3 (dP/dD) / (4 b d^3)``), ``max_stress``, ``strain_at_failure``.
    """
    _validate.positive("support", support)
    _validate.positive("zone", zone)
    _validate.boolean("periodic_width", periodic_width)
    model, control = configure(model, control, rn=rn, rb=rb, **options)
    return run_test("bending",
                    lambda x, r, box: bending_setup(x, r, box, support, zone, periodic_width=periodic_width),
                    packing, binder, model, control,
                    extra_options=dict(support=float(support), zone=float(zone), periodic_width=bool(periodic_width)),
                    progress=progress)
