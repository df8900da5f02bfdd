import json
from pathlib import Path

import numpy as np
import pytest
import torch

FIXTURES = Path(__file__).resolve().parent / "fixtures"
NUSC = FIXTURES / "nuscenes_sample"


@pytest.fixture(scope="session")
def nusc_sample():
    """The real nuScenes keyframe of tests/fixtures: calibration dict and LiDAR points (P, 5)."""
    meta = json.loads((NUSC / "sample.json").read_text())
    pts = np.fromfile(NUSC / meta["lidar"]["path"], dtype=np.float32).reshape(-1, 5)
    return meta, pts


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)
