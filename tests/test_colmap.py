"""COLMAP sparse models: written here from a synthetic capture (binary and text, from COLMAP's format
description, independently of nvos.io.colmap) and read back; undistortion; every bad input.

pycolmap (4.2.1) read the models these writers produce, and nvos read models pycolmap wrote, with the
same cameras (a one-off check: pycolmap is not a dependency).
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_io import assert_same_cameras, write_llff, write_png

from nvos.camera import Camera, look_at
from nvos.io import detect_layout, load_scene
from nvos.synthetic import make_scene

MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5,
             "FULL_OPENCV": 6}


@pytest.fixture(scope="module")
def synth():
    return make_scene("easy", "tiny")


def quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation: the eigenvector of Bar-Itzhack's symmetric 4x4 matrix."""
    (xx, yx, zx), (xy, yy, zy), (xz, yz, zz) = R
    M = np.array([[xx - yy - zz, 0, 0, 0], [yx + xy, yy - xx - zz, 0, 0], [zx + xz, zy + yz, zz - xx - yy, 0],
                  [yz - zy, zx - xz, xy - yx, xx + yy + zz]]) / 3
    q = np.linalg.eigh(M)[1][[3, 0, 1, 2], -1]
    return q if q[0] >= 0 else -q


def scene_points(scene, n: int = 300, seed: int = 0) -> np.ndarray:
    """Random world points between the scene's near and far, in front of the reference camera."""
    rng = np.random.default_rng(seed)
    cam = scene.cameras[scene.reference]
    pixels = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (n, 2))
    return cam.unproject(pixels, rng.uniform(scene.near * 1.2, scene.far * 0.8, n))


