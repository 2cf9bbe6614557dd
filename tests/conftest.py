"""Shared fixtures: small scenes, built once per session so compiled programs are reused."""
import types

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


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
