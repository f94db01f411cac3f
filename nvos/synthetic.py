"""Synthetic captures with exact ground truth: forward-facing (an MPI) and all around (a grid).

Forward-facing presets: a 4 × 5 grid of cameras (LLFF-like, all aimed at one point) looks at
textured spheres, boxes and cylinders at different depths in front of a textured backdrop.
Ground truth per view: the image (ray-cast), the depth (camera z) and the object id of every
pixel (0 = backdrop). Per scene: the MPI in the reference view (alpha = fraction of each voxel's
depth slab inside an object, colour = mean solid texture there, the last plane the opaque
backdrop) and the object id per voxel.

The 360° preset ``orbit``: objects on a textured table (a slab) inside a world box, seen by two
rings of 12 cameras (elevations 20° and 45°, the upper ring turned by 15°) looking at the centre
of the table's top. Its exact volume is a :class:`~nvos.volumes.Grid` (:func:`_ground_truth_grid`):
alpha = the fraction of each voxel inside a solid (sub-sampled, ``ORBIT_SAMPLES`` per axis),
converted to density (``σ = −ln(1 − α) / edge``, a voxel wholly inside keeps back
``ORBIT_OPAQUE``), colour = the mean solid texture over the voxel's inside, the palette's grey
outside the box. Its photos, depths, object ids and masks are *rendered from that grid*, so the
exact volume reproduces its photos exactly (a ray-cast photo would differ from a 32³ grid by the
voxelisation, an error no selection could remove); a mask is the target's voxel indicator rendered
through the grid, > 0.5: what a perfect selection renders. Reference view: the lower ring's first
camera; test view: the one a quarter turn around the ring.

Every texture is a solid (3D) blend of one shared palette, so colour alone cannot tell an object
from the backdrop (table) or from another object. Everything is deterministic from the seed.

Presets:
    easy        separated objects, the target a sphere in the middle.
    occlusion   the target is partly hidden behind a box, another object behind it.
    camouflage  the target wears exactly the backdrop's texture, beside a look-alike object.
    orbit       360°: a sphere in the middle of a table, a smaller look-alike sphere in the same
                texture, a box and a cylinder around it (each hides part of another from some side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

import nvos_kernels as nk

from .camera import Camera, look_at
from .scene import Scene
from .volumes import MPI, Grid, Volume, disparity_depths

PALETTE = np.array(
    [[0.80, 0.25, 0.20], [0.20, 0.55, 0.30], [0.85, 0.75, 0.30], [0.25, 0.35, 0.75], [0.60, 0.60, 0.58]],
    dtype=np.float64,
)



class Size(NamedTuple):
    """A synthetic size: the photos (height × width), the forward presets' MPI (planes, margin in pixels)
    and ``orbit``'s grid (voxels per axis, a cube)."""

    height: int
    width: int
    planes: int
    offset: int
    grid: int = 64


SIZES = {
    "tiny": Size(36, 48, planes=24, offset=6, grid=32),  # orbit: 32³, ~1.5 px per voxel edge across the table
    "small": Size(72, 96, planes=40, offset=10, grid=64),
    "default": Size(120, 160, planes=64, offset=16, grid=96),  # orbit: ~1 voxel per pixel across the table
    "paper": Size(756, 1008, planes=192, offset=200, grid=512),  # NeX / NVOS: 1408×1156×192 voxels; the
    # paper's PlenOctree volumes 512³ (use a GPU)
}

BACKDROP_DEPTH = 8.0
NEAR = 1.8


