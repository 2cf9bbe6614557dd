"""Command line: ``coatjax tension|bending|pack|paper|sweep|bench|example``.

Examples::

    coatjax example --out runs/example
    coatjax tension --binder zhu-77 --dim 3 --size 100x10x10 --out runs/zhu77
    coatjax bending --binder najafi-40 --dim 2 --size 300x30 --seed 1 --out runs/najafi40-bend
    coatjax pack --dim 3 --size 100x10x10 --seed 0 --out runs/pack
    coatjax paper --out runs/paper --seeds 0 1 2
    coatjax bench --out runs/bench
    coatjax sweep examples/sweep.toml --out runs/sweep

Units: stresses in MPa, strains as fractions, lengths (sizes, grips, zones) in particle radii.
Bad input ends the command with ``coatjax: error: ...`` on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

PROG = "coatjax"
EXAMPLE_BINDER = "zhu-77"
EXAMPLE_SIZE = (60.0, 12.0)
DEFAULT_PVC = 0.63


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``coatjax: error: ...``, exit status 2."""

    def error(self, message):  # noqa: D401 - argparse API
        fail(message)


def fail(message: str):
    """Print ``coatjax: error: message`` (one line) to stderr and exit with status 2."""
    message = " ".join(str(message).split())
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


# --------------------------------------------------------------------------------------------
# Argument types
# --------------------------------------------------------------------------------------------


def parse_size(text: str) -> tuple:
    """``"100x10x10"`` -> ``(100.0, 10.0, 10.0)``; box lengths in radii."""
    parts = str(text).lower().replace("×", "x").split("x")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must look like 300x30 (2D) or 100x10x10 (3D), box lengths in radii; got {text!r}") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"box lengths must be finite and > 0, got {text!r}")
    return values


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


