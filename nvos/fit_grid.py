"""Fit a dense density + colour grid to a capture's photos (`nvos fit --volume grid`).

Direct voxel optimisation in the manner of DVGO (Sun et al., CVPR 2022) and Plenoxels: a
:class:`~nvos.volumes.Grid` whose voxels are the parameters, rendered through the differentiable
:func:`nvos_kernels.grid_composite` along random rays of the training photos.

1. **Box** (:func:`fit_box`): ``--box`` when given; else the region the training cameras' frusta
   cover between the scene's near and far bounds (:func:`camera_box`, DVGO's
   ``compute_bbox_by_cam_frustrm``: the bounding box of every frustum's corners; for IDR / NeuS
   captures the loader's near and far are those of the unit sphere that holds the object).
   Voxels are cubes: ``resolution`` voxels along the box's longest edge, the other edges in
   proportion.
2. **Parameters**: raw density ``d``, colour logits ``k`` (3, X, Y, Z) (with ``sh_degree`` 1 (the default)
   or 2 also the spherical harmonics' coefficients of the view-dependent colour, :mod:`nvos.volumes.grid`,
   started at 0 and stepped at a quarter of the colour's rate once ``sh_from`` (0.5) of the budget is
   spent: the geometry forms from view-independent colour first, and on DTU scan 24 the harmonics from the
   start fog the box (held out 19.9 dB against 21.0 on the GPU) where from half on they add 0.46–0.71 dB;
   TV as the colour's), one background colour
   logit ``b`` (3,) for everything outside the box, started at the median colour of the photos'
   borders (:func:`border_colour`; a grey start left a fog of background colour in the box).
   Density ``σ = act(d + shift) / u · keep`` (``act`` softplus or exp; ``u`` the final voxel
   edge, so that up-sampling ``d`` keeps ``σ``), colour ``sigmoid(k)``, background ``sigmoid(b)``;
   ``keep`` is the pruning mask. ``d = 0`` at the start, and ``shift`` makes a ray across the
   whole box start with opacity ``init_opacity`` (DVGO's ``alpha_init``: the start is nearly
   transparent, so no early surface hides what lies behind it).
3. **Steps**: ``rays_per_step`` random pixels of all the training photos (drawn on the device:
   no host round trip a step), composited with jittered sample offsets, over the background
   (with ``exposure``, times their photo's learnt colour gain, :mod:`nvos.exposure`; with ``sh_degree``
   the spherical harmonics join once ``sh_from`` of the budget is spent);
   loss = mean squared error + ``opacity_entropy ·`` the rays' opacity entropy
   (:func:`binary_entropy`, DVGO's ``weight_entropy_last``: a ray ends in the box or shows the
   background, not a fog blended with it; once ``entropy_from`` of the budget is spent: from the start
   it can drive a short fit's nearly transparent start to transparent everywhere before anything
   forms) + ``sample_color ·`` the rays' per-sample colour loss
   (:func:`composited_sample_color`, DVGO's ``weight_rgbper``: each sample's colour against the pixel's, by weight)
   + ``depth_spread ·`` the spread of the rays' weight along them beyond ``spread_margin``
   (:func:`composited_depth_spread`: the weighted variance of the samples' depths, a squared form of
   mip-NeRF 360's distortion prior, from the composite's exact depth rows)
   + ``tv_density · TV(d) + tv_color · TV(k)`` on the
   whole grid every step (:func:`total_variation`: Huber on neighbour differences, scaled by the
   grid size so that a weight means the same prior at every resolution; its gradient added
   directly). Adam with a learning rate per
   parameter, decayed exponentially over the budget to ``lr_decay`` × (a grid's default: 0.1).
4. **Coarse to fine**: the grid starts ``2^len(upsample_at)`` times coarser and doubles when the
   budget's progress (steps or seconds, whichever is further along) passes each fraction of
   ``upsample_at``; the parameters are up-sampled trilinearly and Adam starts afresh. At the first
   up-sampling the box shrinks to the surfaces the coarsest level renders (``tighten_box``: the box of the
   points of largest rendering weight along the training rays that end in it, padded by a coarse voxel;
   DVGO's coarse geometry search, by rendering weight rather than by a threshold on density, which the
   short coarse level leaves above any threshold in empty space), and the finer levels take ``resolution``
   voxels along *that* box's longest edge: an object in a wide box of frusta gets the voxels the box spent
   on empty space.
5. **Pruning** (at the start and at every up-sampling): voxels no ``min_views`` training
   cameras see (their centres project outside those images; dilated by one voxel) and voxels
   whose one-voxel opacity ``1 − exp(−σ u)`` is below ``prune_below`` are set empty for good
   (``keep``); :func:`nvos_kernels.grid_occupancy` of ``keep`` skips the empty blocks in the
   march. The saved grid is pruned once more at the end; a fit that leaves it empty (a budget
   too short for anything to form: on ``orbit``'s tiny photos 300–400 steps end with every voxel
   below ``prune_below``, the photos explained by the background colour) is an error, not an
   empty volume.

Budget: ``steps`` and ``time_limit`` as :class:`nvos.fit.FitConfig`'s (``-1``: by device,
:func:`nvos.fit.resolve_budget`); the time spent scoring at evaluation points is not counted.
The result is a :class:`nvos.fit.FitResult` scored by :func:`nvos.fit.score_views`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

import nvos_kernels as nk

from .camera import Camera
from .config import option
from .exposure import Exposure
from .fit import (
    LR_DECAY_GRID,
    PYRAMID_GRID,
    FitBudget,
    FitResult,
    Pyramid,
    adam,
    fit_views,
    fitted_photo,
    resampled,
    resolve_budget,
    score_views,
)
from .metrics import psnr
from .scene import Scene
from .timing import synchronize
from .volumes import Grid
from .volumes.grid import view_colour

#: Sizes of ``--preset`` (resolution: voxels along the box's longest edge; random rays per step).
PRESETS = {"default": dict(resolution=160, rays_per_step=4096), "paper": dict(resolution=512, rays_per_step=8192)}
ACTIVATIONS = ("softplus", "exp")
#: Voxels per block edge of the occupancy grid that skips empty space in the march.
OCCUPANCY_BLOCK = 8
#: Training rays (evenly spread over every photo's pixels) whose surfaces bound the box of ``tighten_box``.
SURFACE_BOX_RAYS = 1 << 16
#: A ray ends on a surface where one sample (half a voxel) weighs at least this.
SURFACE_WEIGHT = 0.05
#: At most this many training views (evenly spread) are rendered for ``FitResult.train_psnr``.
TRAIN_SCORE_VIEWS = 8


@dataclass
class GridFitConfig(FitBudget):
    """Settings of one grid fit (each field is also a CLI option of ``nvos fit --volume grid``).

    The settings every fit has (:class:`nvos.fit.FitBudget`: ``holdout``, ``steps``, ``time_limit``, ``eval_every``,
    ``seed``, ``device``, ``backend``, ``progress``, ``lr_decay``, ``pyramid``) and ``lr_color`` mean what
    :class:`nvos.fit.FitConfig`'s do, with the same defaults: ``nvos fit`` gives both kinds one flag for each.
    """

    VOLUME_LR_DECAY, VOLUME_PYRAMID = LR_DECAY_GRID, PYRAMID_GRID

    preset: str = option("default", "sizes: 'default' (160 voxels along the box's longest edge, 4096 rays a step: "
                                    "a CPU fit in minutes) or 'paper' (512 voxels, 8192 rays: a GPU)")
    resolution: int = option(0, "voxels along the box's longest edge at the end (cubic voxels); 0: the preset's")
    rays_per_step: int = option(0, "random rays of all the training photos per step; 0: the preset's")
    box: str = option("", "the grid's world box 'x0,y0,z0,x1,y1,z1'; empty: from the training cameras (the region "
                          "their frusta cover between the scene's near and far)")
    upsample_at: str = option("0.1,0.2", "coarse to fine: the grid doubles its resolution when this share of the "
                                         "budget is spent, at each of these comma-separated fractions (it starts "
                                         "2^count times coarser; empty: fit at the final resolution only)")
    lr_density: float = option(0.1, "Adam learning rate of the raw density")
    lr_color: float = option(0.1, "Adam learning rate of the colour logits")
    lr_background: float = option(0.05, "Adam learning rate of the background colour's logits")
    exposure: bool = option(False, "a colour gain per training photo learnt with the fit (nvos.exposure: a "
                                   "capture's exposure and lighting that change from photo to photo, which the "
                                   "volume would otherwise explain with floaters); a held-out view is scored at "
                                   "the gain interpolated from the nearest training cameras")
    lr_exposure: float = option(0.01, "Adam learning rate of the photos' log gains (--exposure)")
    tv_density: float = option(1e-5, "weight of the total-variation prior on the raw density (Huber of neighbour "
                                     "differences times the squared grid size: the same prior at every resolution)")
    tv_color: float = option(1e-6, "weight of the total-variation prior on the colour logits (as --tv-density)")
    opacity_entropy: float = option(0.01, "weight of the binary entropy of each ray's opacity (DVGO's "
                                          "weight_entropy_last): rays either end in the box or show the background")
    entropy_from: float = option(0.0, "the share of the budget after which the opacity entropy applies (0: from "
                                      "the start; it pushes the nearly transparent start towards transparent before "
                                      "anything forms)")
    sample_color: float = option(0.0, "weight of the per-sample colour loss (DVGO's weight_rgbper) on every "
                                      "training ray: each sample's colour against the pixel's, by its rendering "
                                      "weight, so that a ray's colour comes from one surface, not a blend along it")
    tighten_box: bool = option(False, "at the first up-sampling shrink the box to the surfaces the coarsest level "
                                      "renders (the points of largest weight along the training rays that end in "
                                      "it, padded by a coarse voxel), the finer levels spending their voxels there")
    depth_spread: float = option(1.0, "weight of the spread of each training ray's rendering weight along it (the "
                                      "weighted variance of its samples' depths, in units of the box's longest "
                                      "edge, beyond --spread-margin): one surface a ray, not floaters in front of "
                                      "it (mip-NeRF 360's distortion prior in its squared form)")
    spread_margin: float = option(0.1, "the spread a ray's weight may have along it without cost (a standard "
                                       "deviation, as a share of the box's longest edge): the prior acts on "
                                       "floaters well in front of a surface, not on the surface's own depth")
    activation: str = option("softplus", "density activation of the raw density: 'softplus' (shifted, DVGO) or 'exp'")
    init_opacity: float = option(0.1, "opacity of a ray across the whole box at the start (DVGO's alpha_init)")
    prune_below: float = option(0.001, "voxels whose opacity over one voxel is below this are emptied for good at "
                                       "each up-sampling and in the saved grid (their blocks skipped in the march)")
    min_views: int = option(1, "voxels seen by fewer training cameras are emptied at the start (0: keep all)")
    jitter: bool = option(True, "jitter each training ray's sample offsets (stratified sampling)")
    sh_degree: int = option(1, "view-dependent colour: spherical harmonics of this degree (0: RGB only; 1 or 2: "
                               "Plenoxels' colour, 4 or 9 coefficients per channel, started view-independent)")
    sh_from: float = option(0.5, "the share of the budget after which the spherical harmonics train (before: held "
                                 "at 0 and not composited, so the geometry forms from view-independent colour "
                                 "first; 0: from the start)")

    def check(self) -> None:
        """Raise ``ValueError`` naming the first bad setting."""
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.resolution != 0 and self.resolution < 4:
            raise ValueError(f"resolution must be >= 4 voxels (or 0: the preset's), got {self.resolution}")
        if self.rays_per_step < 0:
            raise ValueError(f"rays_per_step must be >= 1 (or 0: the preset's), got {self.rays_per_step}")
        if self.box.strip():
            parse_box(self.box)
        fractions = upsample_fractions(self.upsample_at)
        if self.final_resolution() >> len(fractions) < 2:
            raise ValueError(f"resolution {self.final_resolution()} cannot be halved {len(fractions)} times "
                             f"(upsample_at {self.upsample_at!r}) and keep 2 voxels")
        self.check_budget()
        for name in ("lr_density", "lr_color", "lr_background", "lr_exposure", "tv_density", "tv_color",
                     "opacity_entropy", "sample_color", "depth_spread", "spread_margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")
        if not 0 < self.init_opacity < 1:
            raise ValueError(f"init_opacity must be in (0, 1), got {self.init_opacity}")
        if not 0 <= self.entropy_from < 1:
            raise ValueError(f"entropy_from must be in [0, 1), got {self.entropy_from}")
        if not 0 <= self.prune_below < 1:
            raise ValueError(f"prune_below must be in [0, 1), got {self.prune_below}")
        if self.sh_degree not in (0, 1, 2):
            raise ValueError(f"sh_degree must be 0, 1 or 2, got {self.sh_degree}")
        if not 0 <= self.sh_from < 1:
            raise ValueError(f"sh_from must be in [0, 1), got {self.sh_from}")
        if self.min_views < 0 or self.eval_every < 0:
            raise ValueError(f"min_views and eval_every must be >= 0, got {self.min_views}, {self.eval_every}")

    def final_resolution(self) -> int:
        """Voxels along the box's longest edge at the end (``resolution``, else the preset's)."""
        return self.resolution or PRESETS[self.preset]["resolution"]

    def rays(self) -> int:
        """Random rays per step (``rays_per_step``, else the preset's)."""
        return self.rays_per_step or PRESETS[self.preset]["rays_per_step"]


# ----------------------------------------------------------------------------- the box


def parse_box(text: str) -> tuple[np.ndarray, np.ndarray]:
    """``'x0,y0,z0,x1,y1,z1'`` -> (lo, hi); a clear error unless six finite numbers with lo < hi."""
    try:
        values = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        values = []
    if len(values) != 6 or not all(map(math.isfinite, values)):
        raise ValueError(f"box must be six numbers 'x0,y0,z0,x1,y1,z1', got {text!r}")
    lo, hi = np.array(values[:3]), np.array(values[3:])
    if not (hi > lo).all():
        raise ValueError(f"box needs x0 < x1, y0 < y1 and z0 < z1, got lo={lo.tolist()}, hi={hi.tolist()}")
    return lo, hi


def camera_box(cameras: list[Camera], near: float, far: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the bounding box of the cameras' frusta between camera depths ``near`` and ``far``.

    A frustum slice is convex, so its box is that of its 8 corners: the image corners unprojected
    to depths ``near`` and ``far`` (DVGO's ``compute_bbox_by_cam_frustrm``, with pinhole corners
    instead of every pixel's ray).
    """
    if not cameras:
        raise ValueError("camera_box needs at least one camera")
    if not 0 < near < far:
        raise ValueError(f"camera_box needs 0 < near < far, got {near}, {far}")
    points = []
    for cam in cameras:
        h, w = cam.size
        corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
        for z in (near, far):
            points.append(cam.unproject(corners, np.full(4, z)))
    points = np.concatenate(points)
    return points.min(0), points.max(0)


def fit_box(scene: Scene, views: list[int], box: str = "") -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the grid fitted to ``scene``: ``box`` when given (:func:`parse_box`), else :func:`camera_box`
    of the ``views``' cameras between the scene's near and far.

    For IDR / NeuS captures (DTU) the loader's cameras are in the frame where the object fills the unit
    sphere, and its near / far are that sphere's (``nvos.io.idr``), so the frusta between them hold the
    object and what the photos show around it. The unit sphere's cube alone (``--box -1,-1,-1,1,1,1``) leaves
    DTU's table and backdrop to the one background colour: on scan 24 at 200×150, 300 s on the CPU, its
    held-out view scored 17.3 dB against 20.5 dB in the frusta's box.
    """
    if box.strip():
        return parse_box(box)
    return camera_box([scene.cameras[i] for i in views], scene.near, scene.far)


def grid_shape(lo: np.ndarray, hi: np.ndarray, resolution: int) -> tuple[int, int, int]:
    """Voxels per axis: ``resolution`` along the longest edge, the others in proportion (at least 2)."""
    extent = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    return tuple(max(2, int(round(resolution * e / extent.max()))) for e in extent)  # type: ignore[return-value]


def upsample_fractions(text: str) -> list[float]:
    """The fractions of ``upsample_at``: increasing, each in (0, 1)."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = [math.nan]
    if not all(0 < v < 1 for v in values) or values != sorted(set(values)):
        raise ValueError(f"upsample_at must be increasing fractions in (0, 1), comma-separated, got {text!r}")
    return values


# ----------------------------------------------------------------------------- priors and pruning


def total_variation(x: torch.Tensor) -> torch.Tensor:
    """``Σ_a n_a² · mean(huber(Δ_a x))`` over the last three (grid) axes, ``n_a`` voxels along axis ``a``.

    ``huber`` is the Huber loss of neighbour differences with δ = 1 (quadratic below, linear above:
    DVGO clamps the TV gradient at 1). The ``n_a²`` factor makes it the Dirichlet energy
    ``mean |∇x|²`` in units of the box for smooth ``x``, so one weight is the same prior at every
    resolution of the coarse-to-fine schedule. The fit adds its gradient directly
    (:func:`add_total_variation_grad`).
    """
    total = x.new_zeros(())
    for axis in range(-3, 0):
        n = x.shape[axis]
        if n < 2:
            continue
        diff = x.narrow(axis, 1, n - 1) - x.narrow(axis, 0, n - 1)
        total = total + n * n * F.huber_loss(diff, torch.zeros_like(diff), delta=1.0)
    return total


@torch.no_grad()
def add_total_variation_grad(x: torch.Tensor, weight: float, backend: str | None = None) -> None:
    """Add the gradient of ``weight · total_variation(x)`` to ``x.grad`` (created if missing), without an
    autograd graph (DVGO's ``total_variation_add_grad``: :func:`nvos_kernels.total_variation_grad`, one pass)."""
    if x.grad is None:
        x.grad = torch.zeros_like(x)
    nk.total_variation_grad(x.detach(), x.grad, weight, backend=backend)


def _stacked(groups: list[torch.Tensor]) -> torch.Tensor:
    """(C, X, Y, Z) groups of channels joined along C, stored channels last (:func:`nvos_kernels.channels_last`)
    whatever their own layouts; differentiable."""
    if len(groups) == 1:
        return nk.channels_last(groups[0])
    return torch.cat([g.permute(1, 2, 3, 0) for g in groups], dim=3).permute(3, 0, 1, 2)


def voxel_centres(lo: np.ndarray, hi: np.ndarray, shape: tuple[int, int, int], device) -> list[torch.Tensor]:
    """Each axis's voxel centres ``lo + (i + 0.5) · edge`` (float32, 1D)."""
    return [torch.tensor(lo[a] + (np.arange(n) + 0.5) * (hi[a] - lo[a]) / n, dtype=torch.float32, device=device)
            for a, n in enumerate(shape)]


def binary_entropy(opacity: torch.Tensor) -> torch.Tensor:
    """Mean binary entropy of ray opacities, ``−o log o − (1 − o) log(1 − o)``: 0 for rays that are fully
    transparent or opaque, largest for half-transparent ones (a fog blending the background in)."""
    o = opacity.clamp(1e-6, 1 - 1e-6)
    return -(o * torch.log(o) + (1 - o) * torch.log1p(-o)).mean()


def composited_sample_color(rgb: torch.Tensor, square: torch.Tensor, opacity: torch.Tensor,
                            target: torch.Tensor) -> torch.Tensor:
    """``Σ_k w_k mean_rgb (c_k − t)²`` per ray (DVGO's per-sample colour loss, as :func:`nvos.fit.sample_color_loss`
    in an MPI), from three composites along it: the base colour ``Σ w_k c_k`` (3, N), the squared norm ``Σ w_k q_k``
    (N,) of a channel ``q = |c|²`` per voxel, and the opacity ``Σ w_k`` (N,), against the target colours ``t``
    (N, 3): ``(Σ w q − 2 t · Σ w c + |t|² Σ w) / 3``.

    ``q`` is interpolated between voxels like every channel, so ``q_k ≥ |c_k|²`` (Jensen): the loss is that of the
    samples' colours plus the spread of the colours each sample's eight voxels hold. It is 0 where every sample a
    ray weighs is its pixel's colour, and grows with a blend of colours along the ray (a fog in front of a surface).
    """
    return (square - 2 * (rgb.T * target).sum(1) + target.square().sum(1) * opacity).clamp(min=0) / 3


def composited_depth_spread(first: torch.Tensor, second: torch.Tensor, opacity: torch.Tensor,
                            margin: float = 0.0) -> torch.Tensor:
    """``max(0, Σ_k w_k (t_k − t̄)² − margin² Σ_k w_k)`` per ray, ``t̄ = Σ w t / Σ w``: the spread of its rendering
    weight along it beyond ``margin`` (a standard deviation in the depths' unit), from its composited depth rows
    ``Σ w t`` and ``Σ w t²`` (N,) (``nvos_kernels.grid_composite(..., depths=True)``: exact) and its opacity
    ``Σ w`` (N,), with ``Σ w (t − t̄)² = Σ w t² − (Σ w t)² / Σ w``, in the square of the depths' unit. Without a
    margin: 0 for a ray whose weight sits at one depth, ``ab (t_2 − t_1)² / (a + b)`` for two thin surfaces of
    weights ``a``, ``b``; with it, 0 for any ray whose weight's standard deviation stays within it."""
    spread = (second - first.square() / opacity.clamp(min=1e-6)).clamp(min=0)
    return (spread - margin ** 2 * opacity).clamp(min=0) if margin else spread


def seen_voxels(cameras: list[Camera], lo: np.ndarray, hi: np.ndarray, shape: tuple[int, int, int],
                min_views: int = 1, device: str | torch.device = "cpu") -> torch.Tensor:
    """(X, Y, Z) bool: voxels whose centre at least ``min_views`` cameras see (in front of the camera, inside its
    image), dilated by one voxel (a voxel whose centre lies just outside a frustum may still be crossed by its
    border pixels' rays). ``min_views = 0``: every voxel."""
    if min_views <= 0:
        return torch.ones(shape, dtype=torch.bool, device=device)
    xs, ys, zs = voxel_centres(lo, hi, shape, device)
    count = torch.zeros(shape, dtype=torch.int32, device=device)
    rows = max(1, (1 << 22) // (shape[1] * shape[2]))  # slabs of ~4M voxels
    projections = [torch.tensor(cam.K @ np.concatenate([cam.R, cam.t[:, None]], 1), dtype=torch.float32,
                                device=device) for cam in cameras]
    for x0 in range(0, shape[0], rows):
        x = xs[x0 : x0 + rows, None, None]
        for cam, P in zip(cameras, projections, strict=True):
            # K [R | t] (x, y, z, 1) separates by axis: sums of three 1D terms, no (N, 3) points
            u, v, z = (P[r, 0] * x + (P[r, 1] * ys[None, :, None] + (P[r, 2] * zs + P[r, 3])[None, None, :])
                       for r in range(3))
            h, w = cam.size  # in front, and (u / z, v / z) inside the image: u compared with z times the bound
            count[x0 : x0 + rows] += ((z > 0) & (u >= -0.5 * z) & (u <= (w - 0.5) * z) & (v >= -0.5 * z)
                                      & (v <= (h - 0.5) * z)).int()
    seen = (count >= min_views).float()
    return F.max_pool3d(seen[None, None], 3, stride=1, padding=1)[0, 0] > 0


def empty_below(density: torch.Tensor, unit: float, below: float) -> torch.Tensor:
    """(X, Y, Z) bool: voxels whose opacity over a length ``unit``, ``1 − exp(−σ · unit)``, is below ``below``.

    Emptying them moves any rendering by at most ``2 max|values| (1 − exp(−σ_b L))`` for a ray of length ``L``
    in the box, ``σ_b = −log(1 − below) / unit`` (the bound of :mod:`nvos_kernels.grid`'s occupancy skipping).
    """
    return density * unit < -math.log1p(-below)


def border_colour(images: np.ndarray) -> np.ndarray:
    """(3,) the median colour of the photos' outermost pixels: the background colour's start (what lies
    behind the object fills the photos' borders more than anything else does)."""
    ring = np.concatenate([images[:, 0], images[:, -1], images[:, :, 0], images[:, :, -1]], 1)
    return np.median(ring.reshape(-1, 3), axis=0)


# ----------------------------------------------------------------------------- the model


class _Rendered(NamedTuple):
    """Training rays rendered (:meth:`_GridModel.render_rays`): (N, 3) colour, (N,) opacity, and the (N,) losses
    asked for (None otherwise)."""

    rgb: torch.Tensor
    opacity: torch.Tensor
    sample_color: torch.Tensor | None
    depth_spread: torch.Tensor | None


class _GridModel:
    """The fitted parameters: raw density, colour logits, background logit, and the pruning mask."""

    def __init__(self, shape, lo, hi, unit: float, shift: float, activation: str, background: np.ndarray,
                 device: torch.device, sh_degree: int = 0, pyramid: int = 0):
        self.lo, self.hi, self.unit, self.shift, self.activation = lo, hi, unit, shift, activation
        self.raw = torch.zeros(shape, device=device, requires_grad=True)
        # colour parameters stored channels last (nk.channels_last): the composite reads a sample's channels together
        self.color_logit = nk.channels_last(torch.zeros((3, *shape), device=device)).requires_grad_()
        self.levels = pyramid
        self.raw_pyramid, self.color_pyramid = Pyramid(self.raw, pyramid, 3), Pyramid(self.color_logit, pyramid, 3)
        # the spherical harmonics' coefficients after the constant one (Grid's colour channels 3:), started at 0
        self.sh = nk.channels_last(torch.zeros((3 * ((sh_degree + 1) ** 2 - 1), *shape), device=device)
                                   ).requires_grad_()
        start = torch.tensor(np.clip(background, 0.01, 0.99), dtype=torch.float32, device=device)
        self.background_logit = torch.logit(start).requires_grad_()
        self.keep = torch.ones(shape, dtype=torch.bool, device=device)
        self.occupancy: nk.GridOccupancy | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.raw.shape)  # type: ignore[return-value]

    @property
    def centre(self) -> np.ndarray:
        return (np.asarray(self.lo) + np.asarray(self.hi)) / 2

    @property
    def extent(self) -> float:
        """The box's longest edge."""
        return float(np.max(np.asarray(self.hi) - np.asarray(self.lo)))

    @property
    def step(self) -> float:
        """Sample spacing: half the smallest voxel edge of the current level (the :class:`Grid` default)."""
        return 0.5 * float(((self.hi - self.lo) / np.array(self.shape)).min())

    def density(self) -> torch.Tensor:
        act = F.softplus if self.activation == "softplus" else torch.exp
        return act(self.raw_pyramid(self.raw) + self.shift) / self.unit * self.keep

    def color(self, view_dependent: bool = True) -> list[torch.Tensor]:
        """The :class:`Grid`'s colour channels in groups (join them with :func:`_stacked`): the base RGB, then the
        spherical harmonics' coefficients (unless not ``view_dependent``: the base RGB alone)."""
        rgb = torch.sigmoid(self.color_pyramid(self.color_logit))
        return [rgb, self.sh] if len(self.sh) and view_dependent else [rgb]

    def parameters(self) -> tuple[list[torch.Tensor], ...]:
        """What Adam steps, by learning rate (:func:`_rates`): raw density, colour logits (each with its coarse
        copies), background logits and the spherical harmonics (if any)."""
        return ([self.raw, *self.raw_pyramid.copies], [self.color_logit, *self.color_pyramid.copies],
                [self.background_logit]) + (([self.sh],) if len(self.sh) else ())

    def background(self) -> torch.Tensor:
        return torch.sigmoid(self.background_logit)

    def prune(self, seen: torch.Tensor, below: float) -> None:
        """Empty for good the voxels nobody sees and those below ``below`` (:func:`empty_below`); rebuild the
        occupancy grid the march skips by."""
        with torch.no_grad():
            self.keep &= seen
            if below > 0:
                self.keep &= ~empty_below(self.density(), self.unit, below)
            self.occupancy = nk.grid_occupancy(self.keep.float(), 0.0, OCCUPANCY_BLOCK)

    def upsample(self, shape: tuple[int, int, int], box: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Trilinear up-sampling of the parameters to ``shape`` (voxel centres as the grid's convention,
        ``align_corners=False``), onto the sub-box ``box`` (lo, hi) of the current one when given; a fine voxel is
        kept where any coarse voxel it interpolates is. Densities stay as they are: ``unit`` does not change."""
        lo, hi = box if box is not None else (self.lo, self.hi)
        if box is not None:  # each new voxel centre in the current box's normalised coordinates (-1, 1: its faces)
            axes = [torch.tensor(2 * (c.numpy() - a) / (b - a) - 1, dtype=torch.float32, device=self.raw.device)
                    for c, a, b in zip(voxel_centres(lo, hi, shape, "cpu"), self.lo, self.hi, strict=True)]
            where = torch.stack(torch.meshgrid(*axes, indexing="ij")[::-1], -1)[None]  # grid_sample's (z, y, x)

        def up(x: torch.Tensor) -> torch.Tensor:
            if not x.numel():  # no spherical harmonics
                return x.detach().new_zeros((*x.shape[:-3], *shape))
            if box is None:
                return resampled(x.detach(), shape).contiguous()
            lead = x.shape[:-3]
            flat = x.detach().reshape(1, -1, *x.shape[-3:]).float()
            out = F.grid_sample(flat, where, mode="bilinear", padding_mode="border", align_corners=False)
            return out.reshape(*lead, *shape).to(x.dtype).contiguous()

        with torch.no_grad():  # the coarse copies summed in, then new ones at the new size
            raw, color = self.raw_pyramid(self.raw), self.color_pyramid(self.color_logit)
        self.raw = up(raw).requires_grad_()
        self.color_logit = nk.channels_last(up(color)).requires_grad_()
        self.sh = nk.channels_last(up(self.sh)).requires_grad_()
        self.keep = up(self.keep.float()) > 0
        self.raw_pyramid = Pyramid(self.raw, self.levels, 3)
        self.color_pyramid = Pyramid(self.color_logit, self.levels, 3)
        self.lo, self.hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)

    def surface_box(self, origins: torch.Tensor, directions: torch.Tensor, backend, margin: int = 1
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): the box of the points of largest rendering weight along the rays (N, 3) that end on a surface
        (their largest sample weight at least :data:`SURFACE_WEIGHT`: a fog spread along the ray weighs each sample
        little), padded by ``margin`` voxels within the current box; the current box when fewer than a hundred rays
        end so."""
        with torch.no_grad():
            march = nk.grid_march(self.density(), self.lo, self.hi, origins, directions, 0.0, math.inf, self.step,
                                  occupancy=self.occupancy, backend=backend)
        ends = (march.max_weight >= SURFACE_WEIGHT) & torch.isfinite(march.max_weight_depth)
        if int(ends.sum()) < 100:
            return self.lo, self.hi
        points = (origins[ends] + march.max_weight_depth[ends, None] * directions[ends]).double().cpu().numpy()
        edge = (self.hi - self.lo) / np.array(self.shape)
        return np.maximum(points.min(0) - margin * edge, self.lo), np.minimum(points.max(0) + margin * edge, self.hi)

    def render_rays(self, origins, directions, near, backend, target: torch.Tensor | None = None,
                    spread: float | None = None, view_dependent: bool = True) -> _Rendered:
        """The rays' colour over the background and opacity; given their ``target`` colours (N, 3) also their
        per-sample colour loss (:func:`composited_sample_color`), given a ``spread`` margin their weight's spread
        along them beyond it (:func:`composited_depth_spread`, in units of the box's longest edge); differentiable
        in every parameter.
        Without ``view_dependent`` the spherical harmonics are left out (the base colour alone, as while they are
        0)."""
        groups = self.color(view_dependent)  # then channels composited beside the colour, peeled off after it
        if target is not None:  # the squared norm of each voxel's base colour
            groups.append(groups[0].square().sum(0, keepdim=True))
        image, opacity = nk.grid_composite(self.density(), _stacked(groups), self.lo, self.hi, origins, directions,
                                           near, math.inf, self.step, occupancy=self.occupancy,
                                           depths=spread is not None, backend=backend)
        sample_color = depth_spread = None
        if spread is not None:  # the depth rows, in units of the box's longest edge
            first, second, image = image[-2] / self.extent, image[-1] / self.extent ** 2, image[:-2]
            depth_spread = composited_depth_spread(first, second, opacity, spread)
        if target is not None:
            sample_color = composited_sample_color(image[:3], image[-1], opacity, target)
            image = image[:-1]
        rgb = view_colour(image, directions).T + (1 - opacity)[:, None] * self.background()
        return _Rendered(rgb, opacity, sample_color, depth_spread)

    @torch.no_grad()
    def grid(self, camera: Camera, prune: float = 0.0) -> Grid:
        """The model as a :class:`Grid` (the final grid: pruned once more below ``prune``)."""
        density = self.density()
        if prune > 0:
            density = torch.where(empty_below(density, self.unit, prune), 0.0, density)
        return Grid(density.contiguous(), torch.cat(self.color()).contiguous(), self.lo, self.hi, camera, self.step,
                    self.background().double().cpu().numpy())


class _Rays:
    """Every pixel of the training photos as a ray, drawn at random on the device."""

    def __init__(self, scene: Scene, views: list[int], device: torch.device, seed: int):
        self.images = torch.from_numpy(np.ascontiguousarray(scene.images[views])).to(device).view(-1, 3)
        self.h, self.w = scene.size
        # direction of pixel (u, v) of view i: Rᵀ K⁻¹ (u, v, 1)
        world_from_pixel = np.stack([scene.cameras[i].R.T @ np.linalg.inv(scene.cameras[i].K) for i in views])
        self.world_from_pixel = torch.tensor(world_from_pixel, dtype=torch.float32, device=device)
        self.centres = torch.tensor(np.stack([scene.cameras[i].center for i in views]), dtype=torch.float32,
                                    device=device)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)
        self.device = device

    def draw(self, n: int, jitter: float
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` random rays: origins (n, 3), directions (n, 3), near (n,) offsets in ``[0, jitter)``, colours (n, 3)
        and the training photo each comes from (n,: an index into the views the rays were made of)."""
        index = torch.randint(self.images.shape[0], (n,), generator=self.generator, device=self.device)
        view = index // (self.h * self.w)
        pixel = index % (self.h * self.w)
        uv1 = torch.stack([pixel % self.w, pixel // self.w, torch.ones_like(pixel)], 1).float()
        directions = (self.world_from_pixel[view] @ uv1[:, :, None])[:, :, 0]
        near = torch.rand(n, generator=self.generator, device=self.device) * jitter
        return self.centres[view], directions.contiguous(), near, self.images[index], view

    def every(self, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        """About ``count`` rays evenly spread over every pixel of every photo: origins (n, 3), directions (n, 3)."""
        index = torch.arange(0, self.images.shape[0], max(1, self.images.shape[0] // count), device=self.device)
        view, pixel = index // (self.h * self.w), index % (self.h * self.w)
        uv1 = torch.stack([pixel % self.w, pixel // self.w, torch.ones_like(pixel)], 1).float()
        return self.centres[view], (self.world_from_pixel[view] @ uv1[:, :, None])[:, :, 0].contiguous()


# ----------------------------------------------------------------------------- the fit


def fit_grid(scene: Scene, reference: int | str | None = None, config: GridFitConfig | None = None) -> FitResult:
    """Fit a dense :class:`Grid` to the scene's photos (module docstring).

    Args:
        scene: the capture (images, cameras, near/far).
        reference: the grid's reference camera (strokes default to it), index or name (default ``scene.reference``).
        config: settings (defaults: :class:`GridFitConfig`).

    Returns:
        A :class:`nvos.fit.FitResult` whose ``volume`` is the :class:`Grid` on ``config.device``; held-out PSNR,
        SSIM and fog share by view name; ``train_psnr`` over at most :data:`TRAIN_SCORE_VIEWS` training views.

    Raises:
        ValueError: bad settings, an unknown or held-out reference, fewer than two training views, a box that
            holds no voxel a training camera sees.
    """
    config = config or GridFitConfig()
    config.check()
    config = resolve_budget(config)
    ref, held, train, device = fit_views(scene, reference, config)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    lo, hi = fit_box(scene, train, config.box)
    fractions = upsample_fractions(config.upsample_at)
    final = config.final_resolution()
    shapes = [grid_shape(lo, hi, max(2, final >> (len(fractions) - k))) for k in range(len(fractions) + 1)]
    unit = float(((hi - lo) / np.array(shapes[-1])).min())
    # A ray across the longest edge crosses `final` voxels of edge `unit`: optical depth τ = act(shift)·final.
    depth = -math.log1p(-config.init_opacity) / final
    shift = math.log(math.expm1(depth)) if config.activation == "softplus" else math.log(depth)
    model = _GridModel(shapes[0], lo, hi, unit, shift, config.activation, border_colour(scene.images[train]), device,
                       config.sh_degree, config.pyramid_levels())
    train_cams = [scene.cameras[i] for i in train]
    model.prune(seen_voxels(train_cams, lo, hi, shapes[0], config.min_views, device), 0.0)
    if not bool(model.keep.any()):
        raise ValueError(f"no voxel of the box lo={lo.tolist()}, hi={hi.tolist()} is seen by {config.min_views} "
                         "training cameras; pass another --box or lower --min-views")
    rays = _Rays(scene, train, device, config.seed)
    exposure = Exposure(train_cams, device) if config.exposure else None
    gain = None if exposure is None else exposure.for_camera  # each scored view's gain
    synchronize(device)
    timings["load"] = time.perf_counter() - t0

    history: list[tuple[int, int, float, float]] = []
    level, step, spent, t_eval = 0, 0, 0.0, 0.0
    bar = tqdm(total=config.steps, desc="fit grid", unit="step", disable=not config.progress, leave=False)
    opt = _optimizer(model, exposure, config, device)
    t_opt = time.perf_counter()
    n_rays = config.rays()
    decay = config.learning_rate_decay()
    while True:
        spent = time.perf_counter() - t_opt - t_eval
        progress = config.budget_used(step, spent)
        if progress >= 1:
            break
        while level < len(fractions) and progress >= fractions[level]:
            level = _next_level(model, shapes, level, train_cams, config, device, rays)
            opt = _optimizer(model, exposure, config, device)
        view_dependent = progress >= config.sh_from
        rates = _rates(config)  # the model's groups; the exposure's (last) keeps its rate
        for group, lr in zip(opt.param_groups[:len(rates)], rates, strict=True):
            group["lr"] = lr * decay ** progress
        origins, directions, near, target, view = rays.draw(n_rays, model.step if config.jitter else 0.0)
        rendered = model.render_rays(origins, directions, near, config.backend,
                                     target if config.sample_color else None,
                                     spread=config.spread_margin if config.depth_spread > 0 else None,
                                     view_dependent=view_dependent)
        loss = F.mse_loss(rendered.rgb if exposure is None else exposure(rendered.rgb, view), target)
        if rendered.sample_color is not None:
            loss = loss + config.sample_color * rendered.sample_color.mean()
        if rendered.depth_spread is not None:
            loss = loss + config.depth_spread * rendered.depth_spread.mean()
        if config.opacity_entropy and progress >= config.entropy_from:
            loss = loss + config.opacity_entropy * binary_entropy(rendered.opacity)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        add_total_variation_grad(model.raw, config.tv_density, config.backend)
        add_total_variation_grad(model.color_logit, config.tv_color, config.backend)
        if len(model.sh) and view_dependent:
            add_total_variation_grad(model.sh, config.tv_color, config.backend)
        opt.step()
        step += 1
        bar.update(1)
        if config.eval_every and step % config.eval_every == 0:
            t = time.perf_counter()
            views = held or train[:1]
            grid = model.grid(scene.cameras[ref])
            score = float(np.mean([_psnr(grid, scene, v, config.backend, gain) for v in views]))
            history.append((step, level, spent, score))
            bar.set_postfix_str(f"{'x'.join(map(str, model.shape))} {'held-out' if held else 'train'} "
                                f"PSNR {score:.2f} dB")
            t_eval += time.perf_counter() - t
    bar.close()
    while level < len(fractions):  # the budget ran out early: the result still has the final resolution
        level = _next_level(model, shapes, level, train_cams, config, device, rays)
    synchronize(device)
    timings["optimise"] = time.perf_counter() - t_opt

    t = time.perf_counter()
    grid = model.grid(scene.cameras[ref], config.prune_below)
    if not bool((grid.density > 0).any()):
        raise ValueError(f"the fitted grid is empty after {step} steps: no voxel reached an opacity of "
                         f"{config.prune_below} over one voxel; fit longer (--steps, --time-limit) or lower "
                         "--prune-below")
    heldout, heldout_ssim, heldout_fog = score_views(grid, scene, held, backend=config.backend, gain=gain)
    scored = [train[int(k)] for k in np.unique(np.linspace(0, len(train) - 1, min(TRAIN_SCORE_VIEWS, len(train))
                                                           ).round().astype(int))]
    train_psnr = float(np.mean([_psnr(grid, scene, i, config.backend, gain) for i in scored]))
    timings["score"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    info: dict[str, Any] = dict(
        reference=scene.names[ref], holdout=[scene.names[i] for i in held], start_box=[lo.tolist(), hi.tolist()],
        box=[model.lo.tolist(), model.hi.tolist()],
        shape=list(grid.shape), levels=[list(s) for s in shapes], steps=step, time_limit=config.time_limit,
        optimise_seconds=spent, rays_per_step=n_rays, train_views=len(train),
        train_scored=[scene.names[i] for i in scored], kept=float((grid.density > 0).float().mean()),
        background=grid.background.tolist(), device=str(device))
    if exposure is not None:  # the gains, and the held-out views as the grid renders them without one
        gains = exposure.gains().detach().cpu().tolist()
        info["exposure"] = {scene.names[i]: g for i, g in zip(train, gains, strict=True)}
        info["heldout_gain"] = {scene.names[i]: exposure.for_camera(scene.cameras[i]).tolist() for i in held}
        info["heldout_psnr_without_gain"] = {scene.names[i]: _psnr(grid, scene, i, config.backend) for i in held}
    if device.type == "cuda":
        info["peak_cuda_bytes"] = int(torch.cuda.max_memory_allocated(device))
    return FitResult(grid, heldout, train_psnr, heldout_ssim, heldout_fog, history, timings, info)


def _rates(config: GridFitConfig) -> tuple[float, ...]:
    """The learning rate of each of :meth:`_GridModel.parameters`: the spherical harmonics' coefficients (colour
    units) take a quarter of the colour logits' (the sigmoid's steepest slope: the same step in colour; before
    ``sh_from`` they are not composited, so they have no gradient and Adam leaves them at 0)."""
    sh = (config.lr_color / 4,) if config.sh_degree else ()
    return (config.lr_density, config.lr_color, config.lr_background) + sh


def _optimizer(model: _GridModel, exposure: Exposure | None, config: GridFitConfig, device: torch.device
               ) -> torch.optim.Adam:
    """Adam over the model's parameters at :func:`_rates` (scheduled by the loop), then the photos' log gains at
    ``lr_exposure`` (constant: the loop's schedule zips the model's groups only)."""
    params = [{"params": p, "lr": lr} for p, lr in zip(model.parameters(), _rates(config), strict=True)]
    if exposure is not None:
        params.append({"params": [exposure.log_gain], "lr": config.lr_exposure})
    return adam(params, device)


def _next_level(model: _GridModel, shapes, level: int, cameras: list[Camera], config: GridFitConfig,
                device: torch.device, rays: _Rays) -> int:
    """Up-sample the model to the next level's shape and prune it there; the next level's index. Leaving the
    coarsest level, the box shrinks to the surfaces it renders (``config.tighten_box``) and ``shapes`` of the finer
    levels are made again for that box (in place)."""
    box = None
    if level == 0 and config.tighten_box:
        box = model.surface_box(*rays.every(SURFACE_BOX_RAYS), config.backend)
        final = config.final_resolution()
        shapes[1:] = [grid_shape(*box, max(2, final >> (len(shapes) - 1 - k))) for k in range(1, len(shapes))]
    level += 1
    model.upsample(shapes[level], box)
    model.prune(seen_voxels(cameras, model.lo, model.hi, shapes[level], config.min_views, device), config.prune_below)
    return level


def _psnr(grid: Grid, scene: Scene, view: int, backend: str | None,
          gain: Callable[[Camera], np.ndarray] | None = None) -> float:
    return psnr(fitted_photo(grid, scene.cameras[view], backend=backend, gain=gain), scene.images[view])


def grid_options() -> list[str]:
    """The :class:`GridFitConfig` fields that :class:`nvos.fit.FitConfig` lacks (the grid's own CLI flags)."""
    from .fit import FitConfig

    shared = {f.name for f in fields(FitConfig)}
    return [f.name for f in fields(GridFitConfig) if f.name not in shared]


__all__ = ["GridFitConfig", "add_total_variation_grad", "binary_entropy", "border_colour", "camera_box",
           "composited_depth_spread", "composited_sample_color", "empty_below", "fit_box", "fit_grid", "grid_options",
           "grid_shape", "parse_box", "seen_voxels", "total_variation", "upsample_fractions"]
