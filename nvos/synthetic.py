"""Synthetic forward-facing captures with exact ground truth.

A 4 × 5 grid of cameras (LLFF-like, all aimed at one point) looks at textured spheres, boxes
and cylinders at different depths in front of a textured backdrop. Every texture is a
solid (3D) blend of one shared palette, so colour alone cannot tell an object from the
backdrop or from another object. Everything is deterministic from the seed.

Ground truth per view: the image, the depth (camera z) and the object id of every pixel
(0 = backdrop). Per scene: the MPI in the reference view (alpha = fraction of each voxel's
depth slab inside an object, colour = mean solid texture there, the last plane the opaque
backdrop) and the object id per voxel.

Presets:
    easy        separated objects, the target a sphere in the middle.
    occlusion   the target is partly hidden behind a box, another object behind it.
    camouflage  the target wears exactly the backdrop's texture, beside a look-alike object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .camera import Camera, look_at
from .scene import Scene
from .volumes import MPI, Volume, disparity_depths

PALETTE = np.array(
    [[0.80, 0.25, 0.20], [0.20, 0.55, 0.30], [0.85, 0.75, 0.30], [0.25, 0.35, 0.75], [0.60, 0.60, 0.58]],
    dtype=np.float64,
)

SIZES = {  # name: (height, width, planes, offset)
    "tiny": (36, 48, 24, 6),
    "small": (72, 96, 40, 10),
    "default": (120, 160, 64, 16),
    "paper": (756, 1008, 192, 200),  # NeX / NVOS: 1408×1156×192 voxels (use a GPU)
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
        depth: (N, H, W) float32 camera-frame depth of the first surface.
        object_ids: (N, H, W) int16 object id per pixel, 0 = backdrop.
        target: the object id to select.
        gt_volume: the exact volume: the ground-truth MPI in the reference view.
        gt_voxel_ids: (D, H', W') int16 object id per voxel (0 = empty or backdrop).
        preset, seed: how it was made.
    """

    depth: np.ndarray = field(default=None)  # type: ignore[assignment]
    object_ids: np.ndarray = field(default=None)  # type: ignore[assignment]
    target: int = 1
    gt_volume: Volume | None = None
    gt_voxel_ids: np.ndarray | None = None
    preset: str = ""
    seed: int = 0

    @property
    def gt_mpi(self) -> MPI | None:  # transitional: nvos.evaluate still reads it
        """:attr:`gt_volume` when it is an MPI (read-only; use :attr:`gt_volume`)."""
        return self.gt_volume if isinstance(self.gt_volume, MPI) else None

    def object_mask(self, view: int, obj: int | None = None) -> np.ndarray:
        """(H, W) bool mask of object ``obj`` (default: the target) in ``view``."""
        return self.object_ids[view] == (self.target if obj is None else obj)


PRESETS = ("easy", "occlusion", "camouflage")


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
    preset: str = "easy", size: str | tuple[int, int, int, int] = "default", seed: int = 0,
    device: str | torch.device = "cpu",
) -> SyntheticScene:
    """Generate a synthetic capture with ground truth.

    Args:
        preset: one of :data:`PRESETS`.
        size: a name in :data:`SIZES` or (height, width, planes, offset).
        seed: drives textures (and nothing else: the layouts are fixed per preset).
        device: where the ground-truth MPI is computed and kept (``cuda`` for paper-size volumes).

    Returns:
        A :class:`SyntheticScene` (reference = the grid's centre camera, test = a corner view).
    """
    if isinstance(size, str):
        if size not in SIZES:
            raise ValueError(f"unknown synthetic size {size!r}; choose one of {list(SIZES)}")
        size = SIZES[size]
    height, width, planes, offset = size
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