def _psd(text: str):
    from coatjax.psd import parse_psd

    try:
        return parse_psd(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _pvc(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    # The exact bounds (0.05 up to the packing's own fraction or the CPVC) are checked by pack().
    if not (math.isfinite(value) and 0.0 < value < 1.0):
        raise argparse.ArgumentTypeError(f"must be a volume fraction in (0, 1) such as 0.63, got {text!r}")
    return value


# --------------------------------------------------------------------------------------------
# Parser
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Discrete element virtual tests of pigmented coating layers "
                     "(stresses in MPa, strains as fractions, lengths in particle radii).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    def geometry(p, pvc_default, saved=False):
        """The sample's options; ``saved``: a ``--packing FILE`` may give the sample instead."""
        p.add_argument("--dim", type=int, choices=(2, 3), default=None,
                       help="2 (disc monolayer) or 3 (spheres); default: the number of --size entries")
        p.add_argument("--size", type=parse_size, required=not saved, default=None,
                       help="box lengths in radii, one per dimension: AxB (2D) or AxBxC (3D), e.g. 100x10x10"
                       + (" (or --packing)" if saved else ""))
        p.add_argument("--seed", type=_seed, default=None if saved else 0, help="packing seed (default 0)")
        p.add_argument("--psd", type=_psd, default=None, metavar="PSD",
                       help="particle size distribution by volume: lognormal:D50,GSD[,TAILS] or a CSV file of "
                       "diameter and percent_finer columns (the box is then in the diameters' unit); default equal "
                       "particles")
        p.add_argument("--pvc", type=_pvc, default=None if saved else pvc_default,
                       help=f"pigment volume concentration (default {pvc_default})" if pvc_default is not None
                       else "pigment volume concentration to thin the packing to (default: as packed)")
        if saved:
            p.add_argument("--packing", type=Path, default=None, metavar="FILE",
                           help="run on a saved packing (Packing.save, or coatjax pack's packing.npz) as it is, "
                           "instead of packing one (then give no --size, --dim, --seed or --pvc)")
        p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")

    for name, what in (("tension", "uniaxial tension to failure"), ("bending", "three-point bending to failure")):
        p = sub.add_parser(name, help=what, description=f"Pack a sample and run {what}. Writes DIR/curve.csv, "
                           "DIR/summary.json and DIR/curve.png.")
        p.add_argument("--binder", required=True, help="Table 1 binder as SOURCE-LATEX, e.g. zhu-77 or najafi-40, "
                       "or the film's own data as A=MPa,B=-,stf=fraction, e.g. A=9.4,B=24,stf=2.0")
        geometry(p, DEFAULT_PVC, saved=True)
        p.add_argument("--rn", type=_positive, default=1.0, help="bond criterion: max initial gap, mean radii (unequal particles: "
                       "radii of the smaller one; default 1)")
        p.add_argument("--rb", type=_positive, default=1.0, help="bridge radius, mean radii (unequal particles: radii of the smaller one; "
                       "default 1)")
        p.add_argument("--C", type=_positive, default=None, help="overlap stiffness, MPa*radius^2 (default: library's)")
        if name == "tension":
            p.add_argument("--grip", type=_positive, default=None, help="width of each grip, radii (default: library's, 5)")
        else:
            p.add_argument("--support", type=_positive, default=None,
                           help="width of each end support, radii (default: library's, 5)")
            p.add_argument("--zone", type=_positive, default=None,
                           help="width of the pull-up zone, radii (default: library's, 20)")
        p.add_argument("--periodic-width", action="store_true",
                       help="3D: make the width (z) periodic, a strip of an infinitely wide layer held at its width, "
                       "in place of two free side faces")
        p.add_argument("--solver", choices=("quasistatic", "dynamics"), default="quasistatic",
                       help="quasistatic (default) or dynamics")
        p.add_argument("--vtk", action="store_true",
                       help="also write DIR/vtk/: the sample at every point of the curve, .vtu frames and a .pvd "
                       "series (ParaView, OVITO)")
        p.add_argument("--smooth", type=float, default=None,
                       help="run the smooth surrogate model with this relative width in (0, 0.5] (default: the hard model)")
        p.set_defaults(func=_cmd_test, test=name)

    p = sub.add_parser("pack", help="make a packing and write its report",
                       description="Pack a sample; writes DIR/packing.json (packing_report) and DIR/packing.npz.")
    geometry(p, None)
    p.add_argument("--rn", type=_positive, default=1.0, help="bond criterion for the report (default 1)")
    p.set_defaults(func=_cmd_pack)

    p = sub.add_parser("paper", help="reproduce the paper's study (all Table 1 binders, 2D and 3D)",
                       description="Tension and bending of all Table 1 binders at PVC 0.63, 2D 300x30 and "
                       "3D 100x10x10 (rn 1), plus 3D tension at rn 1.5. Writes results.csv, summary.csv, "
                       "paper.png, timing.json. Takes hours at full size; --quick for a smoke run.")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--seeds", type=_seed, nargs="+", default=[0, 1, 2], help="packing seeds (default 0 1 2)")
    p.add_argument("--quick", action="store_true", help="small samples and one seed (smoke test)")
    p.add_argument("--binders", nargs="+", default=None, help="restrict to these binders, e.g. zhu-77 najafi-40")
    p.add_argument("--dims", type=int, nargs="+", choices=(2, 3), default=[2, 3], help="dimensions (default 2 3)")
    p.add_argument("--resume", action="store_true", help="keep the runs already in DIR/results.csv and do the rest")
    p.set_defaults(func=_cmd_paper)

    p = sub.add_parser("sweep", help="one test over a batch of parameter sets, from a TOML file",
                       description="Runs the test of CONFIG.toml over its parameter sets (cj.sweep) and writes "
                       "sweep.csv, sweep.png and sweep.json. See coatjax.cli.sweep_config for the file's format.")
    p.add_argument("config", type=Path, metavar="CONFIG.toml")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--resume", action="store_true",
                   help="keep the complete rows already in DIR/sweep.csv and run the rest")
    p.set_defaults(func=_cmd_sweep)

    from coatjax.bench import KNOBS  # (numpy only: cheap)

    p = sub.add_parser("bench", help="error against run time of every accuracy knob (the Pareto front)",
                       description="For tension and bending in 2D and 3D: each solver knob (quasi-static step and "
                       "tolerance, dynamics rate, sample size) against a tightly converged reference. Writes "
                       "bench.csv and bench.png. About 1.5 hours at full size on 2 cores; --quick for a smoke run.")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--quick", action="store_true", help="small samples and fewer knob values (smoke test)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per point, median reported (default 3)")
    p.add_argument("--dims", type=int, nargs="+", choices=(2, 3), default=[2, 3], help="dimensions (default 2 3)")
    p.add_argument("--tests", nargs="+", choices=("tension", "bending"), default=["tension", "bending"])
    p.add_argument("--knobs", nargs="+", choices=KNOBS, default=None,
                   help="rerun only these knobs; the other rows of DIR/bench.csv are kept (default: all)")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("example", help="built-in example: zhu-77, 2D 60x12, tension and bending",
                       description="Run the built-in example end to end: Table 1 binder zhu-77 on a 2D 60x12 "
                       "sample in tension and in bending; writes OUT/tension/ and OUT/bending/.")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=_cmd_example)
    return parser


