"""Batched sweeps: one virtual test over many parameter sets, vmapped as one computation.

``sweep("tension", packing, A=[...], B=[...], stf=[...], rn=[...])`` builds one scene per row
exactly as ``cj.tension`` would (the same checks, bonds and boundary conditions), pads the rows'
bond and contact arrays to one capacity so that rows of different ``rn`` share their shapes
(``scene.build_scene``), stacks them, and runs the quasi-static loading loop of all rows at once
(``quasistatic.load`` under ``jax.vmap``): one compiled program, one call per chunk of
equilibria. Rows whose scenes differ in structure (another packing size or dimension) form
separate batches.

``vectorize=True`` runs a batch vmapped, on the iterative linear solver (all XLA; the direct
solver's host loop runs one run at a time, so ``linear_solver="direct"`` (or ``"amg"``) with a vmapped batch is
refused). On a CPU that does not pay: what a row costs is its arithmetic, every level of the
loading loop (cut-back steps, cascades, Newton steps) runs as long as its slowest row, and the
iterative solver needs far more work per Newton step than the direct one
(``benchmarks/sweep_throughput.py``: 64 tension runs of a 2D 60 x 12 packing take about ten times
as long vmapped as in turn). So ``vectorize=None`` (the default) vmaps on an accelerator only
and on the CPU runs the rows one after another through the same compiled program (one
compilation for the whole sweep, thanks to the shared capacity), whose rows equal
``cj.tension``/``cj.bending``'s exactly. Vmapped rows agree with them to the solver's
tolerance (1.4e-3 at the default ``force_tol``, tested to 1e-6 at 1e-8).

With ``executor=`` (a ``dask.distributed.Client`` or any ``concurrent.futures`` executor) the
rows are split into chunks and each chunk is swept on a worker (vmapped there with
``vectorize=True``).
"""
from __future__ import annotations

import csv
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import _validate, io
from coatjax import scene as scene_lib
from coatjax.binder import Binder
from coatjax.loading import prepare
from coatjax.model import CONTROL_FIELDS, MODEL_FIELDS, configure
from coatjax.solvers import quasistatic
from coatjax.summary import FIGURES

TESTS = ("tension", "bending")
VARIED = ("A", "B", "stf", "rn", "rb", "pvc")


