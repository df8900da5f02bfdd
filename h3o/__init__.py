"""h3o: hyper-efficient 3D semantic occupancy prediction with heterogeneous supervision."""

__version__ = "0.1.0"
