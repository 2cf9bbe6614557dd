"""Tension against the exact solution of a lattice, and the tension set-up's checks."""
import numpy as np
import pytest

import coatjax as cj
from conftest import lattice

SPACING, GAP = 2.1, 0.1


@pytest.mark.parametrize("shape", [(12, 4), (10, 3, 3)], ids=["square-2d", "cubic-3d"])
@pytest.mark.parametrize("binder", [cj.Binder(A=9.4, B=24.0, stf=0.5), cj.Binder(A=1.5, B=2.0, stf=2.0)],
                         ids=["stiff", "soft"])
def test_lattice_matches_hand_derivation(shape, binder):
    """Bonds along the lattice axes only (rn=0.5 excludes the diagonals: shear has zero stiffness).

    The transverse bonds carry no load (this lattice has no Poisson effect); every bond in an x-chain
    carries the same force, so its gap strain is ``eps = u / (n h0)`` for
    ``n`` bonds in the gauge ``L = n a``, i.e. ``eps = strain * a / h0``. With ``k`` chains over
    the cross-section ``S``: ``E = k A B pi (a / h0) / S``, peak ``k A (1 - exp(-B stf)) pi / S``
    and failure at ``strain = stf h0 / a``.
    """
    packing = lattice(shape, SPACING)
    res = cj.tension(packing, binder, rn=0.5, rb=1.0, grip=1.5)
    chains = int(np.prod(shape[1:]))
    section = packing.box[1] * (packing.box[2] if len(shape) == 3 else 2.0)
    # nearest neighbours along each axis only, no diagonals
    along_axes = sum(int(np.prod(shape)) // n * (n - 1) for n in shape)
    assert res.info["bonds"] == along_axes
    assert res.modulus == pytest.approx(chains * binder.A * binder.B * np.pi * (SPACING / GAP) / section, rel=0.02)
    peak = chains * binder.A * (1 - np.exp(-binder.B * binder.stf)) * np.pi / section
    assert res.max_stress == pytest.approx(peak, rel=0.02)
    assert res.strain_at_failure == pytest.approx(binder.stf * GAP / SPACING, rel=0.02)
    assert res.failed and res.info["broken"] >= chains


@pytest.mark.parametrize("shape", [(12, 4), (10, 3, 3)], ids=["square-2d", "cubic-3d"])
def test_center_strain_matches_hand_derivation(shape):
    """``strain="center"``: a bridge's strain is ``(d - d0) / d0`` on its centre distance. On the
    lattice above every x-bond has ``d0 = a`` and stretches by ``u / n``, so its strain is the
    sample strain itself: ``E = k A B pi / S``, the same peak, failure at ``strain = stf``."""
    binder = cj.Binder(A=9.4, B=24.0, stf=0.5)
    packing = lattice(shape, SPACING)
    res = cj.tension(packing, binder, rn=0.5, grip=1.5, strain="center")
    chains = int(np.prod(shape[1:]))
    section = packing.box[1] * (packing.box[2] if len(shape) == 3 else 2.0)
    assert res.options["strain"] == "center"
    assert res.modulus == pytest.approx(chains * binder.A * binder.B * np.pi / section, rel=0.02)
    assert res.max_stress == pytest.approx(chains * binder.A * (1 - np.exp(-binder.B * binder.stf)) * np.pi / section,
                                           rel=0.02)
    assert res.strain_at_failure == pytest.approx(binder.stf, rel=0.02)
    assert res.failed


def test_random_packing_is_in_force_balance_and_reports(small_2d):
    res = cj.tension(small_2d, cj.binder_from_table("zhu", 58))
    assert res.failed
    assert res.info["force_balance_error"] < 0.01
    assert np.all(np.isfinite(res.stress)) and np.all(np.isfinite(res.strain))
    assert 0 < res.strain_at_failure < res.strain[-1] + 1e-15
    assert res.max_stress == pytest.approx(res.stress.max())
    # the exact tangent bounds every secant of the (softening) curve from above
    secant = res.stress[1] / res.strain[1]
    assert res.modulus >= secant * (1 - 1e-6)
    d = res.to_dict()
    assert d["options"]["rn"] == 1.0 and d["run_time"] > 0 and len(d["strain"]) == len(res.strain)


def test_larger_rn_bonds_more_and_stiffens(small_2d):
    binder = cj.binder_from_table("najafi", 80)
    a = cj.tension(small_2d, binder, rn=0.5, max_strain=1e-4)
    b = cj.tension(small_2d, binder, rn=1.0, max_strain=1e-4)
    assert b.info["bonds"] > a.info["bonds"]
    assert b.modulus > a.modulus


@pytest.mark.parametrize("kwargs, name", [
    (dict(rn=0.0), "rn"), (dict(rn=-1.0), "rn"), (dict(rn=float("nan")), "rn"), (dict(rb=0.0), "rb"),
    (dict(grip=0.0), "grip"), (dict(grip=30.0), "grip"), (dict(C=-5.0), "C"), (dict(solver="fire"), "solver"),
    (dict(strain="log"), "strain"), (dict(strain="literal"), "strain"), (dict(compression="none"), "compression"),
    (dict(max_strain=-1.0), "max_strain"), (dict(contact="no"), "contact"), (dict(rnn=1.0), "rnn"),
    (dict(model="rn=1"), "model"), (dict(control=0.5), "control"), (dict(solver_options="x"), "solver_options"),
    (dict(smooth=0.05, compression="literal"), "smooth"), (dict(smooth=0.05, solver="dynamics"), "smooth"),
    (dict(grip="5"), "grip"), (dict(rn=[1.0, 2.0]), "rn"), (dict(rb="1"), "rb"), (dict(progress="yes"), "progress"),
])
def test_bad_options_raise_value_errors_naming_them(small_2d, kwargs, name):
    with pytest.raises(ValueError, match=name):
        cj.tension(small_2d, cj.binder_from_table("zhu", 58), **kwargs)


def test_a_bond_model_passed_whole_equals_its_fields_as_keywords(small_2d):
    binder = cj.binder_from_table("zhu", 58)
    model = cj.BondModel(rn=0.8, rb=0.9, contact=False)
    control = cj.LoadControl(max_strain=2e-4)
    whole = cj.tension(small_2d, binder, model=model, control=control)
    fields = cj.tension(small_2d, binder, 0.8, 0.9, contact=False, max_strain=2e-4)
    # a keyword replaces the one field it names, the rest of the model stays
    override = cj.tension(small_2d, binder, model=model, control=control, rn=1.0)
    assert whole.options == fields.options and whole.options["rn"] == 0.8 and override.options["rn"] == 1.0
    assert override.options["contact"] is False and override.options["max_strain"] == 2e-4
    np.testing.assert_array_equal(whole.stress, fields.stress)
    assert whole.modulus == fields.modulus and override.info["bonds"] > whole.info["bonds"]


def test_bad_packings_are_refused():
    good = lattice((6, 3))
    binder = cj.binder_from_table("zhu", 58)
    outside = lattice((6, 3))
    outside.positions = outside.positions.copy()
    outside.positions[0, 0] = -0.5
    with pytest.raises(ValueError, match="positions"):
        cj.tension(outside, binder)
    nan = lattice((6, 3))
    nan.positions = nan.positions.copy()
    nan.positions[1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        cj.tension(nan, binder)
    with pytest.raises(ValueError, match="too short|grip"):
        cj.tension(good, binder, grip=6.2)
    with pytest.raises(ValueError, match="binder"):
        cj.tension(good, {"A": 1.0})
    with pytest.raises(ValueError, match="rn"):
        cj.tension(good, binder, rn=0.01)  # no pair that close: nothing bonded
    # A binder valid on its own whose modulus makes the derived contact stiffness overflow: the
    # message names A*B, not the C the user never set.
    with pytest.raises(ValueError, match=r"A\*B"):
        cj.tension(good, cj.Binder(1e6, 1e6, 2.0))


@pytest.mark.parametrize("smooth", [None, 0.1])
def test_the_progress_bar_says_compiling_then_shows_strain_and_stress(small_2d, capsys, smooth):
    """The bar's last figures are the curve's last point, in % and MPa (the hard model's host
    loop and the smooth model's driver)."""
    import re

    res = cj.tension(small_2d, cj.Binder(15.5, 29.0, 0.41), smooth=smooth, progress=True)
    err = capsys.readouterr().err
    assert "tension 2D (compiling)" in err
    shown = re.findall(r"strain ([-\d.e+]+) %, stress ([-\d.e+]+) MPa", err)
    assert shown, err[-500:]
    strain, stress = (float(v) for v in shown[-1])
    assert strain == pytest.approx(100 * res.strain[-1], rel=5e-3)
    assert stress == pytest.approx(res.stress[-1], rel=5e-4, abs=1e-6 * res.max_stress)
