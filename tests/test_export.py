"""Exports of a selection: masks, masked MPIs, point cloud, mesh, and `nvos export`.

The selection is the exact ground truth (the target's voxels of a tiny synthetic scene), so
every check compares against known geometry rather than a trained classifier's output.
"""

import zipfile
from io import BytesIO

import cv2
import numpy as np
import pytest
import torch

from nvos import export as ex
from nvos.cli import main
from nvos.metrics import mask_metrics
from nvos.select import Selection
from nvos.synthetic import make_scene
from nvos.volumes import MPI


@pytest.fixture(scope="module")
def scene():
    return make_scene("easy", "tiny")


@pytest.fixture(scope="module")
def selection(scene):
    labels = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    return Selection(scene.gt_volume, labels.float(), labels, {}, list(scene.cameras), list(scene.names))


def voxel_steps(mpi: MPI, sel: Selection) -> np.ndarray:
    """World size of one voxel step per axis around the selection (x, y from the farthest
    selected plane, z from the widest plane gap there)."""
    d = torch.nonzero(sel.labels)[:, 0].numpy()
    z = mpi.depths[d.max()]
    dz = np.diff(mpi.depths)[max(d.min() - 1, 0): d.max() + 1].max()
    return np.array([z / mpi.camera.K[0, 0], z / mpi.camera.K[1, 1], dz])


