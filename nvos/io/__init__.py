"""Captures users arrive with: detect the layout of a folder and load it as a :class:`~nvos.scene.Scene`.

Layouts (checked in this order; see each module for the format and its conversion to our
OpenCV convention):

============================  =========  ===========================================================
file in the folder            layout     images, masks
============================  =========  ===========================================================
``poses_bounds.npy``          ``llff``   ``images/`` or ``images_k/`` (k = ``factor``), SPIn-NeRF masks
                                         in ``images_k/label/`` (:mod:`nvos.io.llff`)
``cameras_sphere.npz``        ``idr``    ``image/`` or ``images/``, masks in ``mask/`` (:mod:`nvos.io.idr`)
``transforms.json``           ``nerf``   ``frames[].file_path``, optional ``mask_path`` (:mod:`nvos.io.nerf`)
``sparse/0/cameras.bin``      ``colmap`` ``images/<name in the model>``, no masks; also ``.txt``, and
                                         ``sparse/`` without ``0/`` (:mod:`nvos.io.colmap`)
============================  =========  ===========================================================

A folder with both ``poses_bounds.npy`` and a COLMAP model (LLFF, Mip-NeRF 360 releases) loads as
LLFF; the two agree on the cameras (:mod:`nvos.io.colmap`).

Default reference and test views: :mod:`nvos.io.common` (reference = the view nearest the mean
camera centre; test = the masked view at the median distance from it).

:func:`open_scene` also accepts ``synthetic:PRESET[:SIZE]`` (e.g. ``synthetic:easy``,
``synthetic:occlusion:tiny``), the bundled captures of :mod:`nvos.synthetic` with exact ground truth.

Example:
    >>> scene = load_scene("../shared/data/spinnerf/statue", scale=0.5)   # doctest: +SKIP
    >>> scene.layout, len(scene), scene.size, scene.names[scene.reference]  # doctest: +SKIP
"""

from __future__ import annotations

import os

from ..scene import Scene
from .colmap import MODEL_FILES, load_colmap
from .common import CaptureScene, as_path, default_views
from .idr import CAMERAS_FILE, load_idr
from .llff import POSES_FILE, load_llff
from .nerf import TRANSFORMS_FILE, load_nerf

LAYOUTS = {POSES_FILE: "llff", CAMERAS_FILE: "idr", TRANSFORMS_FILE: "nerf", **dict.fromkeys(MODEL_FILES, "colmap")}
SYNTHETIC_PREFIX = "synthetic:"


def detect_layout(path: str | os.PathLike) -> str:
    """``"llff"``, ``"idr"``, ``"nerf"`` or ``"colmap"`` from the files in ``path``; a clear error otherwise."""
    root = as_path(path)
    if not root.is_dir():
        raise ValueError(f"scene {root} is not a folder (expected a capture folder holding one of "
                         f"{', '.join(LAYOUTS)})")
    for name, layout in LAYOUTS.items():
        if (root / name).is_file():
            return layout
    raise ValueError(f"scene {root}: unknown layout, expected one of {', '.join(LAYOUTS)} in the folder "
                     f"(found {sorted(p.name for p in root.iterdir())[:8]})")


def load_scene(path: str | os.PathLike, scale: float = 1.0, *, factor: int | None = None,
               near: float | None = None, far: float | None = None) -> CaptureScene:
    """Load a capture folder, its layout detected (see the module docstring).

    Args:
        path: the capture folder.
        scale: resize every image by this factor after reading (test-time down-scaling; the
            cameras follow with :meth:`Camera.scaled`).
        factor: LLFF only: read ``images_<factor>/`` (1 = ``images/``; default: the folder
            with masks, else ``images/``, else the smallest k).
        near, far: override the depth bounds from the file / the estimate.

    Returns:
        A :class:`CaptureScene` (OpenCV cameras, default reference and test views set).
    """
    root = as_path(path)
    layout = detect_layout(root)
    if factor is not None and layout != "llff":
        raise ValueError(f"factor= applies to LLFF captures (images_k/ folders), but {root} is {layout}")
    if layout == "llff":
        scene = load_llff(root, scale, factor)
    elif layout == "idr":
        scene = load_idr(root, scale)
    elif layout == "nerf":
        scene = load_nerf(root, scale, near, far)
    else:
        scene = load_colmap(root, scale, near, far)
    if near is not None or far is not None:
        scene.near = scene.near if near is None else float(near)
        scene.far = scene.far if far is None else float(far)
        if not 0 < scene.near < scene.far:
            raise ValueError(f"depth bounds must satisfy 0 < near < far, got {scene.near}, {scene.far}")
    return scene


def open_scene(spec: str | os.PathLike, scale: float = 1.0, *, device: str = "cpu", **kwargs) -> Scene:
    """A capture folder (:func:`load_scene`) or ``synthetic:PRESET[:SIZE[:SEED]]``, the latter generated on
    ``device`` (its ground-truth volume computed and its photos rendered there: the device the command then
    selects or fits on, since Taichi runs on one device per process)."""
    text = str(spec)
    if text.startswith(SYNTHETIC_PREFIX):
        from ..synthetic import make_scene

        parts = text[len(SYNTHETIC_PREFIX):].split(":")
        if len(parts) > 3 or not parts[0]:
            raise ValueError(f"synthetic scene {text!r}: expected synthetic:PRESET[:SIZE[:SEED]]")
        if scale != 1:
            raise ValueError("--scale applies to captures on disk; pick a synthetic size instead "
                             "(synthetic:PRESET:tiny|small|default)")
        size = parts[1] if len(parts) > 1 else "default"
        seed = int(parts[2]) if len(parts) > 2 else 0
        return make_scene(parts[0], size, seed, device=device)
    return load_scene(text, scale, **kwargs)


def scene_masks(scene: Scene) -> list[int]:
    """Indices of the views that have a ground-truth mask."""
    if isinstance(scene, CaptureScene):
        return list(scene.mask_views)
    return list(range(len(scene))) if scene.masks is not None else []


__all__ = ["CaptureScene", "default_views", "detect_layout", "load_colmap", "load_idr", "load_llff", "load_nerf",
           "load_scene", "open_scene", "scene_masks"]
