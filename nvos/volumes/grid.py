"""Dense voxel grids: a :class:`~nvos.volumes.base.Volume` of density and colour on a world-space box.

The paper's NeRF branch (a NeRF baked into a dense volume) for captures whose cameras surround the
object, where an MPI in one camera cannot hold the scene.

Convention (that of :mod:`nvos_kernels.grid`):
    ``density`` σ (X, Y, Z) in world units⁻¹ and colour coefficients ``color`` (C, X, Y, Z) (the
    first 3 the base RGB in [0, 1]) on the axis-aligned box ``lo .. hi``; grid axes ``(i, j, k)`` run
    along world x, y, z and voxel ``i`` is centred at ``lo + (i + 0.5) · (hi − lo) / n``. Rays are
    sampled trilinearly every ``step`` (world units, default half the smallest voxel edge):
    ``α_k = 1 − exp(−σ(x_k) · step)``. A voxel's ``alpha`` (what the pipeline compares and thresholds)
    is the opacity of one voxel's worth of ray, ``1 − exp(−σ · e)`` with ``e`` the smallest voxel edge.
    What lies outside the box is one ``background`` colour, seen where a ray's transmittance is left
    (photos of unbounded captures; rendering of per-voxel values ignores it).

View-dependent colour (PlenOctrees, Plenoxels): ``color`` holds 3·(L+1)² channels for spherical
harmonics of degree L ≤ 2 (:data:`SH_CHANNELS`): the base RGB, then one RGB coefficient per real
spherical-harmonic basis function ``Y_k`` after the constant one (:func:`sh_basis`, svox2's order and
signs). A sample seen along unit direction ``d`` has colour ``base + Σ_k Y_k(d) c_k``; the map is linear
and ``d`` is constant along a ray, so a photo is every channel composited and combined per ray
(:func:`view_colour`), exactly. The base colour is what the rest of the pipeline takes as a voxel's colour.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import nvos_kernels as nk

from ..camera import Camera, look_at
from .base import (
    LIFT_RULES,
    OPERATOR_MIN_WEIGHT,
    MarchingOperator,
    RenderingOperator,
    SparseOperator,
    Volume,
    combine_basis,
    load_npz,
    operator_fits,
    reference_camera,
    register,
    save_npz,
    voxel_indices,
)

FORMAT = "nvos-grid"
FORMAT_VERSION = 1
#: what a grid's arrays hold (:meth:`Grid.arrays`), in its own files and in selection files
GRID_ARRAYS = ["density", "color", "lo", "hi", "step", "background", "K", "R", "t", "image_size"]
#: colour channels of spherical harmonics of degree 0, 1, 2 (RGB each): 3·(L+1)²
SH_CHANNELS = {3: 0, 12: 1, 27: 2}
#: :meth:`Grid.operator` estimates a view's entries from every this-many-th pixel (a prime: no stripes of the image)
ESTIMATE_EVERY = 61
# real spherical harmonics' normalisations (svox2's eval_sh_bases)
_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
#: the most opacity a voxel's alpha is converted back from (:meth:`Grid.with_alpha`): σ stays finite
MAX_ALPHA = 1 - 1e-6


@dataclass
class Grid(Volume):
    """A dense density + colour grid on a world-space box, with a reference camera.

    Attributes:
        density: (X, Y, Z) σ ≥ 0 in world units⁻¹, float32.
        color: (C, X, Y, Z) colour: the base RGB in [0, 1], then (C = 12 or 27) the spherical harmonics'
            coefficients of the view-dependent colour (module docstring).
        lo, hi: (3,) the box's corners in world coordinates.
        camera: the reference camera (strokes default to it; paths orbit the box from it).
        step: ray sample spacing in world units (0: half the smallest voxel edge).
        background: (3,) RGB of what lies outside the box.
    """

    density: torch.Tensor
    color: torch.Tensor
    lo: np.ndarray
    hi: np.ndarray
    camera: Camera
    step: float = 0.0
    background: np.ndarray = field(default_factory=lambda: np.zeros(3))
    kind = "grid"
    any_viewpoint = True

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, dtype=np.float64).reshape(-1)
        self.hi = np.asarray(self.hi, dtype=np.float64).reshape(-1)
        self.background = np.asarray(self.background, dtype=np.float64).reshape(-1)
        if self.density.ndim != 3:
            raise ValueError(f"grid density must be (X, Y, Z), got {tuple(self.density.shape)}")
        shape = tuple(self.density.shape)
        if self.color.ndim != 4 or tuple(self.color.shape[1:]) != shape or self.color.shape[0] not in SH_CHANNELS:
            raise ValueError(f"grid color must be (C, {', '.join(map(str, shape))}) with C = 3 (RGB), 12 or 27 "
                             f"(spherical harmonics of degree 1 or 2), got {tuple(self.color.shape)}")
        if self.lo.shape != (3,) or self.hi.shape != (3,) or not (self.hi > self.lo).all():
            raise ValueError(f"grid box needs lo < hi on every axis (3 values each), got lo={self.lo}, hi={self.hi}")
        if self.background.shape != (3,):
            raise ValueError(f"grid background must be 3 values (RGB), got {self.background.tolist()}")
        if not self.step > 0:
            self.step = 0.5 * float(self.edge.min())
        self.alpha = 1 - torch.exp(-self.density * float(self.edge.min()))

    @property
    def sh_degree(self) -> int:
        """Degree of the view-dependent colour's spherical harmonics (0: RGB only)."""
        return SH_CHANNELS[self.color.shape[0]]

    @property
    def edge(self) -> np.ndarray:
        """(3,) voxel edge lengths in world units."""
        return (self.hi - self.lo) / np.array(self.density.shape, dtype=np.float64)

    def to(self, device: str | torch.device) -> Grid:
        return Grid(self.density.to(device), self.color.to(device), self.lo, self.hi, self.camera, self.step,
                    self.background)

    def with_alpha(self, alpha: torch.Tensor) -> Grid:
        return Grid(self._density_of(alpha).contiguous(), self.color, self.lo, self.hi, self.camera, self.step,
                    self.background)

    # ---------------------------------------------------------------- rays

    def rays(self, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
        """(H·W, 3) origins and unit directions (world) of ``camera``'s pixel centres, row by row."""
        h, w = camera.size
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        pixels = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], axis=1)
        directions = pixels @ np.linalg.inv(camera.K).T @ camera.R  # R^T K^-1 (u, v, 1)
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        origins = np.broadcast_to(camera.center, directions.shape)
        like = self.density
        return (torch.from_numpy(np.ascontiguousarray(origins)).to(like), torch.from_numpy(directions).to(like))

    def _density_of(self, alpha: torch.Tensor | None) -> torch.Tensor:
        return self.density if alpha is None else -torch.log1p(-alpha.clamp(0, MAX_ALPHA)) / float(self.edge.min())

    # ---------------------------------------------------------------- rendering

    def render(self, camera: Camera, values: torch.Tensor | None = None, alpha: torch.Tensor | None = None,
               *, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`Volume.render`; without ``values`` the photo: the colour seen along each ray (:func:`view_colour`)
        over the ``background``."""
        origins, directions = self.rays(camera)
        h, w = camera.size
        image, opacity = nk.grid_composite(self._density_of(alpha), self.color if values is None else values,
                                           self.lo, self.hi, origins, directions, 0.0, math.inf, self.step,
                                           backend=backend)
        if values is None:
            image = view_colour(image, directions)
            image = image + torch.from_numpy(self.background).to(image).view(3, 1) * (1 - opacity)
        return image.view(-1, h, w), opacity.view(h, w)

    def samples(self, camera: Camera, min_weight: float = 1e-5, *, backend: str | None = None, every: int = 1
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``camera``'s ray samples as sparse entries (:func:`nvos_kernels.grid_samples`): flat pixel, flat voxel,
        rendering weight × trilinear coefficient (entries above ``min_weight``), and each entry's depth along its
        ray; pixel-major, each pixel's front to back. With ``every`` > 1, only every ``every``-th pixel's (flat
        order; the pixel indices are then into that subset)."""
        origins, directions = self.rays(camera)
        return nk.grid_samples(self.density, self.lo, self.hi, origins[::every], directions[::every], 0.0, math.inf,
                               self.step, min_weight=min_weight, backend=backend)

    def operator(self, camera: Camera, min_weight: float = OPERATOR_MIN_WEIGHT, *, backend: str | None = None,
                 max_bytes: int | None = None) -> RenderingOperator:
        """:meth:`Volume.operator`; its entries estimated first from every :data:`ESTIMATE_EVERY`-th pixel."""
        estimate = len(self.samples(camera, min_weight, backend=backend, every=ESTIMATE_EVERY)[0]) * ESTIMATE_EVERY
        if not operator_fits(estimate, self.device, max_bytes):
            return MarchingOperator(self, camera, backend)
        pixel, voxel, weight, _ = self.samples(camera, min_weight, backend=backend)
        return SparseOperator(camera, self.shape, pixel, voxel, weight)

    def surface_voxels(self, camera: Camera, rule: str = "weight", gamma: float = 0.01, min_opacity: float = 0.5,
                       *, backend: str | None = None) -> torch.Tensor:
        """:meth:`Volume.surface_voxels`: ``weight``, the voxel carrying the largest share of the ray's rendering
        weight (its samples' weights times their trilinear coefficients on it, summed: where the pixel's colour
        comes from; the voxel around the sample of largest weight would often be the empty one just in front of
        a crisp surface, where the interpolated density starts to rise); ``median``, of the voxels around the
        sample where the summed weight reaches half the ray's opacity, the one carrying most of the ray's weight
        (the same choice among that sample's trilinear taps); ``first-surface``, the voxel holding the first
        sample after which ``T < gamma``."""
        if rule not in LIFT_RULES:
            raise ValueError(f"unknown lift rule {rule!r}; choose from {', '.join(LIFT_RULES)}")
        origins, directions = self.rays(camera)
        march = nk.grid_march(self.density, self.lo, self.hi, origins, directions, 0.0, math.inf, self.step,
                              gamma=gamma, backend=backend)
        if rule == "first-surface":
            depth = march.first_depth
            voxel = self.voxel_of(origins + depth.nan_to_num(posinf=0.0)[:, None] * directions)
            voxel[~torch.isfinite(depth)] = -1
            return voxel.view(*camera.size, 3).cpu()
        pixel, flat, weight, depth = self.samples(camera, min_weight=1e-4 * min_opacity, backend=backend)
        n = int(np.prod(self.shape))
        pairs, inverse = torch.unique(pixel * n + flat, return_inverse=True)  # (pixel, voxel) keys, sorted
        total = torch.zeros(len(pairs), dtype=weight.dtype, device=weight.device).index_add_(0, inverse, weight)
        if rule == "median":  # only the taps of each ray's median sample compete
            pixel, flat, score = _median_taps(len(origins), pixel, flat, weight, depth, total[inverse])
        else:
            pixel, flat, score = pairs // n, pairs % n, total
        most = torch.zeros(len(origins), dtype=score.dtype, device=score.device).scatter_reduce(
            0, pixel, score, "amax", include_self=False)
        top = score == most[pixel]  # each ray's voxel of most weight (on an exact tie, either)
        best = torch.full((len(origins),), -1, dtype=torch.long, device=weight.device)
        best[pixel[top]] = flat[top]
        hit = (march.opacity >= min_opacity) & (best >= 0)
        voxel = voxel_indices(best.clamp_min(0), self.shape)
        voxel[~hit] = -1
        return voxel.view(*camera.size, 3).cpu()

    def voxel_of(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) int64: the voxel whose cell holds each world point (clamped to the grid)."""
        lo = torch.from_numpy(self.lo).to(points)
        edge = torch.from_numpy(self.edge).to(points)
        n = torch.tensor(self.shape, device=points.device)
        return torch.minimum(((points - lo) / edge).floor().long().clamp(min=0), n - 1)

    def in_front(self, camera: Camera, hit: torch.Tensor) -> torch.Tensor:
        """:meth:`Volume.in_front`: along each pixel's ray, the voxels of every sample up to the first sample
        whose voxel is hit."""
        origins, directions = self.rays(camera)
        out = hit.clone()
        corners = np.stack(np.meshgrid(*zip(self.lo, self.hi, strict=True), indexing="ij"), -1).reshape(-1, 3)
        farthest = float(np.linalg.norm(corners - camera.center, axis=1).max())  # no ray meets the box beyond
        t = torch.arange(0.5 * self.step, farthest, self.step, dtype=origins.dtype, device=origins.device)
        flat_hit = hit.reshape(-1)
        for rows in torch.split(torch.arange(len(origins), device=origins.device), max(1, (1 << 21) // len(t))):
            voxel = self.voxel_of(origins[rows, None] + t[None, :, None] * directions[rows, None])  # (R, K, 3)
            flat = (voxel[..., 0] * self.shape[1] + voxel[..., 1]) * self.shape[2] + voxel[..., 2]
            reached = flat_hit[flat]
            before = (reached.int().cumsum(1) - reached.int()) == 0  # samples up to the first hit
            keep = before & reached.any(1, keepdim=True)
            out.view(-1)[flat[keep]] = True
        return out

    # ---------------------------------------------------------------- geometry

    def normalised_positions(self, index: torch.Tensor) -> torch.Tensor:
        """(N, 3) ``(i, j, k) / (shape − 1)``: position in the box along world x, y, z."""
        norm = torch.tensor([max(n - 1, 1) for n in self.shape], dtype=torch.float32, device=index.device)
        return index.float() / norm

    def edge_lengths(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The voxel edges along x, y, z in units of the smallest one."""
        unit = float(self.edge.min())
        return tuple(torch.full((1, 1, 1), float(e) / unit, device=self.device) for e in self.edge)  # type: ignore

    def axis_coordinates(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Voxel centres along x, y, z in units of the smallest voxel edge."""
        unit = float(self.edge.min())
        return tuple(torch.arange(n, dtype=torch.float32, device=self.device) * float(e) / unit
                     for n, e in zip(self.shape, self.edge, strict=True))  # type: ignore[return-value]

    def world_points(self, index: np.ndarray) -> np.ndarray:
        """``lo + (index + 0.5) · edge``: voxel centres (fractional indices in between)."""
        return self.lo + (np.asarray(index, dtype=np.float64).reshape(-1, 3) + 0.5) * self.edge

    def camera_path(self, n: int = 12, radius: float | None = None) -> list[Camera]:
        """``n`` views on a circle around the box centre through the reference camera (the first view is it),
        in the plane square to the reference's up direction (its image's −y), each looking at the centre with
        the reference's intrinsics and image size; ``radius`` (default: the reference's distance to the
        centre) scales the circle."""
        if n < 1:
            raise ValueError(f"camera path needs n >= 1 cameras, got {n}")
        ref = self.camera
        centre = 0.5 * (self.lo + self.hi)
        up = -ref.R[1]  # the world direction the reference shows as up
        offset = ref.center - centre
        height = up * float(offset @ up)
        across = offset - height
        if radius is not None:
            across = across / max(np.linalg.norm(across), 1e-12) * radius
        side = np.cross(up, across)
        cams = []
        for k in range(n):
            a = 2 * np.pi * k / n
            position = centre + height + np.cos(a) * across + np.sin(a) * side
            R, t = look_at(position, centre, up)
            cams.append(Camera(ref.K, R, t, ref.width, ref.height))
        return cams

    # ---------------------------------------------------------------- files

    def save(self, path: str | os.PathLike) -> Path:
        """Write the grid as an ``.npz`` (no pickle), atomically."""
        return save_npz(path, dict(format=np.array(FORMAT), version=np.array(FORMAT_VERSION), **self.arrays()))

    def arrays(self) -> dict[str, np.ndarray]:
        """The grid and its geometry as numpy arrays (read back by :func:`grid_from_arrays`, tagged
        ``volume = "grid"``)."""
        c = self.camera
        return dict(volume=np.array(self.kind), density=self.density.detach().cpu().numpy().astype(np.float32),
                    color=self.color.detach().cpu().numpy().astype(np.float32), lo=self.lo, hi=self.hi,
                    step=np.array(self.step), background=self.background, K=c.K, R=c.R, t=c.t,
                    image_size=np.array([c.height, c.width]))

    @staticmethod
    def load(path: str | os.PathLike, device: str | torch.device = "cpu") -> Grid:
        """Read a grid written by :meth:`save`; a wrong or corrupt file is a clear error."""
        return grid_from_arrays(load_npz(path, FORMAT, GRID_ARRAYS), path, device)


def sh_basis(directions: torch.Tensor, degree: int) -> torch.Tensor:
    """(N, (degree+1)² − 1) the real spherical harmonics after the constant one at unit ``directions`` (N, 3), in
    svox2's order and signs: degree 1 ``−C₁y, C₁z, −C₁x``; degree 2 ``xy, yz, 2z² − x² − y², xz, x² − y²`` times
    their normalisations."""
    if degree not in (0, 1, 2):
        raise ValueError(f"spherical harmonics degree must be 0, 1 or 2, got {degree}")
    x, y, z = directions.unbind(-1)
    out = []
    if degree >= 1:
        out += [-_SH_C1 * y, _SH_C1 * z, -_SH_C1 * x]
    if degree >= 2:
        out += [_SH_C2[0] * x * y, _SH_C2[1] * y * z, _SH_C2[2] * (2 * z * z - x * x - y * y), _SH_C2[3] * x * z,
                _SH_C2[4] * (x * x - y * y)]
    return torch.stack(out, -1) if out else directions.new_zeros((directions.shape[0], 0))


def view_colour(composited: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """(3, N) the colour seen along each ray: ``base + Σ_k Y_k(d) c_k`` of the rays' composited colour channels
    (C, N) (:data:`SH_CHANNELS`) and their directions (N, 3; normalised here)."""
    degree = SH_CHANNELS.get(composited.shape[0])
    if degree is None:
        raise ValueError(f"colour channels must be 3, 12 or 27, got {composited.shape[0]}")
    if degree == 0:
        return composited
    return combine_basis(composited, sh_basis(torch.nn.functional.normalize(directions, dim=-1).to(composited),
                                              degree).T)


def grid_from_arrays(f: dict[str, np.ndarray], path: str | os.PathLike, device) -> Grid:
    """Build a grid from the arrays of an nvos file, naming the file in any error."""
    camera = reference_camera(f, path, "grid", GRID_ARRAYS)
    try:
        density, color = f["density"].astype(np.float32), f["color"].astype(np.float32)
        if not (np.isfinite(density).all() and np.isfinite(color).all()) or (density < 0).any():
            raise ValueError("density/color hold non-finite values or negative density")
        return Grid(torch.from_numpy(density).to(device), torch.from_numpy(color).to(device), f["lo"], f["hi"],
                    camera, float(f["step"]), f["background"])
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a valid nvos grid: {e}") from None


register(Grid.kind, FORMAT, grid_from_arrays)


def _median_taps(rays: int, pixel: torch.Tensor, flat: torch.Tensor, weight: torch.Tensor, depth: torch.Tensor,
                 score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The entries (pixel-major, each pixel's front to back) of each ray's median sample — the first whose
    summed weight reaches half the ray's — as ``(pixel, voxel, score)``."""
    w = weight.double()
    ray_total = torch.zeros(rays, dtype=w.dtype, device=w.device).index_add_(0, pixel, w)
    start = ray_total.cumsum(0) - ray_total  # the weight of the rays before each ray's first entry
    reached = w.cumsum(0) - start[pixel] >= 0.5 * ray_total[pixel]
    entry = torch.arange(len(w), device=w.device)
    first = torch.full((rays,), len(w), dtype=torch.long, device=w.device).scatter_reduce(
        0, pixel[reached], entry[reached], "amin", include_self=True)
    crossing = depth[first.clamp(max=len(w) - 1)[pixel]]
    mine = (first[pixel] < len(w)) & (depth == crossing)  # the crossing sample's trilinear taps
    return pixel[mine], flat[mine], score[mine]
