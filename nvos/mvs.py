"""``v_MVS``: MVSNeRF's multi-view cost-volume features on the MPI grid.

1. The reference view and its ``views`` nearest views (by camera centre) are normalised as
   MVSNeRF's inputs are (ImageNet mean / std, on RGB in [0, 1]) and encoded by
   :class:`nvos.networks.FeatureNet` into 32-channel maps at 1/4 resolution.
2. The cost volume lives on the *MVS grid*: the MPI's planes (or ``planes`` planes uniform in
   disparity between the same bounds), each sampled at 1/4 of the MPI's pixel resolution, margin
   included. Per voxel: the variance of the 32 features over the views (the fused
   ``nvos_kernels.warp_mean_var``) and the 3 views' RGB (at feature resolution) warped there —
   9 + 32 = 41 channels in MVSNeRF's order ``[rgb_ref, rgb_src1, rgb_src2, variance]``.
3. :class:`nvos.networks.CostRegNet` turns it into 8 channels, kept at that low resolution
   (:class:`MVSVolume`, 0.6 GB for a paper-size MPI), and sampled trilinearly at any MPI voxel on
   demand, so the full-resolution feature volume never exists.

Convention:
    MVS-grid pixel ``(i, j)`` (column, row) sits on MPI pixel ``(4i, 4j)``: its camera is the
    MPI's padded reference camera with ``K`` scaled by ``diag(1/4, 1/4, 1)``, the same mapping as
    the encoder's (feature pixel k on image pixel 4k) and MVSNeRF's (``intrinsic[:2] / 4``).
    Homographies map MVS-grid pixels to source feature pixels
    (``nvos.camera.plane_homography``). MPI voxel ``(d, y, x)`` samples the grid at
    ``(x/4, y/4, z_d)``, ``z_d`` the fractional cost-volume plane of MPI plane ``d``'s disparity.

Like MVSNeRF, the variance at a voxel is taken over the views whose sample is inside their image,
the reference counted always (``count = 1 + Σ_src valid``), with samples outside contributing
zero; the MVS grid extends past the MPI by at most one row / column plus the padding to multiples
of 8 that the U-Net needs (the planes axis is zero-padded instead).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

import nvos_kernels as nk

from .camera import Camera, nearest_views, plane_homography
from .config import option
from .features import parse_features
from .networks import FEATURE_STRIDE, MVS_CHANNELS, VOLUME_MULTIPLE, MVSNetwork, load_mvs_network, resolve_weights
from .volumes import MPI, Volume, disparity_depths

log = logging.getLogger(__name__)

#: MVSNeRF's input normalisation (torchvision's ImageNet statistics) of RGB in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class MVSConfig:
    """How ``v_MVS`` is built (each field is also a CLI option)."""

    mvs_weights: str | None = option(
        None, "MVSNeRF checkpoint for the 'mvs' feature (default: $NVOS_MVS_WEIGHTS, else "
              "~/.cache/nvos/mvsnerf-v0.tar; with none found 'mvs' is dropped, with a warning)")
    mvs_views: int = option(2, "v_MVS: source views beside the reference, nearest by camera centre (paper: 2)")
    mvs_planes: int = option(0, "v_MVS: cost-volume planes, uniform in disparity (0: the MPI's own planes)")
    mvs_plane_chunk: int = option(16, "v_MVS: planes warped per step while building the cost volume (memory)")


def normalise_images(images: np.ndarray | torch.Tensor, device: str | torch.device = "cpu") -> torch.Tensor:
    """(N, H, W, 3) RGB in [0, 1] -> (N, 3, H, W) float32 normalised as MVSNeRF's inputs."""
    x = torch.as_tensor(np.asarray(images), dtype=torch.float32, device=device).permute(0, 3, 1, 2)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


def scaled_camera(camera: Camera, width: int, height: int, factor: float = 1 / FEATURE_STRIDE) -> Camera:
    """``camera`` with ``K`` rows 0-1 scaled by ``factor`` (pixel k -> k·factor: no half-pixel shift)."""
    S = np.diag([factor, factor, 1.0])
    return Camera(S @ camera.K, camera.R, camera.t, width, height)


