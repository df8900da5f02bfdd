"""The paper setting's label shapes and densities (``python -m h3o.bench --paper``, ``h3o.bench.paper``), torch-free
so that the command's parser offers them as its defaults."""

from __future__ import annotations

from pathlib import Path

PAPER_LABEL_SIZE = (900, 1600)
"""(h, w) of the 2D labels: the nuScenes images' own resolution."""
PAPER_NEIGHBOURS = 6
"""Neighbouring poses whose labels are rendered through the sample's volume."""
NEIGHBOUR_SPACING_M = 2.5
"""Ego-x distance between consecutive keyframes of the synthetic neighbours (0.5 s apart at 5 m/s)."""
LIDAR_PIXELS = 22152
"""Label pixels of the six cameras holding a LiDAR point: one nuScenes keyframe (scene-0061, sample
``ca9a282c9e77460f8360f564131a8af5``), whose LIDAR_TOP sweep of 34,688 points (32 beams) puts 22,152 (camera,
point) pixels into its six 900x1600 images, 3,700 a camera, 0.26 % of their pixels; the rest of the sweep lies
outside every camera's view, and a point two cameras see counts twice. A sweep holds that many points at any
label resolution: a smaller label map holds a larger share of LiDAR pixels (``lidar_fraction``)."""


def lidar_fraction(label_size, cameras: int = 6) -> float:
    """The share of the label pixels of ``cameras`` cameras at ``label_size`` (h, w) that the keyframe's
    ``LIDAR_PIXELS`` fill (a pixel holds one point at most)."""
    h, w = label_size
    return min(1.0, LIDAR_PIXELS / (cameras * h * w))


CPU_PAPER_RAYS = 65536
"""Rays rendered on a CPU unless ``--paper-rays`` says otherwise (the full count is extrapolated)."""
CPU_GEOMETRY_CAMERAS = 6
"""Cameras whose label geometry a CPU run walks at once (``h3o.bench.paper.seed_label_geometry``): the walk holds
about 0.6 KB a label pixel, 36 GB for all 42 cameras at 900x1600, 5 GB for six."""
FIXTURE_IMAGES = Path("/work/shared/fixtures/nuscenes_sample")
"""A folder with one nuScenes keyframe's six 1600x900 JPEGs, used when it exists (else synthetic JPEGs)."""
