"""GPU-portable compute kernels of nvos.

Functions take and return torch tensors (CPU or CUDA) and plain numbers; they know nothing
about scenes, files or networks. Each dispatches to a backend (Taichi by default, Warp, or
the torch twin) chosen by ``backend=``, else ``NVOS_BACKEND``. Importing this package
initialises no framework. It does set torch's OpenMP idle policy when it is imported before
torch (:mod:`._openmp`).
"""

# isort: off
from . import _openmp  # noqa: F401 - first: it sets torch's OpenMP idle policy before torch loads
# isort: on

from ._backend import BackendError, available_backends
from .composite import composite
from .distance import distance_to_seeds, edges_within, geodesic_to_seeds, reached_from_seeds
from .grid import (
    GridMarch,
    GridOccupancy,
    channels_last,
    grid_composite,
    grid_march,
    grid_occupancy,
    grid_samples,
    total_variation_grad,
)
from .homography import warp_mean_var, warp_planes
from .march import first_surface, transmittance
from .maxflow import MaxflowResult, maxflow_grid

__all__ = [
    "BackendError",
    "GridMarch",
    "GridOccupancy",
    "MaxflowResult",
    "available_backends",
    "channels_last",
    "composite",
    "distance_to_seeds",
    "edges_within",
    "geodesic_to_seeds",
    "first_surface",
    "grid_composite",
    "grid_march",
    "grid_occupancy",
    "grid_samples",
    "maxflow_grid",
    "reached_from_seeds",
    "total_variation_grad",
    "transmittance",
    "warp_mean_var",
    "warp_planes",
]
