"""coatjax: a differentiable discrete element model of pigmented coating layers, in JAX.

Spherical pigments joined by binder bridges (eq. 1 of the reference paper), packed in 2D or 3D,
loaded in uniaxial tension or three-point bending until they fail.
"""
import jax

# Physics in float64 by default: bridges at gaps of 0.005 radii need it (docs/model.md, *Precision*).
jax.config.update("jax_enable_x64", True)

from coatjax.binder import Binder, binder_from_table, binder_table, parse_binder  # noqa: E402
from coatjax.bending import bending  # noqa: E402
from coatjax.model import BondModel, LoadControl  # noqa: E402
from coatjax.result import TestResult  # noqa: E402
from coatjax.solvers.quasistatic import QuasiStatic  # noqa: E402
from coatjax.tension import tension  # noqa: E402

from coatjax.packing import Packing, pack, packing_report, with_pvc  # noqa: E402
from coatjax.psd import PSD  # noqa: E402
from coatjax.solvers.dynamics import Dynamics  # noqa: E402
from coatjax.sweep import Table, sweep  # noqa: E402

__all__ = ["Binder", "binder_from_table", "binder_table", "parse_binder", "tension", "bending", "BondModel", "LoadControl", "TestResult",
           "QuasiStatic", "Dynamics", "Packing", "pack", "PSD", "packing_report", "with_pvc",
           "sweep", "Table"]
