"""The fitting loss: weighted residuals of the model's figures against the targets.

``r_i = (prediction_i - value_i) / sigma_i`` and ``loss = sum r_i^2 / 2``. Predictions come from
``cj.tension``/``cj.bending`` with ``smooth=``; their Jacobian to ``(A, B, rn)`` comes from the
same run (``jax.jacfwd`` through ``coatjax.gradients``: one simulation per test and evaluation).
With ``smooth=None`` the predictions are the hard model's and no Jacobian is formed (``calibrate``
then takes the Jacobian from a smooth run: ``residuals="hard"``).
"""
from __future__ import annotations

import functools
import time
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


def ensemble(packing) -> tuple:
    """``packing`` as a tuple of packings: one ``Packing``, or a non-empty sequence of them (an
    ensemble: realisations of one coating, e.g. ``[cj.pack(2, size, seed=s) for s in range(4)]``),
    all of one dimension."""
    members = (packing,) if isinstance(packing, cj.Packing) else tuple(packing) if packing is not None else ()
    if not members or not all(isinstance(p, cj.Packing) for p in members):
        raise ValueError("packing must be a coatjax.Packing or a non-empty list of them (an ensemble), got "
                         f"{type(packing).__name__}")
    if len({p.dim for p in members}) > 1:
        raise ValueError(f"the packings of an ensemble must share one dimension, got {sorted({p.dim for p in members})}")
    return members


class Schedule:
    """Where an ensemble's members run: here, one after another, or one task each on an
    executor (a ``dask.distributed.Client`` or a ``concurrent.futures`` executor), whichever is
    faster, measured.

    Without an executor every member runs here. With one, the first evaluation of each kind (a
    test at a surrogate width, or the hard model) runs here and the second on the executor, each
    timed; from then on that kind runs wherever its evaluation took less wall time. The answers
    are the same either way (each member is one deterministic run), so the choice only moves
    time. ``choose=False`` sends everything to the executor. On a CPU a vmapped batch of
    different packings is no option: the smooth model's runs are host loops, which ``vmap`` runs
    one after another, and a vmapped hard sweep of 64 different rows has 0.097 times the loop's
    throughput (``sweep_throughput.json``).

    One object serves one fit (``calibrate`` and ``profile_rn`` make it): ``seconds`` holds the
    timed evaluations, ``choice`` where each kind now runs.
    """

    def __init__(self, executor=None, choose=True):
        if executor is not None and not callable(getattr(executor, "submit", None)):
            raise ValueError("executor must be None, a dask.distributed.Client or a concurrent.futures executor (an "
                             f"object with submit), got {type(executor).__name__}")
        self.executor, self.choose = executor, bool(choose)
        self.seconds: dict = {}
        self.choice: dict = {}

    def map(self, kind, fn, members):
        """``[fn(m) for m in members]``, here or on the executor as ``kind`` is scheduled."""
        if self.executor is None:
            return [fn(m) for m in members]
        place = self.choice.get(kind)
        if place is None:  # still measuring: here first, then there, then the faster
            timed = self.seconds.setdefault(kind, {})
            place = "executor" if "here" in timed or not self.choose else "here"
        t0 = time.perf_counter()
        if place == "here":
            out = [fn(m) for m in members]
        else:
            out = [f.result() for f in [self.executor.submit(fn, m) for m in members]]
        if kind not in self.choice:
            self.seconds[kind][place] = time.perf_counter() - t0
            timed = self.seconds[kind]
            if not self.choose:
                self.choice[kind] = "executor"
            elif len(timed) == 2:
                self.choice[kind] = min(timed, key=timed.get)
        return out

    def summary(self) -> dict:
        """Per kind, where it ran and the measured seconds of one evaluation in each place."""
        return {kind: dict(ran=self.choice.get(kind, "here"), seconds=dict(self.seconds.get(kind, {})))
                for kind in self.seconds}


def schedule(executor) -> Schedule:
    """``executor`` as a ``Schedule`` (one already is one; None runs everything here)."""
    return executor if isinstance(executor, Schedule) else Schedule(executor)


