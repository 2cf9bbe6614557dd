"""Dense packings of spheres (3D) or discs (2D) that stand for a pigment layer: equal ones, or
sizes drawn from a particle size distribution (``psd=``, ``coatjax.psd``).

A packing is generated at its critical state (the densest random arrangement that the method
reaches, the "CPVC" state) and may then be thinned to a lower pigment volume concentration by
shrinking every radius about its fixed centre (:func:`with_pvc`).

Generation method (both 2D and 3D): **jamming of harmonic soft spheres by over-compression and
decompression** (O'Hern, Silbert, Liu & Nagel, Phys. Rev. E 68, 011306 (2003)), relaxed with
FIRE (Bitzek et al., Phys. Rev. Lett. 97, 170201 (2006)), in a box that is periodic in every
direction while the packing is made (so a sample only a few diameters thick has no walls to
loosen it). Equal particles of diameter ``D`` interact through

    U = 1/2 * sum_{pairs, d_ij < D} (D - d_ij)^2          [length^2, unit stiffness]

The box is fixed and ``D`` is the control variable. Random centres are relaxed at a diameter far
above jamming (fraction 0.75 in 3D, 0.92 in 2D); ``D`` is then lowered toward the jamming diameter
``D_J`` by secant steps on the mean overlap of the jammed states (which is linear in
``D - D_J``), each relaxed from the last jammed state; finally the last jammed state is relaxed at
``D_J (1 - 3e-5)``, just below jamming, where every overlap vanishes. The common radius is then
set from the smallest centre distance ``d_min`` (over periodic images) of that state,

    r* = d_min / (2 + min_gap),

so that the closest pair has surface gap exactly ``min_gap * r*`` and nothing overlaps, with or
without periodic images. The fraction reached is phi_J (1 + min_gap / 2)^-dim, i.e. setting the
default gap (0.5% of the radius) costs 0.75% of phi_J in 3D. Measured (gap set): 3D
phi = 0.636-0.644 for (30, 10, 10) and (100, 10, 10); 2D area fraction 0.862-0.877 for
(300, 30), seeds 0-2 (equal discs partly crystallise into hexagonal patches, some seeds more
than others).

Lengths: the box is exactly the requested ``size``; the unit is the radius the particles would have
if the packing reached its nominal fraction, so ``r*`` comes out within ~1% of 1 (``N`` is an
integer, and the jammed fraction is only known after the run). After generation the centres are
wrapped into ``[0, box)``; users of a packing treat it in free space, i.e. the sample has cut ends
and faces, and pairs that touched across a periodic face are no longer neighbours. Particles are
numbered in order along the box's longest axis.

Size distributions (``psd``): particles are drawn by number from the volume curve until their
measure at the drawn sizes fills the nominal fraction (``PSD.draw``; the unit is the diameters'),
then jammed by the same protocol with relative sizes ``s_i``: a pair touches at
``D (s_i + s_j) / 2``. The radii are ``r* s_i`` with the largest ``r*`` that leaves every pair
a gap of at least ``min_gap`` times its smaller radius (``_radius_scale``), so the radii are the
drawn ones times one common factor (wider distributions jam denser: 3D gsd 1.5 reaches 0.674).

Axes: 0 (x) = sample length (tension axis), 1 (y) = thickness (bending direction), 2 (z) = width.
"""
from __future__ import annotations

import contextvars
import dataclasses
import functools
import itertools
import math
import operator
from typing import Callable, NamedTuple, Optional, Sequence

import numba
import numpy as np

from coatjax import _validate
from coatjax import neighbours
from coatjax.bonds import find_bonds, largest_pair_size
from coatjax.psd import PSD, volume_stats

__all__ = ["Packing", "pack", "with_pvc", "packing_report", "MIN_PVC", "DEFAULT_CPVC"]

#: Lowest pigment volume concentration accepted by :func:`pack` and :func:`with_pvc`.
MIN_PVC = 0.05
#: Most particles :func:`pack` makes with a size distribution (a guard against a box far larger
#: than the particles; the jamming costs about 0.3 us per particle and FIRE step with one).
MAX_PARTICLES = 1_000_000
#: CPVC that a pressed 2D monolayer stands for (the area fraction of discs is not a PVC).
DEFAULT_CPVC = 0.63

# Nominal fractions that fix N = round(phi_N * V / v_particle), v_particle that of radius 1. They
# are near the fraction the method reaches after the gap is set, so that r* stays within ~1% of 1.
_PHI_NOMINAL = {3: 0.64, 2: 0.87}
# Fraction at which the random start is relaxed, well above jamming (3D ~0.64, 2D discs
# ~0.84-0.89). The deeper the over-compression, the denser the jammed state, until equal spheres
# start to crystallise. Measured final fractions (gap set), seeds 0-11 of (30, 10, 10) and 0-6 of
# (100, 10, 10): from 0.70, 0.634-0.641; from 0.75, 0.636-0.644; from 0.80, 0.638-0.648 but one
# (30, 10, 10) seed crystallised to 0.68; from 0.85-0.90 more crystallisation and more steps.
_PHI_START = {3: 0.75, 2: 0.92}


