"""``rn_interval``: rn's confidence interval from the profile of the loss itself.

``calibrate``'s intervals are linear: ``Fit.uncertainty`` comes from ``(J^T J)^-1`` with the
surrogate's Jacobian at the optimum. For A and B that slope describes the loss across the
interval: they scale the bond law, and the figures follow them smoothly. For rn it need not. The
hard model's figures change in steps, one at each pair's surface gap, and on packings of equal
particles the gaps crowd into shells (near-triangular 2D discs have their second neighbours at
``2 sqrt(3) - 2 = 1.464`` mean radii). A fit that ends on a shell sees the surrogate's steep
slope there and reports a narrow interval although the loss may stay flat for a long way on one
side (docs/calibration.md, *Do the intervals cover?*).

The interval here is the likelihood-ratio one: the rn around the fit where the profile loss

    L_p(rn) = min_{A, B} L(A, B, rn)

lies within ``chi2_1(level) / 2`` of the lowest loss found (1.92 for 95 %; ``L = chi^2 / 2``).
Each ``L_p(rn)`` is bounded from above by losses actually run: at the A, B carried over from the
nearest rn evaluated, then after up to ``ab_steps`` Gauss-Newton steps in ``(log A, log B)``; their
Jacobian holds each figure's elasticities to A and B at the fit (from ``Fit.jacobian``) fixed and
scales them by the figure's current value. The lowest loss is kept. From the fit's rn
the search goes out on each side, first to the end of the linear interval, then in steps that
double, until the loss rises past the threshold or rn's range ends (the interval is then open on
that side); each crossing is bisected ``refine`` times and placed by linear interpolation. A run
whose loss is not finite (a sample with no figures) counts as outside.

The crossings are bisected against the lowest loss found so far. Where the second side's search
finds a lower loss, the first side's end is placed against it by interpolation between the points
already run, without further bisection, so it is known to the width of that bracket only.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from coatjax import _validate
from fitting import loss as loss_lib
from fitting.calibrate import Fit, _per_blend, check_rn_range
from fitting.parameters import Space


@dataclasses.dataclass(frozen=True)
class Interval:
    """The outcome of ``rn_interval``.

    Attributes:
      lo, hi: the interval's ends (mean radii).
      open: ``(lo_open, hi_open)``: the loss stayed within the threshold up to that end of rn's
        range, so the interval reaches the range's end and may go on beyond it.
      best: the rn of the lowest loss evaluated (the fit's own unless the search found a lower one).
      level: the confidence level; threshold: the rise of the loss that bounds the interval,
        ``chi2_1(level) / 2``.
      rn, loss, params: every rn evaluated (in the order run), the lowest loss there and the
        ``{"A", "B", "rn"}`` that gave it.
      simulations: sample-runs made (one per packing, blend and test of each evaluation).
    """

    lo: float
    hi: float
    open: tuple
    best: float
    level: float
    threshold: float
    rn: list
    loss: list
    params: list
    simulations: int

    def covers(self, rn) -> bool:
        """Whether ``rn`` (mean radii) lies inside the interval."""
        return bool(self.lo <= rn <= self.hi)

    def plot(self, ax=None):
        """The loss above its lowest value against rn, the threshold and the interval marked."""
        import matplotlib.pyplot as plt

        ax = ax or plt.gca()
        order = np.argsort(self.rn)
        rise = np.asarray(self.loss)[order] - min(self.loss)
        ax.plot(np.asarray(self.rn)[order], rise, "o-", label=r"$\min_{A,B} L - L_{min}$")
        ax.axhline(self.threshold, color="k", ls="--", lw=1, label=f"{100 * self.level:g} % threshold")
        ax.axvspan(self.lo, self.hi, color="C1", alpha=0.2, label="interval")
        ax.set_xlabel("rn (mean radii)")
        ax.set_ylabel("loss rise")
        ax.legend()
        return ax


def rn_interval(fit, targets, packing, *, stf, level=0.95, smooth=None, step=0.01, refine=3, ab_steps=2,
                rn_range=None, executor=None, **options) -> Interval:
    """The ``level`` confidence interval of rn from the loss's profile (module docstring).

    Args:
      fit: the ``Fit`` that ``calibrate`` (or ``profile_rn`` without ``inner=``) returned for these
        targets and this packing: its ``params`` are the start, its ``jacobian`` gives the A, B directions and its
        ``spread`` the ensemble's part of the sigmas.
      targets, packing, stf: as given to ``calibrate`` (``packing`` one or a list: an ensemble).
      level: the confidence level, in (0, 1).
      smooth: the model the loss is taken from: None, the hard model (the fit's
        ``residuals="hard"``), or the surrogate width of a fit with ``residuals="smooth"``.
      step: the smallest step away from the fit's rn (mean radii), > 0.
      refine: bisections of each crossing of the threshold (a whole number >= 0).
      ab_steps: Gauss-Newton steps in A, B at each rn at most (a whole number >= 0).
      rn_range: ``(lo, hi)`` of rn, as for ``calibrate``; default ``calibrate.ensemble_rn_range``
        (with ``periodic_width``, at most ``scene.widest_rn``).
      executor: where the ensemble's members run, as for ``calibrate``.
      options: passed to ``cj.tension``/``cj.bending`` (the fit's own ``max_strain``, ``rb``, ...).

    Each evaluation costs one sample-run per packing, blend and test; a 95 % interval takes
    about 15 to 30 evaluations of up to ``1 + ab_steps`` runs.
    """
    from scipy import stats

    if not isinstance(fit, Fit):
        raise ValueError(f"fit must be the Fit that calibrate returned, got {type(fit).__name__}")
    if not 0.0 < _validate.scalar("level", level) < 1.0:
        raise ValueError(f"level must be a confidence level in (0, 1), got {level!r}")
    if not _validate.scalar("step", step) > 0:
        raise ValueError(f"step must be > 0 (mean radii), got {step!r}")
    if smooth is not None and not 0.0 < _validate.scalar("smooth", smooth) <= 0.5:
        raise ValueError(f"smooth must be None (the hard model) or a surrogate width in (0, 0.5], got {smooth!r}")
    for name, value in (("refine", refine), ("ab_steps", ab_steps)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= 50:
            raise ValueError(f"{name} must be a whole number in [0, 50], got {value!r}")
    if fit.jacobian is None:
        raise ValueError("fit.jacobian is None: pass the Fit that calibrate returned")
    if fit.jacobian.shape != (len(targets), len(fit.labels)):
        raise ValueError(f"fit.jacobian is {fit.jacobian.shape}, {len(targets)} targets need ({len(targets)}, "
                         f"{len(fit.labels)}): the fit must be of these targets")
    packing = loss_lib.ensemble(packing)
    executor = loss_lib.schedule(executor)
    blends = tuple(dict.fromkeys(t.blend for t in targets))
    if rn_range is not None:
        bounds = tuple(rn_range)
        if len(bounds) != 2 or not 0.0 < _validate.scalar("rn_range[0]", bounds[0]) < _validate.scalar(
                "rn_range[1]", bounds[1]):
            raise ValueError(f"rn_range must be (lo, hi) with 0 < lo < hi (mean radii), got {rn_range!r}")
    space = Space(check_rn_range(rn_range, packing, options.get("periodic_width"), smooth), blends)
    if space.labels != tuple(fit.labels):
        raise ValueError(f"the targets' blends give the labels {space.labels}, the fit's are {tuple(fit.labels)}")
    stf = _per_blend("stf", stf, blends)
    lo_range, hi_range = space.rn_range
    inside_margin = 1e-9 * (hi_range - lo_range)  # rn strictly inside its range (its logit is finite)
    ends = (lo_range + inside_margin, hi_range - inside_margin)
    if not lo_range <= fit.params["rn"] <= hi_range:
        raise ValueError(f"the fit's rn = {fit.params['rn']:.4g} lies outside rn_range ({lo_range:.4g}, {hi_range:.4g})")
    # A fit at an end of the range starts just inside it.
    z0 = space.to_z(dict(fit.params, rn=float(np.clip(fit.params["rn"], *ends))))
    rn0 = space.blend_params(z0, blends[0])["rn"]
    # The fit's elasticities d log F / d log A (and B) of each figure: A dr/dA at the fit over its
    # figure there. They are taken to hold at every rn, so the Jacobian at another point is each
    # figure's own value times them (the modulus, for one, is close to proportional to A).
    ab = [k for k, n in enumerate(space.names()) if n != "rn" and np.any(fit.jacobian[:, k] != 0)]
    scale = loss_lib.sigmas(targets, fit.spread)
    measured = np.array([t.value for t in targets], dtype=float)
    figure = lambda r: np.maximum(np.abs(measured + r * scale), 1e-300)
    elasticity = None
    threshold = 0.5 * float(stats.chi2.ppf(level, 1))
    points = {}  # rn -> (loss, z)
    runs = 0

    def loss_at(z):
        nonlocal runs
        r, _, n = loss_lib.residuals(targets, packing, space, z, stf=stf, smooth=smooth, spread=fit.spread,
                                     executor=executor, **options)
        runs += n
        loss = 0.5 * float(r @ r)
        return (loss, r) if np.isfinite(loss) else (np.inf, r)  # a run with no figures lies outside

    def evaluate(rn, z_from):
        """The lowest loss at ``rn`` from the A, B of ``z_from``, with Gauss-Newton steps in A, B."""
        if rn in points:
            return points[rn][0]
        z = z_from.copy()
        z[-1] = space.to_z(dict(space.to_params(z), rn=rn))[-1]
        best, r = loss_at(z)
        best_z = z
        for _ in range(ab_steps if ab and np.isfinite(best) else 0):
            J_ab = elasticity * (figure(r) / scale)[:, None]
            dz = np.linalg.lstsq(J_ab, -r, rcond=None)[0]
            dz *= min(1.0, 1.0 / max(np.abs(dz).max(), 1e-300))  # a factor e in A or B at most
            if np.abs(dz).max() < 1e-3:
                break
            trial = best_z.copy()
            trial[ab] += dz
            value, r_trial = loss_at(trial)
            if not value < best:
                break
            best, best_z, r = value, trial, r_trial
        points[rn] = (best, best_z)
        return best

    def rise(rn):
        return points[rn][0] - min(p[0] for p in points.values())

    loss0, r0 = loss_at(z0)
    if not np.isfinite(loss0):
        raise ValueError(f"the loss at the fit ({fit.params}) is not finite: no interval around it")
    elasticity = fit.jacobian[:, ab] * np.exp(z0[ab])[None, :] * (scale / figure(r0))[:, None]
    evaluate(rn0, z0)
    linear = 1.96 * float(fit.uncertainty["rn"]) if np.isfinite(fit.uncertainty["rn"]) else 0.0
    for sign, end in zip((-1.0, 1.0), ends):
        inside, outside = rn0, None
        offset = min(max(linear, step), abs(end - rn0))
        while outside is None and sign * (end - inside) > 0:
            rn = float(np.clip(rn0 + sign * offset, min(end, rn0), max(end, rn0)))
            evaluate(rn, points[inside][1])
            if not rise(rn) <= threshold:
                outside = rn
            else:
                inside = rn
            offset *= 2.0
        for _ in range(refine if outside is not None else 0):
            mid = 0.5 * (inside + outside)
            evaluate(mid, points[inside][1])
            inside, outside = (inside, mid) if not rise(mid) <= threshold else (mid, outside)
    lo, hi, is_open = _edges(points, threshold, ends)
    order = list(points)
    best = min(order, key=lambda x: points[x][0])
    return Interval(lo=lo, hi=hi, open=is_open, best=best, level=float(level), threshold=threshold, rn=order,
                    loss=[points[x][0] for x in order], params=[space.to_params(points[x][1]) for x in order],
                    simulations=runs)


def _edges(points, threshold, ends) -> tuple[float, float, tuple]:
    """``(lo, hi, (lo_open, hi_open))``: the hull of the rn whose loss is within ``threshold`` of the
    lowest, each end moved by linear interpolation towards the nearest point beyond it that is not;
    an end with no such point is that of rn's range ``ends``, and open."""
    rn = np.array(sorted(points))
    rise = np.array([points[x][0] for x in rn]) - min(p[0] for p in points.values())
    within = np.flatnonzero(rise <= threshold)
    edges, is_open = [], []
    for k, beyond, end in ((within[0], within[0] - 1, ends[0]), (within[-1], within[-1] + 1, ends[1])):
        if not 0 <= beyond < rn.size:
            edges.append(float(end) if np.isclose(rn[k], end, rtol=0, atol=1e-6) else float(rn[k]))
            is_open.append(bool(np.isclose(rn[k], end, rtol=0, atol=1e-6)))
            continue
        t = (threshold - rise[k]) / (rise[beyond] - rise[k])
        edges.append(float(rn[k] + t * (rn[beyond] - rn[k])))
        is_open.append(False)
    return edges[0], edges[1], tuple(is_open)