@dataclass(frozen=True)
class Texture:
    """A solid texture: a soft choice among palette colours driven by random plane waves."""

    waves: np.ndarray  # (P, 4, 3) wave vectors per palette colour (4 waves each)
    phases: np.ndarray  # (P, 4)
    sharpness: float = 6.0

    @staticmethod
    def random(rng: np.random.Generator, scale: float) -> Texture:
        waves = rng.normal(size=(len(PALETTE), 4, 3)) * scale
        return Texture(waves, rng.uniform(0, 2 * np.pi, size=(len(PALETTE), 4)))

    def moved(self, offset) -> Texture:
        """The same texture translated by ``offset`` (3,): ``moved(o)(p + o) == self(p)``."""
        return Texture(self.waves, self.phases - self.waves @ np.asarray(offset, dtype=np.float64), self.sharpness)

    def __call__(self, points):
        """(N, 3) points (numpy or torch) -> (N, 3) RGB in [0, 1], of the same kind."""
        if isinstance(points, np.ndarray):
            return self(torch.from_numpy(points)).numpy()
        waves = torch.as_tensor(self.waves, dtype=points.dtype, device=points.device)
        phases = torch.as_tensor(self.phases, dtype=points.dtype, device=points.device)
        score = torch.sin(torch.einsum("nd,pkd->npk", points, waves) + phases).sum(-1)  # (N, P)
        w = torch.softmax(self.sharpness * score, dim=1)
        return w @ torch.as_tensor(PALETTE, dtype=points.dtype, device=points.device)