# --------------------------------------------------------------------------------------------
# The packing container
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Packing:
    """Spherical particles in a rectangular box.

    Attributes:
      positions: (N, dim) float64 centres, every coordinate in ``[0, box)`` (length).
      radii: (N,) float64 radii > 0 (length).
      box: (dim,) float64 box lengths > 0 (length). Axis 0 = sample length (tension),
        axis 1 = thickness (bending), axis 2 = width (3D only).

    The arrays are stored as read-only float64 copies, so a cached packing cannot be altered in
    place by one of its users.
    """

    positions: np.ndarray
    radii: np.ndarray
    box: np.ndarray

    def __post_init__(self):
        positions = _validate.float_array("positions", self.positions)
        radii = _validate.float_array("radii", self.radii)
        box = _validate.float_array("box", self.box)
        if positions.ndim != 2 or positions.shape[1] not in (2, 3):
            raise ValueError(
                f"positions must have shape (N, dim) with dim 2 or 3, got shape {positions.shape}"
            )
        n, dim = positions.shape
        if n < 1:
            raise ValueError("positions must hold at least one particle, got shape (0, dim)")
        if radii.shape != (n,):
            raise ValueError(f"radii must have shape (N,) = ({n},) to match positions, got {radii.shape}")
        if box.shape != (dim,):
            raise ValueError(f"box must have shape (dim,) = ({dim},) to match positions, got {box.shape}")
        for k in range(dim):
            _validate.positive(f"box[{k}]", box[k])
        bad = np.argwhere(~np.isfinite(positions))
        if bad.size:
            p, c = bad[0]
            raise ValueError(
                f"positions must be finite, got positions[{p}, {c}] = {positions[p, c]!r}"
            )
        bad = np.flatnonzero(~np.isfinite(radii) | (radii <= 0))
        if bad.size:
            _validate.positive(f"radii[{bad[0]}]", radii[bad[0]])
        bad = np.argwhere((positions < 0) | (positions >= box))
        if bad.size:
            p, c = bad[0]
            raise ValueError(
                f"positions must lie in [0, box) on every axis: particle {p} has coordinate {c} = "
                f"{positions[p, c]!r}, outside [0, {box[c]!r})"
            )
        for name, value in (("positions", positions), ("radii", radii), ("box", box)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def dim(self) -> int:
        return int(self.positions.shape[1])

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])

    @property
    def mean_radius(self) -> float:
        return float(np.mean(self.radii))

    @property
    def volume_fraction(self) -> float:
        """Solid fraction: 3D ``sum(4/3 pi r^3) / prod(box)``; 2D the area fraction
        ``sum(pi r^2) / prod(box)``."""
        return _solid_measure(self.radii, self.dim) / float(np.prod(self.box))

    def save(self, path):
        """Write the packing to ``path`` as a NumPy ``.npz`` archive of float64 ``positions``,
        ``radii`` and ``box`` (what ``coatjax pack`` writes), whole or not at all
        (``io.atomic``); ``Packing.load`` reads it back bit for bit. Returns the path."""
        from pathlib import Path

        from coatjax import io

        path = Path(path)
        with io.atomic(path) as tmp, open(tmp, "wb") as fh:  # a file object: savez adds no suffix
            np.savez(fh, positions=self.positions, radii=self.radii, box=self.box)
        return path

    @classmethod
    def load(cls, path) -> "Packing":
        """The packing that ``save`` (or ``coatjax pack``) wrote to ``path``. A file that is
        missing, is not such an archive, or holds an invalid packing is a ValueError naming it."""
        import pickle
        import zipfile

        try:
            data = np.load(path, allow_pickle=False)
            if isinstance(data, np.lib.npyio.NpzFile):
                with data:
                    arrays = {k: data[k] for k in data.files}
            else:  # a single .npy array
                arrays = None
        except ValueError:  # np.load takes a file that is no archive for a pickle, and refuses it
            raise ValueError(f"{path}: not a saved packing (not a NumPy .npz archive of float arrays)") from None
        except (OSError, EOFError, zipfile.BadZipFile, pickle.UnpicklingError) as err:
            raise ValueError(f"{path}: not a saved packing ({type(err).__name__}: {err})") from None
        if arrays is None:
            raise ValueError(f"{path}: not a saved packing (one array of shape {np.shape(data)}, not an .npz archive "
                             "of positions, radii and box)")
        missing = [k for k in PACKING_ARRAYS if k not in arrays]
        if missing:
            raise ValueError(f"{path}: not a saved packing (no {', '.join(missing)}; it holds {sorted(arrays)})")
        try:
            return cls(**{k: arrays[k] for k in PACKING_ARRAYS})
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None


# The arrays of a saved packing (``Packing.save``), in the order the constructor takes them.
PACKING_ARRAYS = ("positions", "radii", "box")


def _solid_measure(radii, dim: int) -> float:
    """Total particle volume (3D, ``4/3 pi r^3``) or area (2D, ``pi r^2``)."""
    radii = np.asarray(radii, dtype=float)
    if dim == 3:
        return float(np.sum(4.0 / 3.0 * np.pi * radii**3))
    return float(np.sum(np.pi * radii**2))


# --------------------------------------------------------------------------------------------
# PVC by shrinking radii
# --------------------------------------------------------------------------------------------


def with_pvc(packing: Packing, pvc: float, cpvc: Optional[float] = None) -> Packing:
    """The packing thinned to pigment volume concentration ``pvc`` by shrinking every radius.

    Centres stay where they are and all radii scale by the same factor ``s``, so no pair can come
    closer and the geometry (the contact network's directions) is kept:

      - 3D, ``cpvc=None``: the packing's own volume fraction ``phi0`` is taken as its PVC, and
        ``s = (pvc / phi0)^(1/3)`` makes the new volume fraction exactly ``pvc``;
        ``pvc`` must lie in ``[0.05, phi0]``.
      - 3D with ``cpvc`` given, or 2D: the packing stands for the CPVC state ``cpvc`` (2D default
        0.63, since a disc monolayer's area fraction is not a PVC), and the spheres' volume sets
        ``s = (pvc / cpvc)^(1/3)``; ``pvc`` must lie in ``[0.05, cpvc]``.

    Args:
      packing: the packing to thin.
      pvc: target pigment volume concentration (volume fraction, dimensionless).
      cpvc: the PVC the input packing represents (see above).

    Returns:
      A new :class:`Packing` with the same centres and box and radii ``s * radii``.
    """
    if not isinstance(packing, Packing):
        raise ValueError(f"packing must be a Packing, got {type(packing).__name__}")
    if cpvc is None:
        reference = packing.volume_fraction if packing.dim == 3 else DEFAULT_CPVC
        what = "the packing's volume fraction" if packing.dim == 3 else "the 2D default cpvc"
    else:
        reference, what = _check_cpvc(cpvc), "cpvc"
    pvc = _check_pvc(pvc, reference, what)
    scale = (pvc / reference) ** (1.0 / 3.0)
    return Packing(positions=packing.positions, radii=packing.radii * scale, box=packing.box)


