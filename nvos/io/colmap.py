"""COLMAP sparse models: ``sparse/0/{cameras,images,points3D}.{bin,txt}`` + ``images/``.

Format (colmap ``doc/format.rst``, ``scripts/python/read_write_model.py``): ``cameras`` lists
``CAMERA_ID MODEL WIDTH HEIGHT PARAMS…``; ``images`` lists the registered images, each
``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and then its 2D points ``(X, Y, POINT3D_ID)``
(−1: no 3D point); ``points3D`` lists ``POINT3D_ID X Y Z R G B ERROR TRACK…``. Binary files are
little-endian with no header: a u64 count, then per camera ``u32 id, i32 model id, u64 width,
u64 height, f64 params``; per image ``u32 id, 4 f64 quaternion, 3 f64 translation, u32 camera id,
NUL-terminated name, u64 count, (f64 x, f64 y, i64 point id) per 2D point``; per point
``u64 id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track length, (i32 image id, i32 point index) per
track element``. The model is read from ``sparse/0/`` (COLMAP's first, usually largest, model),
else ``sparse/``; ``.bin`` when both ``.bin`` and ``.txt`` are there. Images are
``images/<NAME>`` (NAME may hold sub-folders); images on disk that the model did not register
are ignored. COLMAP 3.12+ also writes ``rigs`` and ``frames``, which are not needed: ``images``
still holds every image's pose (checked on models written by pycolmap 4.2.1).

Our own reader, not ``pycolmap``: the format is small and fixed, and ``pycolmap`` (which installs
here and reads models on the CPU) is a 38 MB native wheel whose Python API has changed between
releases (an image's pose: ``qvec`` / ``tvec`` attributes, later ``cam_from_world``, in 4.2 a
method; rigs and frames since 3.12).

Convention:
    COLMAP's pose is already cam_from_world with OpenCV axes: ``R`` from the unit quaternion
    (w first), ``t`` as stored. COLMAP puts pixel centres at +0.5, so our principal point is
    ``(cx − 0.5, cy − 0.5)``. Views are sorted by image name, like the other loaders. The
    world frame is COLMAP's own (no recentring or rescaling), which is also the frame of an
    LLFF ``poses_bounds.npy`` made from the model (LLFF's ``imgs2poses``): both loaders give
    the same cameras.

Camera models: ``SIMPLE_PINHOLE`` and ``PINHOLE`` are used as they are; ``SIMPLE_RADIAL``,
``RADIAL``, ``OPENCV`` and ``FULL_OPENCV`` (whose distortion parameters after ``cx, cy`` are
OpenCV's ``k1, k2, p1, p2, k3, k4, k5, k6`` in order) are undistorted at load time with
``cv2.undistort`` keeping the camera's own intrinsics: the image keeps its size and ``K``, and
pixels whose source lies outside the photo (the corners, under barrel distortion) are black. Fisheye and other
models are refused with an error naming the model. Every registered image must share one size
(a :class:`~nvos.scene.Scene` holds one ``(N, H, W, 3)`` array); cameras may differ otherwise.

Near / far: as LLFF's ``imgs2poses`` makes ``poses_bounds``: per image, the 0.1 and 99.9
percentiles of the depths of the 3D points it observes (in front of it); the scene's bounds are
the smallest near and largest far. Without ``points3D`` (or points), the bounds are estimated
from the cameras as for NeRF captures (:func:`~nvos.io.common.estimate_bounds`); ``near=`` /
``far=`` override either (:func:`~nvos.io.common.depth_bounds`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from .common import CaptureScene, check_scale, depth_bounds, make_capture, read_images, scaled

MODEL_DIRS = ("sparse/0", "sparse")
MODEL_FILES = tuple(f"{d}/cameras.{ext}" for d in MODEL_DIRS for ext in ("bin", "txt"))
IMAGE_FOLDER = "images"

# COLMAP's camera models (src/colmap/sensor/models.h): id -> (name, number of parameters).
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
    12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5), 14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4),
    16: ("EUCM", 6),
}
MODEL_PARAMS = {name: n for name, n in CAMERA_MODELS.values()}
# The models we read: how many focal lengths lead their parameters (f, or fx fy); then cx, cy; then
# OpenCV's distortion coefficients (k1, k2, p1, p2, k3, k4, k5, k6) in order, the missing ones 0.
FOCALS = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 1, "RADIAL": 1, "OPENCV": 2, "FULL_OPENCV": 2}
BOUNDS_PERCENTILES = (0.1, 99.9)  # LLFF imgs2poses


@dataclass(frozen=True)
class ColmapCamera:
    """One entry of ``cameras``: model name, size, parameters as COLMAP stores them."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass(frozen=True)
