"""Capture loaders: each format written by the test from a synthetic capture and read back, bad inputs,
and the real captures in ../shared/data when present (with reprojection sanity checks).

The writers below encode each format's conventions independently of the loaders (from the format
descriptions in nvos/io/*.py and ../shared/FORMATS.md), so reading back the original cameras pins
every conversion.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from nvos.io import detect_layout, load_scene, open_scene
from nvos.io.common import default_views
from nvos.synthetic import make_scene

DATA = Path(os.environ.get("NVOS_DATA") or Path(__file__).parents[1] / ".." / "shared" / "data")


def data_scene(rel: str) -> Path:
    path = DATA / rel
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (set NVOS_DATA to the shared data folder to run this)")
    return path


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for the module: on a shared 2-core machine torch's intra-op threads spin against
    each other (measured under load: the classifier's training took 20-60 s with 2 threads, 1.5 s with 1)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def synth():
    return make_scene("easy", "tiny")


def write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.ndim == 3:
        image = cv2.cvtColor((image * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), image)


def write_llff(root: Path, scene, factor: int = 1, masks: bool = True) -> Path:
    """poses_bounds.npy at full size (the scene's) and images_<factor>/ (+ label/ masks)."""
    rows = []
    for cam in scene.cameras:
        c2w = cam.R.T  # columns: camera x (right), y (down), z (forward) in world
        down, right, back = c2w[:, 1], c2w[:, 0], -c2w[:, 2]
        m = np.stack([down, right, back, cam.center, [cam.height, cam.width, cam.K[0, 0]]], axis=1)
        rows.append(np.concatenate([m.reshape(-1), [scene.near, scene.far]]))
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", np.array(rows))
    folder = root / ("images" if factor == 1 else f"images_{factor}")
    h, w = scene.size
    for i, name in enumerate(scene.names):
        image = cv2.resize(scene.images[i], (w // factor, h // factor), interpolation=cv2.INTER_AREA)
        write_png(folder / f"{name}.png", image)
        if masks:
            m = cv2.resize(scene.masks[i].astype(np.uint8), (w // factor, h // factor), interpolation=cv2.INTER_NEAREST)
            write_png(folder / "label" / f"{name}.png", m)  # SPIn-NeRF: values 0/1
    return root


def write_idr(root: Path, scene, radius: float = 2.5, centre=(0.3, -0.2, 4.0)) -> Path:
    """cameras_sphere.npz (world_mat = K[R|t] of the world, scale_mat = unit sphere -> world),
    image/000000.png, mask/000.png."""
    scale_mat = np.diag([radius, radius, radius, 1.0])
    scale_mat[:3, 3] = centre
    arrays = {}
    for i, cam in enumerate(scene.cameras):
        P = np.eye(4)
        P[:3] = cam.K @ np.concatenate([cam.R, cam.t[:, None]], axis=1)
        arrays[f"world_mat_{i}"] = 3.7 * P  # a projection is defined up to scale
        arrays[f"scale_mat_{i}"] = scale_mat
    root.mkdir(parents=True, exist_ok=True)
    np.savez(root / "cameras_sphere.npz", **arrays)
    for i in range(len(scene)):
        write_png(root / "image" / f"{i:06d}.png", scene.images[i])
        write_png(root / "mask" / f"{i:03d}.png", scene.masks[i].astype(np.uint8) * 255)
    return root


def write_nerf(root: Path, scene, nerfstudio: bool = False) -> Path:
    """transforms.json (OpenGL camera-to-world) and images/ (file_path without suffix)."""
    frames = []
    for i, cam in enumerate(scene.cameras):
        c2w = np.eye(4)
        c2w[:3, :3] = cam.R.T @ np.diag([1.0, -1.0, -1.0])  # OpenCV axes -> OpenGL (y up, z back)
        c2w[:3, 3] = cam.center
        frames.append({"file_path": f"./images/{scene.names[i]}", "transform_matrix": c2w.tolist()})
        write_png(root / "images" / f"{scene.names[i]}.png", scene.images[i])
    h, w = scene.size
    K = scene.cameras[0].K
    if nerfstudio:  # pixel centres at +0.5
        meta = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5, "w": w, "h": h}
    else:
        meta = {"camera_angle_x": 2 * np.arctan(0.5 * w / K[0, 0])}
    (root / "transforms.json").write_text(json.dumps({**meta, "frames": frames}))
    return root


def assert_same_cameras(got, want, atol=1e-6):
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a.size == b.size
        np.testing.assert_allclose(a.K, b.K, atol=atol)
        np.testing.assert_allclose(a.R, b.R, atol=atol)
        np.testing.assert_allclose(a.t, b.t, atol=atol)


# ---------------------------------------------------------------- formats written here


def test_llff_round_trip_with_spinnerf_masks(tmp_path, synth):
    scene = load_scene(write_llff(tmp_path / "llff", synth))
    assert scene.layout == "llff" and detect_layout(tmp_path / "llff") == "llff"
    assert_same_cameras(scene.cameras, synth.cameras)
    np.testing.assert_allclose(scene.images, synth.images, atol=1 / 255)
    assert scene.mask_views == list(range(len(synth))) and (scene.masks == synth.masks).all()
    assert (scene.near, scene.far) == (synth.near, synth.far)
    assert scene.names == synth.names


def test_llff_images_k_scales_focal(tmp_path, synth):
    scene = load_scene(write_llff(tmp_path / "llff", synth, factor=2, masks=False), factor=2)
    assert scene.size == (18, 24) and scene.masks is None and scene.mask_views == []
    assert_same_cameras(scene.cameras, [c.scaled(0.5) for c in synth.cameras])


def test_idr_decomposes_world_mat_with_scale_mat(tmp_path, synth):
    radius, centre = 2.5, np.array([0.3, -0.2, 4.0])
    scene = load_scene(write_idr(tmp_path / "idr", synth, radius, centre))
    assert scene.layout == "idr"
    # In the unit-sphere frame x_n = (x_world - centre) / radius: R stays, t becomes (R centre + t) / radius.
    want = [type(c)(c.K, c.R, (c.R @ centre + c.t) / radius, c.width, c.height) for c in synth.cameras]
    assert_same_cameras(scene.cameras, want)
    assert (scene.masks == synth.masks).all() and len(scene.mask_views) == len(synth)
    dist = [np.linalg.norm(c.center) for c in scene.cameras]
    assert scene.near == pytest.approx(max(min(dist) - 1, 0.05 * max(min(dist), 1)))
    assert scene.far == pytest.approx(max(dist) + 1)


@pytest.mark.parametrize("nerfstudio", [False, True])
def test_nerf_opengl_c2w_and_intrinsics(tmp_path, synth, nerfstudio):
    scene = load_scene(write_nerf(tmp_path / "nerf", synth, nerfstudio))
    assert scene.layout == "nerf" and scene.masks is None
    assert_same_cameras(scene.cameras, synth.cameras)
    assert 0 < scene.near < 4.0 < scene.far  # estimated around the cameras' focus point (0, 0, 4)


def test_scale_resizes_images_and_cameras(tmp_path, synth):
    scene = load_scene(write_llff(tmp_path / "llff", synth), scale=0.5)
    assert scene.size == (18, 24) and scene.masks.shape == (20, 18, 24) and scene.scale == 0.5
    assert_same_cameras(scene.cameras, [c.scaled(0.5) for c in synth.cameras])


def test_reprojection_consistent_between_views(tmp_path, synth):
    """A 3D point seen by two loaded cameras triangulates back to itself (every format)."""
    X = np.array([[0.2, -0.1, 4.3]])
    for root in (write_llff(tmp_path / "a", synth), write_idr(tmp_path / "b", synth, 1.0, (0, 0, 4)),
                 write_nerf(tmp_path / "c", synth)):
        scene = load_scene(root)
        a, b = scene.cameras[0], scene.cameras[19]
        pa, pb = a.project(X)[0][0], b.project(X)[0][0]
        assert triangulate(a, pa, b, pb)[1] < 1e-6
        np.testing.assert_allclose(triangulate(a, pa, b, pb)[0], X[0], atol=1e-6)


def test_default_views_documented_rule(synth):
    ref, test = default_views(synth.cameras)
    centres = np.stack([c.center for c in synth.cameras])
    d = np.linalg.norm(centres - centres.mean(0), axis=1)
    tie = 1e-6 * d.mean()
    assert ref == np.nonzero(d <= d.min() + tie)[0][0]  # the grid has 4 central cameras: the first by name
    others = np.linalg.norm(np.delete(centres, ref, 0) - centres[ref], axis=1)
    assert np.linalg.norm(centres[test] - centres[ref]) == pytest.approx(np.sort(others)[(len(others) - 1) // 2],
                                                                         abs=tie)
    assert default_views(synth.cameras, [3, 4])[1] in (3, 4)


# ---------------------------------------------------------------- bad inputs


def test_count_mismatch_names_both_files(tmp_path, synth):
    root = write_llff(tmp_path / "llff", synth, masks=False)
    (root / "images" / f"{synth.names[-1]}.png").unlink()
    with pytest.raises(ValueError, match=r"poses_bounds.npy has 20 camera poses but .*images holds 19 images"):
        load_scene(root)
    root = write_idr(tmp_path / "idr", synth)
    (root / "mask" / "000.png").unlink()
    with pytest.raises(ValueError, match=r"cameras_sphere.npz has 20 camera poses but .*mask holds 19"):
        load_scene(root)


def test_non_finite_pose_is_an_error(tmp_path, synth):
    root = write_llff(tmp_path / "llff", synth, masks=False)
    poses = np.load(root / "poses_bounds.npy")
    poses[3, 7] = np.nan
    np.save(root / "poses_bounds.npy", poses)
    with pytest.raises(ValueError, match=r"poses_bounds.npy: poses / bounds of views \[3\] hold non-finite"):
        load_scene(root)
    root = write_nerf(tmp_path / "nerf", synth)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][5]["transform_matrix"][0][3] = float("inf")
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"transforms.json: transform_matrix of views \[5\] hold non-finite"):
        load_scene(root)


def test_unknown_layout_and_missing_folders(tmp_path, synth):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hi")
    with pytest.raises(ValueError, match=r"unknown layout, expected one of poses_bounds.npy, cameras_sphere.npz, "
                                         r"transforms.json"):
        load_scene(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_scene(tmp_path / "nowhere")
    root = write_llff(tmp_path / "llff", synth, masks=False)
    with pytest.raises(FileNotFoundError, match=r"no image folder images_4/"):
        load_scene(root, factor=4)
    np.save(root / "poses_bounds.npy", np.zeros((20, 15)))
    with pytest.raises(ValueError, match=r"must be an \(N, 17\) array"):
        load_scene(root)
    with pytest.raises(ValueError, match="unknown synthetic preset 'nope'"):
        open_scene("synthetic:nope")


def test_wrong_llff_rotation_and_mask_size(tmp_path, synth):
    root = write_llff(tmp_path / "llff", synth)
    poses = np.load(root / "poses_bounds.npy")
    poses[2, :3] *= 2  # the first row of view 2's matrix: no longer a rotation
    np.save(root / "poses_bounds.npy", poses)
    with pytest.raises(ValueError, match="the rotation of view 2 is not a rotation matrix"):
        load_scene(root)
    root = write_llff(tmp_path / "llff2", synth)
    write_png(root / "images" / "label" / f"{synth.names[0]}.png", np.zeros((5, 5), np.uint8))
    with pytest.raises(ValueError, match="mask .* is 5x5 but its image is 48x36"):
        load_scene(root)


# ---------------------------------------------------------------- real captures in ../shared/data


def triangulate(a, pa, b, pb):
    """Midpoint of the closest points of two pixel rays, and the rays' gap."""
    da = a.unproject(pa[None], [1.0])[0] - a.center
    db = b.unproject(pb[None], [1.0])[0] - b.center
    s = np.linalg.lstsq(np.stack([da, -db], 1), b.center - a.center, rcond=None)[0]
    pa3, pb3 = a.center + s[0] * da, b.center + s[1] * db
    return (pa3 + pb3) / 2, float(np.linalg.norm(pa3 - pb3))


def centroid(mask):
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


def check_mask_centroid_reprojects(scene, views):
    """The object's centre triangulated from two views' mask centroids falls inside the masks of other views."""
    a, b = views
    X, gap = triangulate(scene.cameras[a], centroid(scene.masks[a]), scene.cameras[b], centroid(scene.masks[b]))
    inside = []
    for c in scene.mask_views:
        (u, v), z = scene.cameras[c].project(X[None])[0][0], scene.cameras[c].project(X[None])[1][0]
        h, w = scene.size
        inside.append(z > 0 and 0 <= round(u) < w and 0 <= round(v) < h and scene.masks[c][round(v), round(u)])
    assert np.mean(inside) > 0.9, f"the triangulated centre lies inside only {np.mean(inside):.0%} of the masks"


def test_real_fern_llff():
    scene = load_scene(data_scene("llff/fern"), factor=8)
    assert scene.layout == "llff" and len(scene) == 20 and scene.size == (378, 504) and scene.masks is None
    assert scene.names[scene.reference] == "image012"  # the NVOS paper's fern reference (IMG_4038)
    poses = np.load(data_scene("llff/fern") / "poses_bounds.npy")
    assert scene.cameras[0].K[0, 0] == pytest.approx(poses[0, 14] / 8, rel=1e-6)
    # Forward-facing: every camera looks the same way (optical axes within 30 degrees of each other).
    axes = np.stack([c.R[2] for c in scene.cameras])
    assert (axes @ axes.mean(0) / np.linalg.norm(axes.mean(0)) > np.cos(np.radians(30))).all()


def test_real_spinnerf_statue_masks_and_reprojection():
    scene = load_scene(data_scene("spinnerf/statue"), scale=0.5)
    assert scene.layout == "llff" and len(scene) == 29 and len(scene.mask_views) == 29
    assert scene.size == (189, 252) and 0.01 < scene.masks.mean() < 0.5
    check_mask_centroid_reprojects(scene, (scene.reference, scene.test))


def test_real_dtu_idr_masks_and_reprojection():
    scene = load_scene(data_scene("dtu/scan24"), scale=0.125)
    assert scene.layout == "idr" and len(scene) == 49 and scene.size == (150, 200) and len(scene.mask_views) == 49
    # The unit sphere's centre (the object's) projects inside every view's mask.
    inside = []
    for c, m in zip(scene.cameras, scene.masks, strict=True):
        (u, v), z = c.project(np.zeros((1, 3)))[0][0], c.project(np.zeros((1, 3)))[1][0]
        inside.append(z > 0 and m[round(v), round(u)])
    assert all(inside)
    check_mask_centroid_reprojects(scene, (scene.reference, scene.test))


def test_synthetic_scenes_are_generated_on_the_commands_device(monkeypatch):
    """``nvos eval / select / fit synthetic:orbit --device cuda`` rendered the orbit photos with Taichi on the CPU
    first, and Taichi (one device a process) then refused the CUDA selection: the scene is now generated on the
    command's device."""
    import nvos.synthetic

    asked = []
    monkeypatch.setattr(nvos.synthetic, "make_scene", lambda *a, **k: asked.append((a, k)) or "scene")
    assert open_scene("synthetic:orbit:tiny:3", device="cuda") == "scene"
    assert asked == [(("orbit", "tiny", 3), {"device": "cuda"})]
    open_scene("synthetic:easy")
    assert asked[-1] == (("easy", "default", 0), {"device": "cpu"})
