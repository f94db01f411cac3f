"""The :class:`nvos.volumes.Volume` contract, one suite for every implementation.

Each kind contributes a small random volume and a camera other than its reference; every test
checks what the pipeline relies on, whatever the representation: rendering and its sparse operator
agree, splatting is rendering's adjoint, the lift lands on the voxel of largest rendering weight,
geometry is consistent, and files and arrays round-trip.
"""

import numpy as np
import pytest
import torch

from nvos.camera import Camera, look_at
from nvos.synthetic import make_scene
from nvos.volumes import LIFT_RULES, MPI, Grid, MarchingOperator, SparseOperator, Volume, load_npz, volume_from_arrays
from nvos.volumes.base import ENTRY_BYTES


def _mpi() -> tuple[Volume, Camera]:
    scene = make_scene("occlusion", "tiny")
    mpi = scene.gt_volume
    g = torch.Generator().manual_seed(0)
    # soft random alpha over the exact scene's: every plane carries weight, so sums and argmaxes are exercised
    alpha = (0.7 * mpi.alpha + 0.3 * torch.rand(mpi.alpha.shape, generator=g) ** 4).clamp(0, 1)
    other = scene.cameras[(scene.reference + 1) % len(scene.cameras)]
    return MPI(alpha, mpi.color, mpi.depths, mpi.camera, mpi.offset), other


def _grid() -> tuple[Volume, Camera]:
    # a ball on a slab inside a box, seen from two cameras a quarter turn apart
    n = (20, 18, 16)
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 0.8, 1.2])
    centres = [lo[a] + (np.arange(n[a]) + 0.5) * (hi[a] - lo[a]) / n[a] for a in range(3)]
    x, y, z = np.meshgrid(*centres, indexing="ij")
    density = 25.0 * (np.hypot(np.hypot(x, y + 0.1), z) < 0.5) + 40.0 * (y > 0.55)
    g = torch.Generator().manual_seed(0)
    color = torch.rand(3, *n, generator=g)
    K = np.array([[36.0, 0, 19.5], [0, 36.0, 15.5], [0, 0, 1]])
    cams = []
    for angle in (0.0, 0.9):
        centre = 3.2 * np.array([np.sin(angle), -0.3, -np.cos(angle)])
        R, t = look_at(centre, np.zeros(3))
        cams.append(Camera(K, R, t, 40, 32))
    grid = Grid(torch.from_numpy(density).float(), color, lo, hi, cams[0], background=np.array([0.2, 0.3, 0.4]))
    return grid, cams[1]


KINDS = {"mpi": _mpi, "grid": _grid}


@pytest.fixture(params=sorted(KINDS), scope="module")
def volume_and_camera(request) -> tuple[Volume, Camera]:
    return KINDS[request.param]()


def _cameras(volume: Volume, other: Camera) -> list[Camera]:
    return [volume.camera, other]


def test_render_of_ones_is_opacity_and_operator_agrees(volume_and_camera):
    volume, other = volume_and_camera
    for camera in _cameras(volume, other):
        ones = torch.ones(1, *volume.shape)
        image, opacity = volume.render(camera, ones, backend="torch")
        assert image.shape == (1, *camera.size) and opacity.shape == camera.size
        assert torch.allclose(image[0], opacity, atol=1e-5)
        values = torch.rand(2, *volume.shape, generator=torch.Generator().manual_seed(1))
        want, _ = volume.render(camera, values, backend="torch")
        got = volume.operator(camera, min_weight=0.0, backend="torch").render(values)
        assert torch.allclose(got, want, atol=1e-4)


def test_splat_is_the_adjoint_of_render(volume_and_camera):
    volume, other = volume_and_camera
    g = torch.Generator().manual_seed(2)
    for camera in _cameras(volume, other):
        values = torch.rand(1, *volume.shape, generator=g)
        pixels = torch.rand(1, *camera.size, generator=g)
        image, _ = volume.render(camera, values, backend="torch")
        splat = volume.splat(camera, pixels, backend="torch")
        assert splat.shape == values.shape
        lhs, rhs = float((image * pixels).sum()), float((values * splat).sum())
        assert lhs == pytest.approx(rhs, rel=1e-4)
        op = volume.operator(camera, min_weight=0.0, backend="torch")
        assert torch.allclose(op.splat(pixels), splat, atol=1e-4)
        ones = volume.splat(camera, torch.ones(1, *camera.size), backend="torch")[0]
        assert torch.allclose(op.coverage(), ones, atol=1e-4) and op.coverage() is op.coverage()  # kept
        assert 0.0 <= volume.fog_share(camera, backend="torch") <= 1.0


