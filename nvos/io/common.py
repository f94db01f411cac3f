"""Pieces every capture loader shares: image lists, reading and resizing, validation, default views.

Convention:
    Loaders return cameras in nvos's OpenCV convention (:mod:`nvos.camera`): cam_from_world
    ``R``, ``t``; x right, y down, z forward; pixel centres at integer coordinates. A loader's
    ``scale`` resizes every image by that factor (``cv2.INTER_AREA``; masks nearest neighbour)
    and scales its camera with :meth:`Camera.scaled`.

Default views (documented, deterministic):
    reference  the view whose camera centre is nearest the mean of all camera centres;
    test       among the other views (those with a ground-truth mask when the capture has
               masks), the one whose centre distance to the reference is the median of those
               distances (the lower median): a held-out view that is neither the easiest
               neighbour nor the farthest extreme.
    Distances equal to 1e-6 of the mean centre distance are ties, won by the first view by name. On
    object-centric captures whose cameras surround the object on a ring or a sphere every view is
    equally central: the reference is then the first photo, and the test view about 90° around the
    object from it (the median chord of a ring), where it sees the scribbled side obliquely and
    parts the reference does not. Partial arcs and domes keep a true centre view (DTU: the middle of
    its 49).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from ..camera import Camera
from ..io_utils import imread
from ..scene import Scene

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


@dataclass
class CaptureScene(Scene):
    """A :class:`Scene` read from files.

    Attributes (beyond :class:`Scene`):
        root: the capture folder.
        layout: ``"llff"``, ``"idr"``, ``"nerf"`` or ``"colmap"``.
        image_paths: the file of every view.
        mask_views: indices of the views whose ground-truth mask was read (``masks`` is all
            False elsewhere); empty when the capture has no masks (then ``masks`` is None).
        scale: the factor the images were resized by at load time.
    """

    root: str = ""
    layout: str = ""
    image_paths: list[str] = field(default_factory=list)
    mask_views: list[int] = field(default_factory=list)
    scale: float = 1.0

    def object_mask(self, view: int) -> np.ndarray:
        """(H, W) bool ground-truth mask of ``view``; a clear error when it has none."""
        if self.masks is None or view not in self.mask_views:
            raise ValueError(f"view {view} ({self.names[view]}) of {self.root} has no ground-truth mask")
        return self.masks[view]


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, sorted by name; a clear error when there are none."""
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {folder} does not exist")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in IMAGE_SUFFIXES)
    if not paths:
        raise FileNotFoundError(f"image folder {folder} holds no .png / .jpg images")
    return paths


def check_count(n_images: int, n_poses: int, images: Path, poses: Path) -> None:
    if n_images != n_poses:
        raise ValueError(f"{poses} has {n_poses} camera poses but {images} holds {n_images} images; "
                         "they must match one to one (sorted by file name)")


def check_finite(array: np.ndarray, path: Path, what: str) -> None:
    bad = ~np.isfinite(array).reshape(len(array), -1).all(axis=1)
    if bad.any():
        raise ValueError(f"{path}: {what} of views {np.nonzero(bad)[0].tolist()} hold non-finite values")


def nearest_rotation(R: np.ndarray, path: Path, view: int) -> np.ndarray:
    """The rotation nearest ``R`` (SVD); a clear error when ``R`` is far from one (not a pose)."""
    U, _, Vt = np.linalg.svd(R)
    Q = U @ Vt
    if np.linalg.det(Q) < 0 or np.abs(Q - R).max() > 1e-2:
        raise ValueError(f"{path}: the rotation of view {view} is not a rotation matrix "
                         f"(det {np.linalg.det(R):.4f}, max |R - nearest rotation| {np.abs(Q - R).max():.4f})")
    return Q


def scaled_size(size: tuple[int, int], scale: float) -> tuple[int, int]:
    """(height, width) after resizing by ``scale`` (as :meth:`Camera.scaled` rounds)."""
    return round(size[0] * scale), round(size[1] * scale)


def scaled(camera: Camera, scale: float) -> Camera:
    """``camera`` for images resized by ``scale`` (itself when ``scale`` is 1)."""
    return camera if scale == 1 else camera.scaled(scale)


def check_scale(scale: float) -> None:
    if not (np.isfinite(scale) and 0 < scale <= 4):
        raise ValueError(f"scale must be in (0, 4], got {scale}")


def read_images(paths: list[Path], scale: float = 1.0, desc: str = "read images",
                prepare: Callable[[int, np.ndarray], np.ndarray] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """Images as (N, H, W, 3) float32 RGB in [0, 1], each resized by ``scale``, and their
    (height, width) as stored; all files must share one size.

    ``prepare(i, image)``, when given, sees image ``i`` as stored (uint8 BGR, before resizing) and
    returns the image to keep (a loader's check of its size, undistortion).
    """
    images = []
    first = None
    for i, p in enumerate(tqdm(paths, desc=desc, unit="img", leave=False, disable=len(paths) < 8)):
        image = imread(p)
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if image.dtype == np.uint16:
            image = (image / 257).astype(np.uint8)
        if image.shape[2] == 4:  # RGBA renders (NeRF-synthetic): composite over white, as NeRF does
            a = image[..., 3:4].astype(np.float32) / 255
            image = (image[..., :3] * a + 255 * (1 - a) + 0.5).astype(np.uint8)
        if prepare is not None:
            image = prepare(i, image)
        if first is None:
            first = (p, image.shape[:2])
        elif image.shape[:2] != first[1]:
            raise ValueError(f"image {p} is {image.shape[1]}x{image.shape[0]} but {first[0]} is "
                             f"{first[1][1]}x{first[1][0]} (WxH); all views must share one size")
        images.append(_resize(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), scale, cv2.INTER_AREA))
    return np.stack(images).astype(np.float32) / 255.0, first[1]


