"""Figures of virtual tests: the stress-strain curve, the (deformed, cracked) sample, the paper study.

Everything draws on ``matplotlib.figure.Figure`` objects with the Agg canvas, never through
``pyplot``, so no global figure state is created or leaked (safe in servers, tests and loops).
Particles and bonds are drawn as collections, so samples of thousands of particles and tens of
thousands of bonds draw in a fraction of a second.

Units: stress in MPa; strains are stored as fractions and shown in percent; lengths in radii.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
# The Agg canvas directly: no pyplot, and the user's pyplot backend is left as it is.
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from coatjax import io

# Labels (``Artist.get_label()``) of the sample's collections, so that callers and tests can find them.
PARTICLES_LABEL = "particles"
INTACT_LABEL = "intact bonds"
FAILED_LABEL = "failed bonds"

#: Default magnification: the largest particle displacement is drawn as this many mean radii.
TARGET_DISPLACEMENT = 2.0


def _new_axes(ax, figsize=(6.0, 4.0)):
    if ax is not None:
        return ax
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig.add_subplot()


def _fmt_modulus(value_mpa: float) -> str:
    if not np.isfinite(value_mpa):
        return "nan"
    if abs(value_mpa) >= 1e3:
        return f"{value_mpa / 1e3:.3g} GPa"
    return f"{value_mpa:.3g} MPa"


# --------------------------------------------------------------------------------------------
# One test
# --------------------------------------------------------------------------------------------


def plot_curve(result, ax=None):
    """The stress-strain curve of a ``TestResult``, its peak and failure point marked.

    The initial tangent (the modulus, an exact slope at zero load) is drawn dashed up to the peak
    stress, to show how much softer the curve becomes before the first bond breaks.

    Returns the axes.
    """
    ax = _new_axes(ax)
    strain = np.asarray(result.strain, dtype=float) * 100.0
    stress = np.asarray(result.stress, dtype=float)
    ax.plot(strain, stress, "-", color="C0", lw=1.5, marker=".", ms=3, label="curve (equilibria)")
    if stress.size:
        k = int(np.argmax(stress))
        ax.plot(strain[k], stress[k], "^", color="C1", ms=9, mec="k", zorder=5,
                label=f"peak {result.max_stress:.3g} MPa")
        if np.isfinite(result.modulus) and result.modulus > 0 and result.max_stress > 0:
            e_peak = result.max_stress / result.modulus * 100.0
            if e_peak <= max(strain.max(), 1e-300) * 1.2:
                ax.plot([0.0, e_peak], [0.0, result.max_stress], "--", color="0.4", lw=1,
                        label="initial tangent (modulus)")
        fail = float(result.strain_at_failure) * 100.0
        j = _failure_index(result, strain / 100.0, stress)
        if result.failed:
            ax.plot(strain[j], stress[j], "X", color="C3", ms=10, mec="k", zorder=6,
                    label=f"failure at {fail:.3g} %")
            ax.axvline(fail, color="C3", lw=0.8, ls=":")
        else:
            ax.plot(strain[j], stress[j], "o", mfc="none", color="C3", ms=9, zorder=6,
                    label=f"not failed (end at {fail:.3g} %)")
    kind = "flexural " if result.test == "bending" else ""
    ax.set_xlabel(f"{kind}strain (%)")
    ax.set_ylabel(f"{kind}stress (MPa)")
    ax.set_xlim(left=0.0)
    ax.set_ylim(bottom=min(0.0, float(stress.min()) if stress.size else 0.0))
    failed = "" if result.failed else " (not failed)"
    ax.set_title(f"{result.test}: modulus {_fmt_modulus(result.modulus)}, max stress {result.max_stress:.3g} MPa,\n"
                 f"strain at failure {result.strain_at_failure * 100:.3g} %{failed}", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return ax


def _failure_index(result, strain, stress) -> int:
    """Index of the curve point that ``summary.strain_at_failure`` picked (the first equilibrium
    after the peak at or below ``failure_drop`` of it); the last point if the sample did not fail."""
    if not result.failed:
        return len(stress) - 1
    options = result.options if isinstance(result.options, dict) else {}
    drop = float(options.get("failure_drop", 0.5))
    k = int(np.argmax(stress))
    below = np.nonzero(stress[k:] <= drop * stress[k])[0]
    if below.size:
        return k + int(below[0])
    return int(np.argmin(np.abs(strain - float(result.strain_at_failure))))


def displacement_scale(result, target: float = TARGET_DISPLACEMENT) -> float:
    """Default displacement magnification of :func:`plot_sample`.

    The factor that draws the large displacements, the 99th percentile of the particles' x-y
    displacement magnitudes, as ``target`` mean radii; never below 1 (displacements are not
    drawn shrunk). The percentile, not the maximum, so that a few particles set loose by the
    breakage do not decide the scale of the whole sample. 1 if nothing moved.
    """
    disp = np.asarray(result.positions, float) - np.asarray(result.reference_positions, float)
    size = np.linalg.norm(disp[:, :2], axis=1) if disp.size else np.zeros(1)
    size = size[np.isfinite(size)]
    large = float(np.percentile(size, 99)) if size.size else 0.0
    if large <= 0.0:
        large = float(size.max()) if size.size else 0.0
    if large <= 0.0:
        return 1.0
    return max(1.0, target * float(np.mean(result.radii)) / large)


def plot_sample(result, ax=None, magnification: float | None = None, *, show_intact: bool = True):
    """The sample in the x-y plane (3D: projected along z), deformed and cracked.

    Particles are drawn as circles at ``reference + magnification * displacement``; intact bonds
    as thin grey lines between the drawn centres; failed bonds (``alive == 0``) as red lines
    between the same drawn centres, so a crack shows as red bridges stretched across its opening.

    Args:
      result: a ``TestResult``.
      ax: axes to draw on (a new figure if None).
      magnification: displacement magnification; default (None): :func:`displacement_scale`,
        which draws the large displacements as ``TARGET_DISPLACEMENT`` (2) mean radii.
        1 draws the true positions.
      show_intact: draw the intact bonds.

    Returns the axes. The collections carry the labels ``PARTICLES_LABEL``, ``INTACT_LABEL``
    and ``FAILED_LABEL``.
    """
    x0 = np.asarray(result.reference_positions, dtype=float)
    x1 = np.asarray(result.positions, dtype=float)
    radii = np.asarray(result.radii, dtype=float)
    bonds = np.asarray(result.bonds, dtype=int).reshape(-1, 2)
    alive = np.asarray(result.alive).reshape(-1)
    if alive.shape[0] != bonds.shape[0]:
        raise ValueError(f"result.alive has {alive.shape[0]} entries for {bonds.shape[0]} bonds")
    if magnification is None:
        magnification = displacement_scale(result)
    magnification = float(magnification)
    if not np.isfinite(magnification) or magnification <= 0:
        raise ValueError(f"magnification must be a finite number > 0, got {magnification!r}")
    figsize = _sample_figsize(x0, radii)
    ax = _new_axes(ax, figsize=figsize)
    shown = (x0 + magnification * (x1 - x0))[:, :2]
    dim = x0.shape[1]
    three_d = dim == 3

    particles = EllipseCollection(
        2.0 * radii, 2.0 * radii, np.zeros_like(radii), units="xy", offsets=shown,
        offset_transform=ax.transData, facecolors=(0.55, 0.7, 0.9, 0.35 if three_d else 0.6),
        edgecolors=(0.2, 0.3, 0.5, 0.5), linewidths=0.3, label=PARTICLES_LABEL, zorder=1)
    ax.add_collection(particles)

    failed = alive == 0
    if show_intact and bonds.size:
        keep = ~failed
        segs = np.stack([shown[bonds[keep, 0]], shown[bonds[keep, 1]]], axis=1)
        ax.add_collection(LineCollection(segs, colors="0.35", linewidths=0.4 if not three_d else 0.25,
                                         alpha=0.8 if not three_d else 0.4, label=INTACT_LABEL, zorder=2))
    fsegs = np.stack([shown[bonds[failed, 0]], shown[bonds[failed, 1]]], axis=1) if bonds.size else np.zeros((0, 2, 2))
    ax.add_collection(LineCollection(fsegs, colors="red", linewidths=1.6, label=FAILED_LABEL, zorder=3))

    r_max = float(radii.max()) if radii.size else 1.0
    lo = shown.min(axis=0) - r_max
    hi = shown.max(axis=0) + r_max
    pad = 0.02 * (hi - lo)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (radii)")
    ax.set_ylabel("y (radii)")
    n_failed = int(failed.sum())
    proj = ", projected along z" if three_d else ""
    ax.set_title(f"{result.test} {dim}D sample{proj}, displacements magnified x{magnification:.3g}\n"
                 f"intact bonds grey; {n_failed} of {bonds.shape[0]} bonds failed (red)",
                 fontsize=10)
    return ax


def _sample_figsize(x0, radii):
    """(width, height) in inches for a sample panel: wider for long samples, height from the aspect."""
    extent = np.ptp(x0[:, :2], axis=0) + 2.0 * float(radii.max() if radii.size else 1.0)
    width = float(np.clip(extent[0] / 20.0, 10.0, 16.0))
    aspect = float(extent[1] / max(extent[0], 1e-12))
    return width, float(np.clip(width * aspect + 1.3, 2.2, 8.0))


def result_figure(result, magnification: float | None = None, title: str | None = None) -> Figure:
    """A figure with the stress-strain curve (top) and the deformed, cracked sample (bottom);
    ``title``: what the run was (binder, sample, seed, PVC), above both."""
    x0 = np.asarray(result.reference_positions, dtype=float)
    radii = np.asarray(result.radii, dtype=float)
    width, sample_h = _sample_figsize(x0, radii)
    curve_h = 4.2
    fig = Figure(figsize=(width, curve_h + sample_h), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, height_ratios=[curve_h, sample_h])
    plot_curve(result, ax=top)
    plot_sample(result, ax=bottom, magnification=magnification)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def save_result_figure(result, path, dpi: int = 120, magnification: float | None = None, title: str | None = None) -> Path:
    """Write :func:`result_figure` to ``path`` (format from the suffix, e.g. ``.png``)."""
    path = Path(path)
    fig = result_figure(result, magnification=magnification, title=title)
    with io.atomic(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    return path


# --------------------------------------------------------------------------------------------
# The paper study
# --------------------------------------------------------------------------------------------

_QUANTITIES = (
    ("modulus", "modulus (MPa)", "E", 1.0),  # the film's A*B (Table 1's rounded E column differs by <2 %)
    ("max_stress", "max stress (MPa)", "A_MPa", 1.0),
    ("strain_at_failure", "strain at failure (%)", "stf_pct", 100.0),
)
# (dim, rn) -> series style
_SERIES = {
    (2, 1.0): dict(color="C0", label="2D, rn=1"),
    (3, 1.0): dict(color="C1", label="3D, rn=1"),
    (3, 1.5): dict(color="C2", label="3D, rn=1.5"),
}
_SOURCE_MARKER = {"zhu": "o", "najafi": "s"}
_SOURCE_LINE = {"zhu": "-", "najafi": "--"}


def _float(value, default=math.nan):
    try:
        out = float(value)
    except (TypeError, ValueError):
        return default
    return out


def _aggregate(rows):
    """Mean and spread over seeds per (source, latex, dim, test, rn), from per-run rows.

    Rows that already hold ``<quantity>_mean`` (the summary table) are used as they are.
    """
    groups: dict = {}
    for r in rows:
        key = (str(r["source"]), _float(r["latex"]), int(_float(r["dim"])), str(r["test"]), round(_float(r["rn"]), 9))
        groups.setdefault(key, []).append(r)
    out = {}
    for key, members in groups.items():
        entry = {}
        for q, _, _, _ in _QUANTITIES:
            if f"{q}_mean" in members[0]:
                entry[q] = (_float(members[0][f"{q}_mean"]), _float(members[0].get(f"{q}_std"), 0.0))
                continue
            vals = np.array([_float(m.get(q)) for m in members if not m.get("error")], dtype=float)
            vals = vals[np.isfinite(vals)]
            if vals.size == 0:
                entry[q] = (math.nan, math.nan)
            else:
                entry[q] = (float(vals.mean()), float(vals.std(ddof=1)) if vals.size > 1 else 0.0)
        out[key] = entry
    return out


def _film_value(row, key) -> float:
    if key == "E":
        return float(row["A_MPa"]) * float(row["B"])
    if key == "stf_pct":
        return float(row["stf_pct"]) / 100.0  # a fraction, as the coating's strain at failure
    return float(row[key])


def paper_figure(rows, binders=None) -> Figure:
    """Figure of the paper study: see :func:`plot_paper`."""
    from coatjax.binder import binder_table

    table = binders if binders is not None else binder_table()
    agg = _aggregate(rows)
    fig = Figure(figsize=(12.0, 12.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 2, sharex=True)
    tests = ("tension", "bending")
    offsets = {(2, 1.0): -1.2, (3, 1.0): 0.0, (3, 1.5): 1.2}  # small x shifts so error bars do not hide each other
    for col, test in enumerate(tests):
        for row, (q, label, table_key, factor) in enumerate(_QUANTITIES):
            ax = axes[row, col]
            for (dim, rn), style in _SERIES.items():
                for source, marker in _SOURCE_MARKER.items():
                    pts = sorted((k[1], v[q]) for k, v in agg.items()
                                 if k[0] == source and k[2] == dim and k[3] == test and abs(k[4] - rn) < 1e-9)
                    if not pts:
                        continue
                    xs = np.array([p[0] for p in pts]) + offsets[(dim, rn)]
                    ys = np.array([p[1][0] for p in pts]) * factor
                    es = np.nan_to_num(np.array([p[1][1] for p in pts]) * factor)
                    ax.errorbar(xs, ys, yerr=es, color=style["color"], marker=marker, ls=_SOURCE_LINE[source],
                                ms=6, lw=1.2, capsize=3, mec="k", mew=0.5)
            for source, marker in _SOURCE_MARKER.items():
                pts = sorted((float(t["latex_wt_pct"]), _film_value(t, table_key) * factor)
                             for t in table if t["source"] == source)
                if pts:
                    ax.plot([p[0] for p in pts], [p[1] for p in pts], color="k", marker=marker, mfc="white",
                            ls=_SOURCE_LINE[source], lw=1.0, ms=7)
            ax.set_yscale("log")
            ax.grid(True, which="major", alpha=0.35)
            ax.grid(True, which="minor", alpha=0.1)
            ax.set_ylabel(label)
            if row == 0:
                ax.set_title(f"{test}" + (" (flexural stress and strain)" if test == "bending" else ""))
            if row == len(_QUANTITIES) - 1:
                ax.set_xlabel("latex content (wt %)")
    handles = [Line2D([], [], color=s["color"], lw=2, label=f"coating, {s['label']}") for s in _SERIES.values()]
    handles.append(Line2D([], [], color="k", marker="o", mfc="white", lw=1,
                          label="binder film, Table 1 (A·B, A, stf)"))
    handles += [Line2D([], [], color="0.3", marker=m, ls=_SOURCE_LINE[s], label=f"{s} et al.")
                for s, m in _SOURCE_MARKER.items()]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=9, frameon=False)
    seeds = {r.get("seed") for r in rows if r.get("seed") not in (None, "")}
    if len(seeds) == 1:
        spread = "one packing seed, no spread"
    else:
        spread = f"mean over {len(seeds) or 'the'} packing seeds, error bars: their standard deviation"
    fig.suptitle("Pigmented coating (PVC 0.63) against its binder film: modulus, max stress, strain at failure\n"
                 f"({spread}; points of one latex content are offset slightly in x for legibility)")
    return fig


def plot_paper(rows, path, binders=None) -> Path:
    """The paper reproduction figure, written to ``path``.

    Panels: modulus, max stress and strain at failure (rows) against latex content (wt %) in
    tension and bending (columns). Per series, 2D / 3D at rn=1 and 3D at rn=1.5 (tension, the
    paper's Fig. 13), mean with error bars for the spread (sample standard deviation) over
    seeds; the binder film values of Table 1 (A*B, A, stf) in black with open markers on the
    same log axes. Circles and solid lines: Zhu et al.; squares and dashed lines: Najafi et al.

    Args:
      rows: per-run rows (``paper.reproduce``'s ``results.csv``: source, latex, dim, test, rn,
        seed, modulus, max_stress, strain_at_failure, ...) or the per-group summary rows
        (with ``<quantity>_mean`` and ``<quantity>_std``).
      path: the image file to write.
      binders: Table 1 rows to draw (default: all of ``binder_table()``).
    """
    path = Path(path)
    fig = paper_figure(rows, binders=binders)
    with io.atomic(path) as tmp:
        fig.savefig(tmp, dpi=110)
    return path