@dataclass(frozen=True)
class Shape:
    """A solid: 'sphere' (radius), 'box' (half sizes), 'cylinder' (radius, half height; axis y)."""

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, ...]
    texture: Texture

    def inside(self, p):
        """(..., 3) points (numpy or torch) -> (...) bool, strictly inside the solid."""
        if torch.is_tensor(p):
            q = p - torch.as_tensor(self.center, dtype=p.dtype, device=p.device)
        else:
            q = p - np.asarray(self.center)
        if self.kind == "sphere":
            return (q**2).sum(-1) < self.size[0] ** 2
        if self.kind == "box":
            return (abs(q[..., 0]) < self.size[0]) & (abs(q[..., 1]) < self.size[1]) & (abs(q[..., 2]) < self.size[2])
        if self.kind == "cylinder":
            return (q[..., 0] ** 2 + q[..., 2] ** 2 < self.size[0] ** 2) & (abs(q[..., 1]) < self.size[1])
        raise ValueError(f"unknown shape kind {self.kind!r}")

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ray parameter of the first entry into the solid for rays o + s d (s > 0), inf if none."""
        q = o - np.asarray(self.center)
        inf = np.full(len(d), np.inf)
        if self.kind == "sphere":
            return _quadratic_entry((d**2).sum(-1), 2 * (q * d).sum(-1), (q**2).sum(-1) - self.size[0] ** 2)
        if self.kind == "box":
            return _slab_entry(q, d, np.asarray(self.size))
        if self.kind == "cylinder":
            r, hh = self.size
            a = d[:, 0] ** 2 + d[:, 2] ** 2
            s = _quadratic_entry(a, 2 * (q[:, 0] * d[:, 0] + q[:, 2] * d[:, 2]), q[:, 0] ** 2 + q[:, 2] ** 2 - r * r)
            y = q[:, 1] + s * d[:, 1]
            side = np.where(np.isfinite(s) & (np.abs(y) <= hh), s, inf)
            with np.errstate(divide="ignore", invalid="ignore"):
                caps = []
                for cap in (-hh, hh):
                    sc = (cap - q[:, 1]) / d[:, 1]
                    xz = (q[:, 0] + sc * d[:, 0]) ** 2 + (q[:, 2] + sc * d[:, 2]) ** 2
                    caps.append(np.where((sc > 0) & (xz <= r * r), sc, inf))
            return np.minimum(side, np.minimum(*caps))
        raise ValueError(f"unknown shape kind {self.kind!r}")


def _quadratic_entry(a, b, c):
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        s = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (s > 0), s, np.inf)


def _slab_entry(q, d, half):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - q) / d, (half - q) / d
    t1 = np.nan_to_num(t1, nan=-np.inf)
    t2 = np.nan_to_num(t2, nan=np.inf)
    near = np.minimum(t1, t2).max(-1)
    far = np.maximum(t1, t2).min(-1)
    return np.where((near <= far) & (near > 0), near, np.inf)


@dataclass
class SyntheticScene(Scene):
    """A :class:`Scene` with exact ground truth.

    Attributes (beyond :class:`Scene`):
        depth: (N, H, W) float32 camera-frame depth of the first surface (``orbit``: of the sample of largest
            rendering weight; inf where a ray sees the background).
        object_ids: (N, H, W) int16 object id per pixel, 0 = backdrop (``orbit``: the table or the background).
        target: the object id to select.
        gt_volume: the exact volume: the ground-truth MPI in the reference view (forward-facing presets), the
            ground-truth :class:`~nvos.volumes.Grid` (``orbit``).
        gt_voxel_ids: int16 object id per voxel of ``gt_volume``, (D, H', W') or (X, Y, Z) (0 = empty or backdrop).
        preset, seed: how it was made.
    """

    depth: np.ndarray = field(default=None)  # type: ignore[assignment]
    object_ids: np.ndarray = field(default=None)  # type: ignore[assignment]
    target: int = 1
    gt_volume: Volume | None = None
    gt_voxel_ids: np.ndarray | None = None
    preset: str = ""
    seed: int = 0

    def object_mask(self, view: int, obj: int | None = None) -> np.ndarray:
        """(H, W) bool mask of object ``obj`` (default: the target) in ``view``."""
        return self.object_ids[view] == (self.target if obj is None else obj)


#: forward-facing presets: a camera grid, the exact volume an MPI
FORWARD_PRESETS = ("easy", "occlusion", "camouflage")
#: the 360° preset: camera rings, the exact volume a Grid
ORBIT = "orbit"
PRESETS = (*FORWARD_PRESETS, ORBIT)


def _layout(preset: str, rng: np.random.Generator) -> tuple[list[Shape], Texture, int]:
    """Objects, backdrop texture and target id (1-based index into the objects)."""
    tex = [Texture.random(rng, scale) for scale in (3.0, 4.5, 2.5, 6.0, 3.5)]
    backdrop = Texture.random(rng, 1.2)
    if preset == "easy":
        shapes = [
            Shape("sphere", (0.05, 0.0, 4.0), (0.55,), tex[0]),
            Shape("box", (-1.1, 0.45, 5.5), (0.35, 0.35, 0.35), tex[1]),
            Shape("cylinder", (1.1, -0.2, 3.2), (0.3, 0.55), tex[2]),
        ]
        return shapes, backdrop, 1
    if preset == "occlusion":
        shapes = [
            Shape("sphere", (0.1, 0.0, 4.2), (0.6,), tex[0]),
            Shape("box", (-0.45, 0.25, 2.8), (0.3, 0.45, 0.25), tex[0]),
            Shape("cylinder", (0.75, -0.1, 5.6), (0.45, 0.9), tex[1]),
            Shape("sphere", (-1.2, -0.55, 3.6), (0.3,), tex[2]),
        ]
        return shapes, backdrop, 1
    if preset == "camouflage":
        shapes = [
            Shape("cylinder", (0.0, 0.1, 4.5), (0.45, 0.7), backdrop),
            Shape("sphere", (-0.95, -0.2, 4.0), (0.45,), backdrop),
            Shape("box", (0.95, 0.35, 3.3), (0.3, 0.3, 0.3), tex[3]),
        ]
        return shapes, backdrop, 1
    raise ValueError(f"unknown synthetic preset {preset!r}; choose one of {PRESETS}")


def camera_grid(height: int, width: int, rows: int = 4, cols: int = 5, spacing: float = 0.15,
                focus: float = 4.0) -> tuple[list[Camera], int]:
    """A forward-facing rows × cols grid aimed at (0, 0, focus); the reference camera is the
    identity (at the origin) and is returned with its index."""
    f = 1.0 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    ref_r, ref_c = (rows - 1) // 2, cols // 2
    cams = []
    for r in range(rows):
        for c in range(cols):
            center = np.array([(c - ref_c) * spacing, (r - ref_r) * spacing * 0.75, 0.0])
            R, t = look_at(center, np.array([0.0, 0.0, focus]))
            cams.append(Camera(K, R, t, width, height))
    return cams, ref_r * cols + ref_c


def make_scene(
    preset: str = "easy", size: str | tuple[int, ...] = "default", seed: int = 0,
    device: str | torch.device = "cpu",
) -> SyntheticScene:
    """Generate a synthetic capture with ground truth.

    Args:
        preset: one of :data:`PRESETS`.
        size: a name in :data:`SIZES` or a :class:`Size` (a tuple (height, width, planes, offset[, grid])).
        seed: drives textures (and nothing else: the layouts are fixed per preset).
        device: where the ground-truth volume is computed and kept (``cuda`` for paper-size volumes).

    Returns:
        A :class:`SyntheticScene`: forward-facing, reference = the camera grid's centre, test = a corner view;
        ``orbit``, reference = the lower ring's first camera, test = the one 90° around the ring from it.
    """
    if isinstance(size, str):
        if size not in SIZES:
            raise ValueError(f"unknown synthetic size {size!r}; choose one of {list(SIZES)}")
        size = SIZES[size]
    size = Size(*size)
    if preset == ORBIT:
        return _make_orbit(size, seed, device)
    height, width, planes, offset, _ = size
    rng = np.random.default_rng(seed)
    shapes, backdrop, target = _layout(preset, rng)
    cameras, ref = camera_grid(height, width)
    views = [_render_view(cam, shapes, backdrop) for cam in cameras]
    images, depth, ids = (np.stack(x) for x in zip(*views, strict=True))
    mpi, voxel_ids = _ground_truth_mpi(cameras[ref], shapes, backdrop, planes, offset, device=device)
    return SyntheticScene(
        images=images.astype(np.float32), cameras=cameras, near=NEAR, far=BACKDROP_DEPTH,
        names=[f"view{i:03d}" for i in range(len(cameras))], masks=ids == target,
        reference=ref, test=0, depth=depth.astype(np.float32), object_ids=ids.astype(np.int16),
        target=target, gt_volume=mpi, gt_voxel_ids=voxel_ids, preset=preset, seed=seed,
    )


def _render_view(cam: Camera, shapes: list[Shape], backdrop: Texture):
    """Ray-cast one view: image (H, W, 3), depth (H, W), object ids (H, W)."""
    h, w = cam.size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel()], 1)
    o = np.broadcast_to(cam.center, (len(pix), 3))
    d = cam.unproject(pix, np.ones(len(pix))) - cam.center  # rays with camera-frame z = 1
    hits = np.stack([s.hit(o, d) for s in shapes] + [(BACKDROP_DEPTH - o[:, 2]) / d[:, 2]])
    ids = hits.argmin(0)
    s = hits[ids, np.arange(len(pix))]
    p = o + s[:, None] * d
    rgb = np.empty((len(pix), 3))
    for k, shape in enumerate([*shapes, None]):
        sel = ids == k
        tex = backdrop if shape is None else shape.texture
        # Sample the solid texture just inside the surface, as the MPI voxels see it.
        rgb[sel] = tex(p[sel] + 0.02 * d[sel] / np.linalg.norm(d[sel], axis=1, keepdims=True))
    object_ids = np.where(ids == len(shapes), 0, ids + 1)
    return rgb.reshape(h, w, 3), s.reshape(h, w), object_ids.reshape(h, w)


def _ground_truth_mpi(ref: Camera, shapes: list[Shape], backdrop: Texture, planes: int, offset: int,
                      samples: int = 6, device: str | torch.device = "cpu"):
    """Alpha = fraction of each voxel's depth slab inside an object; colour = mean texture.

    Computed plane by plane in torch (float64 geometry, float32 results) on ``device``.
    """
    depths = disparity_depths(NEAR, BACKDROP_DEPTH, planes)
    disp = 1 / depths
    edges = np.concatenate([[disp[0]], (disp[1:] + disp[:-1]) / 2, [disp[-1]]])  # slab bounds in disparity
    cam = ref.padded(offset)
    hp, wp = cam.size
    f64 = dict(dtype=torch.float64, device=device)
    v, u = torch.meshgrid(torch.arange(hp, **f64), torch.arange(wp, **f64), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(hp * wp, **f64)], 1)
    world_from_cam = torch.as_tensor(ref.R.T, **f64)
    rays = pix @ torch.as_tensor(np.linalg.inv(cam.K), **f64).T @ world_from_cam.T  # world direction per unit depth
    origin = torch.as_tensor(ref.center, **f64)
    alpha = torch.zeros((planes, hp * wp), dtype=torch.float32, device=device)
    color = torch.zeros((3, planes, hp * wp), dtype=torch.float32, device=device)
    voxel_ids = torch.zeros((planes, hp * wp), dtype=torch.int16, device=device)
    for d in range(planes - 1):
        counts = torch.zeros((len(shapes), hp * wp), **f64)
        rgb = torch.zeros((hp * wp, 3), **f64)
        for j in range(samples):
            z = 1 / (edges[d] + (edges[d + 1] - edges[d]) * (j + 0.5) / samples)
            p = origin + rays * z
            taken = torch.zeros(hp * wp, dtype=torch.bool, device=device)
            for k, shape in enumerate(shapes):
                inside = shape.inside(p) & ~taken  # the first shape wins where two overlap
                taken |= inside
                counts[k] += inside
                if inside.any():
                    rgb[inside] += shape.texture(p[inside])
        filled = counts.sum(0)
        alpha[d] = (filled / samples).float()
        color[:, d] = torch.where(filled > 0, rgb.T / filled.clamp_min(1), 0).float()
        voxel_ids[d] = torch.where(filled > 0, counts.argmax(0) + 1, 0).to(torch.int16)
    # The last plane is the opaque backdrop.
    alpha[-1] = 1
    color[:, -1] = backdrop(origin + rays * depths[-1]).T.float()
    shape3 = (planes, hp, wp)
    mpi = MPI(alpha.reshape(shape3), color.reshape(3, *shape3), depths, ref, offset)
    return mpi, voxel_ids.reshape(shape3).cpu().numpy()


# ---------------------------------------------------------------- orbit: 360° around a table

#: the world box of ``orbit``'s grid (a cube: cubic voxels); world y points down, as in the forward presets
ORBIT_BOX = (np.array([-1.1, -1.1, -1.1]), np.array([1.1, 1.1, 1.1]))
#: world y of the table's top face; the cameras look at its centre (0, TABLE_TOP, 0)
TABLE_TOP = 0.45
#: camera rings: (elevation in degrees, cameras, azimuth of the first in degrees), distance to the centre
ORBIT_RINGS = ((20.0, 12, 0.0), (45.0, 12, 15.0))
ORBIT_DISTANCE = 3.3
#: sub-samples per voxel axis for the inside fractions and mean colours (paper size: 2, 512³ · 8 points)
ORBIT_SAMPLES = 3
#: the alpha of a voxel wholly inside a solid (alpha = inside fraction, at most this): opaque, σ finite
ORBIT_OPAQUE = 1 - 1e-4
#: what lies outside the box: the palette's grey
ORBIT_BACKGROUND = PALETTE[4]


def _orbit_layout(rng: np.random.Generator) -> tuple[list[Shape], Shape, int]:
    """Objects (each sunk 2–3 % of its size into the table), the table, the target's id."""
    tex = [Texture.random(rng, scale) for scale in (3.0, 4.5, 2.5, 6.0, 3.5)]
    table = Texture.random(rng, 1.5)
    top = TABLE_TOP
    target, twin = np.array([0.0, top - 0.34, 0.0]), np.array([0.62, top - 0.25, 0.55])
    shapes = [
        Shape("sphere", tuple(target), (0.36,), tex[0]),  # the target, in the middle
        # a look-alike: a smaller sphere wearing the target's texture, moved with it (the same colours around it)
        Shape("sphere", tuple(twin), (0.27,), tex[0].moved(twin - target)),
        Shape("box", (-0.62, top - 0.23, 0.32), (0.25, 0.25, 0.22), tex[1]),
        Shape("cylinder", (0.62, top - 0.3, -0.45), (0.17, 0.32), tex[2]),
    ]
    return shapes, Shape("box", (0.0, top + 0.1, 0.0), (0.95, 0.1, 0.95), table), 1


