"""MPI geometry and files."""

import numpy as np
import pytest
import torch

from nvos.camera import Camera
from nvos.synthetic import make_scene
from nvos.volumes import MPI, disparity_depths, flat_indices, voxel_indices
from nvos.volumes.base import OPERATOR_MIN_WEIGHT


def test_disparity_depths():
    d = disparity_depths(2.0, 8.0, 4)
    assert d[0] == pytest.approx(2.0) and d[-1] == pytest.approx(8.0)
    assert np.allclose(np.diff(1 / d), np.diff(1 / d)[0])
    with pytest.raises(ValueError, match="0 < near < far"):
        disparity_depths(3.0, 1.0, 4)


def test_flat_and_voxel_indices_are_each_others_inverse_in_row_major_order():
    shape = (3, 4, 5)
    voxels = torch.tensor([[0, 0, 0], [0, 0, 4], [0, 1, 0], [2, 3, 4], [1, 2, 3]])
    flat = flat_indices(voxels, shape)
    assert flat.tolist() == [0, 4, 5, 59, 20 + 10 + 3]
    assert torch.equal(voxel_indices(flat, shape), voxels)
    assert torch.equal(flat_indices(voxel_indices(torch.arange(60), shape), shape), torch.arange(60))


def test_convention_mpi_pixels_are_offset_reference_pixels():
    cam = Camera(np.array([[20.0, 0, 9.5], [0, 21.0, 6.0], [0, 0, 1]]), np.eye(3), np.zeros(3), 20, 13)
    mpi = MPI(torch.zeros(3, 19, 26), torch.zeros(3, 3, 19, 26), disparity_depths(1, 4, 3), cam, offset=3)
    H = mpi.H_mpi_from_cam(cam)  # the reference camera itself: a pure shift by the offset
    shift = torch.tensor([[1.0, 0, 3], [0, 1, 3], [0, 0, 1]]).expand(3, 3, 3)
    assert torch.allclose(H / H[:, 2:, 2:], shift, atol=1e-6)
    pix, z = cam.project(mpi.world_points(np.array([[1, 3 + 2, 3 + 5]])))
    assert np.allclose(pix, [[5, 2]]) and np.isclose(z, mpi.depths[1])


def test_reference_render_equals_render_through_homographies():
    s = make_scene("occlusion", "tiny")
    ref_cam = s.cameras[s.reference]
    direct, _ = s.gt_volume.render(ref_cam, backend="torch")
    shifted = Camera(ref_cam.K, ref_cam.R, ref_cam.t + 1e-9, *ref_cam.size[::-1])  # forces the homography path
    warped, _ = s.gt_volume.render(shifted, backend="torch")
    assert torch.allclose(direct, warped, atol=1e-4)


def test_save_load_roundtrip(tmp_path):
    s = make_scene("easy", "tiny")
    path = s.gt_volume.save(tmp_path / "scene.npz")
    back = MPI.load(path)
    assert torch.equal(back.alpha, s.gt_volume.alpha) and torch.equal(back.color, s.gt_volume.color)
    assert np.allclose(back.depths, s.gt_volume.depths) and back.offset == s.gt_volume.offset
    assert np.allclose(back.camera.K, s.gt_volume.camera.K)
    assert [p.name for p in tmp_path.iterdir()] == ["scene.npz"], "no temporary files left behind"


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        MPI.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt or unreadable"):
        MPI.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not an nvos-mpi file"):
        MPI.load(tmp_path / "other.npz")
    np.savez(tmp_path / "pickled.npz", format=np.array("nvos-mpi"), alpha=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="lacks arrays|pickle"):
        MPI.load(tmp_path / "pickled.npz")


def test_inconsistent_mpi_is_a_clear_error():
    cam = Camera(np.eye(3) * [[10], [10], [1]], np.eye(3), np.zeros(3), 8, 6)
    with pytest.raises(ValueError, match=r"MPI planes must be \(10, 12\)"):
        MPI(torch.zeros(2, 6, 8), torch.zeros(3, 2, 6, 8), [1.0, 2.0], cam, offset=2)
    with pytest.raises(ValueError, match="positive increasing"):
        MPI(torch.zeros(2, 6, 8), torch.zeros(3, 2, 6, 8), [2.0, 1.0], cam)


@pytest.mark.parametrize("view", ["reference", "other"])
def test_rendering_operator_is_render_and_its_transpose(view):
    s = make_scene("occlusion", "tiny")
    camera = s.cameras[s.reference if view == "reference" else 0]
    op = s.gt_volume.operator(camera, min_weight=0.0, backend="torch")
    g = torch.Generator().manual_seed(0)
    values = torch.rand((2, *s.gt_volume.shape), generator=g)
    want, _ = s.gt_volume.render(camera, values, backend="torch")
    assert torch.allclose(op.render(values), want, atol=1e-5)
    pixels = torch.rand((2, *camera.size), generator=g)
    assert torch.allclose(op.splat(pixels), s.gt_volume.splat(camera, pixels, backend="torch"), atol=1e-5)
    # Dropping plane samples of weight <= OPERATOR_MIN_WEIGHT (the default) changes a rendered value by at most that
    # per sample and tap.
    sparse = s.gt_volume.operator(camera, backend="torch")
    assert len(sparse.weight) <= len(op.weight) and float(sparse.weight.min()) > OPERATOR_MIN_WEIGHT
    assert torch.allclose(sparse.render(values), want, atol=OPERATOR_MIN_WEIGHT * s.gt_volume.shape[0] * 4)