def observations(cameras: list[Camera], points: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per camera: the COLMAP pixel coordinates (centres at +0.5) and ids of the points inside its image."""
    out = []
    for c in cameras:
        uv, z = c.project(points)
        seen = (z > 0) & (uv > -0.5).all(1) & (uv < np.array([c.width, c.height]) - 0.5).all(1)
        out.append((uv[seen] + 0.5, np.nonzero(seen)[0] + 1))
    return out


def colmap_params(cam: Camera, model: str = "PINHOLE", distortion=()) -> list[float]:
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2] + 0.5, cam.K[1, 2] + 0.5  # COLMAP centres at +0.5
    return ([fx, cx, cy] if model.startswith("SIMPLE") or model == "RADIAL" else [fx, fy, cx, cy]) + list(distortion)


def write_colmap(root: Path, cameras: list[Camera], names: list[str], points: np.ndarray | None, ext: str = "bin",
                 models: list[tuple[str, list[float]]] | None = None, images: np.ndarray | None = None) -> Path:
    """sparse/0/{cameras,images,points3D}.<ext> (one COLMAP camera per image, ids in reverse name order
    so that nothing depends on them) and images/<name>.png."""
    models = models or [("PINHOLE", colmap_params(c)) for c in cameras]
    folder = root / "sparse" / "0"
    folder.mkdir(parents=True, exist_ok=True)
    n = len(cameras)
    ids = list(range(n, 0, -1))
    seen = observations(cameras, points) if points is not None else [(np.zeros((0, 2)), np.zeros(0, int))] * n
    tracks = {j: [] for j in range(1, 1 + (0 if points is None else len(points)))}  # (image id, 2D point index)
    for i, (_, pid) in zip(ids, seen, strict=True):
        for k, j in enumerate(pid):
            tracks[j].append((i, k))
    if ext == "bin":
        data = struct.pack("<Q", n)
        for i, c, (model, params) in zip(ids, cameras, models, strict=True):
            data += struct.pack(f"<IiQQ{len(params)}d", 10 * i, MODEL_IDS[model], c.width, c.height, *params)
        (folder / "cameras.bin").write_bytes(data)
        data = struct.pack("<Q", n)
        for i, c, name, (xy, pid) in zip(ids, cameras, names, seen, strict=True):
            data += struct.pack("<I7dI", i, *quaternion(c.R), *c.t, 10 * i) + f"{name}.png".encode() + b"\0"
            data += struct.pack("<Q", len(pid))
            data += b"".join(struct.pack("<ddq", *p, j) for p, j in zip(xy, pid, strict=True))
        (folder / "images.bin").write_bytes(data)
        if points is not None:
            data = struct.pack("<Q", len(points))
            for j, X in enumerate(points, 1):
                track = tracks[j]
                data += struct.pack("<Q3d3BdQ", j, *X, 128, 128, 128, 0.5, len(track))
                data += b"".join(struct.pack("<ii", *t) for t in track)
            (folder / "points3D.bin").write_bytes(data)
    else:
        lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
        lines += [f"{10 * i} {model} {c.width} {c.height} " + " ".join(map(str, map(float, params)))
                  for i, c, (model, params) in zip(ids, cameras, models, strict=True)]
        (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
        lines = ["# Image list with two lines of data per image:", f"# Number of images: {n}"]
        for i, c, name, (xy, pid) in zip(ids, cameras, names, seen, strict=True):
            lines.append(f"{i} " + " ".join(map(str, map(float, [*quaternion(c.R), *c.t]))) + f" {10 * i} {name}.png")
            lines.append(" ".join(f"{float(x)} {float(y)} {j}" for (x, y), j in zip(xy, pid, strict=True)))
        (folder / "images.txt").write_text("\n".join(lines) + "\n")
        if points is not None:
            lines = ["# 3D point list with one line of data per point:"]
            lines += [f"{j} " + " ".join(map(str, map(float, X))) + " 128 128 128 0.5 "
                      + " ".join(f"{i} {k}" for i, k in tracks[j]) for j, X in enumerate(points, 1)]
            (folder / "points3D.txt").write_text("\n".join(lines) + "\n")
    for i, name in enumerate(names):
        write_png(root / "images" / f"{name}.png", np.zeros((cameras[i].height, cameras[i].width, 3)) if images is None
                  else images[i])
    return root


def expected_bounds(cameras: list[Camera], points: np.ndarray) -> tuple[float, float]:
    """LLFF imgs2poses' rule: per view the 0.1 / 99.9 percentiles of the depths of the points it sees."""
    near, far = [], []
    for c, (_, pid) in zip(cameras, observations(cameras, points), strict=True):
        z = c.to_camera(points[pid - 1])[:, 2]
        near.append(np.percentile(z, 0.1))
        far.append(np.percentile(z, 99.9))
    return min(near), max(far)


def write_synth(root: Path, scene, ext: str = "bin", **kwargs) -> Path:
    return write_colmap(root, scene.cameras, scene.names, scene_points(scene), ext, images=scene.images, **kwargs)


# ---------------------------------------------------------------- models written here


@pytest.mark.parametrize("ext", ["bin", "txt"])
def test_colmap_round_trip_reproduces_cameras_and_bounds(tmp_path, synth, ext):
    root = write_synth(tmp_path / "cap", synth, ext)
    assert detect_layout(root) == "colmap"
    scene = load_scene(root)
    assert scene.layout == "colmap" and scene.names == synth.names and scene.masks is None
    assert_same_cameras(scene.cameras, synth.cameras)
    np.testing.assert_allclose(scene.images, synth.images, atol=1 / 255)
    assert (scene.near, scene.far) == pytest.approx(expected_bounds(synth.cameras, scene_points(synth)))
    # A point's stored COLMAP observation (pixel centres at +0.5) is where the loaded camera projects it.
    X = scene_points(synth)[:1]
    (xy, _), = observations(synth.cameras[:1], X)
    np.testing.assert_allclose(scene.cameras[0].project(X)[0] + 0.5, xy, atol=1e-9)


def test_colmap_and_llff_of_one_capture_agree(tmp_path, synth):
    """LLFF's poses_bounds is made from a COLMAP model in its world frame: the two loaders agree."""
    colmap = load_scene(write_synth(tmp_path / "colmap", synth))
    llff = load_scene(write_llff(tmp_path / "llff", synth, masks=False))
    assert_same_cameras(colmap.cameras, llff.cameras)


def test_colmap_txt_empty_point_lines_and_models_per_image(tmp_path, synth):
    """No points3D file: bounds estimated from the cameras; each image its own camera and model."""
    cams = [Camera(np.array([[50.0 + i, 0, 23.5], [0, 52.0, 17.5], [0, 0, 1]]), c.R, c.t, c.width, c.height)
            for i, c in enumerate(synth.cameras)]
    models = [("SIMPLE_PINHOLE", colmap_params(c, "SIMPLE_PINHOLE")) if i % 2 else ("PINHOLE", colmap_params(c))
              for i, c in enumerate(cams)]
    root = write_colmap(tmp_path / "cap", cams, synth.names, None, "txt", models)
    scene = load_scene(root, near=1.5)
    for i, (got, c) in enumerate(zip(scene.cameras, cams, strict=True)):
        fy = c.K[0, 0] if i % 2 else c.K[1, 1]  # SIMPLE_PINHOLE has one focal length
        np.testing.assert_allclose(got.K, [[c.K[0, 0], 0, 23.5], [0, fy, 17.5], [0, 0, 1]])
    assert scene.near == 1.5 and 4.0 < scene.far  # far estimated around the cameras' focus point (0, 0, 4)
    assert load_scene(root, scale=0.5).cameras[3].same_as(scene.cameras[3].scaled(0.5))


def test_colmap_object_centric_ring_default_views(tmp_path):
    """Cameras on a tilted ring around the object: every view is equally central, so the reference is the
    first photo and the test view the median chord away, 90 degrees around the object."""
    tilt = look_at([0.0, 0.0, 0.0], [1.0, -1.0, 0.5])[0]  # by rounding alone view 16 would be the most central
    cams = []
    for a in np.radians(np.arange(0, 360, 18)):
        centre = tilt.T @ (4 * np.array([np.cos(a), 0.0, np.sin(a)]))
        R, t = look_at(centre, [0.0, 0.0, 0.0], up=tilt.T @ [0.0, -1.0, 0.0])
        cams.append(Camera(np.array([[40.0, 0, 23.5], [0, 40.0, 17.5], [0, 0, 1]]), R, t, 48, 36))
    points = np.random.default_rng(1).uniform(-0.8, 0.8, (200, 3))
    scene = load_scene(write_colmap(tmp_path / "ring", cams, [f"{i:03d}" for i in range(20)], points))
    a, b = scene.cameras[scene.reference].center, scene.cameras[scene.test].center
    assert scene.reference == 0 and np.degrees(np.arccos(a @ b / (a @ a))) == pytest.approx(90)
    assert 2.6 < scene.near < 3.5 and 4.5 < scene.far < 5.4  # the points' depths: 4 -+ 0.8 sqrt(3)


def distorted_dots(camera: Camera, distortion: list[float], points: np.ndarray) -> np.ndarray:
    """A photo through the lens: a Gaussian dot where each point lands after COLMAP's distortion
    (colmap ``sensor/models.h``, on normalised coordinates: radial ``(1 + k1 r² + k2 r⁴ + k3 r⁶) /
    (1 + k4 r² + k5 r⁴ + k6 r⁶)``, tangential ``p1``, ``p2``; the parameters after cx, cy of SIMPLE_RADIAL
    (k), RADIAL (k1, k2), OPENCV (k1, k2, p1, p2) and FULL_OPENCV (all eight) in this order), over black."""
    k1, k2, p1, p2, k3, k4, k5, k6 = (list(distortion) + [0] * 8)[:8]
    cam = camera.to_camera(points)
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    u, v = camera.K[0, 0] * xd + camera.K[0, 2], camera.K[1, 1] * yd + camera.K[1, 2]
    vv, uu = np.mgrid[:camera.height, :camera.width]
    image = np.zeros((camera.height, camera.width))
    for a, b in zip(u, v, strict=True):
        image += np.exp(-((uu - a) ** 2 + (vv - b) ** 2) / (2 * 1.5 ** 2))
    return np.repeat(np.clip(image, 0, 1)[..., None], 3, axis=2)


@pytest.mark.parametrize("model, distortion", [("SIMPLE_RADIAL", [-0.25]), ("RADIAL", [-0.2, 0.05]),
                                               ("OPENCV", [-0.2, 0.04, 0.01, -0.008]),
                                               ("FULL_OPENCV", [-0.2, 0.04, 0.01, -0.008, 0.01, 0.05, -0.01, 0.003])])
def test_colmap_undistorts_radial_and_opencv_lenses(tmp_path, model, distortion):
    """Dots drawn through the lens come back where the pinhole camera (intrinsics kept) projects them."""
    R, t = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    cam = Camera(np.array([[110.0, 0, 79.3], [0, 110.0, 61.1], [0, 0, 1]]), R, t, 160, 120)
    grid = np.stack(np.meshgrid(np.linspace(-0.55, 0.55, 5), np.linspace(-0.4, 0.4, 4)), -1).reshape(-1, 2)
    points = np.concatenate([grid, np.ones((len(grid), 1))], 1) * np.linspace(1.5, 3, len(grid))[:, None]
    image = distorted_dots(cam, distortion, points)
    params = colmap_params(cam, model, distortion)
    root = write_colmap(tmp_path / "cap", [cam, cam], ["a", "b"], points, models=[(model, params)] * 2,
                        images=np.stack([image, image]))
    scene = load_scene(root)
    np.testing.assert_allclose(scene.cameras[0].K, cam.K)  # intrinsics kept
    got = scene.images[0].mean(axis=2)
    labels, parts = cv2.connectedComponents((got > 0.3).astype(np.uint8))[1], []
    for uv in scene.cameras[0].project(points)[0]:
        near = labels == labels[round(uv[1]), round(uv[0])]
        v, u = np.nonzero(near)
        w = got[near]
        parts.append(np.linalg.norm([(u * w).sum() / w.sum() - uv[0], (v * w).sum() / w.sum() - uv[1]]))
    # Measured worst case 0.19 px (the dots' warped shape resampled bilinearly); the lens moved them by up to 6-9 px.
    assert max(parts) < 0.3, f"undistorted dots are up to {max(parts):.2f} px from their pinhole projections"


# ---------------------------------------------------------------- bad inputs


def test_colmap_missing_and_truncated_files(tmp_path, synth):
    root = write_synth(tmp_path / "cap", synth)
    folder = root / "sparse" / "0"
    cameras = (folder / "cameras.bin").read_bytes()
    (folder / "cameras.bin").write_bytes(cameras[:-5])
    with pytest.raises(ValueError, match=r"cameras.bin: truncated: the file ends at byte \d+ inside the parameters "
                                         "of camera 10"):
        load_scene(root)
    (folder / "cameras.bin").write_bytes(cameras + b"\0\0")
    with pytest.raises(ValueError, match=r"cameras.bin: 2 bytes after the last record: corrupt, or not a COLMAP"):
        load_scene(root)
    (folder / "cameras.bin").write_bytes(b"# Camera list with one line of data per camera:\n1 PINHOLE 48 36 1 1 1 1\n")
    with pytest.raises(ValueError, match=r"cameras.bin: not a COLMAP binary model file, or truncated: it starts with a "
                                         r"count of \d+ cameras"):
        load_scene(root)
    (folder / "cameras.bin").write_bytes(cameras)
    images = (folder / "images.bin").read_bytes()
    (folder / "images.bin").write_bytes(images[:-10])
    with pytest.raises(ValueError, match=r"images.bin: truncated: the file ends at byte \d+ inside the 2D points of "
                                         "image view019.png"):
        load_scene(root)
    (folder / "images.bin").unlink()
    with pytest.raises(FileNotFoundError, match=r"sparse/0: a COLMAP model needs images.bin beside cameras.bin"):
        load_scene(root)


def test_colmap_camera_models_unknown_and_unsupported(tmp_path, synth):
    root = write_synth(tmp_path / "cap", synth)
    path = root / "sparse" / "0" / "cameras.bin"
    data = bytearray(path.read_bytes())
    data[12:16] = struct.pack("<i", 42)  # the first camera's model id
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"cameras.bin: camera 200 has unknown camera model id 42 \(COLMAP's are "
                                         "0 SIMPLE_PINHOLE, 1 PINHOLE"):
        load_scene(root)
    fisheye = [("OPENCV_FISHEYE", colmap_params(c, "OPENCV_FISHEYE", [0.1, 0, 0, 0])) for c in synth.cameras]
    root = write_synth(tmp_path / "fish", synth, "txt", models=fisheye)
    with pytest.raises(ValueError, match=r"cameras.txt: camera 200 uses the OPENCV_FISHEYE camera model, which nvos "
                                         r"cannot undistort \(it reads SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL"):
        load_scene(root)
    text = root / "sparse" / "0" / "cameras.txt"
    text.write_text(text.read_text().replace("OPENCV_FISHEYE", "PINHOLE_PLUS", 1))
    with pytest.raises(ValueError, match=r"cameras.txt line 3: unknown camera model 'PINHOLE_PLUS'"):
        load_scene(root)
    text.write_text(text.read_text().replace("PINHOLE_PLUS", "PINHOLE", 1))
    with pytest.raises(ValueError, match=r"cameras.txt line 3: a PINHOLE camera has 4 parameters, got 8"):
        load_scene(root)