def _check_pvc(pvc, upper: float, what: str) -> float:
    """``pvc`` in ``[MIN_PVC, upper]``: thinning can only lower the fraction of a packing."""
    pvc = _validate.scalar("pvc", pvc)
    if upper < MIN_PVC:
        raise ValueError(f"pvc cannot be set: the upper bound ({what}) {upper:g} is below {MIN_PVC:g}")
    try:
        _validate.in_range("pvc", pvc, MIN_PVC, upper)
    except ValueError as err:
        raise ValueError(
            f"{err} (upper bound: {what}; the lower bound {MIN_PVC:g} keeps the particles from "
            "shrinking to isolated points)"
        ) from None
    return pvc


def _check_cpvc(cpvc) -> float:
    cpvc = _validate.scalar("cpvc", cpvc)
    _validate.positive("cpvc", cpvc, upper=1.0, inclusive_upper=False)
    return cpvc


# --------------------------------------------------------------------------------------------
# Public generator
# --------------------------------------------------------------------------------------------


def pack(
    dim: int,
    size: Sequence[float],
    pvc: Optional[float] = None,
    seed: int = 0,
    *,
    cpvc: float = DEFAULT_CPVC,
    min_gap: float = 0.005,
    psd: Optional["PSD"] = None,
    progress: bool = False,
) -> Packing:
    """A dense packing at its critical state, optionally thinned to ``pvc``.

    Method: jamming of harmonic soft spheres (3D) or discs (2D) in a box periodic in every
    direction: over-compression, FIRE relaxation, secant decompression toward the jamming
    diameter and a last relaxation just below it where every overlap vanishes; then the common
    radius ``r* = d_min / (2 + min_gap)`` (see the module docstring). In 2D the result is a
    monolayer of discs "pressed into the region"; equal discs partly crystallise into hexagonal
    patches. Costs about 3 s for (100, 10, 10) (1528 spheres) and 7 s for (300, 30) (2492
    discs) on a 2-core machine; the time grows as the particles times the FIRE steps, which grow
    with the box (docs/performance.md, *Packing cost*). The compiled passes are built once per
    machine (about 4 s) and cached on disk by numba.

    Args:
      dim: 2 or 3.
      size: box lengths in particle radii, a sequence of ``dim`` numbers each >= 4, e.g.
        ``(300, 30)`` or ``(100, 10, 10)``. The returned box equals ``size`` exactly; the radius
        comes out within ~1% of 1 for a few hundred particles or more (N is an integer chosen
        from a nominal fraction, 0.64 in 3D and 0.87 in 2D, before the reached one is known).
        Boxes of only a few particles jam looser (e.g. phi ~0.58 for (4, 4, 4)).
      pvc: None for the packing as packed, else the pigment volume concentration to thin it to
        with :func:`with_pvc`: 3D in ``[0.05, phi0]`` with ``phi0`` the packing's own volume
        fraction; 2D in ``[0.05, cpvc]``.
      seed: non-negative int seeding ``numpy.random.default_rng`` for the random start.
      cpvc: 2D only (ignored in 3D): the CPVC that the pressed monolayer stands for, in (0, 1).
      min_gap: surface gap of the closest pair, in units of the radius, in ``(0, 0.5]``.
      psd: None for equal particles, or a :class:`coatjax.PSD` (``PSD.lognormal(d50, gsd)``,
        ``PSD.from_table``, ``PSD.from_csv``): the radii follow its volume curve, ``size`` is in
        the unit of its diameters and must be at least twice its largest diameter on every axis,
        and ``min_gap`` is relative to the smaller radius of the closest pair. At most
        ``MAX_PARTICLES`` particles.
      progress: print a progress bar (tqdm) while packing.

    Returns:
      A :class:`Packing`. The same for given arguments on every machine (the jamming is NumPy
      arithmetic that rounds alike on every CPU, see ``_Relaxer``); the unthinned packing is
      cached in-process, so repeated calls are cheap.
    """
    _validate.choice("dim", dim, (2, 3))
    dim = int(dim)
    if psd is not None and not isinstance(psd, PSD):
        raise ValueError(f"psd must be None (equal particles) or a coatjax.PSD, got {type(psd).__name__}")
    size = _check_size(size, dim, psd)
    seed = _check_seed(seed)
    min_gap = _validate.scalar("min_gap", min_gap)
    _validate.positive("min_gap", min_gap, upper=0.5)
    if dim == 2:
        cpvc = _check_cpvc(cpvc)
        if pvc is not None:
            _check_pvc(pvc, cpvc, "cpvc")  # fail before the costly generation
    token = _PROGRESS.set(bool(progress))
    try:
        packing = _generate(dim, size, seed, min_gap, psd)
    finally:
        _PROGRESS.reset(token)
    if pvc is None:
        return packing
    return with_pvc(packing, pvc, cpvc=cpvc if dim == 2 else None)


