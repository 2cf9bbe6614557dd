"""Reproduction of the reference paper's study: all Table 1 binders, tension and bending, 2D and 3D.

For every packing seed, one packing per dimension at PVC 0.63 (2D 300x30, 3D 100x10x10 radii)
is built once and reused for every binder. On it run, with the library's default options:
tension and bending at rn = rb = 1 (2D and 3D), and in 3D also tension at rn = 1.5 (the paper's
Fig. 13: a larger bonding distance). Outputs in ``out``:

- ``results.csv``: one row per run (source, latex, dim, test, rn, seed, modulus, max_stress,
  strain_at_failure, failed, run_time, the binder's A, B, E, stf, warnings, error, ...);
- ``summary.csv``: mean and sample standard deviation over seeds per (source, latex, dim, test,
  rn), and the ratios of the coating's modulus / max stress / strain at failure to the film's;
- ``paper.png``: :func:`coatjax.plots.plot_paper`;
- ``timing.json``: total wall time, per-run and per-packing times, the machine.

Units: MPa, strains as fractions, lengths in radii.
"""
from __future__ import annotations

import csv
import math
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from coatjax import io, summary

PVC = 0.63
SIZES = {2: (300.0, 30.0), 3: (100.0, 10.0, 10.0)}
# Quick (CI) sizes: the smallest boxes on which the library's default bending zones fit (the
# pull-up zone of 20 radii must be at most half the sample: box_x >= 40 in 3D; 60 in 2D).
QUICK_SIZES = {2: (60.0, 12.0), 3: (40.0, 6.0, 6.0)}
RN = 1.0
RB = 1.0
RN_LARGE = 1.5  # Fig. 13: 3D tension with a larger bonding distance

RESULT_COLUMNS = ("source", "latex", "dim", "test", "rn", "rb", "seed", "size", "pvc", "particles", "bonds",
                  "broken", "modulus", "max_stress", "strain_at_failure", "failed", "run_time",
                  "binder_A", "binder_B", "binder_E", "binder_stf", "warnings", "error")
GROUP_KEYS = ("source", "latex", "dim", "test", "rn")
QUANTITIES = summary.FIGURES


def _binders(binders):
    """(source, latex, Binder) for every requested Table 1 row, in table order."""
    from coatjax.binder import Binder, binder_table, parse_binder

    table = binder_table()
    if binders is None:
        return [(r["source"], r["latex_wt_pct"], Binder(A=r["A_MPa"], B=r["B"], stf=r["stf_pct"] / 100.0))
                for r in table]
    out = []
    for spec in binders:
        if isinstance(spec, str):
            source, _, latex = spec.partition("-")
            b = parse_binder(spec)
            out.append((source, float(latex), b))
        else:
            source, latex = spec
            from coatjax.binder import binder_from_table

            out.append((source, float(latex), binder_from_table(source, latex)))
    return out


def plan(seeds=(0, 1, 2), quick=False, binders=None, dims=(2, 3)):
    """The runs of :func:`reproduce`, as (dim, seed, size, source, latex, binder, test, rn) tuples."""
    seeds = tuple(seeds)[:1] if quick else tuple(seeds)
    if not seeds:
        raise ValueError("seeds must hold at least one packing seed")
    for d in dims:
        if d not in (2, 3):
            raise ValueError(f"dims must be a subset of (2, 3), got {tuple(dims)!r}")
    sizes = QUICK_SIZES if quick else SIZES
    chosen = _binders(binders)
    runs = []
    for dim in dims:
        for seed in seeds:
            for source, latex, binder in chosen:
                tests = [("tension", RN), ("bending", RN)] + ([("tension", RN_LARGE)] if dim == 3 else [])
                for test, rn in tests:
                    runs.append((dim, seed, sizes[dim], source, latex, binder, test, rn))
    return runs


