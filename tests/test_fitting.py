"""The fitting package: targets, parameter space, the film fit and a twin calibration."""
import json
import time
import warnings

import numpy as np
import pytest

import coatjax as cj
from fitting import QUANTITIES, Space, Target, calibrate, film_figures, fit_film, profile_rn, read_targets, write_targets
from coatjax import io
from fitting.calibrate import _state_problem
from fitting.loss import simulate


def test_target_checks_its_fields():
    with pytest.raises(ValueError, match="test"):
        Target("shear", "modulus", 1.0, 0.1)
    with pytest.raises(ValueError, match="quantity"):
        Target("tension", "toughness", 1.0, 0.1)
    with pytest.raises(ValueError, match="sigma"):
        Target("tension", "modulus", 1.0, 0.0)
    with pytest.raises(ValueError, match=r"Target\.value must be a number"):
        Target("tension", "modulus", "abc", 1.0)
    with pytest.raises(ValueError, match=r"Target\.sigma must be a number"):
        Target("tension", "modulus", 1.0, "")


def test_targets_round_trip_through_csv(tmp_path):
    targets = [Target("tension", "modulus", 350.0, 20.0, "a paper, Table 2"),
               Target("bending", "strain_at_failure", 0.012, 0.002, "a paper, Fig. 5")]
    write_targets(targets, tmp_path / "t.csv")
    assert read_targets(tmp_path / "t.csv") == targets
    # A bad file names itself, the line (as an editor counts it) and what is wrong there.
    head = "# measured\ntest,quantity,value,sigma,source\n"
    for body, words in [("tension,modulus,350\n", "line 3: 3 fields for the 5 columns"),
                        ("tension,modulus,350,20,a,b\n", "line 3: 6 fields for the 5 columns"),
                        ("tension,modulus,abc,20,a\n", "line 3: Target.value must be a number"),
                        ("tension,modulus,350,20,a\n\nbending,modulus,1,,b\n", "line 5: Target.sigma must be a number"),
                        ("", "a header and no targets")]:
        (tmp_path / "bad.csv").write_text(head + body)
        with pytest.raises(ValueError, match="bad.csv.*" + words.replace(".", r"\.")):
            read_targets(tmp_path / "bad.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="no header and no targets"):
        read_targets(tmp_path / "empty.csv")


def test_parameter_space_round_trip_and_bounds():
    space = Space((0.05, 2.0))
    params = dict(A=12.0, B=3.5, rn=1.3)
    back = space.to_params(space.to_z(params))
    assert all(abs(back[k] - v) < 1e-12 * v for k, v in params.items())
    # Any z maps inside the valid ranges: nothing is clipped.
    for z in (np.array([-50.0, 50.0, -40.0]), np.array([30.0, -30.0, 40.0])):
        p = space.to_params(z)
        assert p["A"] > 0 and p["B"] > 0 and 0.05 <= p["rn"] <= 2.0
    with pytest.raises(ValueError, match="rn"):
        space.to_z(dict(A=1.0, B=1.0, rn=3.0))
    with pytest.raises(ValueError, match="init gives no B"):
        space.to_z(dict(A=1.0, rn=1.0))
    with pytest.raises(ValueError, match="A must be a number"):
        space.to_z(dict(A="x", B=1.0, rn=1.0))
    z = space.to_z(params)
    h = 1e-6
    fd = [(space.to_params(z + h * e)[n] - space.to_params(z - h * e)[n]) / (2 * h) for e, n in zip(np.eye(3), "A B rn".split())]
    np.testing.assert_allclose(space.jacobian(z), fd, rtol=1e-7)


def test_film_fit_recovers_table_1():
    """Eq. (1) fitted to each film's modulus and maximum stress: Table 1's A is the maximum
    stress and B = E/A, which is the fit wherever the curve saturates before the film breaks."""
    for row in cj.binder_table():
        A, B, stf = row["A_MPa"], row["B"], row["stf_pct"] / 100
        # The film as eq. (1) describes it, then the fit from its two figures:
        modulus, peak = film_figures(A, B, stf)
        A_fit, B_fit = fit_film(modulus, peak, stf)
        assert abs(A_fit / A - 1) < 1e-10 and abs(B_fit / B - 1) < 1e-10
        # Table 1's own numbers (E, max stress = A): the fit equals (A, E/A) to within the part of
        # eq. (1) still unsaturated at stf.
        A_tab, B_tab = fit_film(row["E_MPa"], A, stf)
        unsaturated = np.exp(-B * stf)
        assert abs(A_tab / A - 1) <= 2 * unsaturated + 0.01 and abs(B_tab * A_tab / row["E_MPa"] - 1) < 1e-9


def test_twin_calibration_recovers_A_and_B(tmp_path):
    """Targets made by the smooth model at known A, B; the fit starts a factor ~2 away."""
    packing = cj.pack(2, (24, 8), seed=0)
    options = dict(smooth=0.1, max_strain=0.004)
    true = dict(A=15.5, B=29.0, rn=1.0)
    figures, _, _ = simulate("tension", packing, true, stf=0.41, **options)
    targets = [Target("tension", q, float(v), 0.01 * abs(float(v))) for q, v in zip(("modulus", "max_stress"), figures)]
    save = tmp_path / "fit.json"
    fit = calibrate(targets, packing, stf=0.41, init=dict(A=8.0, B=15.0, rn=1.0), fixed=("rn",), steps=3,
                    progress=False, save=save, **options)
    assert len(fit.loss_history) >= 2 and fit.loss_history[-1] < fit.loss_history[0]
    state = json.loads(save.read_text())
    assert state["simulations"] == fit.simulations
    # Resume from the saved state and finish.
    fit = calibrate(targets, packing, stf=0.41, init=dict(A=8.0, B=15.0, rn=1.0), fixed=("rn",), steps=20,
                    progress=False, save=save, resume=True, **options)
    assert fit.simulations > state["simulations"]
    assert abs(fit.params["A"] / true["A"] - 1) < 0.05 and abs(fit.params["B"] / true["B"] - 1) < 0.05
    assert fit.params["rn"] == 1.0 and fit.uncertainty["rn"] == 0.0
    assert fit.loss_history[-1] < 1e-6 * fit.loss_history[0]
    assert all(np.isfinite(list(fit.uncertainty.values()))) and fit.identifiable == {"A": True, "B": True}


def test_hard_residuals_fit_the_hard_model_past_the_surrogate_bias():
    """Targets made by the hard model; the surrogate (w = 0.1) misses them at the truth by
    several sigma, so fitting it lands off the truth, while ``residuals="hard"`` (hard residuals,
    smooth Jacobian) lands on it."""
    packing = cj.pack(2, (24, 8), seed=0)
    true = dict(A=15.5, B=29.0, rn=1.0)
    hard, jac, _ = simulate("tension", packing, true, stf=0.41, smooth=None)
    assert jac is None
    smooth, _, _ = simulate("tension", packing, true, stf=0.41, smooth=0.1)
    targets = [Target("tension", q, float(v), 0.01 * abs(float(v))) for q, v in zip(("modulus", "max_stress"), hard)]
    assert abs(smooth[1] / hard[1] - 1) > 0.02  # the surrogate's peak bias, in sigmas: > 2
    fit = calibrate(targets, packing, stf=0.41, init=dict(A=8.0, B=15.0, rn=1.0), fixed=("rn",), steps=20,
                    progress=False, smooth=0.1, residuals="hard")
    assert abs(fit.params["A"] / true["A"] - 1) < 2e-3 and abs(fit.params["B"] / true["B"] - 1) < 2e-3
    assert np.abs(fit.residuals).max() < 0.1
    with pytest.raises(ValueError, match="smooth must be a surrogate width"):
        calibrate(targets, packing, stf=0.41, init=true, smooth=None, progress=False)
    with pytest.raises(ValueError, match="residuals must be one of"):
        calibrate(targets, packing, stf=0.41, init=true, residuals="exact", progress=False)


def test_calibrate_takes_an_optax_optimizer_and_checks_resume(tmp_path):
    import optax

    packing = cj.pack(2, (24, 8), seed=0)
    options = dict(smooth=0.1, max_strain=0.004)
    figures, _, _ = simulate("tension", packing, dict(A=15.5, B=29.0, rn=1.0), stf=0.41, **options)
    targets = [Target("tension", "modulus", float(figures[0]), 0.01 * float(figures[0]))]
    save = tmp_path / "adam.json"
    fit = calibrate(targets, packing, stf=0.41, init=dict(A=12.0, B=29.0, rn=1.0), fixed=("B", "rn"), steps=3,
                    optimizer=optax.adam(0.1), progress=False, save=save, **options)
    assert fit.simulations == 4 and len(fit.loss_history) == 4  # the start and one per step
    assert fit.loss_history[-1] < fit.loss_history[0]
    with pytest.raises(ValueError, match="other targets or settings"):
        calibrate(targets, packing, stf=0.5, init=dict(A=12.0, B=29.0, rn=1.0), fixed=("B", "rn"), steps=1,
                  optimizer=optax.adam(0.1), progress=False, save=save, resume=True, **options)
    # A state cut at any byte (a copy interrupted, a disk full) is reported by name and never
    # trusted; only the whole file resumes.
    data = save.read_bytes()
    whole = json.loads(data)
    for cut in range(len(data) + 1):
        save.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            saved = io.read_saved_json(save, whole["setup"], "calibration state")
        if cut < len(data):
            assert saved is None and len(caught) == 1 and str(save) in str(caught[0].message), cut
        else:
            assert saved == whole and not caught and _state_problem(saved, whole, 1) is None
    assert "z is not" in _state_problem(dict(whole, z=whole["z"][:-1]), whole, 1)
    assert "spread" in _state_problem(dict(whole, spread=[1.0, "x"]), whole, 1)
    # Resumed from a cut file: a warning, then a fit from the start that gives the same answer.
    save.write_bytes(data[: len(data) // 2])
    with pytest.warns(RuntimeWarning, match="unreadable calibration state"):
        again = calibrate(targets, packing, stf=0.41, init=dict(A=12.0, B=29.0, rn=1.0), fixed=("B", "rn"), steps=3,
                          optimizer=optax.adam(0.1), progress=False, save=save, resume=True, **options)
    assert again.loss_history == pytest.approx(fit.loss_history, rel=1e-9)


def test_multi_blend_calibration_shares_rn_and_fits_each_blend(tmp_path):
    """Two blends at once: each gets its own A and B, rn is one coordinate for both."""
    packing = cj.pack(2, (24, 8), seed=0)
    options = dict(smooth=0.1, max_strain=0.004)
    true = {"zhu-58": (15.5, 29.0, 0.41), "najafi-80": (4.9, 15.0, 0.8)}
    targets = []
    for blend, (A, B, stf) in true.items():
        figures, _, _ = simulate("tension", packing, dict(A=A, B=B, rn=1.0), stf=stf, **options)
        targets += [Target("tension", q, float(v), 0.01 * abs(float(v)), blend=blend)
                    for q, v in zip(("modulus", "max_stress"), figures)]
    write_targets(targets, tmp_path / "blends.csv")
    assert read_targets(tmp_path / "blends.csv") == targets
    stf = {b: v[2] for b, v in true.items()}
    with pytest.raises(ValueError, match="stf must map each blend"):
        calibrate(targets, packing, stf=0.41, init=dict(A=8.0, B=20.0, rn=1.0), fixed=("rn",), progress=False)
    with pytest.raises(ValueError, match="A gives no value for blend"):
        calibrate(targets, packing, stf=stf, init=dict(A={"zhu-58": 8.0}, B=20.0, rn=1.0), progress=False)
    fit = calibrate(targets, packing, stf=stf, init=dict(A={"zhu-58": 8.0, "najafi-80": 9.0}, B=20.0, rn=1.0),
                    fixed=("rn",), steps=30, progress=False, **options)
    assert fit.labels == ("A[zhu-58]", "B[zhu-58]", "A[najafi-80]", "B[najafi-80]", "rn")
    for blend, (A, B, _) in true.items():
        assert abs(fit.params["A"][blend] / A - 1) < 0.01 and abs(fit.params["B"][blend] / B - 1) < 0.01
        assert 0 < fit.uncertainty["A"][blend] < A and fit.identifiable["B"][blend]
    assert fit.params["rn"] == 1.0 and fit.uncertainty["rn"] == 0.0 and "rn" not in fit.identifiable
    assert fit.covariance.shape == (5, 5) and fit.simulations % 2 == 0  # one run per blend and evaluation


def _stand_in(test, packing, params, *, stf, **options):
    """A stand-in for ``loss.simulate`` with known figures and derivatives: modulus ``A B rn``,
    peak ``A rn^2 stf``, failure strain ``stf / rn``."""
    A, B, rn = params["A"], params["B"], params["rn"]
    value = np.array([A * B * rn, A * rn**2 * stf, stf / rn])
    jac = np.array([[B * rn, A * rn, A * B], [rn**2 * stf, 0.0, 2 * A * rn * stf], [0.0, 0.0, -stf / rn**2]])
    return value, jac, True


def test_profile_search_finds_rn_and_its_uncertainty(monkeypatch, tmp_path):
    """``profile_rn`` on the stand-in model, where the profile is known: A, B always meet the
    modulus and peak, so ``L_p(rn) = ((stf/rn - stf/rn0) / sigma)^2 / 2``, minimal at rn0 with
    ``sigma_rn = sigma rn0^2 / stf``. Also: warm starts, resume without rerunning, a flat profile
    flagged, bad bounds rejected."""
    from fitting import loss, profile

    monkeypatch.setattr(loss, "simulate", _stand_in)
    starts = []
    real = profile.calibrate
    monkeypatch.setattr(profile, "calibrate", lambda *a, **k: starts.append(dict(k["init"])) or real(*a, **k))
    packing = cj.pack(2, (24, 8), seed=0)
    stf, truth, sigma = 0.4, dict(A=2.0, B=5.0, rn=1.2), 0.002
    value = _stand_in("tension", None, truth, stf=stf)[0]
    targets = [Target("tension", q, v, s) for q, v, s in zip(("modulus", "max_stress", "strain_at_failure"), value,
                                                             (0.01 * value[0], 0.01 * value[1], sigma))]
    save = tmp_path / "profile.json"
    run = lambda resume=False, targets=targets: profile_rn(targets, packing, stf=stf, init=dict(A=4.0, B=2.5, rn=9.0),
                                                           bounds=(0.5, 1.9), xtol=1e-3, steps=30, progress=False,
                                                           save=save, resume=resume)
    prof = run()
    assert abs(prof.fit.params["rn"] - truth["rn"]) < 2e-3
    for k in ("A", "B"):
        assert abs(prof.fit.params[k] / truth[k] - 1) < 5e-3
    assert prof.fit.uncertainty["rn"] == pytest.approx(sigma * truth["rn"] ** 2 / stf, rel=0.05)
    assert prof.fit.identifiable == dict(A=True, B=True, rn=True)
    assert min(prof.loss) == prof.fit.loss_history[-1] and len(prof.rn) == len(starts) <= 12
    # The first inner fit starts from init (its rn replaced), later ones from the nearest rn's fit.
    assert starts[0] == dict(A=4.0, B=2.5, rn=prof.rn[0])
    nearest = min(prof.rn[:2], key=lambda x: abs(x - prof.rn[2]))
    assert starts[2]["A"] == prof.params[prof.rn.index(nearest)]["A"]
    assert prof.fit.simulations == sum(prof.simulations)
    # Resumed: the same path through the saved rn, and only the best point's inner fit rerun.
    starts.clear()
    again = run(resume=True)
    assert again.rn == prof.rn and again.loss == prof.loss and len(starts) == 1
    with pytest.raises(ValueError, match="holds a profile of other targets"):
        run(resume=True, targets=targets[:2])
    # A, B fitted to the modulus and peak alone (which they meet exactly at any rn), the failure
    # strain added at that A, B: the same curve here, one run more per rn.
    staged = profile_rn(targets, packing, stf=stf, init=dict(A=4.0, B=2.5), inner=targets[:2], bounds=(0.5, 1.9),
                        xtol=1e-3, steps=30, progress=False)
    assert abs(staged.fit.params["rn"] - truth["rn"]) < 2e-3
    assert staged.fit.loss_history[-1] == min(staged.loss) > 0 and staged.fit.identifiable["rn"]
    with pytest.raises(ValueError, match="inner must be a non-empty sublist"):
        profile_rn(targets[:2], packing, stf=stf, init=truth, inner=targets[1:], progress=False)
    # Without the failure strain, A and B absorb any rn: the profile is flat and rn undetermined.
    with pytest.warns(RuntimeWarning, match="do not determine rn"):
        flat = profile_rn(targets[:2], packing, stf=stf, init=truth, bounds=(0.5, 1.9), maxiter=6, progress=False)
    assert not flat.fit.identifiable["rn"]
    with pytest.raises(ValueError, match="bounds must satisfy"):
        profile_rn(targets, packing, stf=stf, init=truth, bounds=(1.5, 1.0), progress=False)


def test_multi_blend_jacobian_puts_each_blend_in_its_columns(monkeypatch):
    """The residual Jacobian: a blend's A, B columns hold its own sensitivities, the shared rn
    column every blend's; checked against a stand-in simulation with known derivatives."""
    from fitting import loss
    from fitting.parameters import Space

    monkeypatch.setattr(loss, "simulate", _stand_in)
    targets = [Target("tension", "modulus", 1.0, 0.5, blend="a"), Target("tension", "max_stress", 1.0, 2.0, blend="b"),
               Target("tension", "strain_at_failure", 0.1, 0.1, blend="b")]
    space = Space((0.1, 2.0), ("a", "b"))
    z = space.to_z(dict(A={"a": 2.0, "b": 3.0}, B={"a": 5.0, "b": 7.0}, rn=1.2))
    stf = {"a": 0.3, "b": 0.6}
    packing = cj.pack(2, (24, 8), seed=0)
    r, J, n = loss.residuals(targets, packing, space, z, stf=stf)
    assert n == 2
    # Chain rule through z, against central differences of the residuals.
    h = 1e-6
    fd = np.stack([(loss.residuals(targets, packing, space, z + h * e, stf=stf)[0]
                    - loss.residuals(targets, packing, space, z - h * e, stf=stf)[0]) / (2 * h) for e in np.eye(z.size)], 1)
    np.testing.assert_allclose(J * space.jacobian(z)[None, :], fd, rtol=1e-7, atol=1e-9)
    assert J[0, 2] == 0 and J[1, 0] == 0 and J[0, 4] != 0 and J[2, 4] != 0


def test_an_ensemble_fit_meets_the_ensemble_mean_with_its_spread_in_sigma(monkeypatch):
    """Each packing of an ensemble answers the stand-in model times its own factor ``f_k``: the
    targets are the ensemble mean at the truth, which a fit on the ensemble recovers exactly and
    a fit on one realisation cannot. The ensemble's standard error at the start is added to the
    sigmas, every sample-run is counted, and bad ensembles are refused."""
    from fitting import loss

    packings = [cj.pack(2, (24, 8), seed=s) for s in range(4)]
    factor = dict(zip(map(id, packings), (0.9, 1.0, 1.05, 1.15)))
    monkeypatch.setattr(loss, "simulate", lambda test, packing, params, *, stf, **o: tuple(
        a * factor[id(packing)] if i < 2 else a for i, a in enumerate(_stand_in(test, packing, params, stf=stf))))
    stf, truth, init = 0.4, dict(A=2.0, B=5.0, rn=1.2), dict(A=3.0, B=4.0, rn=1.0)
    mean = np.mean(list(factor.values()))
    value = mean * _stand_in("tension", None, truth, stf=stf)[0]
    targets = [Target("tension", q, v, 0.01 * v) for q, v in zip(QUANTITIES, value)]
    fit = calibrate(targets, packings, stf=stf, init=init, steps=30, progress=False)
    assert fit.converged and fit.ensemble == 4
    for k in ("A", "B", "rn"):
        assert fit.params[k] == pytest.approx(truth[k], rel=2e-3)  # stopped within 1 % of the sigmas
    start = np.array(list(factor.values()))[:, None] * _stand_in("tension", None, init, stf=stf)[0]
    np.testing.assert_allclose(fit.spread, start.std(axis=0, ddof=1) / 2, rtol=1e-12)
    assert fit.simulations % 4 == 0 and fit.simulations >= 8  # four sample-runs per evaluation
    # One realisation (factor 1.15) is fitted to its own figures, not to the coating's mean.
    one = calibrate(targets, packings[3], stf=stf, init=init, steps=30, progress=False)
    assert one.ensemble == 1 and np.all(one.spread == 0)
    assert abs(one.params["A"] * one.params["B"] * one.params["rn"] * 1.15 / (mean * 12.0) - 1) < 1e-3
    assert abs(one.params["A"] / truth["A"] - 1) > 0.05
    with pytest.raises(ValueError, match="packing must be a coatjax.Packing or a non-empty list"):
        calibrate(targets, [], stf=stf, init=init, progress=False)
    with pytest.raises(ValueError, match="share one dimension"):
        calibrate(targets, [packings[0], cj.pack(3, (12, 4, 4), seed=0)], stf=stf, init=init, progress=False)


class _CountingExecutor:
    """A ``concurrent.futures`` thread pool that counts the tasks it is given."""

    def __init__(self, delay=0.0):
        from concurrent.futures import ThreadPoolExecutor

        self.pool, self.tasks, self.delay = ThreadPoolExecutor(2), 0, delay

    def submit(self, fn, *args, **kwargs):
        self.tasks += 1
        time.sleep(self.delay)  # a slow scheduler's round trip
        return self.pool.submit(fn, *args, **kwargs)


def test_an_ensemble_runs_on_an_executor_with_the_same_answers(monkeypatch):
    """An executor gets one task per packing and changes no figure: the hard model on two real
    packings in threads equals the members run here, and with ``choose=False`` calibrate and
    profile_rn hand their every ensemble evaluation to it."""
    from fitting import Schedule, loss

    packings = [cj.pack(2, (24, 8), seed=s) for s in range(2)]
    params = dict(A=15.5, B=29.0, rn=1.0)
    here = loss.ensemble_figures("tension", packings, params, stf=0.41, smooth=None, max_strain=0.004)
    pool = _CountingExecutor()
    there = loss.ensemble_figures("tension", packings, params, stf=0.41, smooth=None, max_strain=0.004,
                                  executor=Schedule(pool, choose=False))
    assert pool.tasks == 2 and here[3] == there[3]
    for a, b in zip(here[::2], there[::2]):
        np.testing.assert_array_equal(a, b)
    monkeypatch.setattr(loss, "simulate", _stand_in)
    stf, truth = 0.4, dict(A=2.0, B=5.0, rn=1.2)
    targets = [Target("tension", q, v, 0.01 * v) for q, v in zip(QUANTITIES, _stand_in("tension", None, truth, stf=stf)[0])]
    pool = _CountingExecutor()
    fit = calibrate(targets, packings, stf=stf, init=dict(A=3.0, B=4.0, rn=1.0), steps=5, progress=False,
                    executor=Schedule(pool, choose=False))
    assert pool.tasks == fit.simulations > 0
    assert list(fit.schedule) == ["tension, smooth 0.05"] and fit.schedule["tension, smooth 0.05"]["ran"] == "executor"
    pool = _CountingExecutor()
    prof = profile_rn(targets, packings, stf=stf, init=dict(A=3.0, B=4.0), inner=targets[:2], bounds=(0.9, 1.4),
                      maxiter=3, steps=3, progress=False, executor=Schedule(pool, choose=False))
    assert pool.tasks == prof.fit.simulations > 0
    with pytest.raises(ValueError, match="executor must be None, a dask.distributed.Client"):
        calibrate(targets, packings, stf=stf, init=dict(A=3.0, B=4.0, rn=1.0), progress=False, executor=4)


@pytest.mark.parametrize("faster", ["here", "executor"])
def test_an_executor_takes_the_members_only_where_it_is_faster(monkeypatch, faster):
    """The first evaluation runs here, the second on the executor, the rest wherever that was
    faster: a stand-in member that takes 0.1 s here and nothing on a worker thread (the executor
    wins), or an executor whose every task waits 0.1 s first (here wins)."""
    import threading

    from fitting import loss

    main = threading.main_thread()

    def member(*args, **kwargs):
        if faster == "executor" and threading.current_thread() is main:
            time.sleep(0.1)
        return _stand_in(*args, **kwargs)

    monkeypatch.setattr(loss, "simulate", member)
    pool = _CountingExecutor(delay=0.1 if faster == "here" else 0.0)
    stf, truth = 0.4, dict(A=2.0, B=5.0, rn=1.2)
    targets = [Target("tension", q, v, 0.01 * v) for q, v in zip(QUANTITIES, _stand_in("tension", None, truth, stf=stf)[0])]
    packings = [cj.pack(2, (24, 8), seed=s) for s in range(2)]
    fit = calibrate(targets, packings, stf=stf, init=dict(A=3.0, B=4.0, rn=1.0), steps=5, progress=False,
                    executor=pool)
    (kind, entry), = fit.schedule.items()
    assert kind == "tension, smooth 0.05" and entry["ran"] == faster and set(entry["seconds"]) == {"here", "executor"}
    evaluations = fit.simulations // len(packings)
    assert evaluations > 2
    # One evaluation's members went to the executor to be timed; the rest only if it was faster.
    assert pool.tasks == len(packings) * (evaluations - 1 if faster == "executor" else 1)


def test_a_fit_says_when_it_did_not_converge(monkeypatch):
    """Out of steps, or stuck far above the targets' noise (rn held away from the truth while the
    failure strain pins it): ``converged`` is False, ``reason`` says why, and a RuntimeWarning
    is raised; a fit that meets its targets says so."""
    from fitting import loss

    monkeypatch.setattr(loss, "simulate", _stand_in)
    packing = cj.pack(2, (24, 8), seed=0)
    stf, truth = 0.4, dict(A=2.0, B=5.0, rn=1.2)
    value = _stand_in("tension", None, truth, stf=stf)[0]
    targets = [Target("tension", q, v, 0.01 * v) for q, v in zip(QUANTITIES, value)]
    with pytest.warns(RuntimeWarning, match="did not converge: stopped after 1 steps"):
        short = calibrate(targets, packing, stf=stf, init=dict(A=4.0, B=2.5, rn=1.0), steps=1, progress=False)
    assert not short.converged and "stopped after 1 steps" in short.reason
    with pytest.warns(RuntimeWarning, match="largest residual is"):
        held = calibrate(targets, packing, stf=stf, init=dict(A=4.0, B=2.5, rn=1.0), fixed=("rn",), steps=30,
                         progress=False)
    assert not held.converged and np.abs(held.residuals).max() > 3
    good = calibrate(targets, packing, stf=stf, init=dict(A=4.0, B=2.5, rn=1.0), steps=30, progress=False)
    assert good.converged and np.abs(good.residuals).max() < 3, good.reason
    for steps in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="steps must be a whole number"):
            calibrate(targets, packing, stf=stf, init=truth, steps=steps, progress=False)


def test_a_fit_stops_once_its_loss_has_settled(monkeypatch):
    """Two accepted steps in a row that each lower the loss by less than ``SETTLED`` end the fit
    (converged where the residuals meet the targets); steps that lower it by more do not."""
    import importlib

    from fitting import loss

    calibrate_lib = importlib.import_module("fitting.calibrate")  # the module, not the function
    monkeypatch.setattr(loss, "simulate", _stand_in)
    packing = cj.pack(2, (24, 8), seed=0)
    stf, truth = 0.4, dict(A=2.0, B=5.0, rn=1.2)
    value = _stand_in("tension", None, truth, stf=stf)[0]
    targets = [Target("tension", q, v, 0.01 * v) for q, v in zip(QUANTITIES, value)]
    init = dict(A=2.2, B=4.6, rn=1.15)
    full = calibrate(targets, packing, stf=stf, init=init, steps=30, progress=False)
    decreases = -np.diff(full.loss_history)
    assert "settled" not in full.reason and len(full.loss_history) > 3
    # With the threshold above every decrease the fit makes, it stops after its first two steps.
    monkeypatch.setattr(calibrate_lib, "SETTLED", 1.01 * decreases.max())
    settled = calibrate(targets, packing, stf=stf, init=init, steps=30, progress=False)
    assert len(settled.loss_history) == 3 and "the loss settled" in settled.reason
    assert settled.loss_history == full.loss_history[:3]
    # Just below the second step's decrease, the count restarts there and the fit goes on.
    monkeypatch.setattr(calibrate_lib, "SETTLED", 0.99 * decreases[1])
    later = calibrate(targets, packing, stf=stf, init=init, steps=30, progress=False)
    assert len(later.loss_history) > 3


def test_a_parameter_the_targets_do_not_see_has_infinite_uncertainty():
    from fitting.calibrate import gauss_newton_covariance

    rng = np.random.default_rng(0)
    J = rng.standard_normal((4, 3))
    np.testing.assert_allclose(gauss_newton_covariance(J), np.linalg.inv(J.T @ J), rtol=1e-10)
    blind = J.copy()
    blind[:, 2] = 0.0  # no target moves with the third parameter
    cov = gauss_newton_covariance(blind)
    assert np.isinf(cov[2, 2]) and np.all(np.isfinite(np.diag(cov)[:2]))
    np.testing.assert_allclose(cov[:2, :2], np.linalg.inv(blind[:, :2].T @ blind[:, :2]), rtol=1e-10)
    tied = J.copy()
    tied[:, 1] = 2.0 * tied[:, 0]  # only the combination p0 + 2 p1 is seen
    assert np.all(np.isinf(np.diag(gauss_newton_covariance(tied))[:2]))