def read_mask(path: Path, size: tuple[int, int], threshold: int, scale: float = 1.0) -> np.ndarray:
    """(H, W) bool mask: grey value > ``threshold`` (colour masks: the brightest channel).

    ``size`` is the (height, width) of the view at full size; the mask must match it.
    """
    m = imread(path, "mask")
    if m.ndim == 3:
        m = m[..., :3].max(axis=2)
    if m.shape != tuple(size):
        raise ValueError(f"mask {path} is {m.shape[1]}x{m.shape[0]} but its image is {size[1]}x{size[0]} (WxH)")
    return _resize((m > threshold).astype(np.uint8), scale, cv2.INTER_NEAREST) > 0


def _resize(image: np.ndarray, scale: float, interpolation: int) -> np.ndarray:
    if scale == 1:
        return image
    h, w = scaled_size(image.shape[:2], scale)
    return cv2.resize(image, (w, h), interpolation=interpolation)


def estimate_bounds(cameras: list[Camera]) -> tuple[float, float]:
    """Near / far around the point nearest all optical axes (least squares), at depths ``d_i`` in the
    cameras: ``near = 0.5 min d_i``, ``far = 1.5 max d_i``; a clear error when the axes do not meet
    in front of the cameras."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cameras:
        axis = c.R[2]  # the optical axis in world coordinates
        M = np.eye(3) - np.outer(axis, axis)
        A += M
        b += M @ c.center
    focus = np.linalg.lstsq(A, b, rcond=None)[0]
    depth = np.array([c.to_camera(focus[None])[0, 2] for c in cameras])
    if np.linalg.cond(A) > 1e6 or (depth <= 0).any():
        raise ValueError("cannot estimate near / far from the cameras (their optical axes do not converge in "
                         "front of them); pass near= and far=")
    return 0.5 * float(depth.min()), 1.5 * float(depth.max())


def depth_bounds(path: Path, cameras: list[Camera], near: float | None, far: float | None,
                 known: tuple[float, float] | None = None) -> tuple[float, float]:
    """(near, far): those given, else ``known`` (the capture's own), else :func:`estimate_bounds`;
    a clear error naming ``path`` when they are not ``0 < near < far``."""
    if near is None or far is None:
        if known is None:
            try:
                known = estimate_bounds(cameras)
            except ValueError as e:
                raise ValueError(f"{path}: {e}") from None
        near = known[0] if near is None else near
        far = known[1] if far is None else far
    if not 0 < near < far:
        raise ValueError(f"{path}: depth bounds must satisfy 0 < near < far, got {near:.4g}, {far:.4g} "
                         "(pass near= and far=)")
    return near, far


def default_views(cameras: list[Camera], mask_views: list[int] | None = None) -> tuple[int, int]:
    """(reference, test) view indices by the rule in the module docstring."""
    centres = np.stack([c.center for c in cameras])
    spread = np.linalg.norm(centres - centres.mean(0), axis=1)
    unit = max(float(spread.mean()), 1e-12)
    tied = lambda d: np.round(d / unit, 6)  # noqa: E731 - equal to rounding: the first view by name wins
    reference = int(np.argmin(tied(spread)))
    candidates = [i for i in (mask_views if mask_views else range(len(cameras))) if i != reference]
    if not candidates:
        return reference, reference
    order = np.argsort(tied(np.linalg.norm(centres[candidates] - centres[reference], axis=1)), kind="stable")
    return reference, int(candidates[order[(len(order) - 1) // 2]])


def make_capture(root: Path, layout: str, images: np.ndarray, cameras: list[Camera], near: float, far: float,
                 paths: list[Path], masks: dict[int, np.ndarray] | None, scale: float) -> CaptureScene:
    """Assemble a :class:`CaptureScene` (cameras already scaled) with the default views."""
    n, h, w = images.shape[:3]
    mask_views = sorted(masks) if masks else []
    mask_array = None
    if mask_views:
        mask_array = np.zeros((n, h, w), dtype=bool)
        for i, m in masks.items():
            mask_array[i] = m
    reference, test = default_views(cameras, mask_views)
    return CaptureScene(images=images, cameras=cameras, near=float(near), far=float(far),
                        names=[p.stem for p in paths], masks=mask_array, reference=reference, test=test,
                        root=str(root), layout=layout, image_paths=[str(p) for p in paths],
                        mask_views=mask_views, scale=float(scale))


def as_path(path: str | os.PathLike) -> Path:
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"scene {path} does not exist")
    return path
