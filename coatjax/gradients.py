"""Differentiable virtual tests: ``jax.grad`` (and ``jacfwd``, ``jit``, ``vmap``) through
``tension``/``bending`` with ``smooth=``.

The load path is adaptive and history dependent, so it runs on the host; JAX sees the whole
test as one primitive from ``theta = (A, B, stf, rn, rb)`` to ``(modulus, max_stress,
strain_at_failure)``: a ``jax.pure_callback`` with a custom JVP whose Jacobian the same host run
computes by forward sensitivities (``solvers.sensitivity``). A gradient therefore costs one
forward run with sensitivities, whatever the mode, and nothing of the solver is stored.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from coatjax.summary import FIGURES
from coatjax.solvers.sensitivity import PARAMS


def is_traced(*values) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in values)


def _figures_fn(host):
    """``theta -> (figures..., failed)`` as a JAX function, from ``host(theta, derivatives) ->
    (values, jac)``; ``failed`` (1.0 or 0.0) has a zero derivative."""
    out_shape = jax.ShapeDtypeStruct((len(FIGURES) + 1,), jnp.float64)
    jac_shape = jax.ShapeDtypeStruct((len(FIGURES) + 1, len(PARAMS)), jnp.float64)

    @jax.custom_jvp
    def figures(theta):
        return jax.pure_callback(lambda t: host(t, False)[0], out_shape, theta, vmap_method="sequential")

    @figures.defjvp
    def figures_jvp(primals, tangents):
        (theta,), (dtheta,) = primals, tangents
        value, jac = jax.pure_callback(lambda t: host(t, True), (out_shape, jac_shape), theta,
                                       vmap_method="sequential")
        return value, jac @ dtheta

    return figures


def traced_result(name, rerun, binder, rn, rb):
    """A ``TestResult`` whose summary figures are JAX values of the traced inputs.

    ``rerun(binder, rn, rb, derivatives)`` runs the smooth test at concrete values. ``failed`` is
    a JAX value too (1.0 if the sample failed within the run, else 0.0). The curve, positions and
    diagnostics are left empty: they are not functions JAX can trace.
    """
    from coatjax.binder import Binder
    from coatjax.result import TestResult

    def host(theta, derivatives):
        t = [float(v) for v in np.asarray(theta, dtype=float)]
        res = rerun(Binder(A=t[0], B=t[1], stf=t[2]), t[3], t[4], derivatives)
        value = np.array([getattr(res, q) for q in FIGURES] + [float(res.failed)], dtype=np.float64)
        jac = np.zeros((len(FIGURES) + 1, len(PARAMS)))
        if derivatives:
            jac[:-1] = [[res.info["jacobian"][q][p] for p in PARAMS] for q in FIGURES]
        return value, jac

    theta = jnp.stack([jnp.asarray(v, dtype=jnp.float64) for v in (binder.A, binder.B, binder.stf, rn, rb)])
    modulus, max_stress, strain_at_failure, failed = _figures_fn(host)(theta)
    empty = np.zeros(0)
    return TestResult(test=name, strain=empty, stress=empty, modulus=modulus, max_stress=max_stress,
                      strain_at_failure=strain_at_failure, failed=failed, options={}, run_time=0.0, info={},
                      positions=empty, reference_positions=empty, radii=empty, bonds=empty, alive=empty,
                      bond_strain=empty, bond_force=empty)
