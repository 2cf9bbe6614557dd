"""Smooth surrogates of the hard model, for gradients: bond weight, bridge survival, summary figures.

The hard model has three places where a result jumps with a parameter: the bond criterion
``h0 < rn`` (a pair is bonded or not), bond failure (a bridge carries its full force until
``eps > stf``, then none), and the summary figures read off a sampled curve (max, first crossing).
Each gets a surrogate with one relative width ``w`` (the ``smooth=`` option) that is the hard
model as ``w -> 0``:

- ``bond_weight``: a bridge's weight falls from 1 to 0 across ``h0 in [rn (1 - w), rn (1 + w)]``
  (a C2 quintic step, so pairs farther than ``rn (1 + w)`` are exactly absent).
- ``survival``: the fraction of a bridge's cross-section still intact after it has been
  strained to ``kappa`` (its history maximum, so a broken bridge stays broken). Derivation: let
  the local strain across the bridge vary parabolically with the radial position ``rho = r/Rb``,
  highest on the axis (the thin middle of a meniscus-shaped bridge), ``eps_local = eps (1 + w -
  2 w rho^2)``; its area mean is ``eps``. Binder fails where ``eps_local > stf``, i.e. for
  ``rho^2 < (1 + w - stf/eps) / (2 w)``: the bridge fails from the middle outwards, and since the
  area fraction inside ``rho`` is ``rho^2``, the failed fraction is
  ``phi = clip((1 + w - stf/kappa) / (2 w), 0, 1)``, ``survival = 1 - phi``. It is exactly 1 up
  to ``kappa = stf/(1 + w)`` (so the modulus is the hard model's) and exactly 0 beyond
  ``stf/(1 - w)``. The intact annulus is taken to carry eq. (1) at the bridge's mean strain.
- ``soft_max`` and ``soft_failure_strain``: the curve's peak as a softmax-weighted mean with
  temperature ``w * peak / 20``, and the failure strain as the integral of a soft indicator "some
  later point is still above ``drop * peak``" of the same width in stress. (A temperature of
  ``w * peak`` itself would average over the whole sawtooth of a breaking network: 16 % low at
  ``w = 0.1`` on a 2D 40x10 sample.)

``damage_energy`` is the energy of a bridge with survival: an incremental potential at fixed
history ``kappa`` whose derivative is the force ``s(max(kappa, eps)) F(eps)`` (eq. 1 times the
surviving fraction), so the Newton solver minimises it like any other energy.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import bonds as bonds_lib

_EULER_GAMMA = 0.5772156649015329


def quintic_step(t):
    """``0`` for ``t <= 0``, ``1`` for ``t >= 1``, ``6t^5 - 15t^4 + 10t^3`` between (C2)."""
    t = jnp.clip(t, 0.0, 1.0)
    return t**3 * (10.0 + t * (-15.0 + 6.0 * t))


def bond_weight(h0, rn_gap, width):
    """Weight of the pair with initial gap ``h0`` under the smooth criterion ``h0 < rn_gap``.

    ``1 - quintic_step((h0 - rn_gap (1 - width)) / (2 width rn_gap))``: 1 below ``rn_gap (1 -
    width)``, 0 above ``rn_gap (1 + width)`` (lengths; ``width`` relative to ``rn_gap``).
    """
    return 1.0 - quintic_step((h0 - rn_gap * (1.0 - width)) / (2.0 * width * rn_gap))


def survival(kappa, stf, width):
    """Intact area fraction of a bridge strained at most to ``kappa`` (module docstring)."""
    onset = stf / (1.0 + width)
    safe = jnp.where(kappa > onset, kappa, onset)  # where, not maximum: no split derivative at a tie
    # Exactly 1 below the onset: ``1 + w - stf / onset`` is 0 only up to round-off, which would make
    # the modulus depend on stf by an ulp (and differently for arrays of other lengths).
    return jnp.where(kappa > onset, 1.0 - jnp.clip((1.0 + width - stf / safe) / (2.0 * width), 0.0, 1.0), 1.0)


@jax.custom_jvp
def _ein(z):
    """``Ein(z) = integral_0^z (1 - exp(-t)) / t dt`` for ``z > 0``.

    Its power series ``sum_k (-1)^(k+1) z^k / (k k!)`` for ``z <= 2``; beyond, ``gamma + ln z +
    E1(z)`` with ``E1`` from its continued fraction ``exp(-z) / (z + 1 - 1/(z + 3 - 4/(z + 5 -
    ...)))`` (60 levels: round-off accuracy for ``z >= 2``). The derivative is exact (custom JVP).
    """
    small = jnp.minimum(z, 2.0)
    term, series = small, small
    for k in range(2, 40):
        term = -term * small * (k - 1) / (k * k)
        series = series + term
    large = jnp.maximum(z, 2.0)
    fraction = large + 121.0
    for k in range(60, 0, -1):
        fraction = large + 2.0 * k - 1.0 - k * k / fraction
    e1 = jnp.exp(-large) / fraction
    return jnp.where(z <= 2.0, series, _EULER_GAMMA + jnp.log(large) + e1)


@_ein.defjvp
def _ein_jvp(primals, tangents):
    (z,), (dz,) = primals, tangents
    safe = jnp.where(z > 0, z, 1.0)
    return _ein(z), jnp.where(z > 0, -jnp.expm1(-safe) / safe, 1.0) * dz


def _damage_primitive(e, A, B, stf, width):
    """``G(e) = integral_0^e s(t) f(t) dt`` per unit area and rest length, for ``e >= 0``, where
    ``f = A (1 - exp(-B t))`` and ``s`` is ``survival`` as a function of the current strain.

    Below ``a = stf/(1+w)``: ``s = 1`` and ``G = A Psi(e)``, ``Psi(e) = e + expm1(-B e)/B``.
    On the ramp ``s = (stf/t - (1 - w)) / (2w)``, whose product with ``f`` integrates in closed
    form: ``(A/2w) [stf (Ein(B e) - Ein(B a)) - (1 - w)(Psi(e) - Psi(a))]``. Beyond ``b =
    stf/(1-w)`` nothing is left and ``G`` stays at ``G(b)``.
    """
    a, b = stf / (1.0 + width), stf / (1.0 - width)
    psi = lambda t: bonds_lib._tension_potential(B * t) / B
    below = A * psi(jnp.where(e < a, e, a))  # where, not minimum: no split derivative at a tie
    ramp_end = jnp.clip(e, a, b)
    ramp = (A / (2.0 * width)) * (stf * (_ein(B * ramp_end) - _ein(B * a)) - (1.0 - width) * (psi(ramp_end) - psi(a)))
    return below + jnp.where(e > a, ramp, 0.0)


def damage_energy(eps, kappa, L0, A, B, stf, area, width):
    """Energy (MPa * length^3) of a bridge with survival, at strain ``eps`` and history ``kappa``.

    ``U = L0 area [s(kappa) Phi(min(eps, kappa)) + G(max(eps, kappa)) - G(kappa)]`` with ``Phi``
    the intact bridge's energy density (``bonds.bond_energy``, compression branch included) and
    ``G`` the primitive of ``s f``: ``dU/dh = s(max(eps, kappa)) F(eps)``, continuous at
    ``eps = kappa``. ``kappa >= 0`` (a history maximum that starts at 0).
    """
    # where, not minimum/maximum: at eps == kappa (every bond at the start, kappa = 0) those
    # split the derivative between the branches and would quarter the initial stiffness.
    loading = eps > kappa
    intact = bonds_lib.bond_energy(jnp.where(loading, kappa, eps), 1.0, A, B, 1.0)
    on_top = jnp.where(loading, _damage_primitive(jnp.where(loading, eps, kappa), A, B, stf, width)
                       - _damage_primitive(kappa, A, B, stf, width), 0.0)
    return L0 * area * (survival(kappa, stf, width) * intact + on_top)


FIGURE_SOFTNESS = 1.0 / 20.0  # temperature of the soft summary figures, in units of width * peak


def soft_max(values, width, mask=None):
    """Softmax-weighted mean of ``values`` with temperature ``T = width * max|values| / 20``:
    below the maximum by at most ``T log N`` for ``N`` points (in practice by about ``T``, since
    few points lie near the peak), and the maximum as ``width -> 0``. A curve of zeros gives 0.
    ``mask``: which points belong to the curve (None: all); the others get no weight."""
    top = jnp.max(jnp.abs(values) if mask is None else jnp.where(mask, jnp.abs(values), 0.0))
    scale = FIGURE_SOFTNESS * width * jnp.where(top > 0, top, 1.0)
    if mask is None:
        return jnp.sum(jax.nn.softmax(values / scale) * values)
    p = jax.nn.softmax(jnp.where(mask, values / scale, -jnp.inf))
    return jnp.sum(jnp.where(mask, p * values, 0.0))


def soft_failure_strain(strain, stress, drop, width, mask=None):
    """``sum_k chi_k (strain_{k+1} - strain_k)`` with ``chi_k = 1 - prod_{j >= k} (1 - S_j)`` and
    ``S_j = sigmoid((stress_j - drop * peak) / (width * peak / 20))``: the soft version of "the
    first point after the last one above ``drop * peak``", which on a curve that falls through
    ``drop * peak`` once after its peak is ``summary.strain_at_failure``. ``mask``: which points
    belong to the curve (the others, at its end and at its last strain, add nothing)."""
    peak = soft_max(stress, width, mask)
    scale = FIGURE_SOFTNESS * width * jnp.where(peak > 0, peak, 1.0)  # a curve that never pulls: no NaN
    t = (stress - drop * peak) / scale
    # prod_{j >= k} (1 - S_j) in log space (log(1 - sigmoid(t)) = log_sigmoid(-t), stable),
    # accumulated from the end of the curve.
    log_none = jax.nn.log_sigmoid(-t) if mask is None else jnp.where(mask, jax.nn.log_sigmoid(-t), 0.0)
    log_none_later = jnp.cumsum(log_none[::-1])[::-1]
    chi = -jnp.expm1(log_none_later)
    return jnp.sum(chi[:-1] * jnp.diff(strain))


def check_width(smooth):
    """The ``smooth=`` option: None (the hard model) or a relative width in (0, 0.5]."""
    if smooth is None:
        return None
    value = float(smooth)
    if not np.isfinite(value) or not 0.0 < value <= 0.5:
        raise ValueError(f"smooth must be None (the hard model) or a relative width in (0, 0.5], got {smooth!r}")
    return value