# --------------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------------


def _check_size(args):
    """The sample's dimension from --dim and --size (which must agree)."""
    size, dim = args.size, args.dim
    if dim is None:
        if len(size) not in (2, 3):
            fail(f"argument --size: give 2 (AxB, 2D) or 3 (AxBxC, 3D) box lengths, got {len(size)}: "
                 f"{'x'.join(f'{s:g}' for s in size)}")
        args.dim = dim = len(size)
    if len(size) != dim:
        fail(f"argument --size: --dim {dim} needs {dim} box lengths ({'AxB' if dim == 2 else 'AxBxC'}), "
             f"got {len(size)}: {'x'.join(f'{s:g}' for s in size)}")


def run_one(test, binder_spec, *, dim, size, pvc, seed, out, rn=1.0, rb=1.0, C=None, solver="quasistatic",
            test_options=None, progress=True, stream=None, packing=None, vtk=False, psd=None):
    """Pack (or load ``packing``, a file ``Packing.save`` wrote, as it is: then ``dim``, ``size``,
    ``pvc`` and ``seed`` are the file's), run one test, write ``out/curve.csv``,
    ``out/summary.json``, ``out/curve.png`` (with ``vtk``, ``out/vtk/``: ``TestResult.to_vtk``);
    print the figures. ``psd``: a ``coatjax.PSD`` for the packing, or None (equal particles).

    Raises ValueError (from the library) on bad input. Returns the ``TestResult``.
    """
    import coatjax
    from coatjax import io, plots

    stream = stream or sys.stdout
    try:
        binder = coatjax.parse_binder(binder_spec)
    except ValueError as err:
        raise ValueError(f"argument --binder {binder_spec!r}: {err}") from None
    t0 = time.perf_counter()
    if packing is None:
        packing = coatjax.pack(dim, size, pvc=pvc, seed=seed, psd=psd, progress=progress)
        sample = dict(dim=dim, size=list(size), pvc=pvc, seed=seed, psd=None if psd is None else psd.label)
    else:
        source = packing
        packing = coatjax.Packing.load(source)
        dim, size = packing.dim, tuple(float(b) for b in packing.box)
        sample = dict(dim=dim, size=list(size), pvc=packing.volume_fraction if dim == 3 else None, seed=None,
                      packing=str(source))
    t_pack = time.perf_counter() - t0
    run = coatjax.tension if test == "tension" else coatjax.bending
    kwargs = dict(rn=rn, rb=rb, solver=solver, progress=progress)
    if C is not None:
        kwargs["C"] = C
    kwargs.update({k: v for k, v in (test_options or {}).items() if v is not None})
    if vtk:
        kwargs["frames"] = True  # a frame per point of the curve
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # summary.json marks a finished set: removed before the run, written last, naming the files
    # it belongs with; a folder with curve files and no summary holds an unfinished run.
    (out / "summary.json").unlink(missing_ok=True)
    result = run(packing, binder, **kwargs)
    io.write_curve_csv(result, out / "curve.csv")
    where = (f"seed {seed}, PVC {pvc:g}" + ("" if psd is None else f", {psd.label}")
             if sample.get("packing") is None else f"packing {Path(sample['packing']).name}")
    plots.save_result_figure(result, out / "curve.png", title=f"{test}, binder {binder_spec} (A {binder.A:g} MPa, B "
                             f"{binder.B:g}, stf {binder.stf:g}), {dim}D {'x'.join(f'{v:g}' for v in size)}, {where}")
    files = ["curve.csv", "curve.png"]
    if vtk:
        series = result.to_vtk(out / "vtk")
        files += sorted(str(p.relative_to(out)) for p in series.parent.iterdir() if p.suffix in (".vtu", ".pvd"))
    extra = dict(binder=dict(spec=binder_spec, A=binder.A, B=binder.B, E=binder.E, stf=binder.stf),
                 sample=dict(sample, pack_time=t_pack),
                 files=files)
    io.write_summary_json(result, out / "summary.json", packing=packing, extra=extra)
    failed = "" if result.failed else "  (did not fail within the run)"
    print(f"{test} {dim}D {'x'.join(f'{s:g}' for s in size)}, binder {binder_spec} "
          f"(film E = {binder.E:g} MPa), {packing.n} particles, {result.info['bonds']} bonds", file=stream)
    print(f"  modulus            {result.modulus:.6g} MPa", file=stream)
    print(f"  max stress         {result.max_stress:.6g} MPa", file=stream)
    print(f"  strain at failure  {result.strain_at_failure:.6g}{failed}", file=stream)
    print(f"  run time           {result.run_time:.1f} s (test) + {t_pack:.1f} s (packing)", file=stream)
    for problem in result.problems:
        print(f"  NOT VALID: {problem}", file=stream)
    print(f"  wrote {out / 'curve.csv'}, {out / 'summary.json'}, {out / 'curve.png'}"
          + (f", {out / 'vtk' / 'sample.pvd'}" if vtk else ""), file=stream)
    return result


