"""Profile of the 3D twin's hard-model loss in rn (benchmarks/twin_3d.py's scene and targets).

At each rn given, A and B are fitted (``calibrate(residuals="hard")``, rn held, from the truth's
A and B) to the tension modulus and peak, and all six figures are then evaluated there; prints
one JSON row per rn (residuals in sigmas of 2 %) and writes ``runs/profile.json``.
Usage: ``python benchmarks/twin_profile.py 1.0 1.1 0.9``.
"""
import json, time, warnings, sys
from pathlib import Path
import coatjax as cj
from coatjax.summary import FIGURES
from fitting import Target, calibrate
from fitting.loss import simulate
warnings.simplefilter("ignore")
packing = cj.pack(3, (40., 6., 6.), seed=0)
stf = 0.41
truth = dict(A=15.5, B=29.0, rn=1.0)
# The twin's targets: the hard model at the truth (as in twin_3d.py).
T = {test: dict(zip(FIGURES, map(float, simulate(test, packing, truth, stf=stf, smooth=None)[0])))
     for test in ("tension", "bending")}
targets = [Target("tension", q, T["tension"][q], 0.02 * T["tension"][q]) for q in ("modulus", "max_stress")]
rows = []
for rn in map(float, sys.argv[1:]):
    t0 = time.perf_counter()
    fit = calibrate(targets, packing, stf=stf, init=dict(A=15.5, B=29.0, rn=rn), fixed=("rn",), steps=8,
                    residuals="hard", smooth=0.05, progress=False)
    p = fit.params
    res = {}
    for test in ("tension", "bending"):
        v, _, _ = simulate(test, packing, p, stf=stf, smooth=None)
        res[test] = {q: (float(x) / T[test][q] - 1) / 0.02 for q, x in zip(FIGURES, v)}
    loss = 0.5 * sum(r * r for d in res.values() for r in d.values())
    row = dict(rn=rn, A=p["A"], B=p["B"], sims=fit.simulations, residuals=res, loss6=loss, seconds=time.perf_counter() - t0)
    rows.append(row)
    print(json.dumps(row), flush=True)
Path("runs/profile.json").write_text(json.dumps(rows, indent=1))
