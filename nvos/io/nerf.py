"""NeRF captures: ``transforms.json`` (NeRF-synthetic / Blender and nerfstudio flavours).

Format (bmild/nerf ``load_blender.py``; nerfstudio ``nerfstudio_dataparser.py``):
``frames[].file_path`` (relative to the json; NeRF-synthetic omits the ``.png``) and
``frames[].transform_matrix``, camera-to-world with OpenGL axes (x right, y up, z back).
Intrinsics either ``camera_angle_x`` (focal ``0.5 W / tan(0.5 camera_angle_x)``, principal
point at the image centre) or nerfstudio's ``fl_x, fl_y, cx, cy`` (global or per frame).
Optional ``frames[].mask_path`` (object where > 127), optional top-level ``near`` / ``far``.

Convention:
    OpenCV camera-to-world = OpenGL camera-to-world ``· diag(1, −1, −1)`` (flip y and z);
    cam_from_world ``R = R_c2wᵀ``, ``t = −R c``. Principal point: ``camera_angle_x`` captures
    get the true image centre ``((W − 1) / 2, (H − 1) / 2)``; nerfstudio's ``cx, cy`` count
    pixel centres at +0.5, so ours are ``cx − 0.5, cy − 0.5``. Lens distortion is not
    modelled: a capture with non-zero ``k1..k4, p1, p2`` is refused. RGBA images are composited
    over white (NeRF's ``white_bkgd``).
    Near / far: ``near`` / ``far`` from the file when present; else from the point nearest all
    optical axes (least squares), at distances ``d_i`` from the cameras: ``near = 0.5 min d_i``,
    ``far = 1.5 max d_i`` (NeRF-synthetic: cameras at 4 give NeRF's own 2 and 6). Pass
    ``near=`` / ``far=`` to :func:`nvos.io.load_scene` to override.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..camera import Camera
from .common import (
    IMAGE_SUFFIXES,
    CaptureScene,
    check_finite,
    check_scale,
    depth_bounds,
    make_capture,
    nearest_rotation,
    read_images,
    read_mask,
    scaled,
)

TRANSFORMS_FILE = "transforms.json"
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def _resolve(root: Path, name: str, json_path: Path, what: str) -> Path:
    p = root / name
    if p.is_file():
        return p
    for suffix in IMAGE_SUFFIXES:
        if (q := p.with_name(p.name + suffix)).is_file():
            return q
    raise FileNotFoundError(f"{json_path}: {what} {name!r} does not exist (looked for {p} and {p}.png/.jpg)")


def _intrinsics(meta: dict, frame: dict, size: tuple[int, int], path: Path, view: int) -> np.ndarray:
    h, w = size
    get = lambda k: frame.get(k, meta.get(k))  # noqa: E731 - per-frame values override global ones
    distortion = {k: get(k) for k in ("k1", "k2", "k3", "k4", "p1", "p2") if get(k)}
    if distortion:
        raise ValueError(f"{path}: view {view} has lens distortion {distortion}; nvos models pinhole cameras "
                         "only (undistort the images first)")
    if get("fl_x") is not None:
        fx = float(get("fl_x"))
        fy = float(get("fl_y") if get("fl_y") is not None else fx)
        W, H = float(get("w") or w), float(get("h") or h)
        sx, sy = w / W, h / H  # images stored at another size than the intrinsics describe
        cx = float(get("cx") if get("cx") is not None else W / 2) * sx - 0.5
        cy = float(get("cy") if get("cy") is not None else H / 2) * sy - 0.5
        fx, fy = fx * sx, fy * sy
    elif get("camera_angle_x") is not None:
        fx = fy = 0.5 * w / np.tan(0.5 * float(get("camera_angle_x")))
        cx, cy = (w - 1) / 2, (h - 1) / 2
    else:
        raise ValueError(f"{path}: no intrinsics for view {view}: expected camera_angle_x or fl_x (fl_y, cx, cy)")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    if not np.isfinite(K).all() or fx <= 0 or fy <= 0:
        raise ValueError(f"{path}: view {view} has invalid intrinsics fx={fx}, fy={fy}, cx={cx}, cy={cy}")
    return K


def load_nerf(root: Path, scale: float = 1.0, near: float | None = None, far: float | None = None) -> CaptureScene:
    """Read a NeRF-style capture from ``root/transforms.json``.

    Args:
        root: the folder holding ``transforms.json``.
        scale: resize factor applied after reading (test-time down-scaling).
        near, far: depth bounds overriding the file's / the estimate.
    """
    check_scale(scale)
    path = root / TRANSFORMS_FILE
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: expected an object with a non-empty 'frames' list")
    frames = sorted(frames, key=lambda f: str(f.get("file_path", "")))
    c2w = []
    for i, f in enumerate(frames):
        if "file_path" not in f or "transform_matrix" not in f:
            raise ValueError(f"{path}: frame {i} lacks file_path or transform_matrix")
        m = np.asarray(f["transform_matrix"], dtype=np.float64)
        if m.shape not in ((4, 4), (3, 4)):
            raise ValueError(f"{path}: frame {i} ({f['file_path']}) transform_matrix must be 4x4, got {m.shape}")
        c2w.append(m[:3])
    c2w = np.stack(c2w)
    check_finite(c2w, path, "transform_matrix")
    paths = [_resolve(root, f["file_path"], path, "image") for f in frames]
    images, full = read_images(paths, scale, desc="read images")
    cameras, masks = [], {}
    for i, (f, m) in enumerate(zip(frames, c2w, strict=True)):
        R = nearest_rotation(m[:, :3] @ GL_TO_CV, path, i).T
        K = _intrinsics(meta, f, full, path, i)
        cameras.append(scaled(Camera(K, R, -R @ m[:, 3], full[1], full[0]), scale))
        if f.get("mask_path"):
            masks[i] = read_mask(_resolve(root, f["mask_path"], path, "mask"), full, 127, scale)
    known = (float(meta["near"]), float(meta["far"])) if "near" in meta and "far" in meta else None
    near, far = depth_bounds(path, cameras, near, far, known)
    return make_capture(root, "nerf", images, cameras, near, far, paths, masks, scale)
