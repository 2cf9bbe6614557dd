"""Stiff and extreme cases: no NaN, no blow-up, grips in balance, failure found."""
import numpy as np
import pytest

import coatjax as cj
from coatjax.packing import pack

STIFFEST = cj.binder_from_table("zhu", 38)  # A = 32 MPa, B = 36


def _check(res):
    assert np.all(np.isfinite(res.stress)) and np.all(np.isfinite(res.strain))
    assert np.isfinite(res.modulus) and res.modulus > 0
    assert res.info["force_balance_error"] < 0.01
    assert res.failed
    assert res.info["solver_stats"]["unconverged"] == 0


@pytest.mark.parametrize("stf", [0.01, 3.55])
def test_extreme_strain_to_failure(small_2d, stf):
    res = cj.tension(small_2d, cj.Binder(A=STIFFEST.A, B=STIFFEST.B, stf=stf))
    _check(res)


def test_stiffest_binder_tiny_gaps_and_huge_C_in_bending(small_2d):
    # the packing's smallest gaps are 0.005 radii
    res = cj.bending(small_2d, STIFFEST, C=1e6, support=4.0, zone=8.0)
    _check(res)


@pytest.mark.parametrize("pvc", [0.3, 0.63])
def test_pvc_range(pvc):
    res = cj.tension(pack(2, (40, 10), pvc=pvc, seed=0), STIFFEST)
    _check(res)


def test_huge_C_with_literal_law(small_2d):
    _check(cj.tension(small_2d, STIFFEST, C=1e6, compression="literal"))


def test_overlap_check_skips_particles_at_non_finite_positions():
    from coatjax.neighbours import overlapping_pairs

    x = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [np.inf, 0.0, 0.0], [1e300, 1e300, 0.0], [5.0, 0.0, 0.0]])
    radii = np.ones(5)
    keep = np.all(np.abs(x) < 1e100, axis=1)  # as the overlap check keeps them
    i, j = overlapping_pairs(x, radii, keep)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1)]