def reproduce(out, seeds=(0, 1, 2), quick=False, progress=True, binders=None, dims=(2, 3), resume=False) -> list:
    """Run the paper's study and write ``results.csv``, ``summary.csv``, ``paper.png``, ``timing.json``.

    Args:
      out: output folder (created).
      seeds: packing seeds; each (dim, seed) packing is built once and shared by all binders.
      quick: small samples (2D 60x12, 3D 40x6x6) and only the first seed: a smoke run.
      progress: a tqdm bar over the runs and one printed line per run (else silent).
      binders: restrict to these Table 1 binders (``"zhu-77"`` strings or ``(source, latex)``);
        default all eight.
      dims: restrict to these dimensions (default both).
      resume: keep the rows of an existing ``out/results.csv`` that ran without error and skip
        their runs (a study of many hours can be stopped and picked up again).

    Returns:
      The per-run rows (dicts, as in ``results.csv``). A run that raises is recorded with its
      ``error`` and NaN figures, and the study goes on; RuntimeWarnings of a run are collected
      into its ``warnings`` column.
    """
    from coatjax import bending, pack, plots, tension
    from coatjax.io import write_json

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = plan(seeds, quick, binders, dims)
    # timing.json marks a finished study: removed at the start, written last.
    (out / "timing.json").unlink(missing_ok=True)
    rows = []
    if resume and (out / "results.csv").exists():
        done = {_run_key(r): r for r in resumable_rows(out / "results.csv")}
        rows = [done[k] for k in (_run_key(dict(dim=d, seed=s, source=so, latex=la, test=t, rn=rn))
                                  for d, s, _, so, la, _, t, rn in runs) if k in done]
        kept = {_run_key(r) for r in rows}
        runs = [r for r in runs if _run_key(dict(dim=r[0], seed=r[1], source=r[3], latex=r[4], test=r[6], rn=r[7]))
                not in kept]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(runs), desc="paper", unit="run")
    say = (bar.write if bar is not None else print) if progress else (lambda *a, **k: None)

    packings, pack_times = {}, {}
    for dim, seed, size, source, latex, binder, test, rn in runs:
        key = (dim, seed)
        if key not in packings:
            t0 = time.perf_counter()
            try:
                packings[key] = pack(dim, size, pvc=PVC, seed=seed)
            except ValueError as err:
                packings[key] = err
            pack_times[key] = time.perf_counter() - t0
        packing = packings[key]
        row = dict(source=source, latex=latex, dim=dim, test=test, rn=rn, rb=RB, seed=seed,
                   size="x".join(f"{s:g}" for s in size), pvc=PVC, particles=math.nan, bonds=math.nan,
                   broken=math.nan, modulus=math.nan, max_stress=math.nan, strain_at_failure=math.nan,
                   failed="", run_time=math.nan, binder_A=binder.A, binder_B=binder.B, binder_E=binder.E,
                   binder_stf=binder.stf, warnings="", error="")
        if bar is not None:
            bar.set_postfix_str(f"{dim}D {test} {source}-{latex:g} rn={rn:g} seed={seed}")
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                if isinstance(packing, Exception):
                    raise packing
                run = tension if test == "tension" else bending
                result = run(packing, binder, rn=rn, rb=RB, progress=progress)
                row.update(particles=result.info["particles"], bonds=result.info["bonds"],
                           broken=result.info["broken"], modulus=result.modulus, max_stress=result.max_stress,
                           strain_at_failure=result.strain_at_failure, failed=bool(result.failed),
                           run_time=result.run_time)
            except Exception as err:  # noqa: BLE001 - recorded in the row, the study goes on
                row["error"] = f"{type(err).__name__}: {err}"
                row["run_time"] = time.perf_counter() - t0
        messages = []
        for w in caught:
            if issubclass(w.category, RuntimeWarning):
                text = " ".join(str(w.message).split())
                if text not in messages:
                    messages.append(text)
            else:  # not ours to swallow
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        row["warnings"] = " | ".join(messages)
        rows.append(row)
        write_results(rows, out / "results.csv")  # after every run: a long study keeps what it has
        if bar is not None:
            bar.update(1)
        say(_run_line(row))
    if bar is not None:
        bar.close()

    write_results(rows, out / "results.csv")
    summary = summarize(rows)
    write_summary(summary, out / "summary.csv")
    t_plot = time.perf_counter()
    plots.plot_paper(rows, out / "paper.png")
    t_plot = time.perf_counter() - t_plot
    total = time.perf_counter() - t_start
    write_json(dict(
        total_wall_time_s=total, runs=len(rows), errors=sum(1 for r in rows if r["error"]),
        run_time_total_s=float(np.nansum([r["run_time"] for r in rows])),
        packing_time_s={f"{d}D seed {s}": t for (d, s), t in pack_times.items()}, plot_time_s=t_plot,
        per_run_s=[dict(dim=r["dim"], test=r["test"], rn=r["rn"], seed=r["seed"], binder=f"{r['source']}-{r['latex']:g}",
                        run_time=r["run_time"]) for r in rows],
        quick=bool(quick), seeds=sorted({r["seed"] for r in rows}), sizes={f"{d}D": list((QUICK_SIZES if quick else SIZES)[d])
                                                                            for d in dims},
        machine=dict(platform=platform.platform(), python=platform.python_version(), cpus=os.cpu_count(),
                     jax_backend=_jax_backend()),
        files=["results.csv", "summary.csv", "paper.png"],
    ), out / "timing.json")
    say(f"paper: {len(rows)} runs in {total:.1f} s; wrote {out / 'results.csv'}, {out / 'summary.csv'}, "
        f"{out / 'paper.png'}, {out / 'timing.json'}")
    return rows


