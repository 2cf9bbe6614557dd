"""Batched sweeps: each row equals the single test; the table; Dask distribution."""
import numpy as np
import pytest

import coatjax as cj

FIGURES = ("modulus", "max_stress", "strain_at_failure")


@pytest.fixture(scope="module")
def packing():
    return cj.pack(2, (24, 8), seed=0)


# Three blends at three rn (each its own bond count: one shared capacity in the batch).
A, B, STF, RN = [15.5, 9.4, 4.9], [29.0, 24.0, 15.0], [0.41, 2.0, 0.8], [1.0, 0.9, 1.2]


@pytest.mark.parametrize("vectorize", [False, True])
def test_tension_rows_equal_single_runs(packing, vectorize):
    # Vmapped, the rows run the iterative linear solver in lock step, where the rows run in turn
    # take each their own Newton path; at the default force_tol the two equilibria differ within
    # that tolerance. So the vmapped rows are compared at force_tol 1e-8, where the equilibrium,
    # not the solver or the stop, decides.
    options = dict(solver_options=cj.QuasiStatic(force_tol=1e-8)) if vectorize else {}
    table = cj.sweep("tension", packing, A=A, B=B, stf=STF, rn=RN, progress=False, vectorize=vectorize, **options)
    assert len(table) == 3 and list(table["rn"]) == RN
    assert len(set(table["bonds"])) == 3  # the rows really do differ in their bonds
    for k in range(3):
        single = cj.tension(packing, cj.Binder(A[k], B[k], STF[k]), rn=RN[k], **options)
        for q in FIGURES:
            assert table[q][k] == pytest.approx(getattr(single, q), rel=1e-6), (k, q)
        assert table["failed"][k] == single.failed and table["bonds"][k] == single.info["bonds"]
        assert table["valid"][k] == single.valid and table["problems"][k] == "; ".join(single.problems)


@pytest.mark.parametrize("vectorize", [False, True])
def test_bending_rows_equal_single_runs_with_options(packing, vectorize):
    # Vmapped: the supports' active set is a loop of its own, which runs for every lane while any
    # lane's supports change; lanes that have settled must take no host solve meanwhile.
    options = dict(support=3.0, zone=8.0, max_strain=0.02)
    if vectorize:
        options["solver_options"] = cj.QuasiStatic(force_tol=1e-8)
    table = cj.sweep("bending", packing, A=A[:2], B=B[:2], stf=STF[:2], rn=1.0, rb=[1.0, 0.8], progress=False,
                     vectorize=vectorize, **options)
    for k in range(2):
        single = cj.bending(packing, cj.Binder(A[k], B[k], STF[k]), rb=[1.0, 0.8][k], **options)
        for q in FIGURES:
            assert table[q][k] == pytest.approx(getattr(single, q), rel=1e-6), (k, q)
    assert table.results[0].options["zone"] == 8.0


def test_packings_and_pvc_per_row(packing):
    other = cj.pack(2, (24, 8), seed=1)
    table = cj.sweep("tension", [packing, other, packing], A=15.5, B=29.0, stf=0.41, pvc=[0.63, 0.63, 0.5],
                     progress=False)
    assert list(table["packing"]) == [0, 1, 2]
    single = cj.tension(cj.with_pvc(packing, 0.5), cj.Binder(15.5, 29.0, 0.41))
    assert table["modulus"][2] == pytest.approx(single.modulus, rel=1e-6)
    assert table["modulus"][0] != table["modulus"][1] != table["modulus"][2]


def test_table_csv_plot_and_bad_input(packing, tmp_path):
    table = cj.sweep("tension", packing, A=[15.5, 9.4], B=[29.0, 24.0], stf=[0.41, 2.0], progress=False)
    path = table.to_csv(tmp_path / "sweep.csv")
    lines = path.read_text().splitlines()
    assert lines[0].split(",")[:3] == ["packing", "A", "B"] and len(lines) == 3
    assert float(lines[1].split(",")[table.names.index("modulus")]) == table["modulus"][0]
    assert table.plot("A", "modulus") is not None
    with pytest.raises(KeyError, match="columns"):
        table["toughness"]
    with pytest.raises(ValueError, match="one length"):
        cj.sweep("tension", packing, A=[1.0, 2.0], B=[1.0, 2.0, 3.0], stf=0.4)
    with pytest.raises(ValueError, match="unknown tension options"):
        cj.sweep("tension", packing, A=1.0, B=1.0, stf=0.4, zone=3.0)
    with pytest.raises(ValueError, match="smooth"):
        cj.sweep("tension", packing, A=1.0, B=1.0, stf=0.4, smooth=0.1)
    with pytest.raises(ValueError, match="rn must be"):
        cj.sweep("tension", packing, A=1.0, B=1.0, stf=0.4, rn=[1.0, -1.0])
    with pytest.raises(ValueError, match="test"):
        cj.sweep("shear", packing, A=1.0, B=1.0, stf=0.4)
    with pytest.raises(ValueError, match="sweep input A is empty"):
        cj.sweep("tension", packing, A=[], B=1.0, stf=0.4)
    with pytest.raises(ValueError, match="sweep input rn must be a number"):
        cj.sweep("tension", packing, A=1.0, B=1.0, stf=0.4, rn=["abc"])
    with pytest.raises(ValueError, match="non-empty list"):
        cj.sweep("tension", [], A=1.0, B=1.0, stf=0.4)


def test_a_vmapped_batch_on_the_host_solver_is_refused(packing):
    with pytest.raises(ValueError, match="linear_solver='direct'"):
        cj.sweep("tension", packing, A=A, B=B, stf=STF, progress=False, vectorize=True,
                 solver_options=cj.QuasiStatic(linear_solver="direct"))


@pytest.mark.slow
def test_sweep_on_a_dask_local_cluster(packing):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        table = cj.sweep("tension", packing, A=A, B=B, stf=STF, rn=RN, executor=client)
    assert len(table) == 3 and list(table["A"]) == A
    local = cj.sweep("tension", packing, A=A, B=B, stf=STF, rn=RN, progress=False)
    for q in FIGURES:
        np.testing.assert_allclose(table[q], local[q], rtol=1e-9)
