"""rn_interval: rn's likelihood-ratio interval from the loss's profile, on stand-in models whose
profile is known in closed form."""
import dataclasses

import matplotlib
import numpy as np
import pytest

import coatjax as cj
from fitting import Target, calibrate, rn_interval
from tests.test_fitting import _stand_in

matplotlib.use("Agg")

STF, TRUTH, SIGMA = 0.4, dict(A=2.0, B=5.0, rn=1.2), 0.002
QUANTITIES = ("modulus", "max_stress", "strain_at_failure")


@pytest.fixture()
def stand_in(monkeypatch):
    from fitting import loss

    monkeypatch.setattr(loss, "simulate", _stand_in)
    value = _stand_in("tension", None, TRUTH, stf=STF)[0]
    return [Target("tension", q, v, s) for q, v, s in zip(QUANTITIES, value, (0.01 * value[0], 0.01 * value[1], SIGMA))]


def test_the_interval_is_the_profile_loss_crossing_its_threshold(stand_in):
    """A, B meet the modulus and peak at any rn, so the profile loss is
    ``((stf / rn - stf / rn0) / sigma)^2 / 2`` and its 95 % interval ends where
    ``stf / rn = stf / rn0 -+ 1.96 sigma``; the surrogate's slope, however wrong, does not move it."""
    packing = cj.pack(2, (24, 8), seed=0)
    fit = calibrate(stand_in, packing, stf=STF, init=dict(A=3.0, B=4.0, rn=1.0), steps=30, progress=False)
    assert fit.jacobian.shape == (3, 3) and fit.params["rn"] == pytest.approx(TRUTH["rn"], rel=1e-4)
    z = 1.959964 * SIGMA
    exact = (STF / (STF / TRUTH["rn"] + z), STF / (STF / TRUTH["rn"] - z))
    half = 0.5 * (exact[1] - exact[0])
    for reported in (fit.uncertainty["rn"], fit.uncertainty["rn"] / 10):  # a surrogate ten times too steep in rn
        steep = dataclasses.replace(fit, uncertainty=dict(fit.uncertainty, rn=reported))
        interval = rn_interval(steep, stand_in, packing, stf=STF)
        assert interval.lo == pytest.approx(exact[0], abs=0.02 * half)
        assert interval.hi == pytest.approx(exact[1], abs=0.02 * half)
        assert interval.open == (False, False) and interval.covers(TRUTH["rn"]) and not interval.covers(exact[1] + half)
        assert interval.threshold == pytest.approx(1.920729, rel=1e-6)
        # One packing, one test: a run per loss, up to 1 + ab_steps losses per rn.
        assert len(interval.rn) < interval.simulations <= 1 + 3 * len(interval.rn) <= 1 + 3 * 30
        # At every rn A and B were moved onto the valley floor: the modulus and peak met there.
        for params in interval.params:
            value = _stand_in("tension", None, params, stf=STF)[0]
            np.testing.assert_allclose(value[:2], [t.value for t in stand_in[:2]], rtol=1e-3)
    assert interval.plot().get_xlabel() == "rn (mean radii)"


def test_an_rn_the_targets_do_not_see_gives_an_open_interval(stand_in):
    """Without the failure strain A, B absorb any rn: the loss is flat and the interval reaches
    both ends of rn's range, open there."""
    packing = cj.pack(2, (24, 8), seed=0)
    targets = stand_in[:2]
    fit = calibrate(targets, packing, stf=STF, init=TRUTH, steps=5, progress=False)
    interval = rn_interval(fit, targets, packing, stf=STF, rn_range=(0.5, 1.9))
    assert interval.open == (True, True)
    assert interval.lo == pytest.approx(0.5, abs=1e-6) and interval.hi == pytest.approx(1.9, abs=1e-6)
    assert max(interval.loss) - min(interval.loss) < interval.threshold


def test_rn_interval_refuses_bad_input(stand_in):
    packing = cj.pack(2, (24, 8), seed=0)
    fit = calibrate(stand_in, packing, stf=STF, init=TRUTH, steps=2, progress=False)
    for kwargs, message in ((dict(level=1.5), "level must be a confidence level in"),
                            (dict(step=0.0), "step must be > 0"), (dict(refine=-1), "refine must be a whole number"),
                            (dict(ab_steps=1.5), "ab_steps must be a whole number")):
        with pytest.raises(ValueError, match=message):
            rn_interval(fit, stand_in, packing, stf=STF, **kwargs)
    with pytest.raises(ValueError, match="the fit must be of these targets"):
        rn_interval(fit, stand_in[:2], packing, stf=STF)
    with pytest.raises(ValueError, match="fit must be the Fit"):
        rn_interval(fit.params, stand_in, packing, stf=STF)
    for kwargs, message in ((dict(rn_range=(1.9, 0.5)), "rn_range must be"), (dict(rn_range=(0.5, 1.1)), "outside"),
                            (dict(smooth=0.7), "smooth must be None"), (dict(level="0.9"), "level must be a single")):
        with pytest.raises(ValueError, match=message):
            rn_interval(fit, stand_in, packing, stf=STF, **kwargs)


def test_runs_without_figures_lie_outside_and_a_fit_at_the_range_end_is_bounded(monkeypatch, stand_in):
    """Below rn = 1 the stand-in returns NaN figures (a sample with nothing bonded): the interval
    ends above 1 without a crash. A fit whose rn sits at the top of rn's range starts just inside
    it and ends there, open."""
    from fitting import loss

    monkeypatch.setattr(loss, "simulate", lambda test, packing, params, **o: (
        np.full(3, np.nan), None, False) if params["rn"] < 1.0 else _stand_in(test, packing, params, **o))
    packing = cj.pack(2, (24, 8), seed=0)
    targets = stand_in[:2]  # rn unseen: the loss is flat wherever it is finite
    fit = calibrate(targets, packing, stf=STF, init=TRUTH, fixed=("rn",), steps=5, progress=False)
    interval = rn_interval(fit, targets, packing, stf=STF, rn_range=(0.5, 1.9))
    assert 1.0 <= interval.lo < 1.05 and interval.open == (False, True) and np.isinf(max(interval.loss))
    at_end = dataclasses.replace(fit, params=dict(fit.params, rn=1.9))
    interval = rn_interval(at_end, targets, packing, stf=STF, rn_range=(0.5, 1.9))
    assert interval.hi == pytest.approx(1.9, abs=1e-6) and interval.open[1] and interval.lo < 1.9
