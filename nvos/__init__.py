"""nvos: select objects in neural volumetric scenes from scribbles on any of its views.

The public API: scenes and cameras, MPIs, scribbles, selection, metrics.
"""

# isort: off
import nvos_kernels  # noqa: F401 - first: it sets torch's OpenMP idle policy before torch loads
# isort: on

from .camera import Camera, plane_homography
from .export import export_selection
from .fit import FitConfig, fit_mpi
from .io import load_scene, open_scene
from .metrics import cutout_metrics, mask_metrics
from .postprocess import PostprocessConfig
from .scene import Scene
from .scribbles import Scribbles, generate_scribbles, read_scribble_folder, read_scribbles, write_scribbles
from .select import SelectConfig, Selection, Selector, lift, lift_views, select
from .volumes import MPI, Volume, disparity_depths

__all__ = [
    "MPI",
    "Camera",
    "FitConfig",
    "PostprocessConfig",
    "Scene",
    "Scribbles",
    "SelectConfig",
    "Selection",
    "Selector",
    "Volume",
    "cutout_metrics",
    "disparity_depths",
    "export_selection",
    "fit_mpi",
    "generate_scribbles",
    "lift",
    "lift_views",
    "load_scene",
    "mask_metrics",
    "open_scene",
    "plane_homography",
    "read_scribble_folder",
    "read_scribbles",
    "select",
    "write_scribbles",
]