def _cmd_test(args):
    if args.vtk and args.solver == "dynamics":
        fail("argument --vtk: a frame per curve point needs --solver quasistatic (the dynamics solver keeps none)")
    if args.packing is not None:
        given = [f"--{k}" for k in ("size", "dim", "seed", "pvc", "psd") if getattr(args, k) is not None]
        if given:
            fail(f"argument --packing: the file gives the sample; leave out {', '.join(given)}")
    else:
        if args.size is None:
            fail("the following arguments are required: --size (or --packing FILE)")
        args.seed = 0 if args.seed is None else args.seed
        args.pvc = DEFAULT_PVC if args.pvc is None else args.pvc
        _check_size(args)
    options = dict(grip=args.grip) if args.test == "tension" else dict(support=args.support, zone=args.zone)
    options["smooth"] = args.smooth
    options["periodic_width"] = args.periodic_width
    run_one(args.test, args.binder, dim=args.dim, size=args.size, pvc=args.pvc, seed=args.seed, out=args.out,
            rn=args.rn, rb=args.rb, C=args.C, solver=args.solver, test_options=options, packing=args.packing,
            vtk=args.vtk, psd=args.psd)
    return 0


def _cmd_pack(args):
    import coatjax
    from coatjax import io

    _check_size(args)
    t0 = time.perf_counter()
    packing = coatjax.pack(args.dim, args.size, pvc=args.pvc, seed=args.seed, psd=args.psd, progress=True)
    elapsed = time.perf_counter() - t0
    report = coatjax.packing_report(packing, rn=args.rn)
    report.update(seed=args.seed, pvc=args.pvc, psd=None if args.psd is None else args.psd.label, pack_time=elapsed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    packing.save(out / "packing.npz")
    io.write_json(report, out / "packing.json")  # last: the report marks a finished pair
    print(json.dumps(report, indent=2))
    print(f"wrote {out / 'packing.json'} and {out / 'packing.npz'} ({elapsed:.1f} s)")
    return 0


def _cmd_paper(args):
    from coatjax import paper

    seeds = tuple(dict.fromkeys(args.seeds))
    paper.reproduce(args.out, seeds=seeds, quick=args.quick, binders=args.binders, dims=tuple(args.dims),
                    resume=args.resume)
    return 0


SWEEP_VALUES = ("binder", "A", "B", "stf", "rn", "rb", "pvc")


def _check_sweep_config(path, cfg):
    """A ValueError naming the file and the key for anything in a sweep TOML that would run wrong:
    misspelt or empty grid keys, text where a number belongs, a box given as a string."""
    def number(value):
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

    def check_value(where, key, value):
        if key == "binder":
            if not isinstance(value, str):
                raise ValueError(f"{path}: {where} must be a Table 1 name such as \"zhu-77\" or a film's "
                                 f"\"A=9.4,B=24,stf=2.0\", got {value!r}")
        elif not number(value):
            raise ValueError(f"{path}: {where} must be a number, got {value!r}")

    if cfg["test"] not in ("tension", "bending"):
        raise ValueError(f"{path}: test must be \"tension\" or \"bending\", got {cfg['test']!r}")
    if cfg["dim"] not in (2, 3) or isinstance(cfg["dim"], bool):
        raise ValueError(f"{path}: dim must be 2 or 3, got {cfg['dim']!r}")
    size = cfg["size"]
    if not (isinstance(size, list) and len(size) == cfg["dim"] and all(number(v) and v > 0 for v in size)):
        raise ValueError(f"{path}: size must be a list of {cfg['dim']} box lengths in radii, e.g. "
                         f"{[60, 12] if cfg['dim'] == 2 else [40, 6, 6]}, got {size!r}")
    if "pvc" in cfg and not number(cfg["pvc"]):
        raise ValueError(f"{path}: pvc must be a number, got {cfg['pvc']!r}")
    seeds = cfg.get("seeds", [0])
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                       for s in seeds)):
        raise ValueError(f"{path}: seeds must be a non-empty list of whole numbers >= 0, got {seeds!r}")
    for table in ("grid", "params", "options"):
        if not isinstance(cfg.get(table, {}), dict):
            raise ValueError(f"{path}: [{table}] must be a table of keys, got {cfg[table]!r}")
    for table in ("grid", "params"):
        unknown = sorted(set(cfg.get(table, {})) - set(SWEEP_VALUES))
        if unknown:
            raise ValueError(f"{path}: [{table}] has unknown keys {unknown}; allowed: {list(SWEEP_VALUES)}")
    for key, values in cfg.get("grid", {}).items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{path}: grid.{key} must be a non-empty list of values, got {values!r}")
        for k, value in enumerate(values):
            check_value(f"grid.{key}[{k}]", key, value)
    for key, value in cfg.get("params", {}).items():
        if isinstance(value, list):
            if not value:
                raise ValueError(f"{path}: params.{key} is an empty list")
            for k, v in enumerate(value):
                check_value(f"params.{key}[{k}]", key, v)
        else:
            check_value(f"params.{key}", key, value)


