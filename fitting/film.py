"""Eq. (1) fitted to a binder film's own tensile figures (Table 1).

A film is the bridge material alone: ``sigma(eps) = A (1 - exp(-B eps))`` up to its strain to
failure ``stf``. Its modulus is ``A B`` and its maximum stress ``A (1 - exp(-B stf))``.
``fit_film`` finds ``A, B`` from a measured modulus and maximum stress by Gauss-Newton in
``(log A, log B)``; Table 1 sets ``A`` to the maximum stress and ``B = E / A``, which is this fit
wherever ``B stf`` is large (the curve has saturated before the film breaks).
"""
from __future__ import annotations

import numpy as np


def film_figures(A, B, stf):
    """(modulus, max_stress) of a film obeying eq. (1) to ``stf``."""
    return np.array([A * B, A * -np.expm1(-B * stf)])


def fit_film(modulus, max_stress, stf, *, iterations=50):
    """``(A, B)`` of eq. (1) reproducing a film's ``modulus`` and ``max_stress`` (MPa) at ``stf``."""
    if not (modulus > 0 and max_stress > 0 and stf > 0):
        raise ValueError("modulus, max_stress and stf must be > 0")
    if max_stress >= modulus * stf:
        raise ValueError(f"max_stress must be below modulus * stf = {modulus * stf:.4g} (eq. 1 is concave)")
    y = np.log([modulus, max_stress])
    z = np.log([max_stress, modulus / max_stress])  # start from Table 1's own reading
    for _ in range(iterations):
        A, B = np.exp(z)
        saturation = -np.expm1(-B * stf)
        f = np.log([A * B, A * saturation])
        # d log(figures) / d (log A, log B)
        J = np.array([[1.0, 1.0], [1.0, B * stf * np.exp(-B * stf) / saturation]])
        step = np.linalg.solve(J, y - f)
        z = z + step
        if np.abs(step).max() < 1e-14:
            break
    return tuple(float(v) for v in np.exp(z))
