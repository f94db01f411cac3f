"""Multiplane images (MPI): the scene volume nvos selects in.

Convention:
    ``D`` fronto-parallel planes in the reference camera at depths ``z_0 < … < z_{D-1}``
    (plane 0 nearest), uniform in disparity between the near and far bounds. Each plane is
    ``(H + 2·offset) × (W + 2·offset)`` pixels of the reference camera: MPI pixel ``(u', v')``
    is reference pixel ``(u' − offset, v' − offset)`` (:meth:`Camera.padded`). Per voxel:
    ``alpha`` (D, H', W') and colour coefficients ``color`` (C, D, H', W'), C = 3 for a base
    colour, more for view-dependent basis coefficients (NeX), the first 3 being the base colour.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import nvos_kernels as nk

from .camera import Camera, plane_homography
from .io_utils import atomic_write

FORMAT = "nvos-mpi"
FORMAT_VERSION = 1


def disparity_depths(near: float, far: float, planes: int) -> np.ndarray:
    """Plane depths uniform in disparity from ``near`` to ``far`` (both included), nearest first."""
    if not 0 < near < far or not np.isfinite(far):
        raise ValueError(f"depth bounds must satisfy 0 < near < far < inf, got near={near}, far={far}")
    if planes < 1:
        raise ValueError(f"planes must be >= 1, got {planes}")
    if planes == 1:
        return np.array([near], dtype=np.float64)
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, planes)


@dataclass
class MPI:
    """A multiplane image in a reference camera.

    Attributes:
        alpha: (D, H', W') opacity in [0, 1], float32.
        color: (C, D, H', W') colour coefficients (first 3: base RGB in [0, 1]).
        depths: (D,) plane depths, increasing.
        camera: the reference camera (its image size is H × W, without the margin).
        offset: margin in pixels on every side.
    """

    alpha: torch.Tensor
    color: torch.Tensor
    depths: np.ndarray
    camera: Camera
    offset: int = 0

    def __post_init__(self) -> None:
        self.depths = np.asarray(self.depths, dtype=np.float64).reshape(-1)
        if self.alpha.ndim != 3:
            raise ValueError(f"MPI alpha must be (D, H', W'), got {tuple(self.alpha.shape)}")
        d, h, w = self.shape
        if self.color.ndim != 4 or tuple(self.color.shape[1:]) != (d, h, w) or self.color.shape[0] < 3:
            raise ValueError(f"MPI color must be (C>=3, {d}, {h}, {w}), got {tuple(self.color.shape)}")
        if len(self.depths) != d or (np.diff(self.depths) <= 0).any() or (self.depths <= 0).any():
            raise ValueError(f"MPI depths must be {d} positive increasing values, got {self.depths.tolist()}")
        want = (self.camera.height + 2 * self.offset, self.camera.width + 2 * self.offset)
        if (h, w) != want:
            raise ValueError(
                f"MPI planes must be {want} for a {self.camera.size} camera with offset {self.offset}, got {(h, w)}"
            )

    @property
    def shape(self) -> tuple[int, int, int]:
        """(D, H', W')."""
        return tuple(self.alpha.shape)  # type: ignore[return-value]

    @property
    def device(self) -> torch.device:
        return self.alpha.device

    @property
    def plane_camera(self) -> Camera:
        """The reference camera with the margin: its pixels are MPI pixels."""
        return self.camera.padded(self.offset)

    def to(self, device: str | torch.device) -> MPI:
        return MPI(self.alpha.to(device), self.color.to(device), self.depths, self.camera, self.offset)

    def H_mpi_from_cam(self, camera: Camera) -> torch.Tensor:
        """(D, 3, 3) homographies from ``camera``'s pixels to MPI pixels, per plane."""
        H_cam_from_mpi = plane_homography(self.plane_camera, camera, self.depths)
        return torch.from_numpy(np.linalg.inv(H_cam_from_mpi)).to(self.alpha)

    def render(self, camera: Camera, values: torch.Tensor | None = None, alpha: torch.Tensor | None = None,
               *, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Composite per-voxel ``values`` (default: base colour) into ``camera``.

        Args:
            camera: any camera.
            values: (C, D, H', W'), default the base RGB.
            alpha: (D, H', W') opacity to composite with, default the MPI's.

        Returns:
            image (C, H, W) and opacity (H, W) of ``camera``.
        """
        values = self.color[:3] if values is None else values
        alpha = self.alpha if alpha is None else alpha
        if self.is_reference(camera):
            o = self.offset
            image, opacity = nk.composite(alpha, values, backend=backend)
            h, w = camera.size
            return image[:, o : o + h, o : o + w], opacity[o : o + h, o : o + w]
        return nk.composite(alpha, values, self.H_mpi_from_cam(camera), camera.size, backend=backend)

    def first_surface(self, camera: Camera, gamma: float = 0.01, *, backend: str | None = None) -> torch.Tensor:
        """(H, W) index of the first plane after which the transmittance is below gamma, or −1."""
        if self.is_reference(camera):
            o = self.offset
            h, w = camera.size
            return nk.first_surface(self.alpha, gamma, backend=backend)[o : o + h, o : o + w]
        return nk.first_surface(self.alpha, gamma, self.H_mpi_from_cam(camera), camera.size, backend=backend)

    def rendering_weights(self, camera: Camera, *, backend: str | None = None) -> torch.Tensor:
        """(D, H, W) rendering weight ``T_d α_d`` of every plane along ``camera``'s rays.

        From the transmittance of the MPI with an opaque plane appended (at the last plane's
        homography): ``T_d α_d = T_d − T_{d+1}``, exactly, for every plane including the last.
        """
        closed = torch.cat([self.alpha, torch.ones_like(self.alpha[:1])])
        if self.is_reference(camera):
            o = self.offset
            h, w = camera.size
            T = nk.transmittance(closed, backend=backend)[:, o : o + h, o : o + w]
        else:
            H = self.H_mpi_from_cam(camera)
            T = nk.transmittance(closed, torch.cat([H, H[-1:]]), camera.size, backend=backend)
        return T[:-1] - T[1:]

    def splat(self, camera: Camera, pixels: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
        """(C, D, H', W') per-pixel values ``pixels`` (C, H, W) of ``camera`` spread onto the voxels
        their rays render, each voxel receiving ``Σ_pixels T_d α_d · value`` (with the bilinear
        sampling weights): the adjoint of :meth:`render` in its values. Splatting ones gives each
        voxel's rendering weight in that view; a ratio of two splats is a weighted vote.
        """
        pixels = pixels.to(self.alpha)
        if self.is_reference(camera):
            o = self.offset
            h, w = camera.size
            out = self.alpha.new_zeros((pixels.shape[0], *self.shape))
            weights = self.rendering_weights(camera, backend=backend)
            out[:, :, o : o + h, o : o + w] = weights.unsqueeze(0) * pixels.unsqueeze(1)
            return out
        values = self.alpha.new_zeros((pixels.shape[0], *self.shape), requires_grad=True)
        with torch.enable_grad():
            image, _ = self.render(camera, values, backend=backend)
            (grad,) = torch.autograd.grad(image, values, grad_outputs=pixels)
        return grad

    def operator(self, camera: Camera, min_weight: float = 1e-5, *, backend: str | None = None) -> RenderingOperator:
        """:meth:`render` and :meth:`splat` into ``camera`` as one sparse linear map, built once and reused
        (a view's rendering weights do not depend on what is rendered): see :class:`RenderingOperator`.
        Plane samples of rendering weight ``≤ min_weight`` are left out."""
        weights = self.rendering_weights(camera, backend=backend)  # (D, H, W)
        _, h, w = weights.shape
        _, hp, wp = self.shape
        plane, v, u = torch.nonzero(weights > min_weight, as_tuple=True)
        weight, pixel = weights[plane, v, u], v * w + u
        if self.is_reference(camera):  # the reference rays run along the plane axis: one voxel per sample
            voxel = (plane * hp + v + self.offset) * wp + u + self.offset
            return RenderingOperator(camera, self.shape, pixel, voxel, weight)
        H = self.H_mpi_from_cam(camera).double()[plane]  # (N, 3, 3)
        p = H @ torch.stack([u.double(), v.double(), torch.ones_like(u, dtype=torch.float64)], 1).unsqueeze(-1)
        z = p[:, 2, 0]
        x, y = p[:, 0, 0] / z, p[:, 1, 0] / z
        # Valid samples only, as the composite samples: 0 <= x <= W'-1, 0 <= y <= H'-1, in front of the camera.
        valid = (z > 0) & (x >= 0) & (x <= wp - 1) & (y >= 0) & (y <= hp - 1)
        plane, pixel, weight, x, y = plane[valid], pixel[valid], weight[valid], x[valid], y[valid]
        x0, y0 = x.floor().long(), y.floor().long()
        fx, fy = (x - x0).to(weight.dtype), (y - y0).to(weight.dtype)
        pixels, voxels, weights_ = [], [], []
        for dy, dx, b in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
            keep = (y0 + dy < hp) & (x0 + dx < wp) & (b * weight > min_weight)  # neighbours outside: zero
            pixels.append(pixel[keep])
            voxels.append((plane[keep] * hp + y0[keep] + dy) * wp + x0[keep] + dx)
            weights_.append((b * weight)[keep])
        return RenderingOperator(camera, self.shape, torch.cat(pixels), torch.cat(voxels), torch.cat(weights_))

    def fog_share(self, camera: Camera, below: float = 0.1, *, backend: str | None = None) -> float:
        """Share of ``camera``'s rendering weight carried by voxels with α < ``below``: near 0 for a
        volume of crisp surfaces, large for a fitted "fog" that mixes many faint voxels per ray (the
        voxels that carry a selection's label into views where it does not belong)."""
        seen = self.splat(camera, torch.ones(1, *camera.size), backend=backend)[0]
        total = float(seen.sum())
        return float(seen[self.alpha < below].sum()) / total if total > 0 else 0.0

    def is_reference(self, camera: Camera) -> bool:
        """Whether ``camera`` is the MPI's reference camera (its rays run along the plane axis)."""
        return self.camera.same_as(camera)

    def voxel_points(self, planes: slice = slice(None)) -> np.ndarray:
        """World coordinates of voxel centres, (D, H', W', 3) for the chosen planes."""
        cam = self.plane_camera
        d = self.depths[planes]
        v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
        pix = np.stack([u.ravel(), v.ravel()], axis=1)
        pts = [cam.unproject(pix, np.full(len(pix), z)) for z in d]
        return np.stack(pts).reshape(len(d), cam.height, cam.width, 3)

    # ---------------------------------------------------------------- files

    def save(self, path: str | os.PathLike) -> Path:
        """Write the MPI as an ``.npz`` (no pickle), atomically."""
        return save_npz(path, dict(format=np.array(FORMAT), version=np.array(FORMAT_VERSION), **self.arrays()))

    def arrays(self) -> dict[str, np.ndarray]:
        """The volume and its geometry as numpy arrays, as MPI and selection files store them
        (read back by :func:`mpi_from_arrays`)."""
        c = self.camera
        return dict(alpha=self.alpha.detach().cpu().numpy().astype(np.float32),
                    color=self.color.detach().cpu().numpy().astype(np.float32),
                    depths=self.depths, K=c.K, R=c.R, t=c.t, image_size=np.array([c.height, c.width]),
                    offset=np.array(self.offset))

    @staticmethod
    def load(path: str | os.PathLike, device: str | torch.device = "cpu") -> MPI:
        """Read an MPI written by :meth:`save`; a wrong or corrupt file is a clear error."""
        f = load_npz(path, FORMAT, ["alpha", "color", "depths", "K", "R", "t", "image_size", "offset"])
        return mpi_from_arrays(f, path, device)


@dataclass
class RenderingOperator:
    """Rendering into one camera as a sparse linear map of the per-voxel values.

    ``render(m)[p] = Σ_k weight_k · m[voxel_k]`` over the entries ``k`` of pixel ``p``, each entry a
    plane sample's rendering weight ``T_d α_d`` times its bilinear coefficient on one of the four
    voxels around the sample: :meth:`MPI.render` of values with the MPI's own alpha, as a matrix.
    :meth:`splat` is its transpose (:meth:`MPI.splat`). Entries below ``min_weight`` (of
    :meth:`MPI.operator`) are dropped, so both agree with the composite to that tolerance per plane
    sample. Built once per camera, the pair costs two ``index_add_`` over the entries, where the
    composite's forward and backward each march every plane of every pixel.

    Attributes:
        camera: the camera it renders into.
        shape: (D, H', W') of the MPI.
        pixel, voxel: (N,) int64 flat pixel index into the (H, W) image, flat voxel index into the grid.
        weight: (N,) float rendering weight × bilinear coefficient.
    """

    camera: Camera
    shape: tuple[int, int, int]
    pixel: torch.Tensor
    voxel: torch.Tensor
    weight: torch.Tensor

    def render(self, values: torch.Tensor) -> torch.Tensor:
        """(C, H, W) image of per-voxel ``values`` (C, D, H', W')."""
        c = values.shape[0]
        flat = values.reshape(c, -1).to(self.weight)
        out = self.weight.new_zeros((c, self.camera.height * self.camera.width))
        out.index_add_(1, self.pixel, flat[:, self.voxel] * self.weight)
        return out.view(c, *self.camera.size)

    def splat(self, pixels: torch.Tensor) -> torch.Tensor:
        """(C, D, H', W'): per-pixel values ``pixels`` (C, H, W) spread onto the voxels (the transpose)."""
        c = pixels.shape[0]
        flat = pixels.reshape(c, -1).to(self.weight)
        out = self.weight.new_zeros((c, int(np.prod(self.shape))))
        out.index_add_(1, self.voxel, flat[:, self.pixel] * self.weight)
        return out.view(c, *self.shape)


def mpi_from_arrays(f: dict[str, np.ndarray], path: str | os.PathLike, device) -> MPI:
    """Build an MPI from the arrays of an nvos file, naming the file in any error."""
    try:
        h, w = (int(v) for v in f["image_size"])
        camera = Camera(f["K"], f["R"], f["t"], w, h)
        alpha, color = f["alpha"].astype(np.float32), f["color"].astype(np.float32)
        if not (np.isfinite(alpha).all() and np.isfinite(color).all()):
            raise ValueError("alpha/color hold non-finite values")
        return MPI(torch.from_numpy(alpha).to(device), torch.from_numpy(color).to(device), f["depths"], camera,
                   int(f["offset"]))
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a valid nvos MPI: {e}") from None


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """``np.savez_compressed``, atomically (never a half-written file at ``path``)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    return atomic_write(path, write)


def load_npz(path: str | os.PathLike, kind: str, keys: list[str]) -> dict[str, np.ndarray]:
    """Read an nvos ``.npz`` of the given kind without pickle; clear errors for wrong files."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (expected an {kind} .npz)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        # np.load raises ValueError for anything that would need pickle: refuse it as corrupt.
        raise ValueError(f"{path}: corrupt or unreadable {kind} file ({e})") from None
    if "format" not in arrays or str(arrays["format"]) != kind:
        tag = arrays.get("format")
        raise ValueError(f"{path}: not an {kind} file (format tag {None if tag is None else str(tag)!r})")
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(f"{path}: {kind} file lacks arrays {missing}")
    return arrays