def _toml_binder(path, where, spec):
    from coatjax.binder import parse_binder

    try:
        return parse_binder(spec)
    except ValueError as err:
        raise ValueError(f"{path}: {where} {spec!r}: {err}") from None


def sweep_config(path) -> dict:
    """Read a sweep's TOML file into ``cj.sweep`` arguments.

    The file (all lengths in radii)::

        test = "tension"              # or "bending"
        dim = 2
        size = [60, 12]
        pvc = 0.63                    # of the packings (default 0.63)
        seeds = [0]                   # one packing per seed; several seeds multiply the rows
        [params]                      # scalars or lists of one value per row: binder, A, B, stf, rn, rb, pvc
        rn = 1.0
        [grid]                        # lists whose every combination is a row (with the seeds)
        binder = ["zhu-38", "zhu-77"] # Table 1 names or "A=9.4,B=24,stf=2.0" (set A, B, stf), or A/B/stf themselves
        rn = [0.8, 1.0, 1.2]
        [options]                     # keyword options of cj.tension/cj.bending
        grip = 5.0

    A binder and any of A, B, stf in one file is an error (which would set them is ambiguous).
    Returns ``dict(test, dim, size, pvc, seeds, rows, options)`` with one dict of inputs per row.
    """
    import itertools
    import tomllib

    try:
        cfg = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"cannot read sweep config {path}: {err}") from None
    unknown = set(cfg) - {"test", "dim", "size", "pvc", "seeds", "params", "grid", "options"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    for key in ("test", "dim", "size"):
        if key not in cfg:
            raise ValueError(f"{path}: missing {key!r}")
    _check_sweep_config(path, cfg)
    given = {k for table in ("grid", "params") for k in cfg.get(table, {})}
    if "binder" in given and given & {"A", "B", "stf"}:
        raise ValueError(f"{path}: a binder sets A, B and stf; give either binder or {sorted(given & {'A', 'B', 'stf'})}")
    from coatjax.sweep import SHARED_OPTIONS, _geometry

    allowed = tuple(_geometry(cfg["test"])) + SHARED_OPTIONS
    unknown = sorted(set(cfg.get("options", {})) - set(allowed))
    if unknown:
        raise ValueError(f"{path}: unknown [options] keys {unknown} for a {cfg['test']} sweep; allowed: {list(allowed)} "
                         "(sweeps run the hard model, quasi-statically)")
    grid = dict(cfg.get("grid", {}))
    seeds = [int(s) for s in cfg.get("seeds", [0])]
    names = list(grid)
    rows = []
    for seed in seeds:
        for combo in itertools.product(*(grid[n] for n in names)) if names else [()]:
            row = dict(seed=seed, **dict(zip(names, combo)))
            if "binder" in row:
                b = _toml_binder(path, "grid.binder", row["binder"])
                row.update(A=b.A, B=b.B, stf=b.stf)
            rows.append(row)
    params = dict(cfg.get("params", {}))
    if "binder" in params and not isinstance(params["binder"], list):
        b = _toml_binder(path, "params.binder", params["binder"])
        params.update(A=b.A, B=b.B, stf=b.stf)
    for k, v in params.items():
        if isinstance(v, list):
            if len(v) != len(rows):
                raise ValueError(f"{path}: params.{k} has {len(v)} values for {len(rows)} rows (the grid times the seeds)")
            for row, value in zip(rows, v):
                row[k] = value
        else:
            for row in rows:
                row[k] = v
    if isinstance(params.get("binder"), list):  # one binder per row
        for k, row in enumerate(rows):
            b = _toml_binder(path, f"params.binder[{k}]", row["binder"])
            row.update(A=b.A, B=b.B, stf=b.stf)
    missing = [k for k in ("A", "B", "stf") if any(k not in r for r in rows)]
    if missing:
        raise ValueError(f"{path}: every row needs {missing}: give them (or a binder) in [params] or [grid]")
    return dict(test=cfg["test"], dim=int(cfg["dim"]), size=tuple(float(v) for v in cfg["size"]),
                pvc=float(cfg.get("pvc", DEFAULT_PVC)), seeds=seeds, rows=rows, options=dict(cfg.get("options", {})))


SWEEP_KEYS = ("binder", "size", "seed", "A", "B", "stf", "rn", "rb", "pvc")  # what makes a row of sweep.csv the row it is
# sweep.csv: the binder's name (where the row named one) and the sample's size, each row's packing
# by its seed and the PVC it ran at (the row index into the list of packings, ``Table``'s
# ``packing``, says nothing in a file), then the figures and flags.
SWEEP_COLUMNS = SWEEP_KEYS + ("modulus", "max_stress", "strain_at_failure", "failed", "valid", "problems", "bonds")
SWEEP_CHUNK = 16  # rows run between two writes of sweep.csv: what a killed sweep can lose


def _sweep_key(row) -> tuple:
    text = {"binder": str, "size": str, "seed": int}
    return tuple(text.get(k, float)(row[k]) for k in SWEEP_KEYS)


def resumable_sweep_rows(path) -> dict:
    """``{key: row}`` of the complete rows of a ``sweep.csv`` (``_sweep_key`` of its inputs; the
    figures parsed). A row cut short or holding a field that does not parse is named (file,
    line) in a RuntimeWarning and left to run again; an unreadable file is reported the same way."""
    import csv
    import warnings

    figures = ("modulus", "max_stress", "strain_at_failure")
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        warnings.warn(f"{path}: unreadable ({err}); running every row again", RuntimeWarning, stacklevel=2)
        return {}
    absent = [k for k in SWEEP_COLUMNS if k not in (reader.fieldnames or [])]
    if rows and absent:
        warnings.warn(f"{path}: no column {', '.join(absent)} (another layout); running every row again",
                      RuntimeWarning, stacklevel=2)
        return {}
    done, bad = {}, []
    for line, row in enumerate(rows, start=2):
        try:
            if None in row or any(row.get(k) is None for k in SWEEP_COLUMNS):
                raise ValueError("cut short")
            key = _sweep_key(row)
            parsed = dict(zip(SWEEP_KEYS, key), **{k: float(row[k]) for k in figures}, bonds=int(row["bonds"]),
                          problems=row["problems"])
            for k in ("failed", "valid"):
                if row[k] not in ("True", "False"):
                    raise ValueError(f"{k} {row[k]!r}")
                parsed[k] = row[k] == "True"
            done[key] = parsed
        except ValueError as err:
            bad.append(f"line {line} ({err})")
    if bad:
        warnings.warn(f"{path}: {', '.join(bad)} not kept; run again", RuntimeWarning, stacklevel=2)
    return done


def _cmd_sweep(args):
    import csv

    import coatjax as cj
    from coatjax import io
    from coatjax.io import write_json

    t0 = time.perf_counter()
    cfg = sweep_config(args.config)
    out = Path(args.out)
    (out / "sweep.json").unlink(missing_ok=True)  # the completion mark, written last
    size = "x".join(f"{v:g}" for v in cfg["size"])
    rows = [dict(r, rn=r.get("rn", 1.0), rb=r.get("rb", 1.0), pvc=r.get("pvc", cfg["pvc"]), binder=r.get("binder", ""),
                 size=size) for r in cfg["rows"]]
    keys = [_sweep_key(r) for r in rows]
    done = resumable_sweep_rows(out / "sweep.csv") if args.resume and (out / "sweep.csv").exists() else {}
    todo = [k for k, key in enumerate(keys) if key not in done]
    if done:
        print(f"sweep: {len(rows) - len(todo)} of {len(rows)} rows kept from {out / 'sweep.csv'}")
    packings = {s: cj.pack(cfg["dim"], cfg["size"], pvc=cfg["pvc"], seed=s) for s in {rows[k]["seed"] for k in todo}}
    for first in range(0, len(todo), SWEEP_CHUNK):
        part = [rows[k] for k in todo[first:first + SWEEP_CHUNK]]
        column = lambda k: [r[k] for r in part]
        table = cj.sweep(cfg["test"], [packings[r["seed"]] for r in part], A=column("A"), B=column("B"),
                         stf=column("stf"), rn=column("rn"), rb=column("rb"),
                         pvc=None if all(r.get("pvc") == cfg["pvc"] for r in part) else column("pvc"),
                         progress=True, **cfg["options"])
        for local, r in enumerate(part):
            done[_sweep_key(r)] = dict({n: table[n][local] for n in SWEEP_COLUMNS[len(SWEEP_KEYS):]},
                                       **{n: r[n] for n in SWEEP_KEYS})
        # After every chunk: a killed sweep keeps what it has, and --resume takes up the rest.
        with io.atomic(out / "sweep.csv") as tmp, open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(SWEEP_COLUMNS)
            for key in keys:
                if key in done:
                    writer.writerow([repr(float(v)) if isinstance(v, (float, np.floating)) else v
                                     for v in (done[key][n] for n in SWEEP_COLUMNS)])
    columns = {n: np.array([done[key][n] for key in keys]) for n in SWEEP_COLUMNS}
    table = cj.Table(columns=columns, results=[None] * len(rows), seconds=time.perf_counter() - t0)
    # Rows that name their binders are told apart by name, not by the A, B and stf the names set.
    names = set(table["binder"].tolist())
    by_name = len(names) > 1 and "" not in names
    inputs = ("rn", "rb", "pvc") if by_name else ("rn", "A", "B", "stf", "rb", "pvc")
    varied = [k for k in inputs if len(set(np.asarray(table[k]).tolist())) > 1]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    x = varied[0] if varied else ("binder" if by_name else "A")
    by = "binder" if by_name and varied else (varied[1] if len(varied) > 1 else None)
    for ax, q in zip(axes, ("modulus", "max_stress", "strain_at_failure")):
        table.plot(x, q, ax=ax, by=by)
    fig.suptitle(f"{cfg['test']}, {cfg['dim']}D {'x'.join(f'{v:g}' for v in cfg['size'])} radii, PVC {cfg['pvc']:g}, "
                 f"seeds {', '.join(map(str, cfg['seeds']))} ({args.config.name})", fontsize=10)
    fig.tight_layout()
    with io.atomic(out / "sweep.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    write_json(dict(config=str(args.config), test=cfg["test"], runs=len(table), seconds=time.perf_counter() - t0,
                    files=["sweep.csv", "sweep.png"]), out / "sweep.json")
    print(f"sweep: {len(table)} runs in {time.perf_counter() - t0:.1f} s; wrote {out / 'sweep.csv'}, "
          f"{out / 'sweep.png'}, {out / 'sweep.json'}")
    return 0


def _cmd_bench(args):
    from coatjax import bench

    if not 1 <= args.repeats <= 100:
        fail(f"--repeats must be an integer in [1, 100], got {args.repeats}")
    bench.run(args.out, quick=args.quick, repeats=args.repeats, dims=tuple(args.dims), tests=tuple(args.tests),
              knobs=args.knobs)
    return 0


def _cmd_example(args):
    t0 = time.perf_counter()
    out = Path(args.out)
    for test in ("tension", "bending"):
        run_one(test, EXAMPLE_BINDER, dim=2, size=EXAMPLE_SIZE, pvc=DEFAULT_PVC, seed=0, out=out / test)
    print(f"example done in {time.perf_counter() - t0:.1f} s; see {out / 'tension' / 'curve.png'} and "
          f"{out / 'bending' / 'curve.png'}")
    return 0


def main(argv=None) -> int:
    """Entry point of the ``coatjax`` command; returns the exit status (errors raise SystemExit(2))."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "out", None) is None:
            return int(args.func(args) or 0)
        from coatjax import io

        with io.claimed(args.out):  # checked before any work: a bad --out fails at once
            return int(args.func(args) or 0)
    except ValueError as err:  # the library names the parameter and its range
        fail(str(err))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