def orbit_cameras(height: int, width: int) -> list[Camera]:
    """The :data:`ORBIT_RINGS` of cameras around the table's centre, each looking at it (world −y up), the
    rings one after the other, counter-clockwise seen from above; focal length = width (as :func:`camera_grid`)."""
    f = 1.0 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    centre = np.array([0.0, TABLE_TOP, 0.0])
    cams = []
    for elevation, n, first in ORBIT_RINGS:
        e = math.radians(elevation)
        for k in range(n):
            a = math.radians(first) + 2 * math.pi * k / n
            position = centre + ORBIT_DISTANCE * np.array([math.cos(e) * math.sin(a), -math.sin(e),
                                                           -math.cos(e) * math.cos(a)])
            R, t = look_at(position, centre)
            cams.append(Camera(K, R, t, width, height))
    return cams


def _make_orbit(size: Size, seed: int, device: str | torch.device) -> SyntheticScene:
    rng = np.random.default_rng(seed)
    shapes, table, target = _orbit_layout(rng)
    cameras = orbit_cameras(size.height, size.width)
    ref, test = 0, ORBIT_RINGS[0][1] // 4  # the lower ring's first camera and the one a quarter turn around
    grid, voxel_ids = _ground_truth_grid(shapes, table, size.grid, cameras[ref], device=device)
    images, depth, ids = (np.stack(x) for x in zip(*(_render_grid_view(grid, voxel_ids, len(shapes), cam)
                                                     for cam in cameras), strict=True))
    corners = np.stack(np.meshgrid(*zip(*ORBIT_BOX, strict=True), indexing="ij"), -1).reshape(-1, 3)
    z = np.stack([cam.to_camera(corners)[:, 2] for cam in cameras])
    return SyntheticScene(
        images=images, cameras=cameras, near=float(z.min()), far=float(z.max()),
        names=[f"view{i:03d}" for i in range(len(cameras))], masks=ids == target, reference=ref, test=test,
        depth=depth, object_ids=ids, target=target, gt_volume=grid, gt_voxel_ids=voxel_ids, preset=ORBIT, seed=seed,
    )


