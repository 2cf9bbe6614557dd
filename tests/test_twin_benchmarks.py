"""The bookkeeping of the fitting benchmarks (benchmarks/twin_ensemble.py,
benchmarks/interval_coverage.py): what they count is what happened."""
import importlib.util
from pathlib import Path

import numpy as np

from fitting import loss as loss_lib


def _load(name):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


twin = _load("twin_ensemble")
intervals = _load("interval_coverage")


class _Space:
    def to_params(self, z):
        return dict(A=float(z[0]), B=float(z[1]), rn=float(z[2]))


def test_timed_evaluations_count_every_call_and_restore_predict(monkeypatch):
    monkeypatch.setattr(loss_lib, "predict", lambda targets, packing, space, z, **options: ("p", None, None, 4))
    original = loss_lib.predict
    with twin.timed_evaluations([]) as evaluations:
        for z in ([1.0, 2.0, 3.0], [1.5, 2.0, 3.0]):
            assert loss_lib.predict([], None, _Space(), np.array(z), stf=0.4)[-1] == 4
    assert loss_lib.predict is original
    assert [e["sample_runs"] for e in evaluations] == [4, 8]
    assert evaluations[1]["params"] == dict(A=1.5, B=2.0, rn=3.0)
    assert 0 <= evaluations[0]["seconds"] <= evaluations[1]["seconds"]


def test_accepted_trajectory_times_each_accepted_point_at_its_first_evaluation():
    p = [dict(A=a, B=2.0, rn=1.0) for a in (1.0, 2.0, 3.0)]
    evaluations = [dict(sample_runs=4, seconds=1.0, params=p[0]),      # the start
                   dict(sample_runs=8, seconds=9.0, params=p[0]),      # its smooth run, later
                   dict(sample_runs=12, seconds=10.0, params=p[2]),    # a trial that was rejected
                   dict(sample_runs=16, seconds=11.0, params=p[1])]    # the accepted step
    path = twin.accepted_trajectory(evaluations, [p[0], p[1]])
    assert [(e["sample_runs"], e["seconds"], e["params"]) for e in path] == [(4, 1.0, p[0]), (16, 11.0, p[1])]
    truth = dict(A=2.05, B=2.0, rn=1.0)
    assert twin.first_within(path, truth, 0.05) == dict(sample_runs=16, seconds=11.0)
    assert twin.first_within(path, truth, 0.01) is None


def test_coverage_counts_and_the_binomial_range_of_right_intervals():
    truth = dict(A=10.0, rn=1.0)
    twins = [dict(covered={"A": k < 17, "rn": True, "rn (linear)": k < 3},
                  intervals={"A": [8.04, 11.96], "rn": [0.8, 1.2], "rn (linear)": [0.9, 1.0]}) for k in range(20)]
    summary = intervals.coverage(twins, truth)
    assert summary["A"]["covered"] == 17 and summary["rn"]["covered"] == 20 and summary["A"]["of"] == 20
    assert summary["rn (linear)"]["covered"] == 3
    np.testing.assert_allclose([summary["rn"]["median_half_width"], summary["rn (linear)"]["median_half_width"]],
                               [0.2, 0.05])
    low, high = summary["A"]["expected_range"]
    assert low <= 19 <= high and high == 20 and low > 10  # 95 % of 20 is 19, and the range brackets it
    np.testing.assert_allclose(summary["A"]["median_half_width"], 0.196)
