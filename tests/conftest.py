import json
import os
from pathlib import Path

# Under pytest-xdist (make test: two workers) each worker gets its share of the cores, in this process and
# in the processes its tests start (fits, notebooks, sweeps): two workers of two threads each on two cores
# would oversubscribe them. A thread count given in the environment wins.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
THREADS = max(1, len(os.sched_getaffinity(0)) // _WORKERS) if hasattr(os, "sched_getaffinity") else 1
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))
    THREADS = int(os.environ["OMP_NUM_THREADS"])

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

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
    if _WORKERS > 1:
        torch.set_num_threads(THREADS)  # a test may have changed it