class ColmapImage:
    """One entry of ``images``: cam_from_world quaternion (w, x, y, z) and translation, camera,
    file name, and the 3D point id of each 2D point (−1: none)."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    point3D_ids: np.ndarray


@dataclass(frozen=True)
class ColmapModel:
    """A sparse model as stored: cameras and images by id, 3D points as sorted ids (M,) and xyz (M, 3)."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    point_ids: np.ndarray
    points: np.ndarray

    def observed(self, ids: np.ndarray) -> np.ndarray:
        """(K, 3) xyz of the 3D points among ``ids`` (−1 and ids the model lacks are skipped)."""
        if not len(self.point_ids):
            return np.zeros((0, 3))
        k = np.minimum(np.searchsorted(self.point_ids, ids), len(self.point_ids) - 1)
        return self.points[k[self.point_ids[k] == ids]]


# ---------------------------------------------------------------- binary files


class _Binary:
    """Sequential little-endian reads from a COLMAP ``.bin`` file; truncation is a clear error."""

    def __init__(self, path: Path):
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.path}: truncated: the file ends at byte {len(self.data)} inside {what}")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        dtype = np.dtype(dtype)
        if self.pos + count * dtype.itemsize > len(self.data):
            raise ValueError(f"{self.path}: truncated: the file ends at byte {len(self.data)} inside {what}")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += count * dtype.itemsize
        return out

    def count(self, min_record: int, what: str) -> int:
        """The leading u64 record count, checked against the bytes that follow (a file that is not a
        COLMAP binary model reads as an absurd count)."""
        (n,) = self.take("Q", f"the number of {what}")
        left = len(self.data) - self.pos
        if n * min_record > left:
            raise ValueError(f"{self.path}: not a COLMAP binary model file, or truncated: it starts with a count of "
                             f"{n} {what}, which needs at least {n * min_record} bytes, but {left} follow")
        return n

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ValueError(f"{self.path}: truncated: the file ends inside {what} (no NUL terminator)")
        raw, self.pos = self.data[self.pos:end], end + 1
        try:
            return raw.decode()
        except UnicodeDecodeError:
            raise ValueError(f"{self.path}: {what} is not UTF-8 text: {raw[:40]!r}") from None

    def end(self) -> None:
        if self.pos != len(self.data):
            raise ValueError(f"{self.path}: {len(self.data) - self.pos} bytes after the last record: corrupt, or not "
                             "a COLMAP binary model file")


def _model_name(model_id: int, path: Path, camera_id: int) -> str:
    if model_id not in CAMERA_MODELS:
        known = ", ".join(f"{i} {name}" for i, (name, _) in CAMERA_MODELS.items())
        raise ValueError(f"{path}: camera {camera_id} has unknown camera model id {model_id} (COLMAP's are {known})")
    return CAMERA_MODELS[model_id][0]


