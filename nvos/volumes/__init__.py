"""Scene volumes: the :class:`Volume` interface the pipeline uses, and its implementations.

- :class:`MPI` (:mod:`nvos.volumes.mpi`): planes in a reference camera, for forward-facing captures.
- :class:`Grid` (:mod:`nvos.volumes.grid`): density and colour on a world-space box, for captures around
  an object (the paper's NeRF branch).
"""

from .base import (
                   LIFT_RULES,
                   MarchingOperator,
                   RenderingOperator,
                   SparseOperator,
                   Volume,
                   flat_indices,
                   load_npz,
                   load_volume,
                   save_npz,
                   volume_from_arrays,
                   volume_kinds,
                   voxel_indices,
)
from .grid import Grid, grid_from_arrays
from .mpi import MPI, disparity_depths, mpi_from_arrays

__all__ = ["LIFT_RULES", "MPI", "Grid", "MarchingOperator", "RenderingOperator", "SparseOperator", "Volume",
           "disparity_depths", "flat_indices", "grid_from_arrays", "load_npz", "load_volume", "mpi_from_arrays",
           "save_npz", "volume_from_arrays", "volume_kinds", "voxel_indices"]
