"""Summary figures of a stress-strain curve: modulus, maximum stress, strain at failure.

``modulus`` is not fitted to the curve: bonds at gaps near 0.005 radii turn nonlinear at sample
strains near 1e-5, so any visible stretch of the curve is already softer than the initial slope.
The quasi-static solver gives the exact initial tangent ``d stress / d strain`` at zero load from
one linear solve (``solvers.newton.linear_response``), and that is the modulus.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import smooth
from coatjax.scene import bucket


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

    The curve is padded at its end to a length that nearby ``K`` share (``scene.bucket``), its
    last point repeated and masked out, and evaluated by one compiled program per padded length:
    every run of a fit ends at a curve length of its own, and a program per exact length would
    be compiled anew for nearly every run.
    """
    k = len(strain)
    pad = bucket(k)[0] - k
    edge = lambda a: np.pad(np.asarray(a, dtype=float), [(0, pad)] + [(0, 0)] * (np.ndim(a) - 1), mode="edge")
    value, derivative = _smooth_figures(edge(strain), edge(stress), edge(dstrain), edge(dstress),
                                        np.arange(k + pad) < k, float(width), float(failure_drop))
    return (float(value[0]), float(value[1])), np.asarray(derivative)


@jax.jit
def _smooth_figures(e, s, de, ds, mask, width, failure_drop):
    """Figures and their (2, P) derivatives of a padded curve (``smooth_figures``)."""
    def figures(e, s):
        return jnp.stack([smooth.soft_max(s, width, mask), smooth.soft_failure_strain(e, s, failure_drop, width, mask)])

    jvp = lambda de_, ds_: jax.jvp(figures, (e, s), (de_, ds_))[1]
    return figures(e, s), jax.vmap(jvp, in_axes=1, out_axes=1)(de, ds)
