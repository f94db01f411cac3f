"""Multiplane images (MPI): a :class:`~nvos.volumes.base.Volume` of planes in a reference camera.

Convention:
    ``D`` fronto-parallel planes in the reference camera at depths ``z_0 < … < z_{D-1}``
    (plane 0 nearest), uniform in disparity between the near and far bounds. Each plane is
    ``(H + 2·offset) × (W + 2·offset)`` pixels of the reference camera: MPI pixel ``(u', v')``
    is reference pixel ``(u' − offset, v' − offset)`` (:meth:`Camera.padded`). Per voxel:
    ``alpha`` (D, H', W') and colour coefficients ``color`` (C, D, H', W'), C = 3 for a base
    colour, more for view-dependent basis coefficients (NeX), the first 3 being the base colour.
    Grid axes ``(d, y, x)``: plane, row, column. A fractional plane index ``d`` lies at the disparity
    interpolated linearly between planes (extrapolated beyond the first and last).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import nvos_kernels as nk

from ..camera import Camera, look_at, plane_homography
from .base import (
    LIFT_RULES,
    OPERATOR_MIN_WEIGHT,
    MarchingOperator,
    RenderingOperator,
    SparseOperator,
    Volume,
    load_npz,
    operator_fits,
    reference_camera,
    register,
    save_npz,
)

FORMAT = "nvos-mpi"
FORMAT_VERSION = 1
#: what an MPI's arrays hold (:meth:`MPI.arrays`), in its own files and in selection files
MPI_ARRAYS = ["alpha", "color", "depths", "K", "R", "t", "image_size", "offset"]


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
class MPI(Volume):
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
    kind = "mpi"
    #: v_XYZ's frequencies along the planes and across: 6 / 6, where the paper's are 8 / 10 (``--frequencies 8,10``).
    #: With 2^9 pi across a grid of a few hundred pixels the encoding aliases, and the classifier labels what lies far
    #: from every stroke by that hash: on fitted and real MPIs 6 / 6 selected better over 3 stroke draws x 3 styles
    #: (DTU +0.055 a row, the fitted presets +0.02, statue -0.005; benchmarks/RESULTS.md, "## evaluation").
    position_frequencies = (6, 6)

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
    def plane_camera(self) -> Camera:
        """The reference camera with the margin: its pixels are MPI pixels."""
        return self.camera.padded(self.offset)

    def to(self, device: str | torch.device) -> MPI:
        return MPI(self.alpha.to(device), self.color.to(device), self.depths, self.camera, self.offset)

    def with_alpha(self, alpha: torch.Tensor) -> MPI:
        return MPI(alpha.contiguous(), self.color, self.depths, self.camera, self.offset)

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
        """:meth:`Volume.splat`; along the reference rays each voxel receives ``T_d α_d · value`` of its pixel
        (no sampling), elsewhere through the composite's backward."""
        if not self.is_reference(camera):
            return super().splat(camera, pixels, backend=backend)
        pixels = pixels.to(self.alpha)
        o = self.offset
        h, w = camera.size
        out = self.alpha.new_zeros((pixels.shape[0], *self.shape))
        weights = self.rendering_weights(camera, backend=backend)
        out[:, :, o : o + h, o : o + w] = weights.unsqueeze(0) * pixels.unsqueeze(1)
        return out

    def operator(self, camera: Camera, min_weight: float = OPERATOR_MIN_WEIGHT, *, backend: str | None = None,
                 max_bytes: int | None = None) -> RenderingOperator:
        """:meth:`Volume.operator` (a view's rendering weights do not depend on what is rendered): plane samples
        of rendering weight ``≤ min_weight`` are left out; in the reference view one entry each, elsewhere
        at most four (bilinear taps), which is what :func:`operator_fits` is asked of."""
        weights = self.rendering_weights(camera, backend=backend)  # (D, H, W)
        _, h, w = weights.shape
        _, hp, wp = self.shape
        kept = weights > min_weight
        if not operator_fits(float(kept.sum()) * (1 if self.is_reference(camera) else 4), self.device, max_bytes):
            return MarchingOperator(self, camera, backend)
        plane, v, u = torch.nonzero(kept, as_tuple=True)
        weight, pixel = weights[plane, v, u], v * w + u
        if self.is_reference(camera):  # the reference rays run along the plane axis: one voxel per sample
            voxel = (plane * hp + v + self.offset) * wp + u + self.offset
            return SparseOperator(camera, self.shape, pixel, voxel, weight)
        H = self.H_mpi_from_cam(camera).double()  # (D, 3, 3)
        ud, vd = u.double(), v.double()
        x, y, z = (H[:, r, 0][plane] * ud + H[:, r, 1][plane] * vd + H[:, r, 2][plane] for r in range(3))
        x, y = x / z, y / z
        # Valid samples only, as the composite samples: 0 <= x <= W'-1, 0 <= y <= H'-1, in front of the camera.
        valid = (z > 0) & (x >= 0) & (x <= wp - 1) & (y >= 0) & (y <= hp - 1)
        plane, pixel, weight, x, y = plane[valid], pixel[valid], weight[valid], x[valid], y[valid]
        x0, y0 = x.floor().long(), y.floor().long()
        fx, fy = (x - x0).to(weight.dtype), (y - y0).to(weight.dtype)
        # The four bilinear taps, one row each: (0, 0), (0, 1), (1, 0), (1, 1).
        dy, dx = (torch.tensor(d, device=x0.device).view(4, 1) for d in ((0, 0, 1, 1), (0, 1, 0, 1)))
        tap = torch.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx]) * weight
        keep = (y0 + dy < hp) & (x0 + dx < wp) & (tap > min_weight)  # neighbours outside: zero
        voxel = (plane * hp + y0 + dy) * wp + x0 + dx
        return SparseOperator(camera, self.shape, pixel.expand(4, -1)[keep], voxel[keep], tap[keep])

    def surface_planes(self, camera: Camera, rule: str = "weight", gamma: float = 0.01, min_opacity: float = 0.5,
                       *, backend: str | None = None) -> torch.Tensor:
        """(H, W) int64 (CPU): the plane each pixel of ``camera`` lifts to by ``rule`` (:meth:`surface_voxels`),
        −1 for a ray through empty space."""
        if rule in ("median", "weight"):
            weights = self.rendering_weights(camera, backend=backend)  # (D, H, W), plane 0 the nearest
            opacity = weights.sum(0)
            if rule == "weight":
                plane = weights.argmax(dim=0)
            else:  # the planes before the one where the summed weight reaches half the opacity
                plane = (weights.cumsum(0) < 0.5 * opacity).sum(0).clamp(max=weights.shape[0] - 1)
            return torch.where(opacity >= min_opacity, plane, -1).cpu()
        if rule == "first-surface":
            return self.first_surface(camera, gamma, backend=backend).long().cpu()
        raise ValueError(f"unknown lift rule {rule!r}; choose from {', '.join(LIFT_RULES)}")

    def surface_voxels(self, camera: Camera, rule: str = "weight", gamma: float = 0.01, min_opacity: float = 0.5,
                       *, backend: str | None = None) -> torch.Tensor:
        """:meth:`Volume.surface_voxels`: the pixel's plane by :meth:`surface_planes`; on it, the MPI pixel its ray
        crosses (the reference's own pixel shifted by the margin; another camera's through the plane's
        homography, rounded to the nearest voxel and clamped to the grid)."""
        plane = self.surface_planes(camera, rule, gamma, min_opacity, backend=backend)
        h, w = camera.size
        v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        if self.is_reference(camera):
            x, y = u + self.offset, v + self.offset
        else:
            _, hp, wp = self.shape
            H = self.H_mpi_from_cam(camera).double().cpu()[plane.clamp(min=0)]  # (H, W, 3, 3)
            p = H @ torch.stack([u.double(), v.double(), torch.ones((h, w), dtype=torch.float64)], -1).unsqueeze(-1)
            x = (p[..., 0, 0] / p[..., 2, 0]).round().long().clamp(0, wp - 1)
            y = (p[..., 1, 0] / p[..., 2, 0]).round().long().clamp(0, hp - 1)
        out = torch.stack([plane, y, x], dim=-1)
        out[plane < 0] = -1
        return out

    def in_front(self, camera: Camera, hit: torch.Tensor) -> torch.Tensor:
        """:meth:`Volume.in_front` along the reference rays (the plane axis: a reversed cumulative sum)."""
        if not self.is_reference(camera):
            raise ValueError("an MPI marks what lies in front of its voxels along the reference camera's rays only")
        return hit.flip(0).int().cumsum(0).flip(0) > 0

    def normalised_positions(self, index: torch.Tensor) -> torch.Tensor:
        """(N, 3) ``(d, y, x) / (shape − 1)``: plane index (uniform in disparity), row, column."""
        norm = torch.tensor([max(n - 1, 1) for n in self.shape], dtype=torch.float32, device=index.device)
        return index.float() / norm

    def _lateral(self) -> tuple[np.ndarray, float]:
        """Per-plane lateral pixel size ``z_d / f`` (D,) and the middle plane's: the metric unit of the grid."""
        f = float(np.sqrt(self.camera.K[0, 0] * self.camera.K[1, 1]))
        lateral = self.depths / f
        return lateral, float(np.median(lateral))

    def edge_lengths(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """+d: the depth step (the voxel centres lie on one ray from the reference camera, ≈ its length near the
        axis); +y, +x: the plane's lateral pixel size; in units of the middle plane's pixel size, (·, 1, 1)."""
        lateral, unit = self._lateral()
        dz = np.diff(self.depths) if len(self.depths) > 1 else np.zeros(0)
        along, across = (torch.from_numpy(a / unit).float().to(self.device).view(-1, 1, 1) for a in (dz, lateral))
        return along, across, across

    def axis_coordinates(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Plane depths, rows and columns in units of the middle plane's pixel size (rows and columns one apart)."""
        _, unit = self._lateral()
        _, h, w = self.shape
        dev = self.device
        return (torch.from_numpy(self.depths / unit).float().to(dev), torch.arange(h, dtype=torch.float32, device=dev),
                torch.arange(w, dtype=torch.float32, device=dev))

    def voxel_depths(self, camera: Camera) -> torch.Tensor:
        """:meth:`Volume.voxel_depths`: the plane depths (D, 1, 1) in the reference camera, else from the voxels'
        points."""
        if self.is_reference(camera):
            return torch.from_numpy(self.depths).float().to(self.device).view(-1, 1, 1)
        return super().voxel_depths(camera)

    def world_points(self, index: np.ndarray) -> np.ndarray:
        """:meth:`Volume.world_points`: MPI pixel ``(x, y)`` of :attr:`plane_camera` unprojected to the depth of
        plane ``d`` (module docstring: disparity interpolated between planes)."""
        index = np.asarray(index, dtype=np.float64).reshape(-1, 3)
        disp = 1.0 / self.depths
        d = index[:, 0]
        if len(disp) == 1:
            z = np.full(len(d), self.depths[0])
        else:
            inner = np.interp(d, np.arange(len(disp)), disp)
            lo = disp[0] + d * (disp[1] - disp[0])
            hi = disp[-1] + (d - (len(disp) - 1)) * (disp[-1] - disp[-2])
            disparity = np.where(d < 0, lo, np.where(d > len(disp) - 1, hi, inner))
            z = 1.0 / np.maximum(disparity, 1e-12)
        return self.plane_camera.unproject(index[:, [2, 1]], z)

    def camera_path(self, n: int = 12, radius: float | None = None) -> list[Camera]:
        """``n`` novel views on a circle in the reference camera's image plane (z = 0 in its frame), all looking
        at the point on the reference optical axis at the MPI's middle disparity (depth
        ``2 / (1/z_0 + 1/z_{D−1})``), with the reference's intrinsics and image size. The default radius makes
        the nearest plane shift by at most the MPI's margin (at least 5 % of the image width when the margin is
        smaller): ``radius = max(offset, 0.05 W) · z_0 / f_x``, so the novel views stay (mostly) inside what the
        MPI holds. The first view is on the reference's +x side; the path turns towards +y."""
        if n < 1:
            raise ValueError(f"camera path needs n >= 1 cameras, got {n}")
        ref = self.camera
        if radius is None:
            radius = max(self.offset, 0.05 * ref.width) * float(self.depths[0]) / ref.K[0, 0]
        focus = 2.0 / (1.0 / self.depths[0] + 1.0 / self.depths[-1])
        cams = []
        for k in range(n):
            a = 2 * np.pi * k / n
            centre = np.array([radius * np.cos(a), radius * np.sin(a), 0.0])  # in the reference frame
            R_local, t_local = look_at(centre, np.array([0.0, 0.0, focus]))
            # compose with the reference pose: x_cam = R_local (R_ref x + t_ref) + t_local
            cams.append(Camera(ref.K, R_local @ ref.R, R_local @ ref.t + t_local, ref.width, ref.height))
        return cams

    # ---------------------------------------------------------------- files

    def save(self, path: str | os.PathLike) -> Path:
        """Write the MPI as an ``.npz`` (no pickle), atomically."""
        return save_npz(path, dict(format=np.array(FORMAT), version=np.array(FORMAT_VERSION), **self.arrays()))

    def arrays(self) -> dict[str, np.ndarray]:
        """The volume and its geometry as numpy arrays, as MPI and selection files store them
        (read back by :func:`mpi_from_arrays`, tagged ``volume = "mpi"``)."""
        c = self.camera
        return dict(volume=np.array(self.kind), alpha=self.alpha.detach().cpu().numpy().astype(np.float32),
                    color=self.color.detach().cpu().numpy().astype(np.float32),
                    depths=self.depths, K=c.K, R=c.R, t=c.t, image_size=np.array([c.height, c.width]),
                    offset=np.array(self.offset))

    @staticmethod
    def load(path: str | os.PathLike, device: str | torch.device = "cpu") -> MPI:
        """Read an MPI written by :meth:`save`; a wrong or corrupt file is a clear error."""
        f = load_npz(path, FORMAT, MPI_ARRAYS)
        return mpi_from_arrays(f, path, device)


def mpi_from_arrays(f: dict[str, np.ndarray], path: str | os.PathLike, device) -> MPI:
    """Build an MPI from the arrays of an nvos file, naming the file in any error."""
    camera = reference_camera(f, path, "MPI", MPI_ARRAYS)
    try:
        alpha, color = f["alpha"].astype(np.float32), f["color"].astype(np.float32)
        if not (np.isfinite(alpha).all() and np.isfinite(color).all()):
            raise ValueError("alpha/color hold non-finite values")
        return MPI(torch.from_numpy(alpha).to(device), torch.from_numpy(color).to(device), f["depths"], camera,
                   int(f["offset"]))
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a valid nvos MPI: {e}") from None



register(MPI.kind, FORMAT, mpi_from_arrays)
