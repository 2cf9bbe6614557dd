"""Three-point bending: set-up, eq. (2)-(3), supports, and force balance."""
import numpy as np
import pytest

import coatjax as cj
from coatjax.bending import bending_setup


def test_setup_implements_eq_2_and_3(small_2d):
    x, r, box = small_2d.positions, small_2d.radii, small_2d.box
    s = bending_setup(x, r, box, support=4.0, zone=8.0)
    span, d, b = box[0] - 4.0, box[1], 2.0 * r.mean()
    assert s.stress_per_load == pytest.approx(3 * span / (2 * b * d**2))
    assert s.strain_per_u == pytest.approx(6 * d / span**2)
    pulled = np.abs(x[:, 0] - box[0] / 2) < 4.0
    np.testing.assert_array_equal(s.drive[:, 1], pulled.astype(float))
    assert not np.any(s.support & pulled)
    assert np.all(s.prescribed[pulled]) and not np.any(s.prescribed[~pulled])


def test_bending_fails_in_balance_with_the_supports(small_2d):
    res = cj.bending(small_2d, cj.binder_from_table("zhu", 58), support=4.0, zone=8.0)
    assert res.failed and res.info["broken"] > 0
    assert res.info["force_balance_error"] < 0.01
    assert np.all(np.isfinite(res.stress))
    assert res.modulus > 0 and res.max_stress > 0 and res.strain_at_failure > 0
    # supports only push down: no support particle ends above where it started
    s = bending_setup(small_2d.positions, small_2d.radii, small_2d.box, 4.0, 8.0).support
    assert np.all(res.positions[s, 1] <= res.reference_positions[s, 1] + 1e-12)


def test_bending_3d_runs_in_balance(small_3d):
    res = cj.bending(small_3d, cj.binder_from_table("najafi", 60), support=3.0, zone=6.0)
    assert res.info["force_balance_error"] < 0.01
    assert res.failed and res.max_stress > 0


@pytest.mark.parametrize("kwargs, name", [(dict(zone=0.01), "zone"), (dict(support=0.0), "support"),
                                          (dict(zone=30.0, support=8.0), "too short|zone")])
def test_bad_zones_are_refused(small_2d, kwargs, name):
    with pytest.raises(ValueError, match=name):
        cj.bending(small_2d, cj.binder_from_table("zhu", 58), **kwargs)
