import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron


def random_geometry(rng, beta_zero=False, max_angle_deg=20.0):
    """A random plausible cone-beam geometry (Omega drawn, R from eq. 4)."""
    Fx = rng.uniform(60.0, 800.0)
    D = Fx + rng.uniform(0.3, 2.0) * Fx
    beta = 0.0 if beta_zero else math.radians(rng.uniform(-max_angle_deg, max_angle_deg))
    return ScannerGeometry.from_omega(
        beta_rad=beta, gamma_rad=math.radians(rng.uniform(-max_angle_deg, max_angle_deg)),
        Fx_mm=Fx, Fy_mm=rng.uniform(-0.1, 0.1) * Fx, D_mm=D,
        Pu_mm=rng.uniform(-0.15, 0.15) * D, Pv_mm=rng.uniform(-0.15, 0.15) * D)


def random_octahedron_pose(rng, g, min_alpha_zh=0.5):
    """An octahedron well inside the field of view, h axis within 60 deg of the rotation axis."""
    Fx = g.source_mm[0]
    delta = rng.uniform(0.1, 0.3) * Fx
    center = rng.uniform(-0.1, 0.1, 3) * Fx
    while True:
        A = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        if abs(A[2, 2]) < min_alpha_zh:
            continue
        # no axis close to the line of sight
        los = g.source - center
        los /= np.linalg.norm(los)
        if np.max(np.abs(A.T @ los)) > 0.95:
            continue
        return Octahedron(delta), center, A


def pytest_collection_modifyitems(config, items):
    """Tests that load RTK's wrappers (tens of seconds the first time) run on one worker."""
    for item in items:
        if "rtk" in item.name or item.module.__name__.endswith("test_reconstruct_adjust"):
            item.add_marker(pytest.mark.xdist_group("itk"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
