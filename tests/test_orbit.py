"""The 360° synthetic preset ``orbit``: its exact grid, cameras, photos and masks agree, and a selection works."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from nvos import synthetic as syn
from nvos.cli import main
from nvos.metrics import mask_metrics
from nvos.scribbles import generate_scribbles
from nvos.select import SelectConfig, Selection, select
from nvos.synthetic import make_scene
from nvos.volumes import Grid

CENTRE = np.array([0.0, syn.TABLE_TOP, 0.0])  # what every camera looks at: the table top's centre


@pytest.fixture(scope="module")
def scene():
    return make_scene("orbit", "tiny", seed=3)


def test_deterministic_from_seed():
    a, b, c = (make_scene("orbit", "tiny", seed=s) for s in (5, 5, 6))
    assert np.array_equal(a.images, b.images) and torch.equal(a.gt_volume.density, b.gt_volume.density)
    assert np.array_equal(a.gt_voxel_ids, b.gt_voxel_ids) and np.array_equal(a.masks, b.masks)
    assert not np.array_equal(a.images, c.images)
    assert np.array_equal(a.gt_voxel_ids, c.gt_voxel_ids)  # the seed drives textures only


def test_layout(scene):
    n = sum(ring[1] for ring in syn.ORBIT_RINGS)
    size = syn.SIZES["tiny"]
    assert len(scene) == n == 24 and scene.images.shape == (n, size.height, size.width, 3)
    assert isinstance(scene.gt_volume, Grid) and scene.gt_volume.shape == (size.grid,) * 3
    assert scene.gt_voxel_ids.shape == (size.grid,) * 3
    assert scene.gt_volume.camera.same_as(scene.cameras[scene.reference])
    assert np.allclose(scene.gt_volume.lo, syn.ORBIT_BOX[0]) and np.allclose(scene.gt_volume.hi, syn.ORBIT_BOX[1])
    for view in (scene.reference, scene.test):
        assert scene.object_mask(view).sum() > 40
    assert 0 < scene.near < syn.ORBIT_DISTANCE < scene.far


def test_cameras_surround_the_box_on_rings_looking_at_the_centre(scene):
    centres = np.stack([c.center for c in scene.cameras])
    assert np.allclose(np.linalg.norm(centres - CENTRE, axis=1), syn.ORBIT_DISTANCE)
    start = 0
    for elevation, n, _ in syn.ORBIT_RINGS:  # each ring at one height, its cameras all around
        ring = centres[start:start + n] - CENTRE
        start += n
        assert np.allclose(-ring[:, 1], syn.ORBIT_DISTANCE * math.sin(math.radians(elevation)))  # world -y is up
        azimuth = np.sort(np.arctan2(ring[:, 0], -ring[:, 2]))
        gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 2 * np.pi]))
        assert np.allclose(gaps, 2 * np.pi / n)
    corners = np.stack(np.meshgrid(*zip(*syn.ORBIT_BOX, strict=True), indexing="ij"), -1).reshape(-1, 3)
    for cam in scene.cameras:
        pix, z = cam.project(np.stack([CENTRE, CENTRE - [0, 0.5, 0]]))
        assert np.allclose(pix[0], [(cam.width - 1) / 2, (cam.height - 1) / 2])  # looks at the centre
        assert pix[1, 1] < pix[0, 1]  # up in the world is up in the image
        assert (cam.to_camera(corners)[:, 2] > 0).all()  # the whole box in front
    # the test view is a quarter turn around the ring from the reference
    a, b = (scene.cameras[v].center - CENTRE for v in (scene.reference, scene.test))
    a[1] = b[1] = 0
    assert math.degrees(math.acos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))) == pytest.approx(90)


@pytest.mark.parametrize("which", ["reference", "test"])
def test_photos_and_masks_are_the_ground_truth_grids_rendering(scene, which):
    view = getattr(scene, which)
    cam, grid = scene.cameras[view], scene.gt_volume
    image, opacity = grid.render(cam, backend="torch")
    assert np.allclose(image.numpy().transpose(1, 2, 0), scene.images[view], atol=1e-4)
    assert 0.2 < float((opacity > 0.99).float().mean()) < 0.8  # objects and table, and the background around
    target = torch.from_numpy((scene.gt_voxel_ids == scene.target).astype(np.float32))[None]
    mask, _ = grid.render(cam, target, backend="torch")
    assert ((mask[0] > 0.5).numpy() != scene.masks[view]).sum() <= 1  # float rounding right at 0.5
    ids = torch.from_numpy(scene.gt_voxel_ids.astype(np.int64))
    for obj in range(1, int(ids.max()) + 1):
        share, _ = grid.render(cam, (ids == obj).float()[None], backend="torch")
        assert ((share[0] > 0.5).numpy() != scene.object_mask(view, obj)).sum() <= 1


def test_voxels_are_the_shapes_inside_fractions():
    # a fresh layout (textures do not matter here): voxel centres deep inside a shape carry its id and are opaque,
    # those well outside every shape are empty, and the alpha (= inside fraction) adds up to each shape's volume
    scene = make_scene("orbit", "small", seed=0)
    grid, ids = scene.gt_volume, scene.gt_voxel_ids
    shapes, table, target = syn._orbit_layout(np.random.default_rng(0))
    edge = float(grid.edge[0])
    centres = torch.from_numpy(grid.world_points(np.argwhere(np.ones(grid.shape, bool))).reshape(*grid.shape, 3))
    alpha = grid.alpha.numpy()
    half_diagonal = math.sqrt(3) / 2 * edge
    for k, shape in enumerate(shapes, start=1):
        deep = _inset(shape, half_diagonal).inside(centres).numpy()
        near = _inset(shape, -half_diagonal).inside(centres).numpy()
        assert deep.sum() > 50 and (ids[deep] == k).all() and (alpha[deep] >= syn.ORBIT_OPAQUE * 0.9999).all()
        assert not (ids[~near] == k).any()  # the shape's voxels lie within half a voxel diagonal of it
        volume = float(alpha[ids == k].sum()) * edge**3
        assert volume == pytest.approx(_volume(shape), rel=0.04)
    anything = np.zeros(grid.shape, bool)
    for shape in [*shapes, table]:
        anything |= _inset(shape, -half_diagonal).inside(centres).numpy()
    assert (alpha[~anything] == 0).all() and target == 1 and (ids[alpha == 0] == 0).all()


def test_depth_lies_on_the_surfaces(scene):
    # unproject the target's pixels at their depth: the points lie on the target sphere (within a voxel)
    shapes, _, _ = syn._orbit_layout(np.random.default_rng(0))
    sphere = shapes[scene.target - 1]
    edge = float(scene.gt_volume.edge[0])
    for view in (scene.reference, scene.test):
        v, u = np.nonzero(scene.masks[view])
        points = scene.cameras[view].unproject(np.stack([u, v], 1).astype(float), scene.depth[view][v, u])
        radius = np.linalg.norm(points - np.asarray(sphere.center), axis=1)
        assert np.median(np.abs(radius - sphere.size[0])) < edge
    assert np.isinf(scene.depth[scene.reference][0, 0])  # the corner sees the background


def test_colour_alone_cannot_solve_it(scene):
    # one palette: nearly every target colour of the reference and test views also occurs on the table and on the
    # other objects somewhere in the capture (within 0.06 in RGB)
    ids = scene.object_ids
    table = scene.images[(ids == 0) & np.isfinite(scene.depth)]  # id 0 where a surface is seen: the table
    others = scene.images[(ids != 0) & (ids != scene.target)]
    for view in (scene.reference, scene.test):
        target = scene.images[view][ids[view] == scene.target]
        for pixels in (table, others):
            dist = np.linalg.norm(target[:, None] - pixels[None], axis=2).min(1)
            assert (dist < 0.06).mean() > 0.9


def test_selection_on_the_exact_grid_reaches_the_test_view(scene):
    # generated strokes on the reference view, selected in the exact grid (without the photos' refinement: fast),
    # rendered 90° around the ring. Measured on the 2-core CPU: reference IoU 0.924; test view precision 1.000,
    # recall 0.552 (IoU 0.552): the far half of the target, which no stroke reaches, is left to the classifier,
    # and today's v_XYZ (high frequencies along the grid's world axes) mostly misses it. A wrong camera convention
    # or a lift that misses the target would cost the reference IoU and the test view's precision.
    ref, test = scene.reference, scene.test
    scribbles = generate_scribbles(scene.object_mask(ref), 0, view=ref)
    selection = select(scene.gt_volume, scribbles, scene.cameras[ref], SelectConfig(progress=False))
    assert mask_metrics(selection.render(scene.cameras[ref])[0], scene.object_mask(ref))["iou"] > 0.85
    mask, gt = selection.render(scene.cameras[test])[0] > 0.5, scene.object_mask(test)
    assert (mask & gt).sum() > 0.9 * mask.sum() and (mask & gt).sum() > 0.4 * gt.sum()


def _inset(shape, d):
    """The shape shrunk by ``d`` (grown where negative) on every side."""
    if shape.kind == "cylinder":
        return replace(shape, size=(shape.size[0] - d, shape.size[1] - d))
    return replace(shape, size=tuple(s - d for s in shape.size))


def _volume(shape) -> float:
    if shape.kind == "sphere":
        return 4 / 3 * math.pi * shape.size[0] ** 3
    if shape.kind == "box":
        return 8 * float(np.prod(shape.size))
    return math.pi * shape.size[0] ** 2 * 2 * shape.size[1]


def test_demo_runs_on_orbit(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--preset", "orbit", "--size", "tiny", "--out", str(out), "--no-progress",
                 "--max-steps", "150", "--refine-views", "2"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["volume"] == {"kind": "grid", "shape": [32, 32, 32]} and metrics["test_view"]["index"] == 3
    assert metrics["reference_view"]["iou"] > 0.8 and 0 <= metrics["iou"] <= 1
    for name in ("reference_scribbles", "test_overlay", "test_summary", "reference_summary"):
        assert (out / f"{name}.png").stat().st_size > 100
    assert isinstance(Selection.load(out / "selection.npz").volume, Grid)
    # v_MVS lies on an MPI's planes: asking for it on the grid is a clear error
    assert main(["demo", "--preset", "orbit", "--size", "tiny", "--out", str(out), "--no-progress",
                 "--features", "ibr,mvs"]) == 2
    assert "feature 'mvs' is built on an MPI's planes" in capsys.readouterr().err
