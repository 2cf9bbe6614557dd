"""A small draw of ``benchmarks/stress_inputs.py``: over a wide prior of binders, bridges and PVCs,
every run returns sound figures, is refused with a message naming a parameter, or says it is not
valid; none returns a non-finite or non-positive modulus marked valid."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location("stress_inputs",
                                               Path(__file__).parents[1] / "benchmarks" / "stress_inputs.py")
stress_inputs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stress_inputs)


def test_wide_prior_runs_are_sound_refused_or_flagged(small_2d):
    rng = np.random.default_rng(3)
    draws = [stress_inputs.draw(rng, dims=(2,), models=("hard",)) for _ in range(8)]
    # Two draws pushed past what the model accepts: each must be refused by name, not run.
    draws += [dict(draws[0], A=1e7), dict(draws[1], rb=2.5)]
    outcomes = [stress_inputs.outcome(p, small_2d) for p in draws]
    kinds = [o["outcome"] for o in outcomes]
    assert "unflagged" not in kinds, [o["message"] for o in outcomes if o["outcome"] == "unflagged"]
    assert kinds[-2:] == ["refused", "refused"]
    assert "Binder.A" in outcomes[-2]["message"] and "rb" in outcomes[-1]["message"]
    assert kinds.count("valid") >= 3  # the prior is not all refusals
    for o in outcomes:
        if o["outcome"] == "valid":
            assert all(np.isfinite(o["figures"])) and o["figures"][0] > 0


def test_an_unsound_result_marked_valid_is_counted_unflagged(monkeypatch, small_2d):
    """The classification can fail: a run returning a NaN modulus as valid is caught."""
    import dataclasses

    import coatjax as cj

    real = cj.tension
    monkeypatch.setattr(cj, "tension", lambda *a, **k: dataclasses.replace(real(*a, **k), modulus=float("nan")))
    params = dict(A=15.5, B=29.0, stf=0.41, rn=1.0, rb=1.0, pvc=0.63, test="tension", dim=2, seed=0, model="hard")
    assert stress_inputs.outcome(params, small_2d)["outcome"] == "unflagged"


def test_a_stopped_stress_run_goes_on_where_it_stopped(monkeypatch):
    """``done`` rows are kept where they are the seed's draws, the rest run; a row of other draws
    is refused, not mixed in."""
    calls = []

    def outcome(params, packing):
        calls.append(params)
        return dict(outcome="valid", message="", seconds=0.0)

    monkeypatch.setattr(stress_inputs, "outcome", outcome)
    monkeypatch.setattr(stress_inputs.cj, "pack", lambda *a, **k: None)
    whole = stress_inputs.stress(4, seed=5)
    calls.clear()
    resumed = stress_inputs.stress(4, seed=5, done=whole[:3])
    assert resumed == whole and len(calls) == 1 and calls[0] == {k: whole[3][k] for k in calls[0]}
    with pytest.raises(ValueError, match="row 1"):
        stress_inputs.stress(4, seed=5, done=[whole[0], dict(whole[1], rn=whole[1]["rn"] + 0.1)])