def resumable_rows(path) -> list:
    """The rows of a ``results.csv`` that ``reproduce(resume=True)`` may keep: complete (every
    column of ``RESULT_COLUMNS``), ran without error, with numeric keys and figures. Every other
    row is named (file, row number) in a RuntimeWarning and run again; a file that cannot be read
    at all is reported the same way and the whole study runs."""
    try:
        rows = read_csv(path)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        warnings.warn(f"{path}: unreadable ({err}); running every row again", RuntimeWarning, stacklevel=3)
        return []
    if not rows:
        warnings.warn(f"{path}: no complete rows; running every row again", RuntimeWarning, stacklevel=3)
    kept, bad = [], []
    for number, row in enumerate(rows, start=2):  # row 1 is the header
        problem = _row_problem(row)
        if problem is None:
            kept.append(row)
        elif problem != "error":
            bad.append(f"row {number} ({problem})")
    if bad:
        warnings.warn(f"{path}: {', '.join(bad)} not kept; run again", RuntimeWarning, stacklevel=3)
    return kept


def _row_problem(row):
    """Why a results row cannot be kept by a resume, or None where it can."""
    missing = [c for c in RESULT_COLUMNS if row.get(c) is None]
    if missing:
        return f"missing {', '.join(missing)}"
    if row["error"]:
        return "error"
    try:
        _run_key(row)
    except (TypeError, ValueError):
        return "unreadable dim, seed, latex or rn"
    for name in ("modulus", "max_stress", "strain_at_failure", "run_time"):
        if not isinstance(row[name], float) or not math.isfinite(row[name]):
            return f"{name} {row[name]!r} is not a finite number"
    if not isinstance(row["failed"], bool):
        return f"failed {row['failed']!r} is not True or False"
    return None


def _run_key(row) -> tuple:
    return (int(row["dim"]), int(row["seed"]), row["source"], float(row["latex"]), row["test"], float(row["rn"]))


def _run_line(row) -> str:
    head = f"{row['dim']}D {row['test']:<7} {row['source']}-{row['latex']:g} rn={row['rn']:g} seed={row['seed']}"
    if row["error"]:
        return f"{head}: ERROR {row['error']}"
    warn = f"  [{row['warnings'].count(' | ') + 1} warning(s)]" if row["warnings"] else ""
    failed = "" if row["failed"] else " (not failed)"
    return (f"{head}: modulus {row['modulus']:.4g} MPa, max stress {row['max_stress']:.4g} MPa, "
            f"strain at failure {row['strain_at_failure']:.4g}{failed}, {row['run_time']:.1f} s{warn}")


def _jax_backend():
    try:
        import jax

        return jax.default_backend()
    except Exception:  # noqa: BLE001
        return None


def summarize(rows) -> list:
    """Mean and spread over seeds per (source, latex, dim, test, rn) of the per-run rows.

    Each summary row: the group keys, ``n`` (successful runs), ``failed_fraction``, for each of
    modulus, max_stress, strain_at_failure its ``_mean`` and ``_std`` (sample standard deviation,
    NaN with a single run), and the ratios to the binder film: ``modulus_over_binder_E``,
    ``max_stress_over_binder_A``, ``strain_at_failure_over_binder_stf``.
    """
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in GROUP_KEYS), []).append(r)
    out = []
    for key, members in groups.items():
        ok = [m for m in members if not m["error"]]
        first = members[0]
        entry = dict(zip(GROUP_KEYS, key))
        entry.update(n=len(ok), runs=len(members),
                     failed_fraction=float(np.mean([bool(m["failed"]) for m in ok])) if ok else math.nan)
        for q in QUANTITIES:
            vals = np.array([float(m[q]) for m in ok], dtype=float)
            vals = vals[np.isfinite(vals)]
            entry[f"{q}_mean"] = float(vals.mean()) if vals.size else math.nan
            entry[f"{q}_std"] = float(vals.std(ddof=1)) if vals.size > 1 else math.nan
        entry.update(binder_A=first["binder_A"], binder_B=first["binder_B"], binder_E=first["binder_E"],
                     binder_stf=first["binder_stf"])
        entry["modulus_over_binder_E"] = entry["modulus_mean"] / first["binder_E"]
        entry["max_stress_over_binder_A"] = entry["max_stress_mean"] / first["binder_A"]
        entry["strain_at_failure_over_binder_stf"] = entry["strain_at_failure_mean"] / first["binder_stf"]
        out.append(entry)
    return out


def _write_csv(rows, path, columns):
    path = Path(path)
    with io.atomic(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) and math.isfinite(v) else v) for k, v in r.items()})
    return path


def write_results(rows, path) -> Path:
    """``results.csv``: one row per run, columns ``RESULT_COLUMNS``."""
    return _write_csv(rows, path, RESULT_COLUMNS)


def write_summary(summary, path) -> Path:
    """``summary.csv``: one row per (source, latex, dim, test, rn)."""
    columns = list(summary[0].keys()) if summary else list(GROUP_KEYS)
    return _write_csv(summary, path, columns)


def read_csv(path) -> list:
    """Rows of ``results.csv`` or ``summary.csv`` as dicts (numbers parsed where they parse)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in r.items():
            if k in ("source", "test", "size", "warnings", "error"):
                continue
            if v in ("True", "False"):
                r[k] = v == "True"
                continue
            try:
                r[k] = int(v) if k in ("dim", "seed", "n", "runs") else float(v)
            except (TypeError, ValueError):
                pass
    return rows
