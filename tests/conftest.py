from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"
GOLDEN = FIXTURES / "golden"
KITTI_SCANS = sorted(FIXTURES.glob("kitti00_*.bin"))


def pytest_addoption(parser):
    parser.addoption("--regen-golden", action="store_true", help="rewrite fixtures/golden/ from the current writer")


@pytest.fixture
def regen_golden(request):
    return request.config.getoption("--regen-golden")


@pytest.fixture(scope="session")
def kitti_path():
    return KITTI_SCANS[0]


@pytest.fixture(scope="session")
def kitti_points(kitti_path):
    return np.fromfile(kitti_path, dtype=np.float32).reshape(-1, 4)