def _check_size(size, dim: int, psd=None) -> tuple:
    unit = "radii" if psd is None else "the psd's length unit"
    try:
        values = tuple(float(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be a sequence of {dim} box lengths in {unit}, got {size!r}") from None
    if len(values) != dim:
        raise ValueError(f"size must be a sequence of dim={dim} box lengths in {unit}, got {size!r}")
    # At least two diameters a side (of the largest particle): room for a layer of particles,
    # each well clear of its own periodic images.
    shortest = 4.0 if psd is None else 2.0 * psd.diameters[-1]
    for v in values:
        _validate.in_range(f"size (every box length, in {unit})", v, shortest, math.inf)
    if psd is not None:
        expected = psd.expected_count(_PHI_NOMINAL[dim] * math.prod(values), dim)
        if expected > MAX_PARTICLES:
            raise ValueError(f"size {values} with psd {psd.label} would hold about {expected:.3g} particles, more "
                             f"than {MAX_PARTICLES:g}: take a smaller box or coarser particles (a larger d50 or "
                             "tails)")
    return values


def _check_seed(seed) -> int:
    if isinstance(seed, bool):
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    try:
        seed = operator.index(seed)
    except TypeError:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}") from None
    if seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    return seed


def _particle_measure(diameter, dim: int):
    """Volume (3D) or area (2D) of one particle of diameter ``diameter``."""
    return math.pi / 6.0 * diameter**3 if dim == 3 else math.pi / 4.0 * diameter**2


def _diameter_at(phi: float, n: int, box: np.ndarray, sizes: Optional[np.ndarray] = None) -> float:
    """Diameter D at which n equal particles (or ``sizes``, of diameters ``D s_i``) fill
    fraction phi of the box."""
    dim = box.shape[0]
    unit = _particle_measure(1.0, dim)
    if sizes is None:
        return (phi * float(np.prod(box)) / (n * unit)) ** (1.0 / dim)
    return (phi * float(np.prod(box)) / (unit * float(np.sum(sizes**dim)))) ** (1.0 / dim)


# Whether the generator shows a progress bar; a context variable rather than an argument so that
# it stays out of the cache key.
_PROGRESS = contextvars.ContextVar("coatjax_packing_progress", default=False)


@functools.lru_cache(maxsize=32)
def _generate(dim: int, size: tuple, seed: int, min_gap: float, psd=None) -> Packing:
    """The unthinned packing, cached on ``(dim, size, seed, min_gap, psd)``."""
    box = np.asarray(size, dtype=np.float64)
    volume = float(np.prod(box))
    rng = np.random.default_rng(seed)
    if psd is None:
        n = max(2, int(round(_PHI_NOMINAL[dim] * volume / _particle_measure(2.0, dim))))
        start = rng.uniform(0.0, 1.0, size=(n, dim)) * box
        positions, d_min = _jam(start, box, progress=_PROGRESS.get())
        radius = d_min / (2.0 + min_gap)
    else:
        # Particles drawn by number until they would fill the nominal fraction at their drawn
        # sizes; jamming then fixes one common scale, so the radii are the drawn ones times r*.
        sizes = 0.5 * psd.draw(rng, _PHI_NOMINAL[dim] * volume, dim)
        n = sizes.size
        start = rng.uniform(0.0, 1.0, size=(n, dim)) * box
        positions, d_best = _jam(start, box, progress=_PROGRESS.get(), sizes=sizes)
        reach = 1.01 * d_best * float(sizes.max()) * (1.0 + min_gap)
        radius = _radius_scale(positions, box, sizes, min_gap, reach) * sizes
    positions = _wrap(positions, box)
    # Numbered along the longest axis, so that bonded particles have nearby numbers: the direct
    # solver's band is then narrower than reverse Cuthill-McKee finds (``solvers.direct``).
    order = np.argsort(positions[:, np.argmax(box)], kind="stable")
    return Packing(positions=positions[order], radii=np.broadcast_to(radius, (n,))[order], box=box)


def _wrap(positions, box):
    """Centres mapped into [0, box): ``mod`` can return ``box`` itself for tiny negative input."""
    positions = np.mod(np.asarray(positions, dtype=np.float64), box)
    return np.where(positions >= box, positions - box, positions)


# --------------------------------------------------------------------------------------------
# Jamming: periodic harmonic soft spheres, FIRE, decompression toward the jamming diameter
# --------------------------------------------------------------------------------------------

# FIRE parameters (Bitzek et al. 2006) for unit mass and unit contact stiffness (force = overlap):
# the stiffest mode of a contact network has omega^2 <~ 2 z_max ~ 24, so dt_max = 0.3 keeps the
# velocity-Verlet step stable (dt * omega < 2); FIRE itself backs off on any overshoot.
_FIRE = dict(dt_start=0.05, dt_max=0.3, n_min=5, f_inc=1.1, f_dec=0.5, alpha_start=0.1, f_alpha=0.99)
_MAX_STEPS = 40000  # per relaxation; a state cut short is still a valid packing at its own d_min
_FTOL_REL = 3e-2  # force balance to this fraction of the overlap a trial state should keep
# Secant decompression: each trial aims to leave _APPROACH of the distance to the estimated
# jamming diameter; the first estimate takes mean overlap = _SLOPE0 (D - D_J) (measured: ~0.5).
_APPROACH = 0.1
_SLOPE0 = 0.5
_MAX_TRIALS = 40
# Hand over to the unjamming step when the jammed state's mean overlap is below _HANDOVER * D;
# then relax at D_J (1 - _UNJAM), for at most _UNJAM_STEPS steps per try.
_HANDOVER = 3e-4
_UNJAM = 3e-5
_UNJAM_STEPS = 6000
# Verlet-list skin (length, of equal particles of radius ~1): pairs within cutoff + skin are
# listed, and the list is rebuilt (on the host) once some particle has moved skin / 2 since the
# last build. With sizes it scales with their volume-median radius (``_skin``).
_SKIN = 0.3


def _skin(sizes) -> float:
    """The Verlet skin for relative radii ``sizes`` (None: equal particles): ``_SKIN`` times
    their volume-weighted median radius rounded to a power of two, so that a packing's cost does
    not depend on its length unit and a multiple of the default unit keeps the skin exact."""
    if sizes is None:
        return _SKIN
    median = volume_stats(sizes)["d50"] / 2.0
    return _SKIN * 2.0 ** round(math.log2(median))


def _image_shifts(box: np.ndarray, reach: float) -> np.ndarray:
    """Lattice shifts to add to minimum-image displacements.

    A side shorter than two interaction ranges lets a pair meet through two images at once; on
    those axes the neighbouring images (-L, 0, +L) are added. Normal boxes need only zero shift.
    """
    per_axis = [(-L, 0.0, L) if L < 2.0 * reach else (0.0,) for L in box]
    return np.array(list(itertools.product(*per_axis)), dtype=np.float64)


class _Relaxer:
    """FIRE relaxation and overlap statistics for ``n`` soft spheres in a periodic box, equal
    or of relative radii ``sizes`` (a pair then touches at ``D sigma_ij``, ``sigma_ij = (s_i +
    s_j) / 2``, and ``D`` below stands for ``D sigma_ij``).

    Pair force on i from j (repulsive, along the line of centres, unit stiffness):

        F_ij = max(D - d_ij, 0) (x_i - x_j) / d_ij = max(D / d_ij - 1, 0) (x_i - x_j)   [length]

    over a Verlet list of the pairs within ``cutoff + skin`` (``cutoff`` the largest contact
    distance used; ``_skin``), rebuilt once some particle has moved half the skin.

    NumPy and numba, not JAX, so that a seed gives the same packing on every CPU. Jamming is
    chaotic in the last bit of the forces, and XLA compiles for the host's instruction set:
    seed 0 of a 3D 20 x 5 x 5 box jammed to different centres (and radii differing in the 10th
    digit) with ``XLA_FLAGS=--xla_cpu_max_isa=AVX`` and with AVX2, whose fused multiply-adds
    round once instead of twice, and 3D 100 x 10 x 10 gave 8 788 bonds on an AMD EPYC (AVX2)
    against 8 800 on an earlier machine. Every step here is element-wise ufuncs and ``sum``
    reductions, which NumPy rounds alike on every CPU (no ``einsum`` or BLAS, which may fuse),
    and passes compiled with numba (``_fire_passes``, ``_pair_forces``, and the pair search
    ``neighbours.periodic_pairs``), which round as the NumPy expressions they stand for, bit for
    bit (tested): numba fuses no multiply-add unless asked to (``fastmath``), and each of their
    sums runs in one fixed order. A packing costs about a third of what those expressions take
    (``benchmarks/packing_scaling.py``, alternated).
    """

    def __init__(self, box: np.ndarray, n: int, cutoff: float, sizes: Optional[np.ndarray] = None):
        self.box, self.n, self.sizes = box, n, sizes
        self.skin = _skin(sizes)
        self.shifts = _image_shifts(box, cutoff + self.skin)
        self.reach = cutoff + self.skin
        # The largest diameter scale D (the cutoff is the largest pair's contact distance at it).
        self.largest = None if sizes is None else cutoff / float(np.max(sizes))
        self.i = self.j = self.reference = self.sigma = None

    def min_image(self, d):
        """``d - box round(d / box)``, in place (``d`` is overwritten)."""
        t = d / self.box
        np.round(t, out=t)
        t *= self.box
        d -= t
        return d

    def build(self, R):
        """List the pairs within reach of ``R``."""
        self.i, self.j = neighbours.periodic_pairs(R, self.box, self.reach)
        self.reference = R.copy()
        if self.sizes is not None:
            # The cell list reaches as far as the two largest particles touch; keep the pairs
            # within their own contact distance (at the largest D) plus the skin, since the
            # small particles are most of the candidates and few of the contacts.
            sigma = 0.5 * (self.sizes[self.i] + self.sizes[self.j])
            d = self.separations(R)
            near = np.min(np.stack([neighbours.squared_norms(s) for s in d], axis=-1), axis=-1) < (
                self.largest * sigma + self.skin) ** 2
            self.i, self.j, self.sigma = self.i[near], self.j[near], sigma[near]

    def contact(self, diameter):
        """Each listed pair's contact distance at ``diameter``: ``diameter`` itself for equal
        particles, ``diameter (s_i + s_j) / 2`` for relative sizes ``s``."""
        return diameter if self.sigma is None else diameter * self.sigma

    def separations(self, R):
        """Each listed pair's separation ``x_i - x_j`` for every image shift."""
        d0 = R.take(self.i, axis=0)
        d0 -= R.take(self.j, axis=0)
        self.min_image(d0)
        # Most boxes need only the minimum image (a zero shift: adding it would only copy).
        return [d0] if len(self.shifts) == 1 else [d0 + s for s in self.shifts]

    def force(self, R, diameter):
        """Net pair force on each particle at ``diameter`` (length, unit stiffness)."""
        F = np.zeros_like(R)
        contact = np.reshape(np.asarray(self.contact(diameter), dtype=np.float64), -1)
        kernel, shifted = _pair_forces(R.shape[1]), len(self.shifts) > 1
        for shift in self.shifts:  # one image at a time, in the order ``separations`` lists them
            kernel(R, self.i, self.j, self.box, shift, shifted, contact, F)
        return F

    def stats(self, R, diameter):
        """(rms overlap per particle, mean overlap of overlapping pairs, max overlap, d_min):
        ``d_min`` the largest diameter without overlap (the smallest centre distance for equal
        particles, of ``d_ij / sigma_ij`` for sizes)."""
        d = np.stack([np.sqrt(neighbours.squared_norms(s)) for s in self.separations(R)], axis=-1)
        contact = self.contact(diameter)
        ov = np.maximum((contact if self.sigma is None else contact[:, None]) - d, 0.0)
        mean = np.sum(ov) / max(int(np.sum(ov > 0)), 1)
        free = d if self.sigma is None else d / self.sigma[:, None]
        return (math.sqrt(np.sum(ov**2) / self.n), float(mean), float(ov.max(initial=0.0)),
                float(free.min(initial=np.inf)))

    def relax(self, R, diameter: float, ftol: float, max_steps: int = _MAX_STEPS):
        """FIRE-relax ``R`` at ``diameter`` until every net force is below ``ftol`` (length), or
        for ``max_steps`` steps (velocity Verlet, then FIRE's velocity mixing). Returns
        ``(R, steps)``."""
        p, half_skin_sq = _FIRE, (0.5 * self.skin) ** 2
        R = np.array(R, dtype=np.float64)  # moved in place below: the caller's states stay as they are
        self.build(R)
        V, F = np.zeros_like(R), self.force(R, diameter)
        FV, FF, VV = (np.empty_like(R) for _ in range(3))  # the products the FIRE sums take
        largest = neighbours.squared_norms(F).max()
        dt, alpha, n_pos = p["dt_start"], p["alpha_start"], 0
        fire = _fire_passes(R.shape[1])
        for step in range(max_steps):
            if largest <= ftol**2:
                return R, step
            if fire.drift(R, V, F, 0.5 * dt, dt, self.box, self.reference) > half_skin_sq:
                self.build(R)
            F = self.force(R, diameter)
            largest = fire.kick(V, F, 0.5 * dt, FV, FF, VV)
            # FIRE: steer the velocity toward the force while the power F.V is positive; on an
            # overshoot stop dead and shorten the step. The norms carry no floor (jax-md's FIRE
            # adds 1e-6 under the root), since near jamming the forces are ~1e-8 and a floor
            # would switch the steering off. The sums are NumPy's (pairwise, as ``np.sum(F * V)``).
            if np.sum(FV) <= 0:
                V[:] = 0.0
                dt, alpha, n_pos = dt * p["f_dec"], p["alpha_start"], 0
                continue
            f_norm, v_norm = math.sqrt(np.sum(FF)), math.sqrt(np.sum(VV))
            fire.mix(V, F, 1.0 - alpha, alpha * v_norm / (f_norm if f_norm > 0 else 1.0))
            if n_pos >= p["n_min"]:
                dt, alpha = min(dt * p["f_inc"], p["dt_max"]), alpha * p["f_alpha"]
            n_pos += 1
        return R, max_steps


class _FirePasses(NamedTuple):
    drift: Callable
    kick: Callable
    mix: Callable


@functools.cache
def _fire_passes(dim: int) -> _FirePasses:
    """A FIRE step's passes over the particles, compiled with numba for ``dim`` components,
    each in place and each rounding as the NumPy expression given (every element is one
    operation or two, in the same order, so exactly):

    - ``drift(R, V, F, half_dt, dt, box, reference)``: ``V <- V + half_dt F``,
      ``R <- mod(R + dt V, box)``; returns the largest squared distance (nearest image) of a
      particle from ``reference``, the state of the last neighbour list;
    - ``kick(V, F, half_dt, FV, FF, VV)``: ``V <- V + half_dt F``, then the products ``F V``,
      ``F F`` and ``V V`` into the last three, for NumPy's sums; returns ``max_k |F_k|^2``;
    - ``mix(V, F, a, b)``: ``V <- a V + b F``.

    One pass each instead of NumPy's 20 or so per step."""

    @numba.njit(cache=True, nogil=True)
    def drift(R, V, F, half_dt, dt, box, reference):
        largest = 0.0
        for k in range(R.shape[0]):
            moved = 0.0
            for c in range(dim):
                V[k, c] = V[k, c] + half_dt * F[k, c]
                r = R[k, c] + dt * V[k, c]
                R[k, c] = r if 0.0 < r < box[c] else np.mod(r, box[c])  # mod is r itself there
                x = R[k, c] - reference[k, c]
                if 2.0 * abs(x) >= box[c]:
                    x = x - np.rint(x / box[c]) * box[c]
                moved = x * x if c == 0 else moved + x * x
            largest = max(largest, moved)
        return largest

    @numba.njit(cache=True, nogil=True)
    def kick(V, F, half_dt, FV, FF, VV):
        largest = 0.0
        for k in range(V.shape[0]):
            norm = 0.0
            for c in range(dim):
                f = F[k, c]
                v = V[k, c] + half_dt * f
                V[k, c] = v
                FV[k, c] = f * v
                FF[k, c] = f * f
                VV[k, c] = v * v
                norm = f * f if c == 0 else norm + f * f
            largest = max(largest, norm)
        return largest

    @numba.njit(cache=True, nogil=True)
    def mix(V, F, a, b):
        for k in range(V.shape[0]):
            for c in range(dim):
                V[k, c] = a * V[k, c] + b * F[k, c]

    return _FirePasses(drift, kick, mix)


@functools.cache
def _pair_forces(dim: int):
    """The jamming's force pass, compiled with numba for ``dim`` components (a constant, so the
    loops over components unroll) and cached on disk.

    ``kernel(R, i, j, box, shift, shifted, contact, F)`` adds to ``F`` the forces of the listed
    pairs at one image ``shift`` (added to the minimum image when ``shifted``), with contact
    distance ``contact[0]`` (equal particles) or ``contact[p]`` per pair. It rounds as the
    NumPy expression ``bincount(i, f) - bincount(j, f)`` with ``f = (D / d - 1) (x_i - x_j)``
    does: each particle's terms are summed in pair order, from zero, the ``i`` and ``j`` sums
    apart; so a seed gives the same packing as that expression would, on every CPU."""

    @numba.njit(cache=True, nogil=True)
    def kernel(R, i, j, box, shift, shifted, contact, F):
        n = R.shape[0]
        as_i = np.zeros((n, dim))
        as_j = np.zeros((n, dim))
        d = np.empty(dim)
        per_pair = contact.size > 1
        for p in range(i.size):
            a, b = i[p], j[p]
            d2 = 0.0
            for c in range(dim):
                x = R[a, c] - R[b, c]
                if 2.0 * abs(x) >= box[c]:  # else the nearest image is itself: rint(x / L) = 0
                    x = x - np.rint(x / box[c]) * box[c]
                if shifted:
                    x = x + shift[c]
                d[c] = x
                d2 = x * x if c == 0 else d2 + x * x
            D = contact[p] if per_pair else contact[0]
            if d2 < D * D and d2 > 0.0:
                scale = D / np.sqrt(d2) - 1.0
                for c in range(dim):
                    f = scale * d[c]
                    as_i[a, c] += f
                    as_j[b, c] += f
        for k in range(n):
            for c in range(dim):
                F[k, c] += as_i[k, c] - as_j[k, c]
        return F

    return kernel


def _jam(start: np.ndarray, box: np.ndarray, progress: bool = False, sizes: Optional[np.ndarray] = None):
    """Jam n soft spheres in the periodic box from random centres ``start``: equal ones, or
    ``sizes`` (n,) relative radii, where a pair touches at ``D (s_i + s_j) / 2`` and ``D`` is the
    control variable as for equal ones.

    1. Over-compress: relax the random start at the diameter of fraction _PHI_START (jammed).
    2. Decompress toward jamming: near jamming the mean overlap of a jammed state is linear in
       the distance to the jamming diameter, ``mean_overlap ~ a (D - D_J)``. Each trial estimates
       ``D_J`` by the secant through the last two jammed states (``a = _SLOPE0`` at first) and
       relaxes the last jammed state at ``D_J + _APPROACH (D_hi - D_J)``, inside the bracket of
       known unjammed/jammed diameters (bisection when the estimate falls outside). A trial is
       jammed if its rms overlap per particle is above 3% of the overlap it was expected to keep.
       This continues until the mean overlap is below _HANDOVER * D.
    3. Unjam: relax the last jammed state at ``D_J (1 - x)``, just below the estimated jamming
       diameter, until no overlap is left (x = _UNJAM, tripled after each failure; a trial that
       is still jammed refines the estimate). The result has zero overlap at a diameter within
       ~x of jamming: the residual overlap has vanished rather than been minimised, which would
       take ~10^5 FIRE steps so close to jamming (critical slowing down).

    Every relaxed state is a valid hard-particle packing at its own minimum centre distance, so
    the best ``d_min`` seen is what is returned.

    Returns (positions, d_min): centres (in the box) and the exact minimum centre distance over
    periodic images of that state (equal particles), or that state's best ``D`` (sizes).
    """
    n, dim = start.shape
    d_start = _diameter_at(_PHI_START[dim], n, box, sizes)
    # The cutoff is the largest contact distance ever used (d_start depends only on n and box
    # for equal particles; rounded so that it is the same number across seeds).
    cutoff = float(np.round(d_start * (1.0 if sizes is None else float(np.max(sizes))), 9))
    relaxer = _Relaxer(box, n, cutoff, sizes)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=None, desc=f"jamming {n} particles", unit="relaxation", leave=False)

    def relax_from(R, diameter, ftol, max_steps=_MAX_STEPS):
        R, steps = relaxer.relax(R, diameter, ftol, max_steps)
        rms, mean, worst, d_min = relaxer.stats(R, diameter)
        if bar is not None:
            bar.set_postfix(phi=f"{_phi(d_min, n, box, sizes):.4f}", overlap=f"{worst / diameter:.1e}", steps=steps)
            bar.update(1)
        return R, rms, mean, worst, d_min

    # 1. over-compressed start
    R, _, mean, worst, d_min = relax_from(start, d_start, 1e-6 * d_start)
    best_R, best_d = R, d_min
    d_hi, R_hi, mean_hi = d_start, R, mean
    d_lo = d_min  # R at D = d_min has no overlap, so D_J >= d_min along this path
    history = [(d_hi, mean_hi)]  # jammed (D, mean overlap) for the secant

    def jamming_estimate():
        slope = _SLOPE0
        if len(history) >= 2:
            (d1, m1), (d2, m2) = history[-2:]
            if m1 > m2 > 0 and d1 > d2:
                slope = (m1 - m2) / (d1 - d2)
        return d_hi - mean_hi / slope

    # 2. secant decompression
    for _ in range(_MAX_TRIALS):
        if mean_hi <= _HANDOVER * d_hi or d_hi - d_lo <= _UNJAM * d_hi:
            break
        d_jam = jamming_estimate()
        d_try = d_jam + _APPROACH * (d_hi - d_jam)
        width = d_hi - d_lo
        if not (d_lo + 0.02 * width < d_try < d_hi - 0.02 * width):
            d_try = 0.5 * (d_lo + d_hi)
        expected = max(mean_hi * (d_try - d_jam) / (d_hi - d_jam), 1e-3 * _HANDOVER * d_hi)
        R, rms, mean, worst, d_min = relax_from(R_hi, d_try, _FTOL_REL * expected)
        if d_min > best_d:
            best_R, best_d = R, d_min
        if rms > 0.03 * expected:
            d_hi, R_hi, mean_hi = d_try, R, mean
            history.append((d_hi, mean_hi))
        else:
            d_lo = d_try
        d_lo = max(d_lo, min(best_d, d_hi))

    # 3. unjam just below the estimated jamming diameter
    x = _UNJAM
    for _ in range(_MAX_TRIALS):
        d_try = jamming_estimate() * (1.0 - x)
        if d_try <= max(d_lo, best_d) or x > 0.1:
            break  # nothing left to gain below what is already known
        R, rms, mean, worst, d_min = relax_from(R_hi, d_try, 1e-3 * x * d_try, _UNJAM_STEPS)
        if d_min > best_d:
            best_R, best_d = R, d_min
        if worst <= 0.01 * x * d_try:
            break  # overlap-free (to 1% of the margin x): done
        if mean > 0.3 * x * d_try and rms > 0.03 * x * d_try:
            # still jammed at a clear overlap: the estimate was low; refine it from this state
            d_hi, R_hi, mean_hi = d_try, R, mean
            history.append((d_hi, mean_hi))
        else:
            x *= 3.0  # too close to jamming to relax in time: step further down
    if bar is not None:
        bar.close()
    best_R = np.asarray(best_R)
    if sizes is not None:
        return best_R, best_d
    return best_R, _min_distance_periodic(best_R, box, best_d * 1.01)


