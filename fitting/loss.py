"""The fitting loss: weighted residuals of the smooth model's figures against the targets.

``r_i = (prediction_i - value_i) / sigma_i`` and ``loss = sum r_i^2 / 2``. Predictions come from
``cj.tension``/``cj.bending`` with ``smooth=``; their Jacobian to ``(A, B, rn)`` comes from the
same run (``jax.jacfwd`` through ``coatjax.gradients``: one simulation per test and evaluation).
"""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

import coatjax as cj
from fitting.parameters import NAMES
from fitting.targets import QUANTITIES


def simulate(test, packing, params, *, stf, rb=1.0, smooth=0.05, **options):
    """``(figures, jacobian, failed)`` of one virtual test: figures (3,) in the order of
    ``targets.QUANTITIES``, jacobian (3, 3) to ``(A, B, rn)``, and whether the sample failed
    within the run."""
    run = cj.tension if test == "tension" else cj.bending

    def figures(A, B, rn):
        res = run(packing, cj.Binder(A, B, stf), rn=rn, rb=rb, smooth=smooth, **options)
        out = jnp.stack([getattr(res, q) for q in QUANTITIES])
        return out, (out, res.failed)

    args = tuple(jnp.float64(params[n]) for n in NAMES)
    jac, (value, failed) = jax.jacfwd(figures, argnums=(0, 1, 2), has_aux=True)(*args)
    return np.asarray(value), np.stack([np.asarray(j) for j in jac], axis=1), bool(failed)


def residuals(targets, packing, params, *, stf, **options):
    """``(r, J)``: weighted residuals (T,) and their Jacobian (T, 3) to ``(A, B, rn)``; also the
    number of simulations run."""
    by_test = {}
    for test in sorted({t.test for t in targets}):
        by_test[test] = simulate(test, packing, params, stf=stf, **options)
        if not by_test[test][2] and any(t.test == test and t.quantity == "strain_at_failure" for t in targets):
            warnings.warn(f"the {test} run at {params} did not fail: its strain_at_failure is only where loading "
                          "stopped (raise max_strain)", RuntimeWarning, stacklevel=3)
    r = np.array([(by_test[t.test][0][QUANTITIES.index(t.quantity)] - t.value) / t.sigma for t in targets])
    J = np.array([by_test[t.test][1][QUANTITIES.index(t.quantity)] / t.sigma for t in targets])
    return r, J, len(by_test)
