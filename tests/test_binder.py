import math

import pytest

import coatjax as cj


def test_table_rows_match_the_csv_and_E_is_A_times_B():
    rows = cj.binder_table()
    assert {r["source"] for r in rows} == {"zhu", "najafi"}
    assert len(rows) == 8
    for r in rows:
        b = cj.binder_from_table(r["source"], r["latex_wt_pct"])
        assert b.A == r["A_MPa"] and b.B == r["B"]
        assert math.isclose(b.stf, r["stf_pct"] / 100)
        # Table 1 prints E rounded; A*B reproduces it within 3 %.
        assert b.E == pytest.approx(r["E_MPa"], rel=0.03)


def test_parse_binder_spec():
    assert cj.parse_binder("zhu-77") == cj.binder_from_table("zhu", 77)


@pytest.mark.parametrize("kwargs, name", [
    (dict(A=-1.0, B=2.0, stf=0.1), "Binder.A"),
    (dict(A=1.0, B=0.0, stf=0.1), "Binder.B"),
    (dict(A=1.0, B=2.0, stf=float("nan")), "Binder.stf"),
    (dict(A=1.0, B=2.0, stf=0.0), "Binder.stf"),
    (dict(A=[9.4], B=24.0, stf=2.0), "Binder.A"), (dict(A=9.4, B="24", stf=2.0), "Binder.B"),
])
def test_bad_binder_names_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        cj.Binder(**kwargs)


@pytest.mark.parametrize("source, latex, name", [("smith", 77, "source"), ("zhu", 50, "latex")])
def test_bad_table_lookup(source, latex, name):
    with pytest.raises(ValueError, match=name):
        cj.binder_from_table(source, latex)