def read_cameras_binary(path: Path) -> dict[int, ColmapCamera]:
    f = _Binary(path)
    cameras = {}
    for k in range(f.count(24, "cameras")):
        camera_id, model_id, width, height = f.take("IiQQ", f"camera record {k}")
        model = _model_name(model_id, path, camera_id)
        params = f.array("<f8", MODEL_PARAMS[model], f"the parameters of camera {camera_id}").astype(np.float64)
        cameras[camera_id] = ColmapCamera(camera_id, model, width, height, params)
    f.end()
    return cameras


def read_images_binary(path: Path) -> dict[int, ColmapImage]:
    f = _Binary(path)
    images = {}
    points2d = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    for k in range(f.count(73, "images")):
        image_id, *pose, camera_id = f.take("I7dI", f"image record {k}")
        name = f.name(f"the name of image {image_id}")
        (n,) = f.take("Q", f"the number of 2D points of image {name}")
        points = f.array(points2d, n, f"the 2D points of image {name}")
        images[image_id] = ColmapImage(image_id, np.array(pose[:4]), np.array(pose[4:]), camera_id, name,
                                       points["id"].astype(np.int64))
    f.end()
    return images


def read_points_binary(path: Path) -> tuple[np.ndarray, np.ndarray]:
    f = _Binary(path)
    n = f.count(51, "3D points")
    ids, xyz = np.empty(n, np.int64), np.empty((n, 3))
    for k in range(n):
        ids[k], *xyz[k], _, _, _, _, track = f.take("Q3d3BdQ", f"3D point record {k}")
        f.array("<i4", 2 * track, f"the track of 3D point {ids[k]}")
    f.end()
    return ids, xyz


# ---------------------------------------------------------------- text files


