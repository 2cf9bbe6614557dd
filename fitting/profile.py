"""``profile_rn``: fit rn by a one-dimensional search over its profile loss.

The hard model's loss over ``(A, B, rn)`` lies along a long, rough valley: rn changes which pairs
are bonded, and A, B can absorb most of what that does to the modulus and the peak, so a joint
Gauss-Newton step from a distant rn stalls in the valley (docs/calibration.md, the 3D twin). The profile loss

    L_p(rn) = min_{A, B} L(A, B, rn)

takes that freedom out: at each rn the inner fit (``calibrate`` with rn held, where the problem
is well posed and converges in a few steps) finds the best A, B, and the outer search is over one
number. The outer search is Brent's bounded method (``scipy.optimize.minimize_scalar``): it
needs no derivative, which matters because the hard model's L_p is piecewise constant in rn (the
bonded set changes in steps, at each pair's surface gap), and it falls back to golden-section
steps where a parabola through the last three points does not help. Each inner fit starts from
the A, B of the nearest rn already evaluated, so later inner fits need few simulations.

``inner=`` fits A, B at each rn to a subset of the targets (for example the tension modulus and
peak, which determine them exactly at a given rn, so the inner fit converges to its tolerance in a
few steps instead of grinding on a floor it cannot reach) and adds the other targets' residuals
at that A, B: the search is then over the curve ``(A(rn), B(rn))`` on which the inner targets are
met, a staged fit rather than the profile of the full loss.

The uncertainty of rn is from the profile's curvature: a parabola through the three lowest points
of the profile, and ``sigma_rn = 1 / sqrt(L_p'')`` (``L = chi^2 / 2``, so a rise of 1/2 is one
standard deviation).
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import warnings
from pathlib import Path

import numpy as np

from coatjax import io
from fitting import loss as loss_lib
from fitting.calibrate import Fit, _per_blend, calibrate, ensemble_rn_range
from fitting.parameters import Space


@dataclasses.dataclass(frozen=True)
class Profile:
    """The outcome of ``profile_rn``.

    Attributes:
      fit: the inner ``Fit`` at the best rn (its ``params`` hold the fitted A, B and that rn); its
        ``uncertainty["rn"]`` and ``identifiable["rn"]`` (standard deviation below rn) are the
        profile's, the last entry of its ``loss_history`` is the profile loss there (with the
        targets outside ``inner``), and ``simulations`` counts the whole search.
      rn: the rn evaluated, in the order they were, (mean radii).
      loss: the profile loss ``min_{A,B} sum r^2 / 2`` at each.
      params: the inner fit's parameters at each.
      simulations: full forward simulations of each inner fit.
    """

    fit: Fit
    rn: list
    loss: list
    params: list
    simulations: list

    def plot(self, ax=None):
        """The profile loss against rn (log scale), the best point marked."""
        import matplotlib.pyplot as plt

        ax = ax or plt.gca()
        order = np.argsort(self.rn)
        rn, loss = np.asarray(self.rn)[order], np.maximum(np.asarray(self.loss)[order], 1e-12)
        ax.semilogy(rn, loss, "o-", label="profile loss")
        ax.semilogy([self.fit.params["rn"]], [max(self.fit.loss_history[-1], 1e-12)], "r*", ms=12, label="best")
        ax.set_xlabel("rn (mean radii)")
        ax.set_ylabel(r"$\min_{A,B}\ \sum r^2/2$")
        ax.legend()
        return ax


def profile_rn(targets, packing, *, stf, init, inner=None, bounds=None, xtol=0.01, maxiter=12, steps=10,
               progress=True, save=None, resume=False, executor=None, **options) -> Profile:
    """Fit ``A``, ``B`` and ``rn``: Brent's bounded search over ``rn`` of the loss minimised over
    ``A``, ``B`` by ``calibrate`` at that rn.

    Args:
      targets, packing, stf: as for ``calibrate`` (``packing`` one or a list: an ensemble); the targets must determine A and B at a given
        rn and depend on rn beyond that (e.g. tension and bending figures together).
      init: start of the first inner fit, ``{"A": MPa, "B": -}`` (per blend mappings allowed); an
        ``rn`` given is ignored: the search's bracket is ``bounds``.
      inner: the targets A and B are fitted to at each rn (a sublist of ``targets``, naming every
        blend); the rest are evaluated at the inner fit's A, B, with the model ``residuals=``
        names, and added to its loss. Default: all of them (the profile of the full loss).
      bounds: ``(lo, hi)`` of rn (mean radii); default ``parameters.rn_range(packing)``.
      xtol: the search stops when rn is known to this absolute width (mean radii).
      maxiter: outer evaluations at most (each is one inner fit).
      steps: optimiser steps of each inner fit at most.
      progress: show a bar over the outer evaluations.
      save: a JSON file to write the profile to after every evaluation; with ``resume`` the rn
        already evaluated there are not run again (the search is deterministic, so it retraces
        its path through them and goes on from where it stopped).
      executor: where the ensemble's simulations run, as for ``calibrate`` (one ``loss.Schedule``
        for the whole search).
      options: passed to ``calibrate`` (``residuals="hard"``, ``smooth``, ``solver_options``, ...).
    """
    from scipy.optimize import minimize_scalar
    from tqdm.auto import tqdm

    packing = loss_lib.ensemble(packing)
    executor = loss_lib.schedule(executor)  # one for the whole search: its measurements carry over
    valid = ensemble_rn_range(packing, options.get("periodic_width"),
                              options.get("smooth", _CALIBRATE["smooth"].default))
    lo, hi = tuple(map(float, bounds)) if bounds is not None else valid
    if not valid[0] <= lo < hi <= valid[1]:
        raise ValueError(f"bounds must satisfy {valid[0]:.4g} <= lo < hi <= {valid[1]:.4g} (rn_range of the packing), "
                         f"got ({lo}, {hi})")
    if not xtol > 0:
        raise ValueError(f"xtol must be > 0 (mean radii), got {xtol}")
    inner = list(targets) if inner is None else list(inner)
    rest = [t for t in targets if t not in inner]
    if not inner or any(t not in targets for t in inner):
        raise ValueError("inner must be a non-empty sublist of targets")
    missing = {t.blend for t in rest} - {t.blend for t in inner}
    if missing:
        raise ValueError(f"inner must name every blend (the inner fit gives each blend's A, B), missing {sorted(missing)}")
    setup = json.loads(json.dumps(dict(bounds=[lo, hi], stf=stf, targets=[dataclasses.astuple(t) for t in targets],
                                       inner=[dataclasses.astuple(t) for t in inner],
                                       options={k: repr(v) for k, v in sorted(options.items())})))
    done = {}  # rn -> (loss, params, simulations): evaluations of this search, and of a resumed one
    saved = io.read_saved_json(save, setup, "profile") if resume and save and Path(save).exists() else None
    for k, row in enumerate([] if saved is None else saved.get("rows", [])):
        try:
            if not isinstance(row["params"], dict):
                raise TypeError("params")
            done[float(row["rn"])] = (float(row["loss"]), row["params"], int(row["simulations"]))
        except (TypeError, ValueError, KeyError, AttributeError):
            warnings.warn(f"{save}: row {k} of the profile is incomplete; evaluated again", RuntimeWarning,
                          stacklevel=2)
    order, fits = [], {}
    bar = tqdm(total=maxiter, desc="profile rn", disable=not progress)

    def profile_loss(rn):
        rn = float(rn)
        if rn not in done:
            near = min(order, key=lambda x: abs(x - rn), default=None)
            start = {k: v for k, v in (init if near is None else done[near][1]).items() if k != "rn"}
            with warnings.catch_warnings():  # an inner fit's misfit is the profile's to judge
                warnings.filterwarnings("ignore", "the fit did not converge", RuntimeWarning)
                fit = calibrate(inner, packing, stf=stf, init=dict(start, rn=rn), fixed=("rn",), steps=steps,
                                progress=False, executor=executor, **options)
            loss, runs = _rest_loss(rest, packing, fit.params, stf, options, executor)
            fits[rn] = fit
            done[rn] = (fit.loss_history[-1] + loss, fit.params, fit.simulations + runs)
        order.append(rn)
        if save is not None:
            rows = [dict(rn=x, loss=done[x][0], params=done[x][1], simulations=done[x][2]) for x in order]
            io.write_text(save, json.dumps(dict(setup=setup, rows=rows), indent=1))
        bar.update(1)
        bar.set_postfix(rn=f"{rn:.4g}", loss=f"{done[rn][0]:.4g}")
        return done[rn][0]

    minimize_scalar(profile_loss, bounds=(lo, hi), method="bounded", options=dict(xatol=xtol, maxiter=maxiter))
    bar.close()
    loss = [done[x][0] for x in order]
    best = order[int(np.argmin(loss))]
    # The inner fit at the best rn carries the uncertainty of A, B; after a resume it may have to be rerun.
    fit = fits.get(best) or calibrate(inner, packing, stf=stf, init=done[best][1], fixed=("rn",), steps=steps,
                                      progress=False, executor=executor, **options)
    sigma = _curvature_sigma(order, loss)
    if not sigma < abs(best):
        warnings.warn(f"the profile loss is flat or not convex around rn = {best:.4g} (its three lowest points give "
                      f"a standard deviation of {sigma:.3g}): the targets do not determine rn there; add targets that "
                      "depend on it (another test or quantity), or hold it",
                      RuntimeWarning, stacklevel=2)
    total = sum(done[x][2] for x in dict.fromkeys(order)) + (0 if best in fits else fit.simulations)
    fit = dataclasses.replace(fit, uncertainty=dict(fit.uncertainty, rn=sigma), simulations=total,
                              loss_history=fit.loss_history[:-1] + [done[best][0]],
                              identifiable=dict(fit.identifiable, rn=bool(sigma < abs(best))))
    return Profile(fit=fit, rn=list(order), loss=loss, params=[done[x][1] for x in order],
                   simulations=[done[x][2] for x in order])


_CALIBRATE = inspect.signature(calibrate).parameters  # which options are calibrate's, not the simulation's


def _rest_loss(rest, packing, params, stf, options, executor=None) -> tuple[float, int]:
    """``(sum r^2 / 2, simulations)`` of the targets ``rest`` at ``params``, by the model the fit's
    ``residuals=`` names (the hard one for ``"hard"``, else the surrogate of width ``smooth``)."""
    if not rest:
        return 0.0, 0
    defaults = _CALIBRATE
    kept = {k: v for k, v in options.items() if k not in defaults}  # the simulation's own options
    hard = options.get("residuals", defaults["residuals"].default) == "hard"
    blends = tuple(dict.fromkeys(t.blend for t in rest))
    space = Space(ensemble_rn_range(packing, kept.get("periodic_width"), options.get("smooth", defaults["smooth"].default)),
                  blends)
    prediction, _, spread, n = loss_lib.predict(
        rest, packing, space, space.to_z(params), stf=_per_blend("stf", stf, blends),
        smooth=None if hard else options.get("smooth", defaults["smooth"].default), executor=executor, **kept)
    r = (prediction - np.array([t.value for t in rest])) / loss_lib.sigmas(rest, spread)
    return 0.5 * float(r @ r), n


def _curvature_sigma(rn, loss) -> float:
    """``1 / sqrt(L'')`` of the parabola through the three lowest distinct points of the profile
    (``inf`` where the profile is flat or not convex there)."""
    points = sorted(dict(zip(rn, loss)).items(), key=lambda p: p[1])[:3]
    if len(points) < 3:
        return float("inf")
    x, y = np.array(points).T
    curvature = 2.0 * np.polyfit(x, y, 2)[0]
    return float(1.0 / np.sqrt(curvature)) if curvature > 0 else float("inf")
