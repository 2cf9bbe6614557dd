"""The quasi-static solver: its answers must not depend on its own step."""
import numpy as np
import pytest

import coatjax as cj


@pytest.mark.parametrize("test", ["tension", "bending"])
def test_halving_the_step_changes_results_by_under_one_percent(small_2d, test):
    run = getattr(cj, test)
    binder = cj.binder_from_table("najafi", 60)
    kw = dict(support=4.0, zone=8.0) if test == "bending" else {}
    coarse = run(small_2d, binder, **kw)
    fine = run(small_2d, binder, solver_options=cj.QuasiStatic(step=0.05, break_tol=2.5e-4), **kw)
    assert fine.info["solver_stats"]["steps"] > coarse.info["solver_stats"]["steps"]
    for q in ("modulus", "max_stress", "strain_at_failure"):
        assert getattr(fine, q) == pytest.approx(getattr(coarse, q), rel=0.01), q


def test_modulus_is_the_slope_of_the_curve_at_small_strain(small_2d):
    """The exact tangent against a secant taken at a strain far below the first break."""
    binder = cj.binder_from_table("zhu", 100)
    res = cj.tension(small_2d, binder, max_strain=1e-9, solver_options=cj.QuasiStatic(step=0.001, force_tol=1e-9))
    secant = res.stress[-1] / res.strain[-1]
    assert secant == pytest.approx(res.modulus, rel=1e-5)


def test_bad_solver_options():
    with pytest.raises(ValueError, match="step"):
        cj.QuasiStatic(step=0.0)
    with pytest.raises(ValueError, match="force_tol"):
        cj.QuasiStatic(force_tol=1.0)
    with pytest.raises(ValueError, match="dtype"):
        cj.QuasiStatic(dtype="float16")
    with pytest.raises(ValueError, match="max_steps must be a whole number"):
        cj.QuasiStatic(max_steps=1.5)


@pytest.mark.parametrize("test", ["tension", "bending"])
def test_float32_agrees_with_float64(small_2d, test):
    """The state is displacements, so float32 keeps the strain of 0.005-radius gaps at 40 radii
    from the origin (positions there round off by 4e-6 radii, a strain of 8e-4 on such a gap)."""
    run = getattr(cj, test)
    binder = cj.binder_from_table("zhu", 58)
    kw = dict(support=4.0, zone=8.0) if test == "bending" else {}
    f64 = run(small_2d, binder, **kw)
    f32 = run(small_2d, binder, solver_options=cj.QuasiStatic(dtype="float32"), **kw)
    assert f32.info["broken"] > 0 and f32.info["solver_stats"]["unconverged"] == 0
    assert f32.info["force_balance_error"] < 1e-3
    assert f32.stress.dtype == np.float64 and f32.positions.dtype == np.float64
    for q in ("modulus", "max_stress", "strain_at_failure"):
        # Not the float64 program run again (that would agree to the last bit), and close to it.
        assert getattr(f32, q) != getattr(f64, q), q
        assert getattr(f32, q) == pytest.approx(getattr(f64, q), rel=1e-3), q


def test_smooth_model_refuses_float32(small_2d):
    with pytest.raises(ValueError, match="dtype"):
        cj.tension(small_2d, cj.binder_from_table("zhu", 58), smooth=0.05, solver_options=cj.QuasiStatic(dtype="float32"))


def test_literal_law_tangent_takes_each_bond_on_its_loading_side(small_2d):
    """With F = C eps in compression the tangent depends on direction; it must match the curve."""
    binder = cj.binder_from_table("zhu", 58)
    bridge = binder.A * binder.B * np.pi * small_2d.mean_radius**2
    res = cj.tension(small_2d, binder, C=100 * bridge, compression="literal", max_strain=1e-8,
                     solver_options=cj.QuasiStatic(step=0.01, force_tol=1e-9))
    assert res.stress[1] / res.strain[1] == pytest.approx(res.modulus, rel=1e-3)
    default = cj.tension(small_2d, binder, max_strain=1e-8)
    assert res.modulus > 1.2 * default.modulus  # stiffer compression, stiffer coating


