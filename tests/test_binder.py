import math
import re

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
    assert cj.parse_binder(" Najafi-40 ") == cj.parse_binder("NAJAFI-40") == cj.binder_from_table("najafi", 40)
    assert cj.parse_binder("A=9.4,B=24,stf=2.0") == cj.Binder(9.4, 24.0, 2.0)
    assert cj.parse_binder(" stf=0.4 , A=1e3,B=2") == cj.Binder(1000.0, 2.0, 0.4)


@pytest.mark.parametrize("spec, words", [
    ("foo", "Table 1 name"), ("zhu-7", "latex must be one of"), ("A=1,B=2", "gives no stf"),
    ("A=1,B=2,stf=x", "binder stf must be a number, got 'x'"), ("A=1,C=2,stf=1", "got 'C=2'"),
    ("A=1,A=2,B=1,stf=1", "gives A twice"), ("A=-1,B=2,stf=1", "Binder.A"), ("A=1,B=2,stf=500", "Binder.stf"),
])
def test_a_bad_binder_spec_names_what_is_wrong(spec, words):
    with pytest.raises(ValueError, match=re.escape(words)):
        cj.parse_binder(spec)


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