def _ceil_to(n: int, k: int) -> int:
    return -(-n // k) * k


@dataclass
class MVSGrid:
    """Geometry of the cost volume: its camera, plane depths, size and where MPI planes fall."""

    camera: Camera  # MVS-grid pixels (the MPI's padded camera at 1/4 scale)
    depths: np.ndarray  # (D_mvs,) plane depths
    plane_of_mpi: np.ndarray  # (D,) fractional cost-volume plane of each MPI plane

    @property
    def shape(self) -> tuple[int, int, int]:
        """(D_mvs, h, w) of the cost volume before the planes axis is padded."""
        return len(self.depths), self.camera.height, self.camera.width


def mvs_grid(mpi: MPI, planes: int | None = None) -> MVSGrid:
    """The MVS grid of an MPI: 1/4 of its pixels (plus a border, up to multiples of 8), its planes or ``planes``."""
    _, hp, wp = mpi.shape
    # Row (H'−1)/4 must lie inside the grid for trilinear sampling: floor((H'−1)/4) + 2 rows at least.
    h = _ceil_to((hp - 1) // FEATURE_STRIDE + 2, VOLUME_MULTIPLE)
    w = _ceil_to((wp - 1) // FEATURE_STRIDE + 2, VOLUME_MULTIPLE)
    cam = scaled_camera(mpi.plane_camera, w, h)
    if not planes or planes == len(mpi.depths):
        depths = mpi.depths.copy()
        plane_of_mpi = np.arange(len(depths), dtype=np.float64)
    else:
        depths = disparity_depths(mpi.depths[0], mpi.depths[-1], planes)
        # np.interp needs increasing abscissae: negated disparity grows with the plane index.
        plane_of_mpi = np.interp(-1.0 / mpi.depths, -1.0 / depths, np.arange(planes, dtype=np.float64))
    return MVSGrid(cam, depths, plane_of_mpi)


def source_views(cameras: Sequence[Camera], reference: int, views: int = 2) -> list[int]:
    """``[reference, nearest, second nearest, …]``: the views ``v_MVS`` uses (by camera centre)."""
    if views < 1 or views > len(cameras) - 1:
        raise ValueError(f"v_MVS needs 1 <= views <= {len(cameras) - 1} source views, got {views}")
    return [reference, *nearest_views(list(cameras), reference, views)]


@torch.inference_mode()
def cost_volume(network: MVSNetwork, images: np.ndarray | torch.Tensor, cameras: Sequence[Camera],
                grid: MVSGrid, *, plane_chunk: int = 16, backend: str | None = None,
                device: str | torch.device = "cpu") -> torch.Tensor:
    """MVSNeRF's 41-channel cost volume on ``grid`` from M views (the first is the reference).

    ``out[3m:3m+3] = warp(rgb_m)``, ``out[9:] = Σ_m w_m² / n − (Σ_m w_m / n)²`` with ``w_m`` the
    warped features of view m (zero outside its image), ``n = 1 + Σ_{m≥1} valid_m``.

    Args:
        network: the loaded MVSNeRF networks.
        images: (M, H, W, 3) RGB in [0, 1] of the views, reference first.
        cameras: their M cameras.
        grid: from :func:`mvs_grid`.
        plane_chunk: planes warped at once (bounds the temporaries).

    Returns:
        (41, D_mvs_padded, h, w) float32, planes beyond ``grid.shape[0]`` zero.
    """
    x = normalise_images(images, device)
    m = x.shape[0]
    if len(cameras) != m or m < 2:
        raise ValueError(f"cost_volume needs M >= 2 images and M cameras, got {m} images, {len(cameras)} cameras")
    if 3 * m + 32 != network.cost_reg_2.conv0.conv.in_channels:
        raise ValueError(f"the U-Net takes {network.cost_reg_2.conv0.conv.in_channels} channels = 3 views; got {m}")
    feats = network.feature(x).contiguous()  # (M, 32, hf, wf)
    hf, wf = feats.shape[-2:]
    # MVSNeRF resizes the normalised images to the feature size with this interpolation.
    small = torch.nn.functional.interpolate(x, (hf, wf), mode="bilinear", align_corners=False).contiguous()
    feat_cams = [scaled_camera(c, wf, hf) for c in cameras]
    H = torch.from_numpy(np.stack([plane_homography(grid.camera, c, grid.depths) for c in feat_cams]))
    H = H.to(device=device, dtype=torch.float32).contiguous()  # (M, D, 3, 3)
    d_planes, h, w = grid.shape
    out = torch.zeros((3 * m + 32, _ceil_to(d_planes, VOLUME_MULTIPLE), h, w), dtype=torch.float32, device=device)
    for d0 in range(0, d_planes, max(1, plane_chunk)):
        d1 = min(d_planes, d0 + max(1, plane_chunk))
        Hc = H[:, d0:d1].contiguous()
        count = torch.ones((d1 - d0, h, w), dtype=torch.float32, device=device)
        for v in range(m):
            rgb, valid = nk.warp_planes(small[v], Hc[v], (h, w), backend=backend)
            out[3 * v : 3 * v + 3, d0:d1] = rgb
            if v > 0:
                count += valid
        mean, var = nk.warp_mean_var(feats, Hc, (h, w), backend=backend)
        # From the mean/variance over all M views to those over the n views seen there.
        r = m / count
        var.add_(mean * mean).mul_(r)
        mean.mul_(r)
        out[3 * m :, d0:d1] = var.sub_(mean * mean).clamp_min_(0)
        del mean, var
    return out


class MVSVolume:
    """The 8-channel ``v_MVS`` volume at MVS-grid resolution, sampled trilinearly at MPI voxels.

    Call it with (N, 3) integer MPI indices (d, y, x) to get (N, 8) features
    (:class:`nvos.features.VoxelFeatures` accepts it in place of a dense volume).

    Attributes:
        volume: (8, D_mvs, h, w) float32 (a view of the channel-last storage).
        grid: its :class:`MVSGrid`.
        info: views used, shapes, timings.
    """

    def __init__(self, volume: torch.Tensor, grid: MVSGrid, info: dict[str, Any] | None = None):
        if volume.ndim != 4 or tuple(volume.shape[1:]) != grid.shape:
            raise ValueError(f"MVS volume must be (C, {', '.join(map(str, grid.shape))}), got {tuple(volume.shape)}")
        c, d, h, w = volume.shape
        # Stored channel-last, so that each trilinear corner is one row gather of C values.
        self._rows = volume.permute(1, 2, 3, 0).reshape(d * h * w, c).contiguous()
        self.volume = self._rows.view(d, h, w, c).permute(3, 0, 1, 2)  # (C, D, h, w) view, no copy
        self.grid = grid
        self.info = info or {}
        self._plane = torch.as_tensor(grid.plane_of_mpi, dtype=torch.float32, device=volume.device)

    @property
    def channels(self) -> int:
        return self.volume.shape[0]

    def coordinates(self, index: torch.Tensor) -> torch.Tensor:
        """(N, 3) MPI indices (d, y, x) -> (N, 3) MVS-grid coordinates (z, y, x), float32."""
        index = index.to(self.volume.device).long()
        z = self._plane[index[:, 0]]
        return torch.stack([z, index[:, 1].float() / FEATURE_STRIDE, index[:, 2].float() / FEATURE_STRIDE], dim=1)

    def __call__(self, index: torch.Tensor) -> torch.Tensor:
        """Trilinear samples (align-corners grid, clamped to the volume) at MPI voxels: (N, C) float32."""
        c, d, h, w = self.volume.shape
        p = self.coordinates(index)
        dims = torch.tensor([d - 1, h - 1, w - 1], dtype=p.dtype, device=p.device)
        p = torch.minimum(p.clamp_min(0), dims)
        p0 = p.floor().long()
        p0 = torch.minimum(p0, (dims.long() - 1).clamp_min(0))  # the upper corner stays inside
        f = p - p0.float()
        rows = self._rows
        out = torch.zeros((p.shape[0], c), dtype=torch.float32, device=p.device)
        for dz in (0, 1):
            wz = f[:, 0] if dz else 1 - f[:, 0]
            zi = (p0[:, 0] + dz).clamp_max(d - 1)
            for dy in (0, 1):
                wy = f[:, 1] if dy else 1 - f[:, 1]
                yi = (p0[:, 1] + dy).clamp_max(h - 1)
                for dx in (0, 1):
                    wx = f[:, 2] if dx else 1 - f[:, 2]
                    xi = (p0[:, 2] + dx).clamp_max(w - 1)
                    out.addcmul_(rows[(zi * h + yi) * w + xi], (wz * wy * wx).unsqueeze(1))
        return out


def mvs_volume(mpi: MPI, images: np.ndarray, cameras: Sequence[Camera], reference: int, network: MVSNetwork, *,
               views: int = 2, planes: int | None = None, plane_chunk: int = 16,
               backend: str | None = None) -> MVSVolume:
    """Build ``v_MVS`` for an MPI whose reference camera is ``cameras[reference]``.

    Args:
        mpi: the volume (its device is where everything runs).
        images: (N, H, W, 3) RGB in [0, 1] of the capture.
        cameras: the N cameras.
        reference: index of the MPI's reference view.
        network: from :func:`nvos.networks.load_mvs_network` (on the MPI's device).
        views: source views beside the reference (the U-Net of the checkpoint takes 2).
        planes: cost-volume planes (default: the MPI's).

    Returns:
        The :class:`MVSVolume`.
    """
    t0 = time.perf_counter()
    idx = source_views(cameras, reference, views)
    grid = mvs_grid(mpi, planes)
    device = mpi.device
    vol = cost_volume(network, np.asarray(images)[idx], [cameras[i] for i in idx], grid, plane_chunk=plane_chunk,
                      backend=backend, device=device)
    t1 = time.perf_counter()
    with torch.inference_mode():
        out = network.cost_reg_2(vol.unsqueeze(0))[0, :, : grid.shape[0]]
    del vol
    out = out.clone()  # leave inference mode's tensor flags behind; contiguous
    if out.device.type == "cuda":
        torch.cuda.synchronize(out.device)
    t2 = time.perf_counter()
    info = dict(views=idx, grid=list(grid.shape), channels=MVS_CHANNELS,
                timings={"cost_volume": t1 - t0, "unet": t2 - t1})
    return MVSVolume(out, grid, info)


_warned_missing = False


def features_with_mvs(features: str | Sequence[str], config: MVSConfig, mpi: Volume, images: np.ndarray,
                      cameras: Sequence[Camera], reference: int, *,
                      backend: str | None = None) -> tuple[str, MVSVolume | None, dict[str, Any]]:
    """Resolve the ``mvs`` feature for a selection: build ``v_MVS``, or drop it when no weights exist.

    Returns:
        (features actually used as ``"a,b"``, the volume or None, info for metrics files).

    Raises:
        FileNotFoundError / ValueError: weights given explicitly but missing or broken; ``mvs``
            asked for alone without weights, or for a volume other than an MPI (its cost volume lies on the
            MPI's planes).
    """
    global _warned_missing
    use = parse_features(features)
    if "mvs" not in use:
        return ",".join(use), None, {}
    if not isinstance(mpi, MPI):
        raise ValueError(f"feature 'mvs' is built on an MPI's planes; this volume is a {mpi.kind}: "
                         "select with --features ibr,xyz")
    path = resolve_weights(config.mvs_weights)
    if path is None:
        rest = [u for u in use if u != "mvs"]
        if not rest:
            raise FileNotFoundError("feature 'mvs' needs the MVSNeRF weights: pass --mvs-weights PATH or set "
                                    "$NVOS_MVS_WEIGHTS")
        if not _warned_missing:
            log.warning("nvos: no MVSNeRF weights found (--mvs-weights, $NVOS_MVS_WEIGHTS, "
                        "~/.cache/nvos/mvsnerf-v0.tar): selecting without v_MVS, features %s", ",".join(rest))
            _warned_missing = True
        return ",".join(rest), None, {"mvs": "dropped: no MVSNeRF weights found"}
    network = load_mvs_network(path, mpi.device)
    volume = mvs_volume(mpi, images, cameras, reference, network, views=config.mvs_views,
                        planes=config.mvs_planes or None, plane_chunk=config.mvs_plane_chunk, backend=backend)
    return ",".join(use), volume, {"mvs": {"weights": str(path), **volume.info}}
