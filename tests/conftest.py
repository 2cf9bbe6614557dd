"""Shared fixtures: small scenes, built once per session so compiled programs are reused."""
import os
import pathlib
import types

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# JAX's persistent compilation cache, shared by the pytest-xdist workers and by the processes the
# tests start (CLI, notebook kernels: they inherit the variables), so that a program compiled in
# one is loaded in the others. Every program is kept, however quick to compile: the small eager
# ones add up (a smooth 2D 40 x 10 CLI run in a second process: 13.2 s with all cached, 22.3 s
# with only those over JAX's default 1 s, 30.0 s with none).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(pathlib.Path(__file__).parents[1] / ".pytest_cache" / "jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def lattice(shape, spacing=2.1, radius=1.0):
    """A simple cubic (3D) or square (2D) lattice of equal spheres, centred in its box."""
    grid = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, len(shape))
    x = (grid + 0.5) * spacing
    return types.SimpleNamespace(positions=x, radii=np.full(len(x), radius), box=np.array(shape, float) * spacing)


@pytest.fixture(scope="session")
def small_2d():
    from coatjax.packing import pack

    return pack(2, (40, 10), seed=0)


@pytest.fixture(scope="session")
def small_3d():
    from coatjax.packing import pack

    return pack(3, (20, 8, 8), seed=0)


@pytest.fixture(scope="module", autouse=True)
def _drop_compiled_programs():
    """Each test module's compiled programs are dropped after it. XLA's CPU executables hold
    memory mappings (about 3 per small program), and the process's count grew to 6 300 over the
    first three modules (test_bending, test_bonds, test_newton), toward the kernel's limit of 65 530
    (``vm.max_map_count``) over the whole suite; clean-clone CI runs segfaulted inside XLA
    compilations late in the suite (test_tension, the last module), as a failed mmap in LLVM
    would. With the caches cleared after each module the count stays at 1 160. Modules share few
    programs, so little is recompiled. (README's test command runs the modules on pytest-xdist
    workers, one process per core and each module whole on one worker, ``--dist loadfile``, so
    that a module's tests still share its compiled programs.)"""
    yield
    jax.clear_caches()
