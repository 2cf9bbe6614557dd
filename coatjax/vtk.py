"""A test's sample as files ParaView and OVITO open: VTK XML unstructured grids (``.vtu``, written
with meshio) and a ``.pvd`` series that orders them by strain.

Each frame holds the particles as points (one vertex cell each) and the bonds as line cells:

- point data: ``radius`` (length), ``displacement`` (length, from the packing as loaded, three
  components; 0 along z in 2D) and ``broken_bonds`` (the particle's bonds broken so far);
- cell data on the bond cells: ``strain`` (the bridge's local strain), ``force`` (MPa * length^2,
  positive pulling, 0 once broken) and ``broken`` (1 for a broken bond); the particles' vertex
  cells hold NaN there, so a colour map of bonds leaves the particles out.

The series' ``timestep`` is the frame's number: with frames kept, frame k is the curve's point k
(row k of ``curve.csv``, ``result.strain[k]``). Not the strain itself: the hard model records two
points at one strain at every breakage (the trial and the end of its cascade), and a time key must
tell them apart.

The frames are the states a ``TestResult`` keeps: every point of its curve where the test ran
with ``frames=True`` (``TestResult.frames``), else the packing as loaded (strain 0, every bond
intact) and the end of the run (its last strain). 2D points get z = 0, so that the files read the
same way as 3D ones.
"""
from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from coatjax import io

SERIES = "sample.pvd"


def frame_mesh(positions, reference, radii, bonds, alive, strain, force):
    """The ``meshio.Mesh`` of one state (``positions``, ``alive``, bond ``strain`` and ``force``)
    of a sample whose packing as loaded is ``reference`` (N, dim)."""
    import meshio

    positions, reference = np.asarray(positions, float), np.asarray(reference, float)
    n, dim = positions.shape
    pad = lambda a: np.hstack([a, np.zeros((n, 3 - dim))])
    bonds = np.asarray(bonds, dtype=np.int64).reshape(-1, 2)
    broken = (np.asarray(alive, float) <= 0).astype(np.int64)
    per_particle = np.bincount(bonds[broken == 1].ravel(), minlength=n) if bonds.size else np.zeros(n, np.int64)
    on_particles = np.full(n, np.nan)
    return meshio.Mesh(
        pad(positions), [("vertex", np.arange(n, dtype=np.int64)[:, None]), ("line", bonds)],
        point_data=dict(radius=np.asarray(radii, float), displacement=pad(positions - reference),
                        broken_bonds=per_particle),
        cell_data=dict(strain=[on_particles, np.asarray(strain, float)], force=[on_particles, np.asarray(force, float)],
                       broken=[on_particles, broken.astype(float)]))


def write_vtk(result, directory) -> Path:
    """Write ``result``'s frames (the module's docstring) to ``directory`` as ``frame_0000.vtu``,
    ``frame_0001.vtu``, ... and the series ``sample.pvd``, each file whole or not at all
    (``io.atomic``); frames of an earlier, longer series in the folder are removed. Returns the
    ``.pvd`` path."""
    if np.size(result.positions) == 0:
        raise ValueError("this result holds no particles (a result under jax.grad keeps figures only)")
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"directory {str(directory)!r} is a file, not a folder")
    bonds = np.asarray(result.bonds)
    n_bonds = len(bonds)
    frames = [(f.positions, f.alive, f.bond_strain, f.bond_force) for f in result.frames] or [
        (result.reference_positions, np.ones(n_bonds), np.zeros(n_bonds), np.zeros(n_bonds)),
        (result.positions, result.alive, result.bond_strain, result.bond_force)]
    entries = []
    for k, (positions, alive, bond_strain, force) in enumerate(frames):
        name = f"frame_{k:04d}.vtu"
        mesh = frame_mesh(positions, result.reference_positions, result.radii, bonds, alive, bond_strain, force)
        with io.atomic(directory / name) as tmp:
            mesh.write(tmp, file_format="vtu")
        entries.append(f'    <DataSet timestep="{k}" part="0" file={quoteattr(name)}/>')
    for stale in directory.glob("frame_*.vtu"):  # of an earlier, longer series
        number = stale.stem.removeprefix("frame_")
        if number.isdigit() and int(number) >= len(frames):
            stale.unlink()
    series = "\n".join(['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>",
                        *entries, "  </Collection>", "</VTKFile>", ""])
    return io.write_text(directory / SERIES, series)
