"""The synthetic generator's ground truth is self-consistent (forward-facing presets; orbit: test_orbit.py)."""

import numpy as np
import pytest
import torch

from nvos.metrics import mask_metrics, psnr
from nvos.synthetic import FORWARD_PRESETS, PRESETS, SIZES, Size, make_scene
from nvos.volumes import MPI


@pytest.fixture(scope="module", params=FORWARD_PRESETS)
def scene(request):
    return make_scene(request.param, "tiny", seed=3)


def test_deterministic_from_seed():
    a, b = make_scene("easy", "tiny", seed=5), make_scene("easy", "tiny", seed=5)
    c = make_scene("easy", "tiny", seed=6)
    assert np.array_equal(a.images, b.images) and torch.equal(a.gt_volume.alpha, b.gt_volume.alpha)
    assert not np.array_equal(a.images, c.images)


def test_layout(scene):
    assert len(scene) == 20 and scene.images.shape == (20, 36, 48, 3)
    assert np.allclose(scene.cameras[scene.reference].R, np.eye(3))
    assert scene.object_mask(scene.reference).sum() > 20
    assert scene.object_mask(scene.test).sum() > 20
    assert scene.gt_volume.shape == (24, 48, 60)


@pytest.mark.parametrize("which", ["reference", "test"])
def test_rendering_ground_truth_mpi_reproduces_images_and_masks(scene, which):
    view = getattr(scene, which)
    cam = scene.cameras[view]
    image, opacity = scene.gt_volume.render(cam, backend="torch")
    assert torch.all(opacity > 0.999)  # the backdrop closes every ray
    assert psnr(image.numpy().transpose(1, 2, 0), scene.images[view]) > 24
    target = torch.from_numpy((scene.gt_voxel_ids == scene.target).astype(np.float32))[None]
    mask, _ = scene.gt_volume.render(cam, target, backend="torch")
    assert mask_metrics(mask[0].numpy(), scene.object_mask(view))["iou"] > 0.9


def test_depth_agrees_with_the_mpi(scene):
    ref = scene.reference
    z = torch.from_numpy(scene.gt_volume.depths).float().view(1, -1, 1, 1).expand(1, *scene.gt_volume.shape)
    depth, _ = scene.gt_volume.render(scene.cameras[ref], z.contiguous(), backend="torch")
    rel = np.abs(depth[0].numpy() - scene.depth[ref]) / scene.depth[ref]
    assert np.median(rel) < 0.03  # plane quantisation in disparity


def test_depth_and_ids_agree_with_the_geometry(scene):
    # Unproject reference pixels at their depth and reproject into the test view: where the
    # test view sees the same surface (its depth agrees), the object ids agree too.
    ref, test = scene.cameras[scene.reference], scene.cameras[scene.test]
    v, u = np.mgrid[0:36, 0:48]
    pix = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    points = ref.unproject(pix, scene.depth[scene.reference].ravel())
    proj, z = test.project(points)
    uu, vv = np.round(proj).astype(int).T
    inside = (uu >= 0) & (uu < 48) & (vv >= 0) & (vv < 36)
    seen = inside.copy()
    seen[inside] = np.abs(scene.depth[scene.test][vv[inside], uu[inside]] - z[inside]) < 0.02 * z[inside]
    ids_ref = scene.object_ids[scene.reference].ravel()[seen]
    ids_test = scene.object_ids[scene.test][vv[seen], uu[seen]]
    assert seen.sum() > 500 and (ids_ref == ids_test).mean() > 0.97


def test_colour_alone_cannot_solve_it(scene):
    # Objects and backdrop share one palette: nearly every target colour also occurs on the
    # backdrop and on another object (within 0.06 in RGB), in the reference view.
    img, ids = scene.images[scene.reference], scene.object_ids[scene.reference]
    target = img[ids == scene.target]
    for others in (img[ids == 0], img[(ids != 0) & (ids != scene.target)]):
        dist = np.linalg.norm(target[:, None] - others[None], axis=2).min(1)
        assert (dist < 0.06).mean() > 0.8


def test_presets_and_sizes():
    assert PRESETS == (*FORWARD_PRESETS, "orbit")
    assert all(isinstance(s, Size) and s.grid > 0 for s in SIZES.values())
    a, b = make_scene("easy", "tiny"), make_scene("easy", tuple(SIZES["tiny"])[:4])  # a 4-tuple needs no grid
    assert np.array_equal(a.images, b.images) and a.gt_volume.shape == b.gt_volume.shape
    assert isinstance(a.gt_volume, MPI) and not hasattr(a, "gt_mpi")  # gt_volume is the one name


def test_unknown_preset_and_size_are_clear_errors():
    with pytest.raises(ValueError, match="unknown synthetic preset 'nope'"):
        make_scene("nope", "tiny")
    with pytest.raises(ValueError, match="unknown synthetic size"):
        make_scene("easy", "huge")