def _phi(diameter, n, box, sizes=None):
    dim = box.shape[0]
    if sizes is None:
        return n * _particle_measure(diameter, dim) / float(np.prod(box))
    return float(np.sum(_particle_measure(diameter * sizes, dim))) / float(np.prod(box))


def _radius_scale(positions: np.ndarray, box: np.ndarray, sizes: np.ndarray, min_gap: float, reach: float) -> float:
    """The largest ``r*`` at which radii ``r* sizes`` leave every pair (over periodic images) a
    surface gap of at least ``min_gap`` times the smaller radius of the pair:
    ``r* = min d_ij / (s_i + s_j + min_gap min(s_i, s_j))`` (exact; candidates closer than
    ``reach``, which must exceed the closest pair's distance)."""
    i, j = neighbours.periodic_pairs(positions, box, reach)
    d = positions[i] - positions[j]
    d -= box * np.round(d / box)
    dist = np.sqrt(neighbours.squared_norms(d))
    si, sj = sizes[i], sizes[j]
    scale = dist / (si + sj + min_gap * np.minimum(si, sj))
    own_image = float(box.min()) / ((2.0 + min_gap) * float(sizes.max()))
    return float(min(scale.min(initial=np.inf), own_image))


def _min_distance_periodic(positions: np.ndarray, box: np.ndarray, reach: float) -> float:
    """Smallest centre distance over all pairs and periodic images (exact).

    Candidate pairs are those closer than ``reach`` (which must exceed the answer). In a
    rectangular box the nearest image is found axis by axis, since the squared distance is a sum
    over axes; a particle's own images are ``min(box)`` away.
    """
    i, j = neighbours.periodic_pairs(positions, box, reach)
    d = positions[i] - positions[j]
    d -= box * np.round(d / box)
    dist = np.sqrt(neighbours.squared_norms(d))
    return float(min(dist.min(initial=np.inf), box.min()))


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def packing_report(packing: Packing, rn: float = 1.0, bins: int = 20) -> dict:
    """Summary of a packing for logs and run records (JSON-serialisable).

    Near pairs and bonds are taken in free space (the sample's cut ends and faces), with
    :func:`coatjax.bonds.find_bonds`: a bond joins two particles whose surface gap
    ``h = |x_i - x_j| - r_i - r_j`` is below ``rn * min(r_i, r_j)`` (``rn * mean_radius`` for
    equal particles; ``bonds.pair_size``).

    Returns a dict with: ``n``, ``dim``, ``box``, ``volume_fraction`` (2D: the area fraction, also
    under ``area_fraction``), ``mean_radius``, ``size`` (the volume-weighted ``d10``, ``d50``,
    ``d90`` and ``gsd`` of the diameters, and ``size_ratio``, ``psd.volume_stats``), ``gap`` (statistics of the near-pair gaps, length:
    ``count``, ``n_overlapping`` (h < 0), ``min``, ``p01``, ``p05``, ``p50``, ``max_gap``, and
    ``histogram`` with ``counts`` and ``edges`` over ``[0, rn * largest radius]``; statistics are None
    if there is no near pair), ``rn``, ``bonds``, ``bonds_per_particle`` = 2 M / N and
    ``isolated_fraction`` (particles with no bond).
    """
    if not isinstance(packing, Packing):
        raise ValueError(f"packing must be a Packing, got {type(packing).__name__}")
    rn = _validate.scalar("rn", rn)
    _validate.positive("rn", rn)
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 1:
        raise ValueError(f"bins must be a positive int, got {bins!r}")
    max_gap = float(rn) * packing.mean_radius * largest_pair_size(packing.radii)  # the widest a bond spans
    bonds = find_bonds(packing.positions, packing.radii, packing.box, float(rn))
    h = np.asarray(bonds.h0, dtype=float)
    counts, edges = np.histogram(h, bins=int(bins), range=(0.0, max_gap))
    has = h.size > 0
    gap = {
        "count": int(h.size),
        "n_overlapping": int(np.sum(h < 0)),
        "min": float(h.min()) if has else None,
        "p01": float(np.percentile(h, 1)) if has else None,
        "p05": float(np.percentile(h, 5)) if has else None,
        "p50": float(np.percentile(h, 50)) if has else None,
        "max_gap": max_gap,
        "histogram": {"counts": [int(c) for c in counts], "edges": [float(e) for e in edges]},
    }
    degree = np.bincount(np.concatenate([bonds.i, bonds.j]).astype(int), minlength=packing.n)
    report = {
        "n": packing.n,
        "dim": packing.dim,
        "box": [float(b) for b in packing.box],
        "volume_fraction": packing.volume_fraction,
        "mean_radius": packing.mean_radius,
        "size": volume_stats(packing.radii),
        "gap": gap,
        "rn": float(rn),
        "bonds": bonds.count,
        "bonds_per_particle": 2.0 * bonds.count / packing.n,
        "isolated_fraction": float(np.mean(degree == 0)),
    }
    if packing.dim == 2:
        report["area_fraction"] = packing.volume_fraction
    return report
