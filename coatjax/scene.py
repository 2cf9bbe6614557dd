"""A scene: a packing with its bonds, boundary conditions and binder, ready for a solver.

The state a solver moves is the particles' displacement from the reference, ``disp`` (N, dim),
not their positions: each pair's stretch is computed from the difference of its displacements
(``bonds.pair_stretch``), so a gap of 0.005 radii keeps its strain in float32 too (``astype``).

A scene has two parts. ``Structure`` is static (hashable, part of the traced program): the
dimension, whether overlap contacts exist, the compression law and the strain definition. A
scene that leaves contacts out compiles a program with no contact term at all. ``Scene``
holds the arrays (a PyTree): reference positions, bond topology, prescribed displacements, and
the binder parameters kept as arrays so that changing them never retraces.

The pair arrays are padded to a capacity (``bucket``), so that their shapes, and with them the
compiled programs, do not change with ``rn``: a padded slot holds the self-pair ``(0, 0)`` with
mask 0 and contributes exactly nothing (see ``build_scene``).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from coatjax import bonds as bonds_lib
from coatjax import neighbours
from coatjax import smooth as smooth_lib

@dataclasses.dataclass(frozen=True)
class Structure:
    """Static configuration of a scene (changes here retrace; they never change in a sweep).

    Attributes:
      dim: 2 or 3.
      contact: whether overlapping surfaces repel (a candidate list found at set-up).
      compression: ``"bridge"``: a compressed bridge resists with the binder's modulus and
        overlaps repel with ``C``; ``"literal"``: the paper's ``F = C eps`` for every
        neighbour pair closer than its initial gap (broken bonds included).
      strain: ``"gap"`` or ``"center"``, see ``bonds.bond_strain``.
      coarse_cells: number of particle aggregates of the solver's coarse level (set by
        ``build_scene``; 0 turns the coarse level off).
      smooth: bridges lose strength gradually with their history-maximum strain
        (``smooth.damage_energy`` with ``Scene.kappa`` and ``Scene.width``) instead of breaking.
    """

    dim: int
    contact: bool = True
    compression: str = "bridge"
    strain: str = "gap"
    coarse_cells: int = 0
    smooth: bool = False


def _arrays(cls):
    fields = [f.name for f in dataclasses.fields(cls)]
    meta = [n for n in fields if n == "structure"]
    return jax.tree_util.register_dataclass(cls, data_fields=[n for n in fields if n not in meta], meta_fields=meta)


@_arrays
@dataclasses.dataclass(frozen=True)
class Scene:
    """Arrays of a scene. Lengths in the packing's unit, forces in MPa * length^2.

    Attributes:
      x0: (N, dim) reference positions (where ``disp = 0``).
      radii: (N,) radii as simulated.
      bond_i, bond_j: (M,) bonded pairs; h0, d0: their initial surface gap and centre distance;
        sep0: (M, dim) their reference separation ``x0[j] - x0[i]`` (at the nearest image across a
        periodic width, ``build_scene``). ``M`` is the capacity: the
        real bonds first, then padding.
      bond_mask: (M,) 1.0 for a real bond, 0.0 for a padded slot.
      bond_size: (M,) each bond's pair size ``min(r_i, r_j) / r_mean`` (``bonds.pair_size``;
        1 for equal particles and in padded slots): its bridge's cross-section is
        ``area * bond_size^2`` and its bond criterion ``rn r_mean bond_size``.
      contact_i, contact_j: (K,) candidate pairs for overlap repulsion (empty without contact);
        the bond slots come first (``contact_i[:M] == bond_i``, padding included), so a solver
        can hold one Hessian block per pair. contact_mask: (K,) as ``bond_mask``. contact_sep0,
        contact_d0, contact_h0: as ``sep0``, ``d0``, ``h0`` for the candidates (kept, not
        gathered: XLA's CPU gathers are slow).
      prescribed: (N, dim) bool, displacement components set by the test (grips, pull-up zone).
      drive: (N, dim) displacement of each prescribed component per unit load displacement ``u``.
      support: (N,) bool, particles that a one-sided support keeps from moving up (+y).
      aggregate: (N,) int, the coarse cell of each particle (for the solver's preconditioner).
      A, B, stf: binder (MPa, -, fraction). area: bridge cross-section ``pi Rb^2``.
      C: contact (or literal compression) stiffness, MPa * length^2. r_mean: mean radius.
      kappa: (M,) each bond's history-maximum strain, width: the surrogates' relative width
        (both used only where ``structure.smooth``).
      structure: the static ``Structure``.
    """

    x0: jax.Array
    radii: jax.Array
    bond_i: jax.Array
    bond_j: jax.Array
    h0: jax.Array
    d0: jax.Array
    sep0: jax.Array
    bond_mask: jax.Array
    bond_size: jax.Array
    contact_i: jax.Array
    contact_j: jax.Array
    contact_mask: jax.Array
    contact_sep0: jax.Array
    contact_d0: jax.Array
    contact_h0: jax.Array
    prescribed: jax.Array
    drive: jax.Array
    support: jax.Array
    aggregate: jax.Array
    A: jax.Array
    B: jax.Array
    stf: jax.Array
    area: jax.Array
    C: jax.Array
    r_mean: jax.Array
    kappa: jax.Array
    width: jax.Array
    structure: Structure

    @property
    def n(self) -> int:
        return self.x0.shape[0]

    @property
    def n_bonds(self) -> int:
        """Number of real (unpadded) bonds (a host value: not for use under ``jit``)."""
        return int(np.sum(np.asarray(self.bond_mask) > 0))

    @property
    def bond_area(self):
        """(M,) each bridge's cross-section ``pi (rb r_mean bond_size)^2`` (length^2)."""
        return self.area * self.bond_size**2

    @property
    def rest_length(self):
        return self.h0 if self.structure.strain == "gap" else self.d0


def aggregates(x0, target: int = 400):
    """Group particles into at most about ``target`` cubic cells (index per particle, count)."""
    lo, hi = x0.min(axis=0), x0.max(axis=0) + 1e-9
    extent = hi - lo
    n = x0.shape[0]
    wanted = max(1, min(target, n // 8))
    side = (np.prod(extent) / wanted) ** (1.0 / x0.shape[1])
    cells = np.maximum(1, np.floor(extent / side)).astype(int)
    index = np.minimum(((x0 - lo) / extent * cells).astype(int), cells - 1)
    flat = np.ravel_multi_index(index.T, cells)
    used, compact = np.unique(flat, return_inverse=True)
    return compact, int(used.size)


def _sizes():
    """``2^k`` times 1, 1.25, 1.5 and 1.75, rounded up: 1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 14, 16, 20,
    ... (small ones repeat)."""
    k = 0
    while True:
        for f in (1.0, 1.25, 1.5, 1.75):
            yield math.ceil(f * 2**k)
        k += 1


def bucket(m: int) -> tuple[int, int]:
    """``(size, below)``: the smallest of ``_sizes`` that is >= ``m`` (0 for ``m = 0``) and the
    largest one below it. The size is at most 25 % above ``m``, and every count
    in ``(below, size]`` gets the same one."""
    below = 0
    if m <= 0:
        return 0, 0
    for size in _sizes():
        if size >= m:
            return size, below
        below = size


def _padded(values, capacity, fill):
    values = np.asarray(values)
    return np.concatenate([values, np.full(capacity - values.shape[0], fill, dtype=values.dtype)])


def build_scene(packing, binder, *, rn, rb, C, prescribed, drive, support, structure: Structure,
                contact_skin: float = 0.5, width: float = 0.0, capacity: int | None = None, period=None) -> Scene:
    """Find the bonds (and contact candidates) of ``packing`` and assemble a ``Scene``.

    ``rn``, ``rb`` and ``contact_skin`` are multiples of the mean radius as simulated (``rn`` and
    ``rb`` of the pair's size ``bonds.pair_size``). With ``structure.smooth`` the bond list
    reaches out to ``rn (1 + width)``, the end of the smooth criterion's ramp
    (``smooth.bond_weight`` then weighs each bond). Contact candidates are the bonds and the
    other pairs with gap below ``contact_skin`` mean radii at set-up: a fixed list, valid while
    no particle moves more than about half the skin relative to its neighbours (solvers check
    this and warn).

    ``capacity``: length of the bond arrays, >= the number of bonds ``M``; None picks
    ``bucket(M)`` (at most 25 % padding; nearby ``rn`` share it, and with it every compiled
    program). The contact list holds the bond slots first, then the other candidates (not
    bonded, gaps below the skin), padded to ``capacity + bucket(bound)`` with ``bound`` a count of those
    that does not depend on ``rn`` within one bucket (see below).

    A padded slot is the self-pair ``(0, 0)`` with mask 0, not a copy of a real pair: a copy's
    terms would count twice wherever the mask is forgotten, whereas a self-pair has no
    separation (``sep0 = 0``) and no stretch whatever the displacements, so it has no force, no
    Hessian block (``n = 0``) and no strain rate even before masking. Its ``h0 = d0 = r_mean``
    are a harmless positive rest length and gap, so no strain or ``1/L0`` divides by zero and
    nothing overlaps; its energies are masked all the same (``bond_mask``, ``contact_mask``), and
    stiffness bounds skip padded slots.

    ``period``: None for a sample in free space, or (dim,) lengths (packing length), > 0 along the
    axes that are periodic (``neighbours.pairs_within_gap``; ``widest_rn`` is the largest rn a
    period fits). A pair across a periodic face is found at its nearest image, and its reference
    separation ``sep0`` is that image's: every term of the energy is then a function of
    ``disp[j] - disp[i] + sep0``, so the solvers need to know nothing else of the period.
    """
    radii = np.asarray(packing.radii, dtype=float)
    x0 = np.asarray(packing.positions, dtype=float)
    r_mean = float(radii.mean())
    # One neighbour search serves both lists: bonds are the near pairs within rn.
    reach = rn * (1.0 + width) if structure.smooth else rn
    largest = bonds_lib.largest_pair_size(radii)
    i, j, h = neighbours.pairs_within_gap(x0, radii, packing.box,
                                          max(reach * largest, contact_skin if structure.contact else 0) * r_mean,
                                          period=period)
    if h.size and h.min() <= 0:
        k = int(np.argmin(h))
        across = "" if period is None else (" (at the nearest image across the periodic width: the packing must be "
                                            "periodic along it, as coatjax.pack's are)")
        raise ValueError(f"packing particles {i[k]} and {j[k]} overlap (surface gap {h[k]:.3g}){across}; every "
                         "initial gap must be > 0, since a bridge's strain is measured on it")

    def separation(a, b):
        return neighbours.min_image(x0[b] - x0[a], period)

    size = bonds_lib.pair_size(radii, i, j)
    bonded = h < reach * r_mean * size
    table = bonds_lib.BondTable(i=i[bonded], j=j[bonded], h0=h[bonded])
    m = table.count
    if capacity is None:
        capacity, below = bucket(m)
    else:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < m:
            raise ValueError(f"capacity must be an integer >= the number of bonds, {m} (rn={rn}), got {capacity!r}")
        capacity, below = int(capacity), 0
    bond_mask = _padded(np.ones(m), capacity, 0.0)
    bond_size = _padded(size[bonded], capacity, 1.0)
    bi, bj = _padded(table.i, capacity, 0), _padded(table.j, capacity, 0)
    sep0 = np.concatenate([separation(table.i, table.j), np.zeros((capacity - m, x0.shape[1]))])
    d0 = np.linalg.norm(sep0[:m], axis=1)
    h0, d0 = _padded(table.h0, capacity, r_mean), _padded(d0, capacity, r_mean)
    if structure.contact:
        # Bond slots first: the candidate list then starts with the bond list (see ``Scene``).
        in_skin = h < contact_skin * r_mean
        other = ~bonded & in_skin
        other_i, other_j = i[other], j[other]
        # A bound on the non-bonded candidates that is the same for every rn of this bucket, so
        # the contact list keeps its length. Equal particles: none if the skin does not reach
        # past the bonds, else fewer than (pairs within the skin) - (bonds), and there are more
        # than ``below`` bonds. Unequal ones: the pairs within the skin (a bond criterion that
        # varies per pair puts some bonds outside the skin and some non-bonded pairs inside).
        if np.ptp(radii):  # unequal: the pairs within the skin, whatever rn
            bound = int(in_skin.sum())
        elif contact_skin * r_mean > reach * r_mean:
            bound = int(in_skin.sum()) - below
        else:
            bound = 0
        extra, _ = bucket(bound)
        ci = np.concatenate([bi, _padded(other_i, extra, 0)])
        cj = np.concatenate([bj, _padded(other_j, extra, 0)])
        contact_mask = np.concatenate([bond_mask, _padded(np.ones(other_i.size), extra, 0.0)])
        contact_h0 = np.concatenate([h0, _padded(h[other], extra, r_mean)])
    else:
        ci, cj, contact_mask, contact_h0 = np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros(0), np.zeros(0)
    real = contact_mask > 0
    contact_sep0 = np.where(real[:, None], separation(ci, cj), 0.0)
    contact_d0 = np.where(real, np.linalg.norm(contact_sep0, axis=1), r_mean)
    aggregate, n_coarse = aggregates(x0)
    structure = dataclasses.replace(structure, coarse_cells=n_coarse if n_coarse > 1 else 0)
    f = jnp.asarray
    return Scene(
        x0=f(x0), radii=f(radii), bond_i=f(bi), bond_j=f(bj), h0=f(h0), d0=f(d0), sep0=f(sep0),
        bond_mask=f(bond_mask), bond_size=f(bond_size), contact_i=f(ci), contact_j=f(cj), contact_mask=f(contact_mask),
        contact_sep0=f(contact_sep0), contact_d0=f(contact_d0), contact_h0=f(contact_h0),
        prescribed=f(prescribed), drive=f(drive),
        support=f(support),
        aggregate=f(aggregate), A=f(binder.A, dtype=float), B=f(binder.B, dtype=float), stf=f(binder.stf, dtype=float),
        area=math.pi * (rb * r_mean) ** 2 * jnp.ones((), dtype=float), C=f(C, dtype=float),
        r_mean=f(r_mean), kappa=jnp.zeros(capacity, dtype=float), width=f(width, dtype=float),
        structure=structure,
    )


def widest_rn(radii, period: float, width: float = 0.0, contact_skin: float = 0.5) -> float:
    """The largest ``rn`` (mean radii) whose pair search in ``build_scene`` fits a periodic length
    ``period`` (packing length): the search reaches ``2 r_max + max(rn (1 + width) s_max,
    contact_skin) r_mean`` (``s_max``: ``bonds.largest_pair_size``), and a period must hold twice
    that (``neighbours.pairs_within_gap``). 0 where even the contact skin does not fit."""
    radii = np.asarray(radii, dtype=float)
    r_mean, room = float(radii.mean()), float(period) / 2.0 - 2.0 * float(radii.max())
    if room < contact_skin * r_mean:
        return 0.0
    return room / (r_mean * bonds_lib.largest_pair_size(radii) * (1.0 + width))


def bond_gap(s, scene: Scene):
    """Surface gap of every bond slot stretched by ``s``: ``h = h0 + s``."""
    return scene.h0 + s


def strains(disp, scene: Scene):
    """(M,) local strain of every bond at displacements ``disp`` (0 in padded slots)."""
    _, _, s = bonds_lib.pair_stretch(disp, scene.bond_i, scene.bond_j, scene.sep0, scene.d0)
    return scene.bond_mask * bonds_lib.bond_strain(s, scene.h0, scene.d0, scene.structure.strain)


def bond_pair_energy(s, alive, scene: Scene):
    """(M,) energy of each bond as a function of its stretch ``s = d - d0`` (MPa * length^3).

    ``alive`` (M,) weights each bond (1 intact, 0 broken; fractional values are allowed).
    Padded slots give 0 whatever ``alive`` says (``bond_mask``).
    """
    eps = bonds_lib.bond_strain(s, scene.h0, scene.d0, scene.structure.strain)
    L0 = scene.rest_length
    if scene.structure.smooth:
        return scene.bond_mask * alive * smooth_lib.damage_energy(eps, scene.kappa, L0, scene.A, scene.B, scene.stf,
                                                                  scene.bond_area, scene.width)
    if scene.structure.compression == "literal":
        # The paper's F = C eps applies to every neighbour pair closer than its initial gap,
        # broken or not; only the tensile branch belongs to the (breakable) bridge.
        stretched = eps > 0
        tension = bonds_lib.bond_energy(jnp.where(stretched, eps, 0.0), L0, scene.A, scene.B, scene.bond_area)
        return scene.bond_mask * (alive * tension + 0.5 * scene.C * L0 * jnp.where(stretched, 0.0, eps) ** 2)
    return scene.bond_mask * alive * bonds_lib.bond_energy(eps, L0, scene.A, scene.B, scene.bond_area)


def contact_pair_energy(s, scene: Scene):
    """(K,) overlap repulsion of each contact candidate as a function of its stretch (0 in
    padded slots)."""
    return scene.contact_mask * bonds_lib.contact_energy(scene.contact_h0 + s, scene.C, scene.r_mean)


def bond_stretch(disp, scene: Scene):
    """``(sep, d, s)`` of the bond slots (``bonds.pair_stretch``)."""
    return bonds_lib.pair_stretch(disp, scene.bond_i, scene.bond_j, scene.sep0, scene.d0)


def contact_stretch(disp, scene: Scene):
    """``(sep, d, s)`` of the contact candidates (``bonds.pair_stretch``)."""
    return bonds_lib.pair_stretch(disp, scene.contact_i, scene.contact_j, scene.contact_sep0, scene.contact_d0)


def pairs(scene: Scene):
    """``(i, j)`` of the pair list every energy term lives on: the contact candidates where the
    scene has contacts (their first ``M`` slots are the bond slots), else the bond slots."""
    return (scene.contact_i, scene.contact_j) if scene.structure.contact else (scene.bond_i, scene.bond_j)


def pair_stretch(disp, scene: Scene):
    """``(sep, d, s)`` of the pairs of ``pairs`` (``bonds.pair_stretch``). A bonded pair's bridge
    and overlap terms share its stretch, so each pair is gathered once (and, in the gradient,
    scattered once)."""
    return contact_stretch(disp, scene) if scene.structure.contact else bond_stretch(disp, scene)


def pair_energy(s, alive, scene: Scene):
    """(P,) energy of each pair of ``pairs`` as a function of its stretch ``s`` (MPa * length^3):
    the bridge on the bond slots plus, with contacts, every candidate's overlap repulsion."""
    m = scene.bond_i.shape[0]
    bridges = bond_pair_energy(s[:m], alive, scene)
    return contact_pair_energy(s, scene).at[:m].add(bridges) if scene.structure.contact else bridges


def energy(disp, alive, scene: Scene):
    """Total elastic energy (MPa * length^3) of the scene at displacements ``disp``."""
    return jnp.sum(pair_energy(pair_stretch(disp, scene)[2], alive, scene))


def astype(scene: Scene, dtype) -> Scene:
    """The scene with its floating-point arrays in ``dtype`` (e.g. ``jnp.float32``); index and
    boolean arrays stay as they are."""
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree.map(cast, scene)


def pad_contacts(scene: Scene, length: int) -> Scene:
    """The scene with its contact candidate list padded (masked self-pairs) to ``length``."""
    extra = length - scene.contact_i.shape[0]
    if extra == 0:
        return scene
    pad = lambda a, fill: jnp.concatenate([a, jnp.full((extra, *a.shape[1:]), fill, a.dtype)])
    r = scene.r_mean
    return dataclasses.replace(scene, contact_i=pad(scene.contact_i, 0), contact_j=pad(scene.contact_j, 0),
                               contact_mask=pad(scene.contact_mask, 0.0), contact_sep0=pad(scene.contact_sep0, 0.0),
                               contact_d0=pad(scene.contact_d0, r), contact_h0=pad(scene.contact_h0, r))


def bond_stiffness_bound(scene: Scene):
    """Upper bound of any pair's axial stiffness ``dF/dh`` (MPa * length): for the time step
    and for scaling tolerances. The bridge law is stiffest at ``eps <= 0``: ``A B area / L0``
    (``L0`` the rest length its strain is measured on); the literal law's ``C / L0``; overlap
    contacts ``C / r_mean``. Padded slots are left out."""
    k = jnp.zeros((), scene.x0.dtype)
    if scene.bond_i.shape[0]:
        real = scene.bond_mask > 0
        k = jnp.max(jnp.where(real, scene.A * scene.B * scene.bond_area / scene.rest_length, 0.0))
        if scene.structure.compression == "literal":
            k = jnp.maximum(k, jnp.max(jnp.where(real, scene.C / scene.rest_length, 0.0)))
    if scene.structure.contact:
        k = jnp.maximum(k, scene.C / scene.r_mean)
    return k