def test_colmap_images_missing_on_disk_or_of_other_sizes(tmp_path, synth):
    root = write_synth(tmp_path / "cap", synth, "txt")
    for name in synth.names[3:5]:
        (root / "images" / f"{name}.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"images.txt registers 2 images that are not in .*images: "
                                                "view003.png, view004.png"):
        load_scene(root)
    root = write_synth(tmp_path / "cap2", synth)
    write_png(root / "images" / "view002.png", np.zeros((18, 24, 3)))
    with pytest.raises(ValueError, match=r"image .*view002.png is 24x18 but its COLMAP camera 180 is 48x36 \(WxH\)"):
        load_scene(root)
    cams = list(synth.cameras)
    cams[7] = cams[7].scaled(0.5)
    root = write_colmap(tmp_path / "sizes", cams, synth.names, None, "txt")
    with pytest.raises(ValueError, match=r"the registered images have 2 sizes \(24x18 e.g. view007.png, 48x36 e.g. "
                                         r"view000.png\); nvos needs one size"):
        load_scene(root)
    text = root / "sparse" / "0" / "images.txt"
    text.write_text(text.read_text().replace(" 200 view000.png", " 7 view000.png"))
    with pytest.raises(ValueError, match=r"images.txt: images refer to cameras \[7\], which .*cameras.txt does not"):
        load_scene(root)