def ensemble_figures(test, packings, params, *, stf, smooth=0.05, executor=None, **options):
    """``(figures, jacobian, spread, failed)`` of one virtual test over an ensemble of packings:
    the mean of each figure (3,), the mean of their Jacobians (3, 3; None for the hard model),
    the standard error of each mean (3,), ``std / sqrt(n)`` with ``n - 1`` degrees of freedom
    (0 for one packing), and whether every sample failed.

    ``executor``: None runs the members here, one after another; a ``Schedule``, or an executor
    (``dask.distributed.Client``, ``concurrent.futures``) that one is made of, runs them here or
    as one task each, whichever it measures to be faster."""
    run = functools.partial(_member, test, params=params, stf=stf, smooth=smooth, **options)
    kind = f"{test}, " + ("hard model" if smooth is None else f"smooth {smooth:g}")
    runs = schedule(executor).map(kind, run, packings)
    values = np.array([v for v, _, _ in runs])
    n = len(runs)
    spread = values.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(values.shape[1])
    jac = None if smooth is None else np.mean([j for _, j, _ in runs], axis=0)
    return values.mean(axis=0), jac, spread, all(f for _, _, f in runs)


def _member(test, packing, *, params, stf, smooth, **options):
    return simulate(test, packing, params, stf=stf, smooth=smooth, **options)


def predict(targets, packing, space, z, *, stf, smooth=0.05, **options):
    """``(prediction, jacobian, spread, n)`` of every target at ``z``: the ensemble mean of its
    figure (T,), the Jacobian of that mean to the parameters (T, len(z); None with
    ``smooth=None``), its standard error over the ensemble (T,), and the sample-runs made (one
    per packing, blend and test). ``packing``: one or a list (``ensemble``); ``options`` go to
    ``ensemble_figures`` (``executor=``) and on to the test."""
    packings = ensemble(packing)
    prediction, spread = np.zeros(len(targets)), np.zeros(len(targets))
    J = np.zeros((len(targets), len(z)))
    runs = sorted({(t.blend, t.test) for t in targets})
    for blend, test in runs:
        params = space.blend_params(z, blend)
        value, jac, sem, failed = ensemble_figures(test, packings, params, stf=stf[blend], smooth=smooth, **options)
        mine = [k for k, t in enumerate(targets) if (t.blend, t.test) == (blend, test)]
        if not failed and any(targets[k].quantity == "strain_at_failure" for k in mine):
            warnings.warn(f"the {test} run of {blend or 'the blend'} at {params} did not fail: its strain_at_failure "
                          "is only where loading stopped (raise max_strain)", RuntimeWarning, stacklevel=4)
        for k in mine:
            q = QUANTITIES.index(targets[k].quantity)
            prediction[k], spread[k] = value[q], sem[q]
            if jac is not None:
                J[k, space.columns(blend)] = jac[q]
    return prediction, None if smooth is None else J, spread, len(runs) * len(packings)


def sigmas(targets, spread=None) -> np.ndarray:
    """The residuals' scale (T,): each target's sigma, with the ensemble's standard error
    ``spread`` added in quadrature, ``sqrt(sigma^2 + spread^2)``: the measurement's uncertainty
    and that of the model's ensemble mean."""
    sigma = np.array([t.sigma for t in targets], dtype=float)
    return sigma if spread is None else np.sqrt(sigma**2 + np.asarray(spread, dtype=float) ** 2)


def residuals(targets, packing, space, z, *, stf, smooth=0.05, spread=None, **options):
    """``(r, J, n)``: weighted residuals (T,), ``r = (prediction - value) / sigmas(targets,
    spread)``, their Jacobian (T, len(z)) to the parameters (not to ``z``; None with
    ``smooth=None``) and the sample-runs made (``predict``).

    ``space`` is the ``parameters.Space``, ``stf`` a mapping from blend to strain to failure,
    ``spread`` the standard errors added to the sigmas (None: the targets' own sigmas).
    """
    prediction, J, _, n = predict(targets, packing, space, z, stf=stf, smooth=smooth, **options)
    scale = sigmas(targets, spread)
    value = np.array([t.value for t in targets], dtype=float)
    return (prediction - value) / scale, None if J is None else J / scale[:, None], n