def test_default_law_does_not_depend_on_C(small_2d):
    binder = cj.binder_from_table("zhu", 58)
    bridge = binder.A * binder.B * np.pi * small_2d.mean_radius**2
    soft, stiff = (cj.bending(small_2d, binder, C=f * bridge, support=4.0, zone=8.0) for f in (1e2, 1e4))
    for q in ("modulus", "max_stress", "strain_at_failure"):
        assert getattr(soft, q) == pytest.approx(getattr(stiff, q), rel=0.01), q


_FLOOR_CHECK = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import coatjax as cj
from coatjax import loading
from coatjax.tension import tension_setup
from coatjax.solvers import quasistatic as qs
sys.path.insert(0, sys.argv[1])
from conftest import lattice

sample = lattice((10, 3))
packing = cj.Packing(sample.positions, sample.radii, sample.box)
job = loading.prepare("tension", lambda x, r, b: tension_setup(x, r, b, 2.5), packing, cj.Binder(1.0, 1.0, 0.5),
                      cj.BondModel(rn=0.5, contact=False), cj.LoadControl(), extra_options={})
options = qs.resolved(job.options, job.scene)
lane, _, _ = qs.prepare(job.scene, options)
iterate = jax.jit(qs._iterate, static_argnames=("options", "failure_drop", "axis"))
start = qs._start(lane, options)
far = 20.0 * float(lane.du)  # twice the strain at which the first bond fails: it overshoots
for du in (float(lane.du), 0.5 * qs.MIN_STEP * float(lane.du)):
    state = iterate(start._replace(u=far - du, du=du), lane, options, 0.5, 0)
    if bool(state.polish):  # an accepted trial is polished to force_tol before its bonds break
        state = iterate(state, lane, options, 0.5, 0)
    broken = (np.asarray(job.scene.bond_mask) > 0) & (np.asarray(state.alive) < 1)
    print(int(state.refinements), int(broken.sum()))
"""


def test_cut_backs_stop_at_the_step_floor():
    """A trial that overshoots stf is cut back, except once the step is below ``MIN_STEP`` of
    the first: then its bonds break. (Without the floor a bond whose strain jumps past the band
    -- a snapping network -- makes every cut-back fall short, and the run creeps toward the snap
    for thousands of steps.) Run in a child process: it jits the loop's body on its own, and with
    it in the suite's process a later XLA compilation crashed."""
    import subprocess
    import sys
    from pathlib import Path

    done = subprocess.run([sys.executable, "-c", _FLOOR_CHECK, str(Path(__file__).parent)], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    (refined, broken_big), (refined_small, broken_small) = (tuple(map(int, l.split())) for l in
                                                             done.stdout.strip().splitlines()[-2:])
    assert (refined, broken_big) == (1, 0)  # an ordinary step is cut back, nothing breaks
    assert refined_small == 0 and broken_small > 0  # below the floor the overshoot is accepted


@pytest.mark.parametrize("test", ["tension", "bending"])
def test_loose_equilibria_are_polished_before_they_are_recorded(small_2d, test, monkeypatch):
    """Equilibria that only decide the next move are solved to ``10 * force_tol``; recorded ones
    are polished to ``force_tol`` first. Against the loop with every equilibrium at force_tol
    (``LOOSE_TOL = 0``): the recorded curve keeps its force balance (a record taken before its
    polish would be ten times worse) and the figures agree to within break_tol's error."""
    import jax

    from coatjax.solvers import quasistatic

    run = getattr(cj, test)
    binder = cj.binder_from_table("zhu", 58)
    kw = dict(support=4.0, zone=8.0) if test == "bending" else {}
    polished = run(small_2d, binder, **kw)
    monkeypatch.setattr(quasistatic, "LOOSE_TOL", 0.0)
    jax.clear_caches()  # the constant is read when the loop is traced
    try:
        tight = run(small_2d, binder, **kw)
    finally:
        jax.clear_caches()
    p, t = polished.info["solver_stats"], tight.info["solver_stats"]
    assert p["minimisations"] > t["minimisations"]  # the polishes ran
    assert p["unconverged"] == 0 and p["max_residual"] <= p["force_tol"]
    assert polished.info["force_balance_error"] <= 2 * tight.info["force_balance_error"] + 1e-9
    for q in ("modulus", "max_stress", "strain_at_failure"):
        assert getattr(polished, q) == pytest.approx(getattr(tight, q), rel=2e-3), q