def _ground_truth_grid(shapes: list[Shape], table: Shape, n: int, reference: Camera, samples: int | None = None,
                       device: str | torch.device = "cpu") -> tuple[Grid, np.ndarray]:
    """The exact grid: alpha = fraction of each voxel inside a solid, colour = mean texture over that inside.

    Each voxel is sampled at ``samples³`` points (default :data:`ORBIT_SAMPLES`, 2 above 256³); where solids
    overlap the first of ``shapes`` wins, the table last. Density ``σ = −ln(1 − α) / edge`` with
    ``α = min(fraction, ORBIT_OPAQUE)``, so the grid's own ``alpha`` is the fraction. Empty voxels next to a
    surface take their filled neighbours' mean colour (two passes of a 3³ mean): trilinear sampling at a surface
    then mixes no black into the photo; they hold no density, so nothing else sees their colour. Voxel ids:
    the object holding most of the voxel's inside samples, 0 for empty voxels and the table (the backdrop's role).
    Computed in x-slabs in torch (float64 geometry, float32 results) on ``device``.
    """
    samples = samples or (ORBIT_SAMPLES if n <= 256 else 2)
    lo, hi = ORBIT_BOX
    edge = (hi - lo) / n
    f64 = dict(dtype=torch.float64, device=device)
    solids = [*shapes, table]
    centres = [torch.as_tensor(lo[a] + (np.arange(n) + 0.5) * edge[a], **f64) for a in range(3)]
    offsets = (torch.arange(samples, **f64) + 0.5) / samples - 0.5  # in voxel edges
    sub = torch.stack(torch.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3)
    sub = sub * torch.as_tensor(edge, **f64)  # (S, 3) world offsets within a voxel
    alpha = torch.zeros((n, n, n), dtype=torch.float32, device=device)
    color = torch.zeros((3, n, n, n), dtype=torch.float32, device=device)
    voxel_ids = torch.zeros((n, n, n), dtype=torch.int16, device=device)
    slab = max(1, (1 << 22) // (n * n * len(sub)))  # x-slices per chunk: ~4M points
    yz = torch.stack(torch.meshgrid(centres[1], centres[2], indexing="ij"), -1).reshape(-1, 2)
    for i0 in range(0, n, slab):
        xs = centres[0][i0:i0 + slab]
        voxels = torch.cat([xs.repeat_interleave(len(yz))[:, None], yz.repeat(len(xs), 1)], 1)  # (V, 3)
        points = voxels[:, None] + sub[None]  # (V, S, 3)
        counts = torch.zeros((len(solids), len(voxels)), **f64)
        rgb = torch.zeros((len(voxels), 3), **f64)
        taken = torch.zeros(points.shape[:2], dtype=torch.bool, device=device)
        for k, solid in enumerate(solids):
            inside = solid.inside(points) & ~taken  # the first solid wins where two overlap
            taken |= inside
            counts[k] = inside.sum(1)
            if inside.any():
                vox, _ = torch.nonzero(inside, as_tuple=True)
                rgb.index_add_(0, vox, solid.texture(points[inside]))
        filled = counts.sum(0)
        rows = slice(i0, i0 + len(xs))
        alpha[rows] = (filled / len(sub)).clamp(max=ORBIT_OPAQUE).float().view(len(xs), n, n)
        color[:, rows] = torch.where(filled > 0, rgb.T / filled.clamp_min(1), 0).float().view(3, len(xs), n, n)
        ids = torch.where(filled > 0, counts.argmax(0) + 1, 0)
        voxel_ids[rows] = torch.where(ids > len(shapes), 0, ids).to(torch.int16).view(len(xs), n, n)
    occupied = (alpha > 0).float()[None, None]
    for _ in range(2):  # spread surface colours into the empty voxels around them
        num = torch.nn.functional.avg_pool3d(color[None] * occupied, 3, 1, 1)[0]
        den = torch.nn.functional.avg_pool3d(occupied, 3, 1, 1)[0]
        grow = (occupied[0] == 0) & (den > 0)
        color = torch.where(grow, num / den.clamp_min(1e-12), color)
        occupied = torch.maximum(occupied, grow.float()[None])
    density = -torch.log1p(-alpha.double()) / float(edge.min())
    grid = Grid(density.float().contiguous(), color.contiguous(), lo, hi, reference, background=ORBIT_BACKGROUND)
    return grid, voxel_ids.cpu().numpy()


def _render_grid_view(grid: Grid, voxel_ids: np.ndarray, objects: int, camera: Camera
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view of the exact grid: the photo (H, W, 3) float32, the depth (H, W) float32 (camera z of the
    sample of largest rendering weight; inf where the ray's opacity is below 0.5: the background) and the
    object id (H, W) int16 of every pixel (the object whose indicator renders largest, when above 0.5; else 0)."""
    image, _ = grid.render(camera)
    ids = torch.from_numpy(voxel_ids).to(grid.device).long()
    onehot = torch.stack([(ids == k + 1) for k in range(objects)]).to(grid.density)
    shares, _ = grid.render(camera, onehot)
    best, which = shares.max(0)
    object_ids = torch.where(best > 0.5, which + 1, 0)
    origins, directions = grid.rays(camera)
    march = nk.grid_march(grid.density, grid.lo, grid.hi, origins, directions, 0.0, math.inf, grid.step)
    along = directions @ torch.as_tensor(camera.R[2], dtype=directions.dtype, device=directions.device)
    depth = torch.where(march.opacity >= 0.5, march.max_weight_depth * along, math.inf)
    h, w = camera.size
    return (np.ascontiguousarray(image.permute(1, 2, 0).clamp(0, 1).cpu().numpy(), dtype=np.float32),
            depth.view(h, w).cpu().numpy().astype(np.float32), object_ids.view(h, w).cpu().numpy().astype(np.int16))
