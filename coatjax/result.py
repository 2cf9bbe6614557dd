"""The result of a virtual test: curve, summary figures, options and run time."""
from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import numpy as np


class Frame(NamedTuple):
    """The sample at one point of a test's curve: ``strain`` and ``stress`` there (fraction,
    MPa), ``positions`` (N, dim; length, the packing's unit), and per bond ``alive`` (1 intact, 0
    broken; the smooth model's weight times survival, in [0, 1]), ``bond_strain`` and
    ``bond_force`` (MPa * length^2, positive pulling, 0 once broken)."""

    strain: float
    stress: float
    positions: np.ndarray
    alive: np.ndarray
    bond_strain: np.ndarray
    bond_force: np.ndarray


@dataclasses.dataclass(frozen=True)
class TestResult:
    """A virtual test's outcome.

    Attributes:
      test: "tension" or "bending".
      strain, stress: the curve (fraction, MPa); in bending eq. (3) and eq. (2).
      modulus: exact initial slope d stress / d strain (MPa).
      max_stress: peak stress (MPa). strain_at_failure: see ``summary.strain_at_failure``.
      failed: whether the sample failed within the run; where it did not, ``strain_at_failure``
        is the strain the run ended at, a lower bound.
      options: every option used (JSON-able). run_time: wall seconds, compilation included.
      info: scene and solver diagnostics (particles, bonds, broken bonds, force balance, ...).
      positions, bonds, alive: final positions, (M, 2) bonded pairs and their final state, for plots.
      bond_strain, bond_force: (M,) each bridge's local strain and force (MPa * length^2,
        positive pulling; 0 once broken) at the final positions.
      reference_positions, radii: the packing as loaded.
      problems: why the figures cannot be trusted, in words (equilibria above the force
        tolerance, grips that do not balance, contacts the set-up missed); empty when they can.
      valid: whether ``problems`` is empty.
      frames: with ``frames=True`` (``LoadControl``), a ``Frame`` per point of the curve; else ().
    """

    __test__ = False  # not a pytest test class, despite the name

    test: str
    strain: np.ndarray
    stress: np.ndarray
    modulus: float
    max_stress: float
    strain_at_failure: float
    failed: bool
    options: dict
    run_time: float
    info: dict
    positions: np.ndarray = dataclasses.field(repr=False)
    reference_positions: np.ndarray = dataclasses.field(repr=False)
    radii: np.ndarray = dataclasses.field(repr=False)
    bonds: np.ndarray = dataclasses.field(repr=False)
    alive: np.ndarray = dataclasses.field(repr=False)
    bond_strain: np.ndarray = dataclasses.field(repr=False)
    bond_force: np.ndarray = dataclasses.field(repr=False)
    problems: tuple = ()
    frames: tuple = dataclasses.field(default=(), repr=False)

    @property
    def valid(self) -> bool:
        return not self.problems

    def summary(self) -> dict:
        return dict(test=self.test, modulus=self.modulus, max_stress=self.max_stress,
                    strain_at_failure=self.strain_at_failure, failed=self.failed, valid=self.valid,
                    problems=list(self.problems))

    def to_dict(self) -> dict:
        """JSON-able: summary figures, the curve, the options used and the run time."""
        out = self.summary()
        out.update(strain=self.strain.tolist(), stress=self.stress.tolist(), options=self.options,
                   run_time=self.run_time, info=self.info)
        return json.loads(json.dumps(out, default=_jsonable))

    def to_vtk(self, directory):
        """The sample as VTK files for ParaView or OVITO (``coatjax.vtk.write_vtk``): returns the
        ``.pvd`` series file."""
        from coatjax import vtk

        return vtk.write_vtk(self, directory)


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-able: {type(value)}")