def test_an_operator_past_its_memory_budget_marches_instead(volume_and_camera):
    """A view whose entries would not fit (``max_bytes``) gets the volume's own render and splat: the same map."""
    volume, other = volume_and_camera
    g = torch.Generator().manual_seed(3)
    for camera in _cameras(volume, other):
        sparse = volume.operator(camera, min_weight=0.0, backend="torch")
        marching = volume.operator(camera, min_weight=0.0, backend="torch", max_bytes=0)
        assert isinstance(sparse, SparseOperator) and isinstance(marching, MarchingOperator)
        assert sparse.pixel.dtype == sparse.voxel.dtype == torch.int32  # 12 bytes an entry
        room = 2 * ENTRY_BYTES * len(sparse.weight)  # twice its entries: a grid estimates them from a few rays
        assert isinstance(volume.operator(camera, min_weight=0.0, backend="torch", max_bytes=room), SparseOperator)
        assert marching.shape == sparse.shape == volume.shape and marching.camera is camera
        values = torch.rand(2, *volume.shape, generator=g)
        pixels = torch.rand(2, *camera.size, generator=g)
        assert torch.allclose(marching.render(values), sparse.render(values), atol=1e-4)
        assert torch.allclose(marching.splat(pixels), sparse.splat(pixels), atol=1e-4)
        assert torch.allclose(marching.coverage(), sparse.coverage(), atol=1e-4)
        assert marching.coverage() is marching.coverage()