def _records(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines that are not comments; empty lines kept (an image's 2D
    point line may be empty)."""
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a COLMAP text model file (not UTF-8 text)") from None
    return [(i + 1, line.strip()) for i, line in enumerate(lines) if not line.lstrip().startswith("#")]


def _numbers(path: Path, line: int, fields: list[str], what: str, expected: str) -> list[float]:
    try:
        return [float(x) for x in fields]
    except ValueError:
        raise ValueError(f"{path} line {line}: expected {expected} in {what}, got {' '.join(fields)!r}") from None


def read_cameras_text(path: Path) -> dict[int, ColmapCamera]:
    cameras = {}
    layout = "CAMERA_ID MODEL WIDTH HEIGHT PARAMS..."
    for line, text in _records(path):
        if not text:
            continue
        fields = text.split()
        if len(fields) < 4:
            raise ValueError(f"{path} line {line}: expected '{layout}', got {text!r}")
        model = fields[1]
        if model not in MODEL_PARAMS:
            if model.lstrip("-").isdigit():  # some writers store the id
                model = _model_name(int(model), path, int(fields[0]))
            else:
                raise ValueError(f"{path} line {line}: unknown camera model {model!r} (COLMAP's are "
                                 f"{', '.join(MODEL_PARAMS)})")
        values = _numbers(path, line, [fields[0], *fields[2:]], "a camera", f"'{layout}' numbers")
        if len(values) - 3 != MODEL_PARAMS[model]:
            raise ValueError(f"{path} line {line}: a {model} camera has {MODEL_PARAMS[model]} parameters, got "
                             f"{len(values) - 3}")
        cameras[int(values[0])] = ColmapCamera(int(values[0]), model, int(values[1]), int(values[2]),
                                               np.array(values[3:]))
    return cameras


def read_images_text(path: Path) -> dict[int, ColmapImage]:
    records = _records(path)
    while records and not records[-1][1]:
        records.pop()
    images = {}
    layout = "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
    k = 0
    while k < len(records):
        line, text = records[k]
        if not text:
            k += 1
            continue
        fields = text.split(maxsplit=9)
        if len(fields) < 10:
            raise ValueError(f"{path} line {line}: expected '{layout}', got {text!r}")
        values = _numbers(path, line, fields[:9], "an image", f"'{layout}' numbers")
        points_line, points_text = records[k + 1] if k + 1 < len(records) else (line + 1, "")
        points = _numbers(path, points_line, points_text.split(), f"the 2D points of {fields[9]}",
                          "'X Y POINT3D_ID' triples")
        if len(points) % 3:
            raise ValueError(f"{path} line {points_line}: the 2D points of {fields[9]} must be 'X Y POINT3D_ID' "
                             f"triples, got {len(points)} numbers")
        image_id = int(values[0])
        images[image_id] = ColmapImage(image_id, np.array(values[1:5]), np.array(values[5:8]), int(values[8]),
                                       fields[9], np.array(points[2::3], dtype=np.int64))
        k += 2
    return images


def read_points_text(path: Path) -> tuple[np.ndarray, np.ndarray]:
    ids, xyz = [], []
    for line, text in _records(path):
        if text:
            values = _numbers(path, line, text.split()[:4], "a 3D point", "'POINT3D_ID X Y Z' numbers")
            if len(values) < 4:
                raise ValueError(f"{path} line {line}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK...', got {text!r}")
            ids.append(int(values[0]))
            xyz.append(values[1:4])
    return np.array(ids, dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3)


# ---------------------------------------------------------------- the model


def model_folder(root: Path) -> tuple[Path, str]:
    """(folder, ``"bin"`` or ``"txt"``) of the sparse model under ``root``."""
    for name in MODEL_FILES:
        if (root / name).is_file():
            folder, ext = (root / name).parent, name.rsplit(".", 1)[1]
            return folder, ("bin" if (folder / "cameras.bin").is_file() else ext)
    raise FileNotFoundError(f"{root}: no COLMAP sparse model (expected one of {', '.join(MODEL_FILES)})")


def read_model(folder: Path, ext: str = "bin") -> ColmapModel:
    """The cameras, images and (when ``points3D`` exists) 3D points of the model in ``folder``."""
    readers = {"bin": (read_cameras_binary, read_images_binary, read_points_binary),
               "txt": (read_cameras_text, read_images_text, read_points_text)}
    read_cameras, read_images_, read_points = readers[ext]
    for name in ("cameras", "images"):
        if not (folder / f"{name}.{ext}").is_file():
            raise FileNotFoundError(f"{folder}: a COLMAP model needs {name}.{ext} beside cameras.{ext}")
    points = folder / f"points3D.{ext}"
    ids, xyz = read_points(points) if points.is_file() else (np.zeros(0, np.int64), np.zeros((0, 3)))
    order = np.argsort(ids, kind="stable")
    return ColmapModel(read_cameras(folder / f"cameras.{ext}"), read_images_(folder / f"images.{ext}"),
                       ids[order], xyz[order])


def rotation_from_quaternion(q: np.ndarray, path: Path, name: str) -> np.ndarray:
    """The rotation of quaternion (w, x, y, z), normalised; a clear error for a zero or non-finite one."""
    norm = np.linalg.norm(q)
    if not np.isfinite(q).all() or norm < 1e-8:
        raise ValueError(f"{path}: image {name} has an invalid rotation quaternion {q.tolist()}")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pinhole(camera: ColmapCamera, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(our K, OpenCV distortion coefficients (all 0 for a pinhole)) of a COLMAP camera."""
    if camera.model not in FOCALS:
        raise ValueError(f"{path}: camera {camera.id} uses the {camera.model} camera model, which nvos cannot "
                         f"undistort (it reads {', '.join(FOCALS)}); undistort the images with COLMAP "
                         "(colmap image_undistorter) and load its output")
    nf, p = FOCALS[camera.model], camera.params
    fx, fy, cx, cy = p[0], p[nf - 1], p[nf], p[nf + 1]
    if not np.isfinite(p).all() or fx <= 0 or fy <= 0:
        raise ValueError(f"{path}: camera {camera.id} ({camera.model}) has invalid parameters {p.tolist()}")
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
    distortion = np.zeros(max(4, len(p) - nf - 2))
    distortion[:len(p) - nf - 2] = p[nf + 2:]
    return K, distortion


def view_bounds(model: ColmapModel, image: ColmapImage, camera: Camera) -> tuple[float, float] | None:
    """(near, far) of one image from the 3D points it observes (module docstring); None without any."""
    z = camera.to_camera(model.observed(image.point3D_ids))[:, 2]
    z = z[z > 0]
    if not len(z):
        return None
    near, far = np.percentile(z, BOUNDS_PERCENTILES)
    return float(near), float(far)


def load_colmap(root: Path, scale: float = 1.0, near: float | None = None, far: float | None = None) -> CaptureScene:
    """Read a COLMAP capture: a sparse model (module docstring) and its ``images/`` folder.

    Args:
        root: the folder holding ``sparse/``.
        scale: resize factor applied after reading (and undistorting).
        near, far: depth bounds overriding the ones from the sparse points.
    """
    check_scale(scale)
    folder, ext = model_folder(root)
    model = read_model(folder, ext)
    images_path = folder / f"images.{ext}"
    if not model.images:
        raise ValueError(f"{images_path} holds no registered images")
    entries = sorted(model.images.values(), key=lambda im: im.name)
    lost = sorted({im.camera_id for im in entries} - set(model.cameras))
    if lost:
        raise ValueError(f"{images_path}: images refer to cameras {lost}, which {folder / f'cameras.{ext}'} does not "
                         "hold")
    colmap_cameras = [model.cameras[im.camera_id] for im in entries]
    lenses = [pinhole(c, folder / f"cameras.{ext}") for c in colmap_cameras]
    sizes = {(c.width, c.height) for c in colmap_cameras}
    if len(sizes) > 1:
        by_size = {s: next(im.name for im, c in zip(entries, colmap_cameras, strict=True) if (c.width, c.height) == s)
                   for s in sorted(sizes)}
        raise ValueError(f"{folder}: the registered images have {len(sizes)} sizes ("
                         + ", ".join(f"{w}x{h} e.g. {name}" for (w, h), name in by_size.items())
                         + "); nvos needs one size for every view")
    paths = [root / IMAGE_FOLDER / im.name for im in entries]
    missing = [im.name for im, p in zip(entries, paths, strict=True) if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{images_path} registers {len(missing)} images that are not in "
                                f"{root / IMAGE_FOLDER}: {', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}")

    def prepare(i: int, image: np.ndarray) -> np.ndarray:
        c = colmap_cameras[i]
        if image.shape[:2] != (c.height, c.width):
            raise ValueError(f"image {paths[i]} is {image.shape[1]}x{image.shape[0]} but its COLMAP camera {c.id} "
                             f"is {c.width}x{c.height} (WxH); pass --scale to downscale instead of resized files")
        K, distortion = lenses[i]
        return cv2.undistort(image, K, distortion, newCameraMatrix=K) if distortion.any() else image

    images, full = read_images(paths, scale, desc=f"read {IMAGE_FOLDER}", prepare=prepare)
    cameras = []
    for im, (K, _) in zip(entries, lenses, strict=True):
        if not np.isfinite(im.tvec).all():
            raise ValueError(f"{images_path}: image {im.name} has a non-finite translation {im.tvec.tolist()}")
        R = rotation_from_quaternion(im.qvec, images_path, im.name)
        cameras.append(Camera(K, R, im.tvec, full[1], full[0]))
    bounds = [b for im, c in zip(entries, cameras, strict=True) if (b := view_bounds(model, im, c))]
    known = (min(b[0] for b in bounds), max(b[1] for b in bounds)) if bounds else None
    near, far = depth_bounds(folder, cameras, near, far, known)
    cameras = [scaled(c, scale) for c in cameras]
    return make_capture(root, "colmap", images, cameras, near, far, paths, {}, scale)
