"""Summary figures of a stress-strain curve: modulus, maximum stress, strain at failure.

``modulus`` is not fitted to the curve: bonds at gaps near 0.005 radii turn nonlinear at sample
strains near 1e-5, so any visible stretch of the curve is already softer than the initial slope.
The quasi-static solver gives the exact initial tangent ``d stress / d strain`` at zero load from
one linear solve (``solvers.newton.linear_response``), and that is the modulus.
"""
from __future__ import annotations

import numpy as np


def max_stress(stress) -> float:
    """The peak of the curve (MPa); the curve's points are equilibria just before each break."""
    return float(np.max(stress)) if len(stress) else 0.0


def strain_at_failure(strain, stress, failure_drop: float = 0.5):
    """Strain at which the sample has failed, and whether it did.

    Failure is the first equilibrium after the peak at which the stress has fallen to
    ``failure_drop`` (default one half) of the peak or below; with displacement control this is
    the load step whose breakage cascade took the load away. Returns ``(strain, failed)``; if
    the curve never drops that far, the last strain reached and ``False``.
    """
    strain, stress = np.asarray(strain), np.asarray(stress)
    peak_at = int(np.argmax(stress))
    below = np.nonzero(stress[peak_at:] <= failure_drop * stress[peak_at])[0]
    if below.size == 0:
        return float(strain[-1]), False
    return float(strain[peak_at + below[0]]), True


FIGURES = ("modulus", "max_stress", "strain_at_failure")


def smooth_figures(strain, stress, dstrain, dstress, width, failure_drop=0.5):
    """The smooth model's peak stress and failure strain (``smooth.soft_max``,
    ``smooth.soft_failure_strain``) and their derivatives.

    ``dstrain``, ``dstress``: (K, P) derivatives of the curve's points to ``P`` parameters.
    Returns ``((max_stress, strain_at_failure), (2, P) derivatives)``.
    """
    import jax
    import jax.numpy as jnp

    from coatjax import smooth

    def figures(e, s):
        return jnp.stack([smooth.soft_max(s, width), smooth.soft_failure_strain(e, s, failure_drop, width)])

    e, s = jnp.asarray(strain, dtype=float), jnp.asarray(stress, dtype=float)
    jvp = lambda de, ds: jax.jvp(figures, (e, s), (de, ds))[1]
    derivative = jax.vmap(jvp, in_axes=1, out_axes=1)(jnp.asarray(dstrain, dtype=float), jnp.asarray(dstress, dtype=float))
    value = figures(e, s)
    return (float(value[0]), float(value[1])), np.asarray(derivative)
