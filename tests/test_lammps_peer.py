"""The LAMMPS peer's model (benchmarks/lammps_peer.py): its tables are coatjax's laws."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from coatjax import bonds

_spec = importlib.util.spec_from_file_location("lammps_peer", Path(__file__).parents[1] / "benchmarks" / "lammps_peer.py")
peer = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(peer)

A, B, AREA = 32.0, 36.0, np.pi


@pytest.mark.parametrize("h0", [0.005, 0.1, 0.9])
def test_bridge_table_energy_and_force_are_consistent(h0):
    h = np.linspace(-0.2, h0 * 3 + 0.5, 20001)
    energy, force = peer.bridge_table(h, h0, A, B, AREA)
    # LAMMPS wants E and f = -dE/dr consistent: E is the integral of -f (trapezoid rule).
    work = -np.concatenate([[0.0], np.cumsum(0.5 * (force[1:] + force[:-1]) * np.diff(h))])
    np.testing.assert_allclose(energy - energy[0], work, rtol=0, atol=1e-5 * np.abs(energy).max())


def test_contact_table_energy_and_force_are_consistent():
    r = np.linspace(1.0, 2.5, 301)
    energy, force = peer.contact_table(r, 2.0, 1e5, 1.0)
    work = np.concatenate([[0.0], np.cumsum(0.5 * (force[1:] + force[:-1]) * np.diff(r))])
    np.testing.assert_allclose(energy[0] - energy, work, rtol=0, atol=1e-5 * energy.max())
    assert np.all(force[r >= 2.0] == 0) and np.all(force[r < 2.0] > 0)


def test_gap_groups_cover_every_bond_and_shrink_the_prestrain():
    rng = np.random.default_rng(0)
    h0 = np.exp(rng.uniform(np.log(0.005), 0.0, 5000))
    worst = []
    for types in (10, 100, 1000):
        kind, rep = peer.group_by_gap(h0, types)
        assert kind.min() == 1 and kind.max() == types and rep.size == types
        counts = np.bincount(kind)[1:]
        assert counts.max() - counts.min() <= 1
        assert np.all(np.diff(rep) > 0)  # bins in order of gap
        worst.append(np.abs(h0 / rep[kind - 1] - 1).max())
    assert worst[0] > worst[1] > worst[2] and worst[2] < 0.02


# LAMMPS runs in a child process: its library (MPI, OpenMP) loaded into the test process once
# preceded a segfault in a later XLA compilation.
_BOND_CHECK = """
import json, sys, tempfile
from pathlib import Path
import numpy as np
sys.path.insert(0, sys.argv[1])
import lammps_peer as peer
A, B, AREA, h0, reach = 32.0, 36.0, np.pi, 0.05, 2.0
lammps = peer.load_lammps()
out = []
with tempfile.TemporaryDirectory() as work:
    peer.write_bond_tables(work, np.array([h0]), reach, A, B, AREA, stf=0.13, stretch=1.0)
    data = Path(work) / "data.lmp"
    peer.write_data(data, np.array([[0.0, 0, 0], [reach + h0, 0, 0]]), [1, 1], np.array([0]), np.array([1]), [1], 1)
    lmp = lammps.lammps(cmdargs=["-screen", "none", "-log", "none", "-nocite"])
    lmp.commands_string(f"units lj\\natom_style bond\\nboundary f f f\\natom_modify map array\\nread_data {data}\\n"
                        f"bond_style table spline 32768\\nbond_coeff 1 {Path(work) / 'T1.table'} T1\\n"
                        "pair_style zero 3.0\\npair_coeff * *\\nneighbor 0.3 nsq\\ncomm_modify cutoff 6.0\\n")
    for eps in (-0.3, 1e-3, 0.05, 0.13, 1.0):
        x = np.array([0.0, 0, 0, reach + h0 * (1 + eps), 0, 0])
        lmp.scatter_atoms("x", 1, 3, x.ctypes.data_as(peer.ctypes.POINTER(peer.ctypes.c_double)))
        lmp.command("run 0")
        f = np.ctypeslib.as_array(lmp.gather_atoms("f", 1, 3)).reshape(2, 3)[1, 0]  # on the atom at +x
        out.append((eps, float(f)))
    lmp.close()
print(json.dumps(out))
"""


@pytest.mark.skipif(not peer.lammps_available(), reason="LAMMPS (Debian lammps, python3-lammps) not installed")
def test_lammps_bond_force_matches_eq_1():
    """One bridge in LAMMPS, stretched and compressed: its force is eq. (1) to table precision."""
    import json
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _BOND_CHECK, str(Path(peer.__file__).parent)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    for eps, f in json.loads(done.stdout.strip().splitlines()[-1]):
        expected = float(bonds.bond_force(eps, A, B, AREA))  # positive pulls the atoms together
        assert abs(-f - expected) <= 1e-5 * A * AREA + 1e-4 * abs(expected), (eps, f, expected)
