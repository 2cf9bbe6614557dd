"""``calibrate``: fit A, B and rn of the smooth model to measured coating properties.

Targets of several binder blends (``Target.blend``) are fitted at once with one A and B per
blend and one rn shared by all: rn describes the pigment packing and how far binder bridges
reach, which the coating recipe does not change from blend to blend.

The default optimiser is Levenberg-Marquardt on the weighted residuals: every simulation returns
its exact Jacobian (forward sensitivities), so a Gauss-Newton step uses all of it and a fit needs
a handful of simulations. Any optax ``GradientTransformation`` can be passed instead; it then
steps on the loss gradient ``J^T r`` in the unconstrained coordinates (``parameters.Space``).

``residuals="hard"`` fits the hard model instead of its surrogate: the residuals come from hard
runs and only the Jacobian from smooth ones (a Gauss-Newton method with an approximate Jacobian,
the defect correction of multi-fidelity optimisation). Its fixed point is where the hard model
meets the targets, whatever the surrogate's bias; the surrogate only has to point the way. The
smooth Jacobian is taken at the start; after that every trial step corrects it by Broyden's
rank-one secant update from the hard residuals' actual change, and a new smooth run is made only
where a secant-updated Jacobian finds no lower loss (and once at the end, for the uncertainty). A
trial step then costs one hard run per test.

A measurement is a property of the coating, not of one sample: with a list of packings (an
ensemble, e.g. several seeds of one size) every prediction is the ensemble mean of a figure and
its Jacobian the mean of the members' Jacobians, so what is fitted is the coating's response,
which is smoother in rn than any one realisation's. The ensemble's standard error of each mean,
measured at the start of the fit, is added to each target's sigma in quadrature
(``loss.sigmas``) and held for the rest of the fit, so that every step compares one objective.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import warnings
from pathlib import Path

import numpy as np

from coatjax import _validate, io
from fitting import loss as loss_lib
from fitting.parameters import NAMES, Space, rn_range as packing_rn_range


@dataclasses.dataclass(frozen=True)
class Fit:
    """The outcome of ``calibrate``.

    Attributes:
      params: fitted ``{"A": MPa, "B": -, "rn": mean radii}``; with several blends ``A`` and
        ``B`` are mappings from blend to value (``params["A"]["zhu-77"]``).
      loss_history: loss ``sum r^2 / 2`` after every accepted step (the start first).
      uncertainty: one standard deviation of each parameter from the Gauss-Newton covariance
        ``(J^T J)^-1`` at the optimum (residuals weighted by the targets' sigmas), arranged like
        ``params``.
      covariance: that matrix, in the order of ``labels``.
      identifiable: per fitted parameter, whether the targets determine it (relative standard
        deviation below 1 and the normal matrix well conditioned); fixed ones have zero
        uncertainty and no entry.
      simulations: full forward simulations run (smooth ones with their sensitivities, and with
        ``residuals="hard"`` the hard ones too).
      residuals: weighted residuals at the optimum. params_history: parameters per step.
      labels: the fitted coordinates, ``("A", "B", "rn")`` or ``("A[blend]", "B[blend]", ..., "rn")``.
      converged: whether the fit ended on a minimum that meets the targets: stopped by its
        tolerance, a settled loss or the model's floor with every residual within ``FIT_WITHIN`` (combined)
        sigmas. False (with a RuntimeWarning) where the steps ran out or the loss stayed far
        above the targets' noise.
      reason: why the fit stopped, in words.
      ensemble: the number of packings each prediction averages.
      spread: (T,) the ensemble's standard error of each target's prediction, added to its
        sigma in the residuals (zeros for one packing), in the targets' units.
      jacobian: (T, len(labels)) the weighted residuals' Jacobian to the parameters at the optimum
        (the surrogate's, the one the covariance is from; zero columns for fixed parameters).
      schedule: with an executor, per kind of evaluation (``"tension, smooth 0.1"``,
        ``"bending, hard model"``, ...), where its members ran (``"here"`` or ``"executor"``) and the measured
        seconds of one evaluation in each place (``loss.Schedule``).
    """

    params: dict
    loss_history: list
    uncertainty: dict
    covariance: np.ndarray
    identifiable: dict
    simulations: int
    residuals: np.ndarray
    params_history: list
    labels: tuple
    converged: bool = True
    reason: str = ""
    ensemble: int = 1
    spread: np.ndarray | None = None
    jacobian: np.ndarray | None = None
    schedule: dict = dataclasses.field(default_factory=dict)


# A fit has met its targets when every residual is within this many sigmas (the measurement's
# and the ensemble's together): a larger one is a misfit no noise explains.
FIT_WITHIN = 3.0

# The loss has settled when two accepted steps in a row each lower it by less than this. Near a
# minimum the loss rises by (d / sigma)^2 / 2 at d from it, so a Gauss-Newton step that gains
# less than 0.01 leaves the fit within about 0.14 standard deviations along every direction the
# targets see; on an ensemble's slightly rough loss such steps can otherwise go on for many
# steps (and, with residuals="hard", many smooth runs) without moving the answer.
SETTLED = 0.01


def _state_problem(saved, fresh, n_targets):
    """Why a saved calibration state cannot be resumed, or None where it can."""
    def numbers(value, n=None):
        return (isinstance(value, list) and (n is None or len(value) == n)
                and all(isinstance(v, (int, float)) and np.isfinite(v) for v in value))

    if not numbers(saved.get("z"), len(fresh["z"])):
        return f"z is not {len(fresh['z'])} finite numbers"
    if not (isinstance(saved.get("lam"), (int, float)) and saved["lam"] > 0):
        return "lam is not a positive number"
    if not numbers(saved.get("loss")) or not isinstance(saved.get("params"), list):
        return "loss or params is not a list"
    if not (isinstance(saved.get("simulations"), int) and saved["simulations"] >= 0):
        return "simulations is not a count"
    if saved.get("spread") is not None and not numbers(saved["spread"], n_targets):
        return f"spread is not {n_targets} numbers"
    return None


def calibrate(targets, packing, *, stf, init, steps=20, optimizer=None, smooth=0.05, residuals="smooth",
              rn_range=None, fixed=(), progress=True, save=None, resume=False, tol=1e-6, executor=None,
              **options) -> Fit:
    """Fit ``A``, ``B`` and ``rn`` so that the smooth model (with ``residuals="hard"``, the hard
    model) reproduces ``targets``.

    Args:
      targets: a list of ``Target``; targets of several ``blend``s make a multi-blend fit.
      packing: the ``Packing`` to simulate on, or a list of them (an ensemble of realisations of
        the coating, e.g. several seeds): predictions are then the ensemble means, and each
        evaluation runs every packing (``Fit.simulations`` counts each sample-run).
      stf: the binder's strain to failure (fraction), held fixed; with several blends a mapping
        from blend to value (e.g. from Table 1).
      init: start, ``{"A": MPa, "B": -, "rn": mean radii}``; with several blends ``A`` and ``B``
        may be one start for all or mappings from blend to start.
      steps: optimiser iterations at most.
      optimizer: None (Levenberg-Marquardt) or an optax ``GradientTransformation``.
      smooth: the surrogate width of the simulations (``cj.tension(smooth=)``), a float.
      residuals: ``"smooth"`` (fit the surrogate: residuals and Jacobian from one smooth run) or
        ``"hard"`` (fit the hard model: residuals from hard runs, the Jacobian from smooth ones).
      rn_range: ``(lo, hi)`` range of rn; default ``parameters.rn_range(packing)`` (for an
        ensemble the narrowest: every packing keeps some bonds at its lower end; with
        ``periodic_width``, no higher than every packing's width allows, ``scene.widest_rn``).
      fixed: names of parameters held at their ``init`` value (e.g. ``("rn",)``; ``"A"`` holds
        every blend's A).
      progress: show loss and parameters while it runs.
      save: a JSON file to write the state to after every step; with ``resume`` the fit goes on
        from what that file holds.
      tol: stop when an accepted step lowers the loss by less than this fraction of it. The fit
        also stops once every residual is below 1 % of its sigma (further agreement means nothing
        against the data), when two accepted steps in a row each lower the loss by less than
        ``SETTLED`` (0.01, where one standard deviation is 1/2), or when no damping finds a lower
        loss (the model's floor).
      executor: None runs an ensemble's packings here, one after another; with a
        ``dask.distributed.Client`` or a ``concurrent.futures`` executor they run here or as one
        task each, whichever the first evaluations measure to be faster (``loss.Schedule``; the
        same answers either way; ``Fit.schedule`` says what was chosen). A ``loss.Schedule``
        may be passed instead (``Schedule(client, choose=False)`` always sends them there).
      options: passed to ``cj.tension``/``cj.bending`` (``rb``, ``max_strain``, ...).
    """
    if not targets:
        raise ValueError("targets must hold at least one Target")
    unknown = set(fixed) - set(NAMES)
    if unknown:
        raise ValueError(f"fixed must name parameters among {NAMES}, got {sorted(unknown)}")
    if smooth is None:
        raise ValueError("smooth must be a surrogate width in (0, 0.5], not None: the fit's Jacobian comes from the "
                         "smooth model (residuals='hard' takes its residuals from the hard model)")
    _validate.choice("residuals", residuals, ("smooth", "hard"))
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 1 <= steps <= 10_000:
        raise ValueError(f"steps must be a whole number of optimiser steps in [1, 10000], got {steps!r}")
    packing = loss_lib.ensemble(packing)
    executor = loss_lib.schedule(executor)
    blends = tuple(dict.fromkeys(t.blend for t in targets))
    space = Space(check_rn_range(rn_range, packing, options.get("periodic_width"), smooth), blends)
    free = np.array([n not in fixed for n in space.names()], dtype=float)
    stf = _per_blend("stf", stf, blends)
    values = np.array([t.value for t in targets], dtype=float)

    def evaluate(z, width):
        """``(r, J, n)`` at ``z``; the first evaluation fixes the ensemble's spread."""
        prediction, J, spread, n = loss_lib.predict(targets, packing, space, z, stf=stf, smooth=width,
                                                    executor=executor, **options)
        if state["spread"] is None:
            state["spread"] = spread.tolist()
        scale = loss_lib.sigmas(targets, state["spread"])
        return (prediction - values) / scale, None if J is None else J / scale[:, None], n

    # What a saved state must match to be resumed: the problem, not the iteration.
    setup = dict(targets=[dataclasses.astuple(t) for t in targets], fixed=sorted(fixed), rn_range=list(space.rn_range),
                 stf=stf, smooth=smooth, residuals=residuals, ensemble=len(packing),
                 optimizer=None if optimizer is None else repr(type(optimizer)),
                 options={k: repr(v) for k, v in sorted(options.items())})
    setup = json.loads(json.dumps(setup))
    state = dict(z=space.to_z(init).tolist(), lam=1e-2, loss=[], params=[], simulations=0, setup=setup, spread=None)
    saved = io.read_saved_json(save, setup, "calibration state") if resume and save and Path(save).exists() else None
    problem = None if saved is None else _state_problem(saved, state, len(targets))
    if problem:
        warnings.warn(f"{save}: {problem}; starting afresh", RuntimeWarning, stacklevel=2)
    elif saved is not None:
        state.update(saved)
        if optimizer is not None:
            warnings.warn("resuming with an optax optimizer restarts its internal state (moments)", RuntimeWarning,
                          stacklevel=2)
    z = np.array(state["z"])

    hard = residuals == "hard"

    def run(z):
        """``(r, jacobian)`` at ``z``: the residuals, and a function giving their Jacobian to ``z``
        (with ``residuals="hard"`` its smooth run is made on the first call only)."""

        def smooth_run():
            r, J, n = evaluate(z, smooth)
            state["simulations"] += n
            return r, J * (space.jacobian(z) * free)[None, :]  # fixed parameters get no step

        if not hard:
            r, Jz = smooth_run()
            return r, lambda: Jz
        r, _, n = evaluate(z, None)
        state["simulations"] += n
        return r, functools.cache(lambda: smooth_run()[1])

    from tqdm.auto import tqdm

    bar = tqdm(total=steps, desc="calibrate", disable=not progress)
    r, jacobian = run(z)
    Jz = jacobian()
    fresh = True  # Jz is the smooth model's at z (not a secant update)
    if not state["loss"]:
        state["loss"].append(0.5 * float(r @ r))
        state["params"].append(space.to_params(z))
    opt, opt_state = (None, None) if optimizer is None else (optimizer, optimizer.init(z))
    reason = f"stopped after {steps} steps (steps={steps}) before the loss settled"
    small = 0  # accepted steps in a row that lowered the loss by less than SETTLED
    for step in range(steps + 1):
        if np.abs(r).max() < 1e-2:  # every residual within 1 % of its sigma: nothing left to fit
            reason = "every residual within 1 % of its sigma"
            break
        if step == steps:
            break
        current = 0.5 * float(r @ r)
        if optimizer is None:
            z_new, r_new, Jz_new, jacobian_new, accepted = _levenberg_marquardt_step(z, r, Jz, state, run,
                                                                                    secant=hard)
            if not accepted and not fresh:  # a secant-updated Jacobian that led nowhere: renew it
                Jz, fresh = jacobian(), True
                continue
            fresh_new = not hard
        else:
            import optax

            updates, opt_state = opt.update(Jz.T @ r, opt_state, z)
            z_new = np.asarray(optax.apply_updates(z, updates))
            r_new, jacobian_new = run(z_new)
            Jz_new, fresh_new = jacobian_new(), True
            accepted = True  # a first-order step is taken whatever it does to the loss
        if accepted:
            z, r, Jz, jacobian, fresh = z_new, r_new, Jz_new, jacobian_new, fresh_new
            state["loss"].append(0.5 * float(r @ r))
            state["params"].append(space.to_params(z))
        state["z"] = z.tolist()
        if save is not None:
            io.write_text(save, json.dumps(state, indent=1))
        bar.update(1)
        bar.set_postfix(loss=f"{state['loss'][-1]:.4g}", **{k: f"{v:.4g}" for k, v in zip(space.labels, _values(space, z))})
        decrease = current - state["loss"][-1]
        if accepted and 0 <= decrease <= tol * max(current, 1e-300):
            reason = f"the last step lowered the loss by less than tol={tol:g} of it"
            break
        small = small + 1 if accepted and 0 <= decrease < SETTLED else 0
        if small == 2:
            reason = f"the loss settled: two steps in a row each lowered it by less than {SETTLED:g}"
            break
        if not accepted:  # no damping found a lower loss: the (slightly noisy) model's floor
            reason = "no damped step lowered the loss (the model's floor)"
            break
    bar.close()
    worst = float(np.abs(r).max())
    met = worst <= FIT_WITHIN
    converged = met and not reason.startswith("stopped after")
    if not met:
        reason += (f"; the largest residual is {worst:.3g} sigmas (more than {FIT_WITHIN:g}): the model does not "
                   "meet the targets there")
    if not converged:
        warnings.warn(f"the fit did not converge: {reason}", RuntimeWarning, stacklevel=2)
    # The uncertainty is the surrogate's Gauss-Newton covariance at the optimum, not a secant's.
    fit = _summarise(space, z, r, Jz if fresh else jacobian(), state, free)
    return dataclasses.replace(fit, converged=converged, reason=reason, ensemble=len(packing),
                               spread=np.asarray(state["spread"], dtype=float), schedule=executor.summary())


def ensemble_rn_range(packings, periodic_width=False, smooth=None) -> tuple[float, float]:
    """The rn range a fit may explore on every packing of an ensemble (``parameters.rn_range``
    of each, intersected). With ``periodic_width`` its upper end is also at most the largest rn
    whose pair search fits each packing's width at the smooth width ``smooth``
    (``scene.widest_rn``)."""
    from coatjax import scene as scene_lib

    packings = loss_lib.ensemble(packings)
    ranges = [packing_rn_range(p) for p in packings]
    lo, hi = max(lo for lo, _ in ranges), min(hi for _, hi in ranges)
    if periodic_width:
        hi = min([hi] + [scene_lib.widest_rn(p.radii, p.box[-1], smooth or 0.0) for p in packings])
        if not hi > lo:
            raise ValueError(f"periodic_width: no rn above {lo:.3g} fits the packings' widths; every width (box_z) "
                             "must hold twice the pair search's reach (scene.widest_rn): use wider packings")
    return lo, hi


def check_rn_range(rn_range, packings, periodic_width=False, smooth=None) -> tuple[float, float]:
    """``rn_range`` as given, or ``ensemble_rn_range``'s where it is None; refused where its upper
    end is past what a periodic width allows."""
    if rn_range is None:
        return ensemble_rn_range(packings, periodic_width, smooth)
    rn_range = tuple(rn_range)
    if periodic_width and len(rn_range) == 2:
        hi, allowed = _validate.scalar("rn_range[1]", rn_range[1]), ensemble_rn_range(packings, True, smooth)[1]
        if hi > allowed:
            raise ValueError(f"rn_range reaches rn = {hi:g}, but with periodic_width the packings' widths allow rn up "
                             f"to {allowed:.4g} (scene.widest_rn): lower rn_range's upper end or use wider packings")
    return rn_range


def _values(space, z) -> np.ndarray:
    """The parameter of each coordinate of ``z``, in the order of ``space.labels``."""
    return np.concatenate([np.exp(z[:-1]), [space.blend_params(z, space.blends[0])["rn"]]])


def _per_blend(name, value, blends) -> dict:
    """``value`` (one float, or a mapping from blend to float) as a mapping over ``blends``."""
    if isinstance(value, dict):
        missing = [b for b in blends if b not in value]
        if missing:
            raise ValueError(f"{name} gives no value for blends {missing} (targets name blends {list(blends)})")
        return {b: float(value[b]) for b in blends}
    if len(blends) > 1:
        raise ValueError(f"targets name {len(blends)} blends {list(blends)}: {name} must map each blend to its value")
    return {blends[0]: float(value)}


def _levenberg_marquardt_step(z, r, Jz, state, run, secant=False):
    """One damped Gauss-Newton step: ``(J^T J + lam diag(J^T J)) dz = -J^T r``; the damping
    shrinks after a step that lowers the loss and grows (with a retry) after one that does not.
    Returns ``(z, r, J, jacobian, accepted)``, ``jacobian`` giving the smooth Jacobian at ``z``.

    ``secant``: ``J`` is corrected after every trial by Broyden's rank-one update
    ``J += (dr - J dz) dz^T / |dz|^2`` from the residuals' actual change (the hard model's, with
    ``residuals="hard"``), and that, not a new smooth run, is the next step's Jacobian."""
    normal = Jz.T @ Jz
    scale = np.diag(normal) + 1e-12 * np.trace(normal) + 1e-300
    current = float(r @ r)
    for _ in range(5):
        dz = np.linalg.solve(normal + state["lam"] * np.diag(scale), -Jz.T @ r)
        # A step longer than e (a factor ~3 in A or B) is not trusted.
        dz *= min(1.0, 1.0 / max(np.abs(dz).max(), 1e-300))
        z_try = z + dz
        r_try, jacobian = run(z_try)
        if secant:
            Jz = Jz + np.outer(r_try - r - Jz @ dz, dz) / max(float(dz @ dz), 1e-300)
        if float(r_try @ r_try) < current:
            state["lam"] = max(state["lam"] / 3.0, 1e-9)
            return z_try, r_try, Jz if secant else jacobian(), jacobian, True
        state["lam"] *= 4.0
    return z, r, Jz, None, False


def gauss_newton_covariance(J, rcond: float = 1e-12) -> np.ndarray:
    """``(J^T J)^-1`` of a residual Jacobian ``J`` (targets x parameters, residuals in sigmas), in
    its eigenvectors: directions whose eigenvalue is at most ``rcond`` times the largest are not
    determined by the targets, and a parameter with a component in one has infinite variance
    (a pseudo-inverse would give such a direction zero variance: an interval of zero width
    around a parameter the targets do not see). Off-diagonal entries are over the determined
    directions only."""
    J = np.asarray(J, dtype=float)
    w, V = np.linalg.eigh(J.T @ J)
    determined = w > rcond * max(float(w.max(initial=0.0)), 1e-300)
    covariance = (V[:, determined] / w[determined]) @ V[:, determined].T
    # A parameter touched by an undetermined direction (beyond round-off of the eigenvectors).
    unseen = np.any(np.abs(V[:, ~determined]) > 1e-8, axis=1)
    covariance[np.diag_indices_from(covariance)] = np.where(unseen, np.inf, np.diag(covariance))
    return covariance


def _summarise(space, z, r, Jz, state, free) -> Fit:
    fit = free > 0
    scale = space.jacobian(z)
    J = Jz[:, fit] / scale[None, fit]  # back to the parameters, fitted ones only
    covariance = np.zeros((z.size, z.size))
    covariance[np.ix_(fit, fit)] = gauss_newton_covariance(J)
    std = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    eig = np.linalg.eigvalsh(Jz[:, fit].T @ Jz[:, fit])
    conditioned = eig.min() > 1e-8 * max(eig.max(), 1e-300)
    values = _values(space, z)
    flags = {label: bool(conditioned and std[k] < abs(values[k])) for k, label in enumerate(space.labels) if fit[k]}
    poor = [label for label, ok in flags.items() if not ok]
    if poor:
        warnings.warn(f"the targets do not determine {', '.join(poor)}: add targets (another test or quantity) "
                      "or fix those parameters", RuntimeWarning, stacklevel=3)
    if space.single:
        identifiable = flags
    else:  # arranged like params, fitted ones only
        nested = space.nest([flags.get(label) for label in space.labels])
        identifiable = {n: ({b: f for b, f in v.items() if f is not None} if isinstance(v, dict) else v)
                        for n, v in nested.items() if (any(f is not None for f in v.values())
                                                       if isinstance(v, dict) else v is not None)}
    return Fit(params=space.to_params(z), loss_history=list(state["loss"]),
               uncertainty=space.nest(map(float, std)), covariance=covariance, identifiable=identifiable,
               simulations=int(state["simulations"]), residuals=np.asarray(r), params_history=list(state["params"]),
               labels=space.labels, jacobian=Jz / scale[None, :])
