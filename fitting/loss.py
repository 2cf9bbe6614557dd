"""The fitting loss: weighted residuals of the model's figures against the targets.

``r_i = (prediction_i - value_i) / sigma_i`` and ``loss = sum r_i^2 / 2``. Predictions come from
``cj.tension``/``cj.bending`` with ``smooth=``; their Jacobian to ``(A, B, rn)`` comes from the
same run (``jax.jacfwd`` through ``coatjax.gradients``: one simulation per test and evaluation).
With ``smooth=None`` the predictions are the hard model's and no Jacobian is formed (``calibrate``
then takes the Jacobian from a smooth run: ``residuals="hard"``).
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
    ``targets.QUANTITIES``, jacobian (3, 3) to ``(A, B, rn)`` (None for the hard model,
    ``smooth=None``), and whether the sample failed within the run."""
    run = cj.tension if test == "tension" else cj.bending
    if smooth is None:
        res = run(packing, cj.Binder(params["A"], params["B"], stf), rn=params["rn"], rb=rb, **options)
        return np.array([getattr(res, q) for q in QUANTITIES]), None, bool(res.failed)

    def figures(A, B, rn):
        res = run(packing, cj.Binder(A, B, stf), rn=rn, rb=rb, smooth=smooth, **options)
        out = jnp.stack([getattr(res, q) for q in QUANTITIES])
        return out, (out, res.failed)

    args = tuple(jnp.float64(params[n]) for n in NAMES)
    jac, (value, failed) = jax.jacfwd(figures, argnums=(0, 1, 2), has_aux=True)(*args)
    return np.asarray(value), np.stack([np.asarray(j) for j in jac], axis=1), bool(failed)


def residuals(targets, packing, space, z, *, stf, smooth=0.05, **options):
    """``(r, J, n)``: weighted residuals (T,), their Jacobian (T, len(z)) to the parameters (not
    to ``z``; None with ``smooth=None``) and the number of simulations run: one per blend and test.

    ``space`` is the ``parameters.Space``, ``stf`` a mapping from blend to strain to failure.
    """
    r, J = np.zeros(len(targets)), np.zeros((len(targets), len(z)))
    runs = sorted({(t.blend, t.test) for t in targets})
    for blend, test in runs:
        params = space.blend_params(z, blend)
        value, jac, failed = simulate(test, packing, params, stf=stf[blend], smooth=smooth, **options)
        mine = [k for k, t in enumerate(targets) if (t.blend, t.test) == (blend, test)]
        if not failed and any(targets[k].quantity == "strain_at_failure" for k in mine):
            warnings.warn(f"the {test} run of {blend or 'the blend'} at {params} did not fail: its strain_at_failure "
                          "is only where loading stopped (raise max_strain)", RuntimeWarning, stacklevel=3)
        for k in mine:
            q = QUANTITIES.index(targets[k].quantity)
            r[k] = (value[q] - targets[k].value) / targets[k].sigma
            if jac is not None:
                J[k, space.columns(blend)] = jac[q] / targets[k].sigma
    return r, None if smooth is None else J, len(runs)