@dataclasses.dataclass(frozen=True)
class Table:
    """The results of a sweep, one row per run; ``table["modulus"]`` is a column (NumPy array).

    Columns: the inputs (``packing``: index into the sweep's packings, ``A``, ``B``, ``stf``,
    ``rn``, ``rb``, ``pvc``: NaN where not set), then ``modulus`` (MPa), ``max_stress`` (MPa),
    ``strain_at_failure`` (fraction; where ``failed`` is False, the strain the run ended at, a lower
    bound), ``failed``, ``valid`` and ``problems`` (``TestResult.problems``, joined by "; ") and
    ``bonds``. ``results`` holds each row's full
    ``TestResult`` (curves included); ``seconds`` the sweep's wall time.
    """

    columns: dict
    results: list
    seconds: float

    def __getitem__(self, name):
        if name not in self.columns:
            raise KeyError(f"no column {name!r}; columns: {list(self.columns)}")
        return self.columns[name]

    def __len__(self):
        return len(self.results)

    @property
    def names(self) -> list:
        return list(self.columns)

    def to_csv(self, path) -> Path:
        """Write one row per run (``names`` as the header)."""
        path = Path(path)
        with io.atomic(path) as tmp, open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.names)
            for k in range(len(self)):
                writer.writerow([_cell(self.columns[n][k]) for n in self.names])
        return path

    def plot(self, x, y="modulus", ax=None, by=None):
        """``y`` against ``x`` (column names), one line per value of ``by`` if given."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(5.0, 3.6))
        groups = [(None, np.ones(len(self), bool))] if by is None else [
            (v, self[by] == v) for v in np.unique(self[by])]
        for value, rows in groups:
            order = np.argsort(self[x][rows])
            label = None if by is None else (value if isinstance(value, str) else f"{by}={value:g}")
            ax.plot(self[x][rows][order], self[y][rows][order], "o-", label=label)
        ax.set(xlabel=AXIS_LABELS.get(x, x), ylabel=AXIS_LABELS.get(y, y))
        if by is not None:
            ax.legend(fontsize=8)
        return ax


# Axis labels with units: columns are in MPa, fractions and mean radii.
AXIS_LABELS = dict(binder="binder", A="A (MPa)", B="B", stf="stf (fraction)", rn="rn (mean radii)", rb="rb (mean radii)", pvc="PVC",
                   modulus="modulus (MPa)", max_stress="max stress (MPa)", strain_at_failure="strain at failure",
                   bonds="bonds")


def _cell(value):
    return repr(float(value)) if isinstance(value, (float, np.floating)) else value


def _geometry(test):
    """The set-up options of a test and their defaults (lengths in packing length units)."""
    from coatjax.bending import SUPPORT, ZONE
    from coatjax.tension import GRIP

    lengths = dict(grip=GRIP) if test == "tension" else dict(support=SUPPORT, zone=ZONE)
    return dict(lengths, periodic_width=False)


# The options a sweep takes, the same for every row: the bond model's and the load control's
# fields, less those a row varies (rn, rb) and those the batched loop does not run (the smooth
# model, the dynamics solver, frames).
SHARED_OPTIONS = tuple(n for n in MODEL_FIELDS + CONTROL_FIELDS if n not in ("rn", "rb", "smooth", "solver", "frames"))


def _setup(test, geometry):
    """The ``make_setup`` of a test, as ``cj.tension``/``cj.bending`` build it."""
    from coatjax.bending import bending_setup
    from coatjax.tension import tension_setup

    if test == "tension":
        return lambda x, r, box: tension_setup(x, r, box, geometry["grip"], periodic_width=geometry["periodic_width"])
    return lambda x, r, box: bending_setup(x, r, box, geometry["support"], geometry["zone"],
                                           periodic_width=geometry["periodic_width"])


def _rows(packing, params):
    """Broadcast the varied inputs (scalars or equal-length sequences) to a list of rows."""
    packings = list(packing) if isinstance(packing, (list, tuple)) else [packing]
    if not packings:
        raise ValueError("packing must be a Packing or a non-empty list of them")
    arrays = {}
    for k, v in params.items():
        if v is None:
            continue
        try:
            arrays[k] = np.atleast_1d(np.asarray(v, dtype=float))
        except (TypeError, ValueError):
            raise ValueError(f"sweep input {k} must be a number or a sequence of numbers, got {v!r}") from None
        if arrays[k].size == 0:
            raise ValueError(f"sweep input {k} is empty: give a number or a non-empty sequence")
    lengths = {k: a.size for k, a in arrays.items() if a.size != 1}
    if len(packings) != 1:
        lengths["packing"] = len(packings)
    if len(set(lengths.values())) > 1:
        raise ValueError(f"sweep inputs must be scalars or sequences of one length; got lengths {lengths}")
    n = next(iter(lengths.values()), 1)
    for k, a in arrays.items():
        if a.ndim != 1:
            raise ValueError(f"sweep input {k} must be a scalar or a 1-D sequence, got shape {a.shape}")
    index = np.arange(n) if len(packings) > 1 else np.zeros(n, int)
    rows = [dict(packing=int(index[k]), **{p: float(arrays[p][0 if arrays[p].size == 1 else k]) if p in arrays
                                           else float("nan") for p in VARIED}) for k in range(n)]
    return packings, rows


def sweep(test, packing, *, A, B, stf, rn=1.0, rb=1.0, pvc=None, progress=True, vectorize=None, executor=None,
          chunks=None, **options) -> Table:
    """Run one virtual test over a batch of parameter sets.

    Args:
      test: ``"tension"`` or ``"bending"``.
      packing: a ``Packing``, or a list of them (one per row, e.g. several seeds).
      A, B, stf: binder parameters (MPa, -, fraction): scalars or equal-length sequences.
      rn, rb: bond criterion and bridge radius (mean radii), scalars or sequences.
      pvc: PVC per row (``cj.with_pvc`` of the row's packing), or None to use the packing as is.
      progress: a progress bar over the batch (equilibria done, runs finished).
      vectorize: True runs each batch vmapped (one computation, on the iterative linear
        solver), False row after row through the same compiled program; None (default) vmaps on
        an accelerator and runs rows in turn on the CPU, where that is faster (see the module
        docstring).
      executor: None to run here; else a ``dask.distributed.Client`` or a
        ``concurrent.futures`` executor, to which ``chunks`` chunks of rows (default: one per
        worker or 2) are submitted, each swept there.
      options: the same for every row: the test's set-up (``grip``; ``support``, ``zone``; and
        ``periodic_width``) and
        the fields of ``BondModel`` and ``LoadControl`` (``SHARED_OPTIONS``: ``C``, ``contact``,
        ``compression``, ``strain``, ``solver_options``, ``max_strain``, ``failure_drop``). The
        hard model and the quasi-static solver only.

    Returns:
      A ``Table``, one row per parameter set, in input order.
    """
    _validate.choice("test", test, TESTS)
    for bad in ("smooth", "solver"):
        if bad in options:
            raise ValueError(f"sweep runs the hard model with the quasi-static solver; {bad}= is not an option "
                             "(call cj.tension/cj.bending for the smooth model or the dynamics solver)")
    allowed = sorted(SHARED_OPTIONS + tuple(_geometry(test)))
    unknown = set(options) - set(allowed)
    if unknown:
        raise ValueError(f"unknown {test} options {sorted(unknown)}; allowed: {allowed}")
    if vectorize is not None:
        _validate.boolean("vectorize", vectorize)
    packings, rows = _rows(packing, dict(A=A, B=B, stf=stf, rn=rn, rb=rb, pvc=pvc))
    if executor is not None:  # (each worker resolves vectorize=None for its own backend)
        return _distributed(test, packings, rows, options, executor, chunks, vectorize)
    return _sweep_rows(test, packings, rows, options, progress, vectorize)


def _vectorized(vectorize) -> bool:
    """``vectorize`` with None resolved: vmapped on an accelerator, rows in turn on the CPU."""
    return jax.default_backend() != "cpu" if vectorize is None else bool(vectorize)


def _sweep_rows(test, packings, rows, options, progress=False, vectorize=None) -> Table:
    from coatjax.packing import with_pvc

    t_start = time.perf_counter()
    geometry = {k: bool(_validate.boolean(k, options.get(k, v))) if isinstance(v, bool) else float(options.get(k, v))
                for k, v in _geometry(test).items()}
    make_setup = _setup(test, geometry)
    model, control = configure(**{k: v for k, v in options.items() if k not in geometry})
    solver_options = control.solver_options or quasistatic.QuasiStatic()
    control = dataclasses.replace(control, solver_options=solver_options)

    def job(row, capacity=None):
        p = packings[row["packing"]]
        if not np.isnan(row["pvc"]):
            p = with_pvc(p, row["pvc"])
        return prepare(test, make_setup, p, Binder(row["A"], row["B"], row["stf"]),
                       dataclasses.replace(model, rn=row["rn"], rb=row["rb"]), control, extra_options=geometry,
                       capacity=capacity)

    jobs = [job(r) for r in rows]
    # One batch per scene structure (packing size, dimension); inside it, one bond capacity.
    groups = {}
    for k, j in enumerate(jobs):
        groups.setdefault((j.scene.structure, j.scene.x0.shape), []).append(k)
    results = [None] * len(rows)
    for members in groups.values():
        capacity = max(jobs[k].scene.bond_i.shape[0] for k in members)
        for k in members:
            if jobs[k].scene.bond_i.shape[0] != capacity:
                jobs[k] = job(rows[k], capacity)
        n_contact = max(jobs[k].scene.contact_i.shape[0] for k in members)
        scenes = [scene_lib.pad_contacts(jobs[k].scene, n_contact) for k in members]
        jobs_g = [dataclasses.replace(jobs[k], scene=s) for k, s in zip(members, scenes)]
        for k, r in zip(members, _run_batch(jobs_g, solver_options, progress, t_start, _vectorized(vectorize))):
            results[k] = r
    columns = {"packing": np.array([r["packing"] for r in rows])}
    columns.update({p: np.array([r[p] for r in rows]) for p in VARIED})
    columns.update({q: np.array([getattr(res, q) for res in results]) for q in FIGURES})
    columns["failed"] = np.array([bool(res.failed) for res in results])
    columns["valid"] = np.array([res.valid for res in results])
    columns["problems"] = np.array(["; ".join(res.problems) for res in results], dtype=object)
    columns["bonds"] = np.array([res.info["bonds"] for res in results])
    return Table(columns=columns, results=results, seconds=time.perf_counter() - t_start)


def _run_batch(jobs, options, progress, t_start, vectorize):
    """Initial tangents one by one (host), then the loading loops of all jobs: vmapped, or one
    after another through the same compiled program."""
    prepared = [quasistatic.prepare(j.scene, options, j.u_max) for j in jobs]
    axis = quasistatic.load_axis(jobs[0].scene)
    failure_drop = jobs[0].failure_drop
    from tqdm.auto import tqdm

    bar = tqdm(total=len(jobs), desc=f"sweep {jobs[0].label}", unit="run", disable=not progress, leave=False)
    if vectorize:
        lanes = jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *[p[0] for p in prepared])

        def update(state):
            running = np.asarray(jax.vmap(quasistatic._running, in_axes=(0, 0, None))(state, lanes, options))
            bar.n = int(np.sum(~running))
            bar.set_postfix(equilibria=int(np.sum(np.asarray(state.iterations))))
            bar.refresh()

        batch = quasistatic.load(lanes, options, failure_drop, axis, progress=update)
        # One copy to the host, then NumPy slices: 1.0 ms for 64 rows, against 255 ms for
        # slicing the device arrays row by row (a dispatch per leaf and row).
        batch = jax.device_get(batch)
        states = [jax.tree.map(lambda a: a[k], batch) for k in range(len(jobs))]
    else:
        states = []
        for lane, _, _ in prepared:
            states.append(quasistatic.load(lane, options, failure_drop, axis))
            bar.update(1)
    bar.close()
    out = []
    for k, (job, (lane, tangent, t_tangent), state) in enumerate(zip(jobs, prepared, states)):
        path = quasistatic.path_of(state, lane, tangent, options, u_max_chosen=job.u_max is not None,
                                   t_start=t_start, t_tangent=t_tangent)
        quasistatic.warn_incomplete(path.stats, f"sweep row {k}", stacklevel=4)
        out.append(job.finish(path, t_start))
    return out


def _distributed(test, packings, rows, options, executor, chunks, vectorize) -> Table:
    """Chunks of rows swept on the executor's workers, results joined in input order."""
    t_start = time.perf_counter()
    if chunks is None:
        try:
            chunks = max(len(executor.scheduler_info()["workers"]), 1)  # dask.distributed.Client
        except AttributeError:
            chunks = 2
    parts = [list(c) for c in np.array_split(np.arange(len(rows)), min(chunks, len(rows))) if len(c)]
    futures = [executor.submit(_sweep_rows, test, packings, [rows[k] for k in part], options, False, vectorize)
               for part in parts]
    tables = [f.result() for f in futures]
    columns = {n: np.concatenate([t[n] for t in tables]) for n in tables[0].names}
    return Table(columns=columns, results=[r for t in tables for r in t.results], seconds=time.perf_counter() - t_start)