def test_surface_voxels_land_where_the_rendering_weight_is(volume_and_camera):
    volume, other = volume_and_camera
    for camera in _cameras(volume, other):
        for rule in LIFT_RULES:
            voxels = volume.surface_voxels(camera, rule, backend="torch")
            assert voxels.shape == (*camera.size, 3) and voxels.dtype == torch.int64
            hit = voxels[..., 0] >= 0
            assert hit.any()
            assert ((voxels[hit] >= 0) & (voxels[hit] < torch.tensor(volume.shape))).all()
            assert (voxels[~hit] == -1).all()
        # the weight rule: splatting one pixel's ray, its lifted voxel carries the most weight of its ray
        voxels = volume.surface_voxels(camera, "weight", backend="torch")
        v, u = (int(i) for i in torch.nonzero(voxels[..., 0] >= 0)[len(torch.nonzero(voxels[..., 0] >= 0)) // 2])
        pixel = torch.zeros(1, *camera.size)
        pixel[0, v, u] = 1
        weight = volume.splat(camera, pixel, backend="torch")[0]
        assert weight[tuple(voxels[v, u])] >= 0.5 * float(weight.max())  # interpolation spreads a sample's weight


def _fog_before_a_wall(kind: str) -> tuple[Volume, Camera, torch.Tensor]:
    """A faint layer (each voxel α ≈ 0.2, together ≈ 0.6 of a ray) in front of an opaque wall, seen by the
    reference camera, and a mask of the fog's voxels."""
    if kind == "mpi":
        mpi = make_scene("occlusion", "tiny").gt_volume
        alpha = torch.zeros_like(mpi.alpha)
        alpha[4:8], alpha[-1] = 0.2, 1.0
        fog = torch.zeros(alpha.shape, dtype=torch.bool)
        fog[4:8] = True
        return MPI(alpha, mpi.color, mpi.depths, mpi.camera, mpi.offset), mpi.camera, fog
    grid, _ = _grid()
    z = grid.lo[2] + (np.arange(grid.shape[2]) + 0.5) * (grid.hi[2] - grid.lo[2]) / grid.shape[2]
    fog = torch.from_numpy(np.broadcast_to((z > -0.45) & (z < 0.0), grid.shape).copy())
    step = (grid.hi[2] - grid.lo[2]) / grid.shape[2]
    density = torch.zeros(grid.shape)
    density[fog] = -np.log(1 - 0.2) / step  # α ≈ 0.2 per voxel crossed along z
    density[..., -3:] = 200.0
    return Grid(density, grid.color, grid.lo, grid.hi, grid.camera, background=grid.background), grid.camera, fog


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_median_lift_stays_in_a_faint_layer_the_largest_weight_passes(kind):
    # the wall's one voxel carries the largest single weight (≈ 0.4 against ≈ 0.2), the layer most of the ray's
    volume, camera, fog = _fog_before_a_wall(kind)
    centre = tuple(s // 2 for s in camera.size)
    by_rule = {rule: volume.surface_voxels(camera, rule, backend="torch")[centre] for rule in ("median", "weight")}
    assert bool(fog[tuple(by_rule["median"])])
    assert not bool(fog[tuple(by_rule["weight"])])


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_background_strokes_label_the_faint_voxels_their_pixels_show(kind):
    """A background stroke over a faint layer in front of a wall: its lifted voxels are the wall's; with a share,
    also the layer's voxels that carry that share of the stroke's pixels (they render into a background pixel).
    A foreground voxel is never made background."""
    from nvos.scribbles import Scribbles
    from nvos.select import lift

    volume, camera, fog = _fog_before_a_wall(kind)
    h, w = camera.size
    positive, negative = np.zeros((h, w), bool), np.zeros((h, w), bool)
    positive[h // 4, 3 * w // 4] = True
    negative[h // 2, w // 4 : w // 2] = True
    scribbles = Scribbles(positive, negative)
    plain = lift(volume, scribbles, camera, backend="torch")
    rays = lift(volume, scribbles, camera, background_share=0.05, backend="torch")
    in_fog = lambda voxels: int(fog[tuple(voxels.T)].sum())  # noqa: E731
    assert in_fog(plain.background) <= 1 and in_fog(rays.background) >= negative.sum()  # (a grid's tap may be fog)
    assert torch.equal(plain.foreground, rays.foreground)
    keys = lambda v: set(map(tuple, v.tolist()))  # noqa: E731
    assert keys(plain.background) <= keys(rays.background) and not keys(rays.background) & keys(rays.foreground)
    # the stroke's own rays only: rendered back into the camera, the added voxels show on the stroke, not far off it
    added = torch.zeros((1, *volume.shape))
    added[(0, *rays.background.T)] = 1.0
    shown, _ = volume.render(camera, added, backend="torch")
    assert float(shown[0, h // 2, w // 4 : w // 2].mean()) > 0.2
    assert float(shown[0, : h // 2 - 3].max()) < 0.05 and float(shown[0, h // 2 + 4 :].max()) < 0.05
    # by volume (the default): the rays in an MPI, whose reference pixels are voxel columns; not in a grid
    from nvos.select import SelectConfig, background_share

    assert background_share(SelectConfig(), volume) == (0.0 if kind == "grid" else 0.2)
    # strokes on another view lift as before (a fitted MPI can render a far view's background with the object)
    other = Camera(camera.K, camera.R, camera.t + np.array([0.01, 0.0, 0.0]), camera.width, camera.height)
    assert not volume.is_reference(other)
    assert torch.equal(lift(volume, scribbles, other, background_share=0.05, backend="torch").background,
                       lift(volume, scribbles, other, backend="torch").background)


def test_in_front_keeps_the_hit_and_adds_only_voxels_towards_the_camera(volume_and_camera):
    volume, _ = volume_and_camera
    camera = volume.camera
    voxels = volume.surface_voxels(camera, "first-surface", backend="torch")
    hit = torch.zeros(volume.shape, dtype=torch.bool)
    picked = voxels[voxels[..., 0] >= 0][::7]
    hit[tuple(picked.T)] = True
    front = volume.in_front(camera, hit)
    assert front.shape == hit.shape and bool(front[hit].all())
    # the added voxels are nearer the camera than the hit voxel of their pixel
    points = volume.world_points(torch.nonzero(front & ~hit).numpy().astype(np.float64))
    nearest_hit = volume.world_points(picked.numpy().astype(np.float64))
    assert camera.to_camera(points)[:, 2].min() < camera.to_camera(nearest_hit)[:, 2].max()


def test_geometry_is_consistent(volume_and_camera):
    volume, _ = volume_and_camera
    index = torch.tensor([[0, 0, 0], [n - 1 for n in volume.shape]])
    p = volume.normalised_positions(index)
    assert torch.allclose(p, torch.tensor([[0.0, 0, 0], [1, 1, 1]]))
    for axis, (length, coords) in enumerate(zip(volume.edge_lengths(), volume.axis_coordinates(), strict=True)):
        full = list(volume.shape)
        full[axis] -= 1
        assert torch.broadcast_shapes(length.shape, tuple(full)) == tuple(full)
        assert (length > 0).all()
        assert coords.shape == (volume.shape[axis],) and (torch.diff(coords) > 0).all()
    # the pixel a voxel is lifted from lies within the voxel's footprint in that camera (its cell's corners)
    voxels = volume.surface_voxels(volume.camera, "weight", backend="torch")
    hits = torch.nonzero(voxels[..., 0] >= 0)
    corners = np.array([[a, b, c] for a in (-0.5, 0.5) for b in (-0.5, 0.5) for c in (-0.5, 0.5)])
    for v, u in hits[:: max(1, len(hits) // 25)].tolist():
        cell = volume.world_points(voxels[v, u].numpy().astype(np.float64) + corners)
        pix, z = volume.camera.project(cell)
        assert (z > 0).all()
        assert (pix.min(0) - 0.51 <= [u, v]).all() and ([u, v] <= pix.max(0) + 0.51).all()


def test_voxel_depths_are_the_voxel_centres_depths_in_any_camera(volume_and_camera):
    volume, other = volume_and_camera
    g = np.random.default_rng(0)
    index = np.stack([g.integers(0, n, 40) for n in volume.shape], 1)
    for camera in _cameras(volume, other):
        depths = volume.voxel_depths(camera).expand(volume.shape)
        assert depths.dtype == torch.float32 and depths.shape == volume.shape
        want = camera.to_camera(volume.world_points(index))[:, 2]
        np.testing.assert_allclose(depths[tuple(torch.from_numpy(index).T)].numpy(), want, rtol=1e-5)


def test_camera_path_looks_at_the_volume(volume_and_camera):
    volume, _ = volume_and_camera
    path = volume.camera_path(5)
    assert len(path) == 5 and all(c.size == volume.camera.size for c in path)
    centre = volume.world_points(np.array([[(n - 1) / 2 for n in volume.shape]]))
    for camera in path:
        pix, z = camera.project(centre)
        assert z[0] > 0 and 0 <= pix[0, 0] < camera.width and 0 <= pix[0, 1] < camera.height
    with pytest.raises(ValueError, match="n >= 1"):
        volume.camera_path(0)


def test_files_and_arrays_round_trip(volume_and_camera, tmp_path):
    volume, other = volume_and_camera
    back = type(volume).load(volume.save(tmp_path / "v.npz"))
    again = volume_from_arrays(volume.arrays(), "arrays", "cpu")
    for v in (back, again):
        assert type(v) is type(volume) and v.shape == volume.shape and v.kind == volume.kind
        assert torch.equal(v.alpha, volume.alpha) and torch.equal(v.color, volume.color)
        assert torch.allclose(v.render(other, backend="torch")[0], volume.render(other, backend="torch")[0])
    half = volume.with_alpha(volume.alpha * 0.5)
    assert type(half) is type(volume) and torch.equal(half.color, volume.color)
    assert torch.allclose(half.alpha, volume.alpha * 0.5)
    assert volume.to("cpu").shape == volume.shape


def test_unknown_or_incomplete_arrays_are_clear_errors(volume_and_camera, tmp_path):
    volume, _ = volume_and_camera
    arrays = volume.arrays()
    with pytest.raises(ValueError, match="unknown volume kind 'cloud'"):
        volume_from_arrays({**arrays, "volume": np.array("cloud")}, "f.npz", "cpu")
    with pytest.raises(ValueError, match="f.npz.*missing"):
        volume_from_arrays({"volume": arrays["volume"]}, "f.npz", "cpu")
    path = volume.save(tmp_path / "v.npz")
    with pytest.raises(ValueError, match="not an nvos-selection file"):
        load_npz(path, "nvos-selection", [])