def test_point_cloud_ply_loads_back_inside_the_selection(selection, tmp_path):
    path = tmp_path / "points.ply"
    ex.export_selection(selection, ply=path)
    ply = ex.read_ply(path)
    v = ply["vertex"]
    assert "faces" not in ply and len(v) == int(selection.labels.sum()) > 0
    points = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    # Every point is the centre of a selected voxel: project it back into the MPI grid.
    mpi = selection.volume
    uv, depth = mpi.plane_camera.project(points)
    d = np.abs(depth[:, None] - mpi.depths[None]).argmin(1)
    x, y = np.rint(uv).astype(int).T
    np.testing.assert_allclose(uv, np.rint(uv), atol=1e-3)
    np.testing.assert_allclose(depth, mpi.depths[d], rtol=1e-5)
    assert selection.labels[d, y, x].all()
    colors = np.stack([v["red"], v["green"], v["blue"]], 1)
    assert colors.dtype == np.uint8 and colors.max() > 0
    want = mpi.color[:3, d, y, x].numpy().T * 255
    np.testing.assert_allclose(colors, want, atol=1)
    assert ((v["alpha"] > 0) & (v["alpha"] <= 1)).all()


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_is_watertight_with_the_selection_bbox(selection, tmp_path, suffix):
    path = tmp_path / f"mesh{suffix}"
    ex.export_selection(selection, mesh_path=path)
    if suffix == ".ply":
        ply = ex.read_ply(path)
        verts = np.stack([ply["vertex"][k] for k in "xyz"], 1).astype(np.float64)
        faces = ply["faces"]
    else:
        lines = path.read_text().splitlines()
        verts = np.array([[float(c) for c in ln.split()[1:4]] for ln in lines if ln.startswith("v ")])
        faces = np.array([[int(c) - 1 for c in ln.split()[1:]] for ln in lines if ln.startswith("f ")])
    assert len(faces) > 100 and faces.min() >= 0 and faces.max() < len(verts)
    # Watertight: every edge is shared by exactly two triangles.
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert (count == 2).all(), f"edge use counts {np.unique(count)}"
    # Outward orientation: positive signed volume, close to the sphere's (r = 0.55).
    a, b, c = (verts[faces[:, k]] for k in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert 0.5 * (4 / 3 * np.pi * 0.55**3) < volume < 1.6 * (4 / 3 * np.pi * 0.55**3)
    # Bounding box: that of the selected voxel centres, within one voxel step per axis.
    centres = ex.point_cloud(selection).points
    step = voxel_steps(selection.volume, selection)
    assert (np.abs(verts.min(0) - centres.min(0)) <= step).all(), (verts.min(0), centres.min(0), step)
    assert (np.abs(verts.max(0) - centres.max(0)) <= step).all(), (verts.max(0), centres.max(0), step)


def test_masks_match_selection_render_per_view(selection, tmp_path):
    written = ex.export_selection(selection, masks=tmp_path / "masks")["masks"]
    assert [p.rsplit("/", 1)[-1] for p in written] == [f"{n}.png" for n in selection.camera_names]
    for path, cam in zip(written, selection.cameras, strict=True):
        png = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        want, _ = selection.render(cam)
        assert png.shape == want.shape
        np.testing.assert_allclose(png / 255.0, want, atol=0.5 / 255 + 1e-6)
    # the zip the web app serves holds the same files
    with zipfile.ZipFile(BytesIO(ex.masks_zip(selection))) as z:
        assert sorted(z.namelist()) == sorted(p.rsplit("/", 1)[-1] for p in written)
        assert z.read("view000.png") == open(written[0], "rb").read()


def test_masks_without_recorded_cameras_use_reference_and_path(selection):
    bare = Selection(selection.volume, selection.probability, selection.labels, {})
    cams, names = ex.selection_cameras(bare, path_views=5)
    assert names == ["reference", "path00", "path01", "path02", "path03", "path04"]
    assert cams[0] is bare.volume.camera
    for c in cams[1:]:  # the documented circle: radius max(offset, 5 % W) z_0 / f around the reference
        r = max(bare.volume.offset, 0.05 * c.width) * bare.volume.depths[0] / c.K[0, 0]
        np.testing.assert_allclose(np.linalg.norm(c.center - bare.volume.camera.center), r, rtol=1e-9)


def test_removed_object_mpi_renders_test_view_without_it(scene, selection, tmp_path):
    ex.export_selection(selection, masked_mpi_path=tmp_path / "removed.npz", remove=True)
    ex.export_selection(selection, masked_mpi_path=tmp_path / "object.npz")
    removed, obj = MPI.load(tmp_path / "removed.npz"), MPI.load(tmp_path / "object.npz")
    cam, gt = scene.cameras[scene.test], scene.object_mask(scene.test)
    target = torch.from_numpy(scene.gt_voxel_ids == scene.target).float()[None]
    # What of the object still shows through the removed MPI (its voxels composited with the remaining alpha).
    left, opacity = removed.render(cam, target)
    assert mask_metrics(left[0].numpy(), gt)["iou"] < 0.02
    assert float(opacity.min()) > 0.99  # the backdrop fills the hole
    # The object-only MPI's opacity is the object's silhouette.
    _, silhouette = obj.render(cam)
    assert mask_metrics(silhouette.numpy(), gt)["iou"] > 0.8


def test_camera_path_interpolation_closes_the_loop(scene):
    path = [scene.cameras[i] for i in ex.order_cameras(scene.cameras, scene.cameras[scene.reference])]
    assert sorted(ex.order_cameras(scene.cameras)) == list(range(len(scene.cameras)))
    start, end, mid = (ex.interpolate_cameras(path, t) for t in (0.0, 1.0, 0.5 / len(path)))
    np.testing.assert_allclose(start.center, end.center)
    np.testing.assert_allclose(mid.center, (path[0].center + path[1].center) / 2, atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        ex.interpolate_cameras(path, float("nan"))


def test_empty_selection_mesh_is_a_clear_error(selection):
    empty = Selection(selection.volume, selection.probability, torch.zeros_like(selection.labels), {})
    with pytest.raises(ValueError, match="nothing to mesh"):
        ex.mesh(empty)
    assert len(ex.point_cloud(empty).points) == 0


def test_cli_export_writes_everything(selection, tmp_path, capsys):
    path = selection.save(tmp_path / "selection.npz")
    out = tmp_path / "out"
    argv = ["export", str(path), "--ply", str(out / "p.ply"), "--mesh", str(out / "m.obj"), "--masks",
            str(out / "masks"), "--masked-mpi", str(out / "removed.npz"), "--remove"]
    assert main(argv) == 0
    assert (out / "p.ply").stat().st_size > 100 and (out / "m.obj").stat().st_size > 100
    assert len(list((out / "masks").glob("view*.png"))) == len(selection.cameras)
    removed = MPI.load(out / "removed.npz")
    assert float((removed.alpha * selection.labels).sum()) == 0
    assert "mesh:" in capsys.readouterr().out
    assert main(["export", str(path)]) == 2
    assert main(["export", str(path), "--mesh", str(out / "m.stl")]) == 2
    assert "nothing to export" in capsys.readouterr().err
