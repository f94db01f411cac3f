"""v_MVS: the cost volume and the sampled features against a direct (slow) torch computation."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nvos import mvs as mvs_module
from nvos import networks
from nvos.features import VoxelFeatures
from nvos.mvs import MVSConfig, MVSVolume, cost_volume, features_with_mvs, mvs_grid, mvs_volume, source_views
from nvos.networks import MVSNetwork, load_mvs_network
from nvos.synthetic import make_scene

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = Path(os.environ.get("NVOS_DATA", REPO.parent / "shared" / "data")) / "weights" / "mvsnerf-v0.tar"

pytestmark = pytest.mark.family("homography")


@pytest.fixture(scope="module")
def scene():
    return make_scene("occlusion", "tiny", 0)


@pytest.fixture(scope="module")
def network():
    """The checkpoint when present, else a seeded random network (same architecture, same maths)."""
    if WEIGHTS.is_file():
        return load_mvs_network(WEIGHTS)
    torch.manual_seed(0)
    net = MVSNetwork()
    for m in net.modules():
        if isinstance(m, networks.ActivatedBatchNorm):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 2)
    return net.eval().requires_grad_(False)


def slow_cost_volume(net, images, cameras, mpi, planes_depths, grid_hw):
    """MVSNeRF's cost volume written out point by point: unproject every MVS-grid pixel at every
    depth from the reference camera (grid pixel (i, j) = MPI pixel (4i, 4j) = reference pixel
    (4i − offset, 4j − offset)), project into each view, sample its feature map (feature pixel k =
    image pixel 4k) with grid_sample, and take the variance over the views seen there."""
    mean = torch.tensor(mvs_module.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(mvs_module.IMAGENET_STD).view(1, 3, 1, 1)
    x = (torch.from_numpy(np.asarray(images)).float().permute(0, 3, 1, 2) - mean) / std
    with torch.no_grad():
        feats = net.feature(x)
    hf, wf = feats.shape[-2:]
    small = F.interpolate(x, (hf, wf), mode="bilinear", align_corners=False)
    h, w = grid_hw
    j, i = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([4 * i.ravel() - mpi.offset, 4 * j.ravel() - mpi.offset], 1)
    ref = mpi.camera
    out = torch.zeros(41, len(planes_depths), h, w)
    for d, z in enumerate(planes_depths):
        world = ref.unproject(pix, np.full(len(pix), z))
        s1, s2 = torch.zeros(32, h, w), torch.zeros(32, h, w)
        count = torch.ones(h, w)
        for v, cam in enumerate(cameras):
            uv, depth = cam.project(world)
            fx, fy = uv[:, 0] / 4, uv[:, 1] / 4
            valid = torch.from_numpy(((depth > 0) & (fx >= 0) & (fx <= wf - 1) & (fy >= 0) & (fy <= hf - 1))
                                     .reshape(h, w))
            g = torch.from_numpy(np.stack([fx / (wf - 1) * 2 - 1, fy / (hf - 1) * 2 - 1], -1)).float()
            g = g.view(1, h, w, 2)
            wfeat = F.grid_sample(feats[v : v + 1], g, align_corners=True, padding_mode="zeros")[0] * valid
            wrgb = F.grid_sample(small[v : v + 1], g, align_corners=True, padding_mode="zeros")[0] * valid
            out[3 * v : 3 * v + 3, d] = wrgb
            s1 += wfeat
            s2 += wfeat**2
            if v > 0:
                count += valid
        out[9:, d] = s2 / count - (s1 / count) ** 2
    return out


def test_source_views_are_reference_then_nearest(scene):
    idx = source_views(scene.cameras, scene.reference, 2)
    c = np.array([cam.center for cam in scene.cameras])
    dist = np.linalg.norm(c - c[scene.reference], axis=1)
    assert idx[0] == scene.reference and len(set(idx)) == 3
    assert max(dist[idx[1:]]) <= min(np.delete(dist, idx))
    with pytest.raises(ValueError, match="source views"):
        source_views(scene.cameras, 0, len(scene.cameras))


def test_grid_covers_every_mpi_voxel(scene):
    mpi = scene.gt_volume
    grid = mvs_grid(mpi)
    d, h, w = grid.shape
    assert d == mpi.shape[0] and h % 8 == 0 and w % 8 == 0
    # trilinear sampling at the last MPI row / column needs the grid row / column after it
    assert (mpi.shape[1] - 1) // 4 + 1 <= h - 1 and (mpi.shape[2] - 1) // 4 + 1 <= w - 1
    re = mvs_grid(mpi, planes=16)
    assert re.shape[0] == 16 and re.plane_of_mpi[0] == 0 and abs(re.plane_of_mpi[-1] - 15) < 1e-9
    assert (np.diff(re.plane_of_mpi) > 0).all()


def test_cost_volume_matches_slow_computation(scene, network, backend):
    mpi = scene.gt_volume
    idx = source_views(scene.cameras, scene.reference, 2)
    grid = mvs_grid(mpi)
    fast = cost_volume(network, scene.images[idx], [scene.cameras[i] for i in idx], grid, plane_chunk=7,
                       backend=backend)
    slow = slow_cost_volume(network, scene.images[idx], [scene.cameras[i] for i in idx], mpi, grid.depths,
                            grid.shape[1:])
    assert fast.shape == (41, 24, *grid.shape[1:])
    # float32 bilinear weights computed from homographies vs from unproject/project: measured worst 2e-5 (2 cores).
    torch.testing.assert_close(fast[:, : grid.shape[0]], slow, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("planes", [None, 16])
def test_v_mvs_at_voxels_equals_grid_sample_of_slow_volume(scene, network, planes, backend):
    mpi = scene.gt_volume
    vol = mvs_volume(mpi, scene.images, scene.cameras, scene.reference, network, planes=planes, backend=backend)
    grid = vol.grid
    slow = slow_cost_volume(network, scene.images[vol.info["views"]], [scene.cameras[i] for i in vol.info["views"]],
                            mpi, grid.depths, grid.shape[1:])
    pad = (-grid.shape[0]) % 8
    with torch.no_grad():
        slow_out = network.cost_reg_2(F.pad(slow, (0, 0, 0, 0, 0, pad)).unsqueeze(0))[:, :, : grid.shape[0]]
    d, h, w = mpi.shape
    gen = torch.Generator().manual_seed(1)
    index = torch.stack([torch.randint(0, n, (200,), generator=gen) for n in (d, h, w)], 1)
    index = torch.cat([index, torch.tensor([[0, 0, 0], [d - 1, h - 1, w - 1], [d // 2, h - 1, 0]])])
    got = vol(index)
    dg, hg, wg = grid.shape
    z = torch.as_tensor(grid.plane_of_mpi, dtype=torch.float32)[index[:, 0]]
    g = torch.stack([index[:, 2] / 4 / (wg - 1), index[:, 1] / 4 / (hg - 1), z / max(dg - 1, 1)], 1).float() * 2 - 1
    want = F.grid_sample(slow_out, g.view(1, 1, 1, -1, 3), align_corners=True)[0, :, 0, 0].T
    assert got.shape == (len(index), 8) and torch.isfinite(got).all()
    # Inherits the cost-volume difference through the U-Net: measured worst 1e-4 (2 cores).
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-3)


def test_sampler_is_trilinear_grid_sample():
    torch.manual_seed(0)
    from nvos.camera import Camera
    from nvos.mvs import MVSGrid

    grid = MVSGrid(Camera(np.eye(3), np.eye(3), np.zeros(3), 16, 8), np.linspace(1, 2, 6), np.linspace(0, 5, 11))
    volume = torch.randn(3, 6, 8, 16)
    vol = MVSVolume(volume, grid)
    index = torch.stack([torch.randint(0, 11, (300,)), torch.randint(0, 29, (300,)), torch.randint(0, 61, (300,))], 1)
    z = torch.as_tensor(grid.plane_of_mpi, dtype=torch.float32)[index[:, 0]]
    g = torch.stack([index[:, 2] / 4 / 15, index[:, 1] / 4 / 7, z / 5], 1).float() * 2 - 1
    want = F.grid_sample(volume[None], g.view(1, 1, 1, -1, 3), align_corners=True)[0, :, 0, 0].T
    torch.testing.assert_close(vol(index), want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="MVS volume must be"):
        MVSVolume(torch.zeros(3, 5, 8, 16), grid)


def test_voxel_features_take_the_sampler(scene, network):
    mpi = scene.gt_volume
    vol = mvs_volume(mpi, scene.images, scene.cameras, scene.reference, network, backend="torch")
    feats = VoxelFeatures(mpi, ("mvs", "ibr", "xyz"), vol)
    index = torch.tensor([[3, 10, 20], [20, 40, 5]])
    x = feats.at(index)
    assert x.shape == (2, feats.dim) and feats.dim == 8 + 4 + (2 * 6 + 4 * 6)  # mvs + ibr + xyz (an MPI's 6 / 6)
    torch.testing.assert_close(x[:, :8], vol(index))


def test_features_with_mvs_drops_it_without_weights_and_says_so_once(scene, monkeypatch, tmp_path, caplog):
    monkeypatch.delenv(networks.ENV_VAR, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(mvs_module, "_warned_missing", False)
    mpi = scene.gt_volume
    args = (MVSConfig(), mpi, scene.images, scene.cameras, scene.reference)
    with caplog.at_level(logging.WARNING, logger="nvos.mvs"):
        used, vol, info = features_with_mvs("mvs,ibr,xyz", *args)
        used2, _, _ = features_with_mvs("xyz,mvs", *args)
    assert (used, vol, used2) == ("ibr,xyz", None, "xyz")
    assert "dropped" in info["mvs"]
    assert sum("no MVSNeRF weights" in r.message for r in caplog.records) == 1
    assert features_with_mvs("ibr", *args) == ("ibr", None, {})
    with pytest.raises(FileNotFoundError, match="needs the MVSNeRF weights"):
        features_with_mvs("mvs", *args)
    with pytest.raises(FileNotFoundError, match="missing.tar"):
        features_with_mvs("mvs,ibr", MVSConfig(mvs_weights=str(tmp_path / "missing.tar")), *args[1:])


@pytest.mark.skipif(not WEIGHTS.is_file(), reason=f"MVSNeRF checkpoint not found at {WEIGHTS}")
def test_features_with_mvs_builds_the_volume(scene):
    used, vol, info = features_with_mvs("ibr,mvs", MVSConfig(mvs_weights=str(WEIGHTS)), scene.gt_volume, scene.images,
                                        scene.cameras, scene.reference, backend="torch")
    assert used == "mvs,ibr" and isinstance(vol, MVSVolume)
    assert info["mvs"]["weights"] == str(WEIGHTS) and info["mvs"]["views"][0] == scene.reference


@pytest.mark.skipif(not WEIGHTS.is_file(), reason=f"MVSNeRF checkpoint not found at {WEIGHTS}")
def test_demo_cli_with_mvs_records_the_features(tmp_path):
    from nvos.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--size", "tiny", "--no-progress", "--max-steps", "30",
                 "--no-postprocess", "--features", "mvs,ibr,xyz", "--mvs-weights", str(WEIGHTS),
                 "--backend", "torch"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["features"] == ["mvs", "ibr", "xyz"] and metrics["mvs"]["channels"] == 8
