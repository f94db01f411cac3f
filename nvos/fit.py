"""Fit an MPI to a capture's photos (`nvos fit`).

The MPI lives in a reference view; it is fitted by gradient descent through the
differentiable :func:`nvos_kernels.composite`, started from a plane-sweep cost volume so that
it converges in minutes.

1. **Margin**: just enough pixels around the reference frame to hold what the other training
   views see (their image borders warped onto the nearest and farthest plane), capped.
2. **Plane-sweep start** (:func:`sweep_init`): the training images warped onto the planes with
   :func:`nvos_kernels.warp_mean_var`, a fourth channel of ones counting the views that see
   each voxel, so mean and variance are over the views that do. The variance summed over RGB,
   box-filtered, is a matching cost; ``p_d = softmax_d(−cost / τ)`` is the initial
   per-ray depth distribution, turned into alpha by stick breaking
   (``α_d = p_d / max(1 − Σ_{k<d} p_k, 0.05)``: ``T_d α_d = p_d`` in front of the surface, while
   voxels hidden behind it start nearly empty instead of opaque; the farthest plane closes every
   ray; alpha capped at ``init_max_alpha``), and the colour of each voxel starts as the views'
   mean colour there.
3. **Gradient descent**: alpha = sigmoid(alpha logits), base colour = sigmoid(colour logits),
   optional NeX-style view-dependent coefficients ``k_n``; Adam with a learning rate per
   parameter; each step renders several random training views (or random crops of them)
   and minimises the mean squared error plus a total-variation prior on alpha and colour and
   an optional L1 sparsity prior on alpha. Along the reference rays (which run along the plane
   axis, so their weights ``T_d α_d`` are a cumulative product) mip-NeRF 360's distortion prior
   draws each ray's weight into one short run (default 0.001: less fog, selections that leak
   less, 0.5 dB on the synthetic presets) and DVGO's per-sample colour loss is optional.
4. **Coarse to fine**: the first levels fit a 2×, 4×, … down-sampled MPI to down-sampled
   photos (``c2f="image"``), or to the full-size photos (``c2f="grid"``, DVGO's growing grid);
   the logits are up-sampled bilinearly to the next level. Each level's alpha and colour logits
   are the sum of its planes and ``pyramid`` coarser copies (default 4, :data:`PYRAMID_MPI`), each
   half the size of the last and up-sampled bilinearly, all of them Adam parameters: a
   multi-resolution parametrisation, the same MPIs by another path (crisper surfaces, less fog,
   better held-out views). The planes themselves learn at ``fine_lr`` (0.3) of the copies' rate:
   the detail one pixel of one view asks for comes last.

Budget: at most ``steps`` steps and ``time_limit`` seconds of optimisation (shared out over the
levels). The default ``time_limit`` -1 is chosen by the device (:func:`resolve_budget`,
:data:`AUTO_TIME_LIMIT`: 300 s on the CPU, where a full-size capture would otherwise fit for
hours; no limit on CUDA); 0 is no limit. ``nvos fit`` / ``eval`` / ``select`` print the budget
(:func:`budget_line`) before fitting.

View-dependent colour (``basis > 0``): the colour of a voxel seen along a ray with direction
``(x, y, 1)`` in the reference camera frame (``x = d_x/d_z``, ``y = d_y/d_z``, divided by the
reference's half field of view ``(W/2)/f_x``, ``(H/2)/f_y``) is ``k0 + Σ_n B_n(x, y) k_n``
with ``B = (x, y, x·y, x² − y², x², y²)[:basis]``. A ray's direction is the same at every
plane, so rendering composites all coefficients as channels and combines them per pixel
(:func:`render_fitted`). The MPI stores ``color = [k0 (3), k_1 (3), …]``; everything that
reads only the base colour (selection, cut-outs) keeps working.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

import nvos_kernels as nk

from .camera import Camera, plane_homography
from .config import option
from .metrics import psnr, ssim
from .scene import Scene
from .timing import synchronize
from .volumes import MPI, Volume, disparity_depths
from .volumes.base import combine_basis

#: The view-dependent basis, in this order (``basis`` takes the first N).
BASIS_TERMS = ("x", "y", "xy", "x2-y2", "x2", "y2")

#: ``FitConfig.time_limit`` of this value is chosen by the device (:func:`resolve_budget`).
AUTO = -1.0
#: Seconds of optimisation an automatic budget allows, by device type (0: no limit, the step count
#: decides). On a CPU a full-size capture runs ~7 s a step (3000 steps: six hours); a CUDA GPU
#: runs the default 3000 steps in minutes. Other device types get the CPU's budget.
AUTO_TIME_LIMIT = {"cpu": 300.0, "cuda": 0.0}

#: ``lr_decay`` at -1, by volume: an MPI's rates stay constant (decayed to 0.1 or 0.3 its fits rendered 0.1-0.5 dB
#: worse at the CPU's size, ``benchmarks/RESULTS.md``, the planes' own learning rate); a grid's fall to 0.1 (DVGO's)
LR_DECAY_MPI, LR_DECAY_GRID = 1.0, 0.1
#: ``pyramid`` at -1, by volume: an MPI fits with 4 coarser copies (the synthetic
#: presets within 0.02 IoU of their exact MPIs, fog 4x less, fern +2.1 dB at 252x189 and +1.5 dB at 1008x756;
#: ``benchmarks/RESULTS.md``, the fit's multi-resolution parametrisation); a grid none until measured on its captures
PYRAMID_MPI, PYRAMID_GRID = 4, 0


@dataclass
class FitBudget:
    """The settings every fit has, whatever volume it fits (each a CLI option of ``nvos fit``, one flag for every
    kind): which views are held out, how long the fit may run, how its learning rates fall over that time, how many
    coarser copies its parameters have, where, and how it reports."""

    holdout: str = option("test", "views left out of the fit and scored: comma-separated indices or names; "
                                  "'test' = the scene's test view, 'every8' = every 8th view from the first (the "
                                  "LLFF protocol; any 'everyN'), 'none' = fit every view")
    steps: int = option(3000, "most optimisation steps in total (over all levels)")
    time_limit: float = option(AUTO, "stop after this many seconds of optimisation (0: no limit; -1: by device, "
                                     f"{AUTO_TIME_LIMIT['cpu']:.0f} s on the CPU, no limit on CUDA)")
    lr_decay: float = option(-1.0, "learning rates fall exponentially to this factor over the budget (steps or "
                                   "seconds, whichever is further along); 1: constant; -1: by volume, "
                                   f"{LR_DECAY_MPI:g} in an MPI, {LR_DECAY_GRID:g} in a grid")
    pyramid: int = option(-1, "alpha and colour logits (a grid's raw density and colour logits) as the planes (the "
                              "grid) plus this many coarser copies, each half the size of the last, up-sampled and "
                              "added, each its own Adam parameter: a coarse copy moves a whole region per step; 0: "
                              f"off; -1: by volume, {PYRAMID_MPI} in an MPI, {PYRAMID_GRID} in a grid")
    eval_every: int = option(100, "steps between held-out PSNR evaluations on the progress bar")
    seed: int = option(0, "seed of the fit's random draws (views, crops, rays, jitter)")
    device: str = option("cpu", "torch device: cpu or cuda")
    backend: str | None = option(None, "kernel backend: taichi or torch (default: $NVOS_BACKEND, else taichi)")
    progress: bool = option(True, "show a progress bar")

    def check_budget(self) -> None:
        """Raise ``ValueError`` for a setting of an integer field that is not an integer (``seed=1.0`` failed deep
        inside torch), a negative step count or time limit (-1: by device)."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("int", int) and (isinstance(value, bool) or not isinstance(value, int)):
                raise ValueError(f"{f.name} must be an integer, got {value!r}")
        if self.steps < 0 or (self.time_limit < 0 and self.time_limit != AUTO):
            raise ValueError(f"steps and time_limit must be >= 0 (time_limit -1: by device), got {self.steps}, "
                             f"{self.time_limit}")
        if not (self.lr_decay == -1 or 0 < self.lr_decay <= 1):
            raise ValueError(f"lr_decay must be in (0, 1] (or -1: by volume), got {self.lr_decay}")
        if not -1 <= self.pyramid <= 8:
            raise ValueError(f"pyramid must be in [0, 8] (or -1: by volume), got {self.pyramid}")

    #: ``lr_decay`` and ``pyramid`` at -1: the fitted volume's own (:data:`LR_DECAY_MPI`, :data:`LR_DECAY_GRID`,
    #: :data:`PYRAMID_MPI`, :data:`PYRAMID_GRID`)
    VOLUME_LR_DECAY: ClassVar[float] = LR_DECAY_MPI
    VOLUME_PYRAMID: ClassVar[int] = PYRAMID_MPI

    def learning_rate_decay(self) -> float:
        """The factor the learning rates fall to over the budget: ``lr_decay``, or at -1 the volume's own."""
        return by_volume(self.lr_decay, self.VOLUME_LR_DECAY)

    def pyramid_levels(self) -> int:
        """How many coarser copies the fit adds to its parameters: ``pyramid``, or at -1 the volume's own."""
        return int(by_volume(self.pyramid, self.VOLUME_PYRAMID))

    def budget_used(self, step: int, seconds: float) -> float:
        """How far along the budget a fit is after ``step`` steps and ``seconds`` of optimisation: steps or
        seconds, whichever is further (0 .. 1; the time limit resolved, :func:`resolve_budget`)."""
        by_steps = step / self.steps if self.steps else 1.0
        return max(by_steps, seconds / self.time_limit if self.time_limit > 0 else 0.0)


def by_volume(setting: float, volume_default: float) -> float:
    """A fit setting chosen by volume at -1 (``pyramid``, ``lr_decay``): ``setting``, or at -1 the fitted volume's
    own ``volume_default``."""
    return volume_default if setting < 0 else setting


@dataclass
class FitConfig(FitBudget):
    """Settings of one MPI fit (each field is also a CLI option of ``nvos fit``)."""

    planes: int = option(64, "number of MPI planes, uniform in disparity between the scene's near and far bounds")
    margin: int = option(-1, "MPI margin in pixels on every side; -1: just enough to cover the training views "
                             "(capped at --max-margin)")
    max_margin: int = option(200, "largest automatic margin in pixels (NeX uses 200 at 1008x756)")
    levels: int = option(2, "coarse-to-fine levels (1: fit at full size only; each coarser level halves the size)")
    coarse_fraction: float = option(0.3, "share of the steps and time spent on the coarser levels")
    views_per_step: int = option(4, "training views rendered per step")
    patch: int = option(0, "render random crops of this size instead of whole views (0: whole views)")
    lr_alpha: float = option(0.2, "Adam learning rate of the alpha logits")
    lr_color: float = option(0.1, "Adam learning rate of the colour logits")
    lr_basis: float = option(0.005, "Adam learning rate of the view-dependent coefficients")
    tv: float = option(0.005, "weight of the total-variation prior on alpha and colour (per voxel, L1, in x and y)")
    sparsity: float = option(0.0, "weight of the L1 prior on alpha (mean over voxels)")
    distortion: float = option(0.001, "weight of the distortion prior on the reference rays (mip-NeRF 360): each "
                                      "ray's rendering weight drawn together into one short interval, against fog "
                                      "(0: off, the fit before the prior existed)")
    sample_color: float = option(0.0, "weight of the per-sample colour loss on the reference view (DVGO): every "
                                      "voxel's colour against the photo's pixel, by its rendering weight")
    c2f: str = option("image", "coarse to fine: 'image' (coarse levels fit down-sampled photos) or 'grid' (coarse "
                               "planes fitted to the full-size photos, as DVGO grows its grid)")
    prune: float = option(0.01, "alpha below this is set to 0 in the saved MPI (fog no view needs)")
    basis: int = option(0, f"NeX-style view-dependent colour terms, 0-{len(BASIS_TERMS)} "
                           f"({', '.join(BASIS_TERMS)})")
    init: str = option("sweep", "initial MPI: 'sweep' (plane-sweep cost volume) or 'uniform'")
    temperature: float = option(0.002, "plane sweep: softmax temperature over the matching cost (RGB variance)")
    cost_window: int = option(5, "plane sweep: box filter size (pixels) of the matching cost")
    init_max_alpha: float = option(0.9, "plane sweep: largest starting alpha (0.999, the earlier default, starts "
                                        "crisper and renders 5-6 dB worse on the synthetic presets)")
    fine_lr: float = option(0.3, "with coarser copies (pyramid): the planes' own learning rate as a share of "
                                 "lr_alpha / lr_color: the full-resolution detail moves more slowly than the "
                                 "copies' regions, so what one view alone asks for is fitted last (synthetic "
                                 "presets +1.2 to +2.0 dB held out, fern +0.2, fog -18 to -38 %%); 1: the same rate")

    def check(self) -> None:
        """Raise ``ValueError`` naming the first bad setting."""
        if self.planes < 2:
            raise ValueError(f"planes must be >= 2, got {self.planes}")
        if self.margin < -1:
            raise ValueError(f"margin must be >= 0 (or -1 for automatic), got {self.margin}")
        if self.max_margin < 0:
            raise ValueError(f"max_margin must be >= 0, got {self.max_margin}")
        self.check_budget()
        if self.levels < 1:
            raise ValueError(f"levels must be >= 1, got {self.levels}")
        if not 0 <= self.coarse_fraction < 1:
            raise ValueError(f"coarse_fraction must be in [0, 1), got {self.coarse_fraction}")
        if self.views_per_step < 1:
            raise ValueError(f"views_per_step must be >= 1, got {self.views_per_step}")
        if self.patch < 0:
            raise ValueError(f"patch must be >= 0, got {self.patch}")
        if not 0 <= self.basis <= len(BASIS_TERMS):
            raise ValueError(f"basis must be in [0, {len(BASIS_TERMS)}], got {self.basis}")
        if self.c2f not in ("image", "grid"):
            raise ValueError(f"c2f must be 'image' or 'grid', got {self.c2f!r}")
        if self.init not in ("sweep", "uniform"):
            raise ValueError(f"init must be 'sweep' or 'uniform', got {self.init!r}")
        if not 0 < self.init_max_alpha < 1:
            raise ValueError(f"init_max_alpha must be in (0, 1), got {self.init_max_alpha}")
        if self.temperature <= 0 or self.cost_window < 1:
            raise ValueError(f"temperature must be > 0 and cost_window >= 1, got {self.temperature}, "
                             f"{self.cost_window}")
        if not 0 <= self.prune < 1:
            raise ValueError(f"prune must be in [0, 1), got {self.prune}")
        if not 0 < self.fine_lr <= 1:
            raise ValueError(f"fine_lr must be in (0, 1], got {self.fine_lr}")
        for name in ("lr_alpha", "lr_color", "lr_basis", "tv", "sparsity", "distortion", "sample_color"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class FitResult:
    """A fitted volume and how the fit went.

    Attributes:
        volume: the fitted volume (an MPI's ``color`` holds base RGB, then the view-dependent coefficients).
        heldout_psnr: final PSNR in dB of each held-out view at full size, by view name.
        heldout_ssim: final SSIM of each held-out view, by view name.
        heldout_fog: share of each held-out view's rendering weight carried by voxels with α < 0.1
            (:meth:`Volume.fog_share`), by view name.
        train_psnr: final mean PSNR of the training views at full size.
        history: (step, level, seconds, mean held-out PSNR) at each evaluation.
        timings: seconds for loading to the device, the plane sweep, the optimisation, the final scoring.
        info: settings and sizes (margin, planes, views, steps run, peak CUDA memory).
    """

    volume: Volume
    heldout_psnr: dict[str, float]
    train_psnr: float
    heldout_ssim: dict[str, float] = field(default_factory=dict)
    heldout_fog: dict[str, float] = field(default_factory=dict)
    history: list[tuple[int, int, float, float]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- budget


def auto_time_limit(device: str | torch.device) -> float:
    """Seconds an automatic budget allows on ``device`` (:data:`AUTO_TIME_LIMIT`; 0 = no limit)."""
    try:
        kind = torch.device(device).type
    except (RuntimeError, TypeError):
        kind = str(device)
    return AUTO_TIME_LIMIT.get(kind, AUTO_TIME_LIMIT["cpu"])


def resolve_budget(config: Any) -> Any:
    """``config`` with an automatic ``time_limit`` (-1) replaced by its device's (:func:`auto_time_limit`);
    an explicit one, 0 (no limit) included, is kept. Any fit's config dataclass with ``time_limit`` and
    ``device`` (:class:`FitConfig`, :class:`nvos.fit_grid.GridFitConfig`)."""
    if config.time_limit != AUTO:
        return config
    return replace(config, time_limit=auto_time_limit(config.device))


def budget_line(config: Any) -> str:
    """One line saying how long a fit with ``config`` (any fit's config: ``steps``, ``time_limit``, ``device``)
    may run, and which flags change it."""
    config = resolve_budget(config)
    limit = f"or {config.time_limit:g} s" if config.time_limit else "(no time limit)"
    return (f"fit budget: {config.steps} steps {limit} on {config.device} "
            f"(change with --steps / --time-limit, 0: no limit)")


def adam(params: list[dict], device: torch.device) -> torch.optim.Adam:
    """Adam (ε 1e-8) over the parameter groups, fused (one pass over each tensor instead of a dozen) on the devices
    torch fuses it on: in the grid fit's step on DTU at 200×150 (44M values, one CPU thread) 0.24 s → 0.16 s."""
    return torch.optim.Adam(params, eps=1e-8, fused=device.type in ("cpu", "cuda"))


# ----------------------------------------------------------------------------- geometry


def fit_views(scene: Scene, reference: int | str | None, config) -> tuple[int, list[int], list[int], torch.device]:
    """What any fit starts from: the reference view, the held-out and training views (``config.holdout``), and the
    device (``config.device``), each checked with a clear error (fewer than two training views, an unknown device,
    CUDA asked for where there is none)."""
    ref = scene.reference if reference is None else scene.view(reference)
    held = holdout_views(scene, ref, config.holdout)
    train = [i for i in range(len(scene)) if i not in held]
    if len(train) < 2:
        raise ValueError(f"fitting needs at least two training views, got {len(train)} of {len(scene)} "
                         f"({len(held)} held out)")
    try:
        device = torch.device(config.device)
    except RuntimeError as e:
        raise ValueError(f"unknown device {config.device!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for, but torch sees no CUDA GPU here")
    return ref, held, train, device


def holdout_views(scene: Scene, reference: int, spec: str) -> list[int]:
    """Indices of the held-out views named by ``spec`` (see :attr:`FitConfig.holdout`)."""
    spec = spec.strip()
    if spec in ("", "none"):
        return []
    if spec == "test":
        return [] if scene.test == reference else [scene.test]
    if spec.startswith("every"):
        try:
            step = int(spec[5:])
        except ValueError:
            step = 0
        if step < 2:
            raise ValueError(f"holdout {spec!r}: expected 'everyN' with N >= 2 (e.g. 'every8')")
        views = list(range(0, len(scene), step))
        if reference in views:
            raise ValueError(f"holdout {spec!r} holds out the reference view {scene.names[reference]!r}: "
                             f"choose another reference (--ref) or name the held-out views")
        return views
    views = sorted({scene.view(s.strip()) for s in spec.split(",") if s.strip()})
    if reference in views:
        raise ValueError(f"the reference view {scene.names[reference]!r} cannot be held out")
    return views


def auto_margin(ref: Camera, cameras: list[Camera], near: float, far: float, cap: int) -> int:
    """Smallest margin (pixels, a multiple of 4, at most ``cap``) whose planes hold the borders of
    every camera's image warped onto the nearest and farthest reference plane."""
    h, w = ref.size
    need = 0.0
    for cam in cameras:
        ch, cw = cam.size
        xs, ys = np.linspace(0, cw - 1, 9), np.linspace(0, ch - 1, 9)
        border = np.concatenate([np.stack([xs, np.zeros(9)], 1), np.stack([xs, np.full(9, ch - 1)], 1),
                                 np.stack([np.zeros(9), ys], 1), np.stack([np.full(9, cw - 1), ys], 1)])
        pts = np.concatenate([border, np.ones((len(border), 1))], 1)
        for H_cam_from_ref in plane_homography(ref, cam, np.array([near, far])):
            p = pts @ np.linalg.inv(H_cam_from_ref).T
            front = p[:, 2] > 0
            if not front.any():
                continue
            uv = p[front, :2] / p[front, 2:]
            over = np.concatenate([-uv[:, 0], uv[:, 0] - (w - 1), -uv[:, 1], uv[:, 1] - (h - 1)])
            need = max(need, float(over.max()))
    return int(min(cap, 4 * math.ceil(max(need, 0.0) / 4)))


def ray_basis(ref: Camera, cam: Camera, terms: int) -> torch.Tensor:
    """(terms, H, W) view-dependent basis ``B_n`` at each pixel of ``cam`` (module docstring)."""
    h, w = cam.size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T  # camera frame
    d = rays @ cam.R @ ref.R.T  # R_ref R_camᵀ d: the same ray direction in the reference frame
    x = d[..., 0] / d[..., 2] / ((ref.width / 2) / ref.K[0, 0])
    y = d[..., 1] / d[..., 2] / ((ref.height / 2) / ref.K[1, 1])
    all_terms = [x, y, x * y, x * x - y * y, x * x, y * y]
    return torch.from_numpy(np.stack(all_terms[:terms]).astype(np.float32)) if terms else torch.zeros(0, h, w)


def render_fitted(volume: Volume, camera: Camera, *, backend: str | None = None) -> torch.Tensor:
    """Render a fitted volume into ``camera``: (3, H, W) in [0, 1]: its :meth:`Volume.render` (a grid's includes its
    spherical harmonics); an MPI with view-dependent coefficients combines them per pixel (module docstring)."""
    terms = (volume.color.shape[0] - 3) // 3
    if terms == 0 or volume.kind != "mpi":
        return volume.render(camera, backend=backend)[0].clamp(0, 1)
    image, _ = volume.render(camera, volume.color, backend=backend)
    basis = ray_basis(volume.camera, camera, terms).to(image)
    return combine_basis(image, basis).clamp(0, 1)


# ----------------------------------------------------------------------------- plane sweep


def sweep_init(images: torch.Tensor, H_src_from_ref: torch.Tensor, out_hw: tuple[int, int], temperature: float,
               window: int, *, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Initial alpha and colour from a plane-sweep cost volume (module docstring, step 2).

    Args:
        images: (M, 3, h, w) training images.
        H_src_from_ref: (M, D, 3, 3) homographies, MPI pixels -> pixels of image m.
        out_hw: (H', W') of the MPI planes.

    Returns:
        alpha (D, H', W') and colour (3, D, H', W'), both in (0, 1).
    """
    ones = torch.ones_like(images[:, :1])
    mean, var = nk.warp_mean_var(torch.cat([images, ones], 1), H_src_from_ref, out_hw, backend=backend)
    seen = mean[3]  # fraction of the M views that see each voxel
    count = seen * images.shape[0]
    safe = seen.clamp_min(1e-6)
    color = mean[:3] / safe
    second = (var[:3] + mean[:3] ** 2) / safe
    del var
    cost = (second - color**2).clamp_min(0).sum(0)  # variance over the views that see the voxel
    del second
    # Voxels seen by fewer than two views carry no evidence: give them the worst cost.
    cost = torch.where(count > 1.5, cost, cost.new_full((), 1.0))
    if window > 1:
        cost = F.avg_pool2d(cost[None], window, stride=1, padding=window // 2, count_include_pad=False)[0]
    p = torch.softmax(-cost / temperature, dim=0)
    del cost
    remaining = 1 - (torch.cumsum(p, 0) - p)
    # Behind the likely surface the remaining mass is tiny: floor it so that hidden voxels start
    # nearly empty instead of opaque (no view's gradient would ever clear them).
    alpha = (p / remaining.clamp_min(0.05)).clamp(1e-3, 1 - 1e-3)
    alpha[-1] = 1 - 1e-3  # the farthest plane closes every ray
    color = torch.where(count > 0.5, color, color.new_full((), 0.5)).clamp(1e-3, 1 - 1e-3)
    return alpha, color


# ----------------------------------------------------------------------------- fitting


@dataclass
class _Level:
    """Photos, cameras and homographies at one coarse-to-fine scale."""

    factor: float
    plane_camera: Camera
    images: torch.Tensor  # (N, 3, h, w)
    cameras: list[Camera]
    H_mpi_from_cam: torch.Tensor  # (N, D, 3, 3)
    basis: torch.Tensor  # (N, terms, h, w)
    ref_photo: torch.Tensor  # (3, H', W') the reference photo on the planes' pixel grid (0 where it has none)
    ref_seen: torch.Tensor  # (H', W') True where the reference photo covers the planes


def _level(scene: Scene, plane_camera: Camera, ref: int, depths: np.ndarray, factor: float, terms: int,
           device: torch.device, *, full_photos: bool = False) -> _Level:
    """One level: planes at ``factor`` of full size, photos at that size too or (``full_photos``) at full size."""
    import cv2

    pcam = plane_camera if factor == 1 else plane_camera.scaled(factor)
    if factor == 1 or full_photos:
        cams, imgs = list(scene.cameras), scene.images
    else:
        cams = [c.scaled(factor) for c in scene.cameras]
        size = (cams[0].width, cams[0].height)
        imgs = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in scene.images])
    H = np.stack([np.linalg.inv(plane_homography(pcam, c, depths)) for c in cams])
    basis = torch.stack([ray_basis(scene.cameras[ref], c, terms) for c in cams])
    # The reference rays run along the plane axis: its photo warped by any plane's homography lands on them.
    photo = cv2.warpPerspective(np.ascontiguousarray(imgs[ref]), H[ref, 0], (pcam.width, pcam.height))
    seen = cv2.warpPerspective(np.ones(imgs[ref].shape[:2], np.float32), H[ref, 0], (pcam.width, pcam.height)) > 0.99
    return _Level(factor, pcam, torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))).to(device),
                  cams, torch.from_numpy(H).float().to(device), basis.to(device),
                  torch.from_numpy(np.ascontiguousarray(photo.transpose(2, 0, 1))).float().to(device),
                  torch.from_numpy(seen).to(device))


def _shift(H: torch.Tensor, x0: int, y0: int) -> torch.Tensor:
    """Homographies of a crop whose pixel (0, 0) is pixel (x0, y0) of the view."""
    T = torch.eye(3, dtype=H.dtype, device=H.device)
    T[0, 2], T[1, 2] = x0, y0
    return H @ T


def _tv(x: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference of neighbours along the last two axes."""
    return (x[..., 1:, :] - x[..., :-1, :]).abs().mean() + (x[..., :, 1:] - x[..., :, :-1]).abs().mean()


def reference_ray_weights(alpha: torch.Tensor) -> torch.Tensor:
    """(D, H, W) rendering weight ``T_d α_d`` of every voxel along the reference rays (which run along the
    plane axis), differentiable: the torch twin of :func:`nvos_kernels.transmittance` is plain torch ops."""
    return nk.transmittance(alpha, backend="torch") * alpha


def distortion_loss(weights: torch.Tensor) -> torch.Tensor:
    """Mean over rays of mip-NeRF 360's distortion ``Σ_{i,j} w_i w_j |s_i − s_j| + ⅓ Σ_i w_i² δ`` for
    (D, H, W) weights on D equal intervals of ``s`` in [0, 1] (plane d at ``s = (d + ½)/D``, ``δ = 1/D``;
    the planes are uniform in disparity). Zero only for a ray whose weight sits in one voxel and is
    small; lowest, for a given opacity, when the weight is in one short run. O(D) by prefix sums:
    the pair term is ``2 Σ_i w_i (s_i W_{<i} − S_{<i})``.
    """
    d = weights.shape[0]
    s = (torch.arange(d, device=weights.device, dtype=weights.dtype) + 0.5).view(-1, 1, 1) / d
    ws = weights * s
    before_w = torch.cumsum(weights, 0) - weights
    before_ws = torch.cumsum(ws, 0) - ws
    pairs = 2 * (ws * before_w - weights * before_ws).sum(0)
    return (pairs + (weights**2).sum(0) / (3 * d)).mean()


def sample_color_loss(weights: torch.Tensor, color: torch.Tensor, photo: torch.Tensor,
                      seen: torch.Tensor) -> torch.Tensor:
    """DVGO's per-sample colour loss on the reference rays: ``Σ_d w_d · mean_rgb (c_d − I)²`` averaged
    over the pixels the photo covers. Mixing colours along a ray is penalised even where the mix
    renders right; the weight moves onto the voxels that match the photo."""
    error = ((color - photo[:, None]) ** 2).mean(0)  # (D, H, W)
    return (weights * error).sum(0)[seen].mean()


class _Model:
    """The fitted parameters (logits and coefficients) with rendering and losses; ``pyramid`` coarser copies
    of the alpha and colour logits (``FitConfig.pyramid``) are added to them, up-sampled."""

    def __init__(self, alpha: torch.Tensor, color: torch.Tensor, terms: int, pyramid: int = 0):
        self.alpha_logit = torch.logit(alpha).contiguous().requires_grad_()
        self.color_logit = torch.logit(color).contiguous().requires_grad_()
        shape = (3 * terms, *alpha.shape)
        self.coef = torch.zeros(shape, dtype=alpha.dtype, device=alpha.device).requires_grad_()
        self.levels = pyramid
        self.alpha_pyramid, self.color_pyramid = Pyramid(self.alpha_logit, pyramid), Pyramid(self.color_logit, pyramid)

    def parameters(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The alpha and the colour parameters (the planes, then their coarse copies)."""
        return [self.alpha_logit, *self.alpha_pyramid.copies], [self.color_logit, *self.color_pyramid.copies]

    def logits(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The alpha and colour logits: the planes plus their coarse copies up-sampled to them."""
        return self.alpha_pyramid(self.alpha_logit), self.color_pyramid(self.color_logit)

    def volumes(self, prune: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        alpha_logit, color_logit = self.logits()
        alpha = torch.sigmoid(alpha_logit)
        if prune:
            alpha = torch.where(alpha < prune, 0.0, alpha)
        color = torch.sigmoid(color_logit)
        values = torch.cat([color, self.coef]) if self.coef.shape[0] else color
        return alpha, values

    def render(self, alpha, values, H, basis, out_hw, backend) -> torch.Tensor:
        image, _ = nk.composite(alpha, values, H, out_hw, backend=backend)
        return combine_basis(image, basis)

    def upsample(self, size: tuple[int, int]) -> None:
        """The next level: the logits (coarse copies summed in) up-sampled to ``size``, new zero coarse copies."""
        def up(x: torch.Tensor) -> torch.Tensor:
            if x.numel() == 0:
                return x.detach().new_zeros((*x.shape[:-2], *size)).requires_grad_()
            return resampled(x.detach(), size).contiguous().requires_grad_()

        with torch.no_grad():
            alpha, color = self.logits()
        self.alpha_logit, self.color_logit, self.coef = up(alpha), up(color), up(self.coef)
        self.alpha_pyramid = Pyramid(self.alpha_logit, self.levels)
        self.color_pyramid = Pyramid(self.color_logit, self.levels)


class Pyramid:
    """A multi-resolution parametrisation of a parameter ``x`` (``FitConfig.pyramid``, ``GridFitConfig.pyramid``):
    ``levels`` coarser copies over its last ``dims`` axes (an MPI's plane axes, a grid's three), each half the size
    of the last and zero at the start, each its own Adam parameter; the values are ``x`` plus the copies resized
    to it (bilinear or trilinear, voxel centres aligned). The same values as ``x`` alone can take, another path to
    them: a copy's step moves a whole region at once."""

    def __init__(self, like: torch.Tensor, levels: int, dims: int = 2):
        self.dims = dims
        size = like.shape[like.dim() - dims:]
        self.copies = [like.detach().new_zeros((*like.shape[:like.dim() - dims],
                                                 *(max(1, -(-n // 2**k)) for n in size))).requires_grad_()
                       for k in range(1, levels + 1)]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        size = tuple(x.shape[x.dim() - self.dims:])
        for copy in self.copies:
            x = x + resampled(copy, size)
        return x


def resampled(x: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    """``x`` resized to ``size`` in its last ``len(size)`` (2 or 3) axes, bilinearly or trilinearly with voxel
    centres aligned (``align_corners=False``); differentiable."""
    n = len(size)
    if tuple(x.shape[x.dim() - n:]) == tuple(size):
        return x
    lead = x.shape[:x.dim() - n]
    flat = x.reshape(1, -1, *x.shape[x.dim() - n:])
    out = F.interpolate(flat, size=size, mode="bilinear" if n == 2 else "trilinear", align_corners=False)
    return out.reshape(*lead, *size)


def _schedule(config: FitConfig) -> list[tuple[float, int, float]]:
    """(scale factor, steps, seconds) per level, coarsest first."""
    n = config.levels
    shares = [1.0] if n == 1 else [config.coarse_fraction / (n - 1)] * (n - 1) + [1 - config.coarse_fraction]
    steps = [int(round(config.steps * s)) for s in shares]
    steps[-1] = config.steps - sum(steps[:-1])
    return [(2.0 ** -(n - 1 - i), steps[i], config.time_limit * shares[i]) for i in range(n)]


def fit(scene: Scene, reference: int | str | None = None, config: FitConfig | None = None) -> FitResult:
    """Fit an MPI in view ``reference`` to the scene's photos (module docstring).

    Args:
        scene: the capture (images, cameras, near/far).
        reference: reference view index or name (default ``scene.reference``).
        config: settings (defaults: :class:`FitConfig`).

    Returns:
        A :class:`FitResult`; ``result.volume`` is on ``config.device``.

    Raises:
        ValueError: bad settings, an unknown or held-out reference, fewer than two training views,
            or a reference whose planes no training view sees.
    """
    config = config or FitConfig()
    config.check()
    config = resolve_budget(config)
    ref, held, train, device = fit_views(scene, reference, config)
    rng = np.random.default_rng(config.seed)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    ref_cam = scene.cameras[ref]
    depths = disparity_depths(scene.near, scene.far, config.planes)
    margin = config.margin if config.margin >= 0 else auto_margin(
        ref_cam, [scene.cameras[i] for i in train], scene.near, scene.far, config.max_margin)
    plane_camera = ref_cam.padded(margin)
    terms = config.basis
    decay = config.learning_rate_decay()
    schedule = _schedule(config)
    levels = [_level(scene, plane_camera, ref, depths, f, terms, device, full_photos=config.c2f == "grid")
              for f, _, _ in schedule]
    timings["load"] = time.perf_counter() - t0

    # Start at the coarsest level.
    t = time.perf_counter()
    first = levels[0]
    hw = first.plane_camera.size
    if config.init == "sweep":
        H_src_from_mpi = torch.linalg.inv(first.H_mpi_from_cam[train].double()).float()
        alpha, color = sweep_init(first.images[train], H_src_from_mpi, hw, config.temperature,
                                  config.cost_window, backend=config.backend)
        alpha = alpha.clamp(max=config.init_max_alpha)
    else:
        alpha = torch.full((config.planes, *hw), 0.05, device=device)
        alpha[-1] = 0.999
        color = torch.full((3, config.planes, *hw), 0.5, device=device)
    model = _Model(alpha, color, terms, config.pyramid_levels())
    del alpha, color
    synchronize(device)
    timings["sweep"] = time.perf_counter() - t

    history: list[tuple[int, int, float, float]] = []
    t_opt = time.perf_counter()
    step = 0
    bar = tqdm(total=config.steps, desc="fit", unit="step", disable=not config.progress, leave=False)
    for li, ((_, n_steps, seconds), lv) in enumerate(zip(schedule, levels, strict=True)):
        if li > 0:
            model.upsample(lv.plane_camera.size)
        params = []  # the planes at fine_lr of the rate when coarse copies share their work, the copies at the rate
        for (planes, *copies), lr in zip(model.parameters(), (config.lr_alpha, config.lr_color), strict=True):
            params.append({"params": [planes], "lr": lr * (config.fine_lr if copies else 1.0)})
            if copies:
                params.append({"params": copies, "lr": lr})
        if terms:
            params.append({"params": [model.coef], "lr": config.lr_basis})
        opt = adam(params, device)
        rates = [group["lr"] for group in opt.param_groups]
        h, w = lv.images.shape[-2:]
        t_level = time.perf_counter()
        for _ in range(n_steps):
            if seconds and time.perf_counter() - t_level >= seconds:
                break
            if decay < 1:
                share = decay ** min(config.budget_used(step, time.perf_counter() - t_opt), 1.0)
                for group, lr in zip(opt.param_groups, rates, strict=True):
                    group["lr"] = lr * share
            opt.zero_grad(set_to_none=True)
            alpha, values = model.volumes()
            loss = 0.0
            for v in rng.choice(train, size=min(config.views_per_step, len(train)), replace=False):
                H, target, basis = lv.H_mpi_from_cam[v], lv.images[v], lv.basis[v]
                out_hw = (h, w)
                if config.patch and (config.patch < h or config.patch < w):
                    ph, pw = min(config.patch, h), min(config.patch, w)
                    y0, x0 = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
                    H = _shift(H, x0, y0)
                    target = target[:, y0 : y0 + ph, x0 : x0 + pw]
                    basis = basis[:, y0 : y0 + ph, x0 : x0 + pw]
                    out_hw = (ph, pw)
                rgb = model.render(alpha, values, H, basis, out_hw, config.backend)
                loss = loss + F.mse_loss(rgb, target)
            loss = loss / min(config.views_per_step, len(train))
            if config.tv:
                loss = loss + config.tv * (_tv(alpha) + _tv(values[:3]))
            if config.sparsity:
                loss = loss + config.sparsity * alpha.mean()
            if config.distortion or config.sample_color:
                weights = reference_ray_weights(alpha)
                if config.distortion:
                    loss = loss + config.distortion * distortion_loss(weights)
                if config.sample_color:
                    loss = loss + config.sample_color * sample_color_loss(weights, values[:3], lv.ref_photo,
                                                                          lv.ref_seen)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if config.eval_every and step % config.eval_every == 0:
                score = _evaluate(model, lv, held or train[:1], config.backend)
                history.append((step, li, time.perf_counter() - t_opt, score))
                bar.set_postfix_str(f"level {li + 1}/{len(levels)} {'held-out' if held else 'train'} "
                                    f"PSNR {score:.2f} dB")
        del opt
    bar.close()
    synchronize(device)
    timings["optimise"] = time.perf_counter() - t_opt

    t = time.perf_counter()
    with torch.no_grad():
        alpha, values = model.volumes(config.prune)
        mpi = MPI(alpha.detach().contiguous(), values.detach().contiguous(), depths, ref_cam, margin)
    full = levels[-1]
    heldout, heldout_ssim, heldout_fog = score_views(mpi, scene, held, backend=config.backend)
    train_psnr = float(np.mean([_psnr_view(model, full, i, config.backend, config.prune) for i in train]))
    timings["score"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    info: dict[str, Any] = dict(reference=scene.names[ref], holdout=[scene.names[i] for i in held], margin=margin,
                                planes=config.planes, shape=list(mpi.shape), channels=int(mpi.color.shape[0]),
                                steps=step, time_limit=config.time_limit, train_views=len(train),
                                device=str(device))
    if device.type == "cuda":
        info["peak_cuda_bytes"] = int(torch.cuda.max_memory_allocated(device))
    return FitResult(mpi, heldout, train_psnr, heldout_ssim, heldout_fog, history, timings, info)


def fit_mpi(scene: Scene, reference: int | str | None = None, config: FitConfig | None = None) -> MPI:
    """Fit an MPI in view ``reference`` to the scene's photos; see :func:`fit`."""
    return fit(scene, reference, config).volume


def fitted_photo(volume: Volume, camera: Camera, *, backend: str | None = None,
                 gain: Callable[[Camera], np.ndarray] | None = None) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]: the fitted volume rendered into ``camera`` as its photo would show it
    (:func:`render_fitted`, times ``gain(camera)`` (3,) when given)."""
    image = render_fitted(volume, camera, backend=backend).cpu().numpy().transpose(1, 2, 0)
    return image if gain is None else np.clip(image * gain(camera).astype(np.float32), 0, 1)


def score_views(volume: Volume, scene: Scene, views: list[int], *, backend: str | None = None,
                gain: Callable[[Camera], np.ndarray] | None = None
                ) -> tuple[dict[str, float], dict[str, float], dict[str, float]]:
    """PSNR, SSIM and fog share (:meth:`Volume.fog_share`) of a fitted volume of any kind (rendered by
    :func:`render_fitted`, times ``gain(camera)`` (3,) when given: :meth:`nvos.exposure.Exposure.for_camera`) in
    each of ``views``, by view name."""
    scores: tuple[dict[str, float], dict[str, float], dict[str, float]] = ({}, {}, {})
    for i in views:
        image = fitted_photo(volume, scene.cameras[i], backend=backend, gain=gain)
        name = scene.names[i]
        scores[0][name] = psnr(image, scene.images[i])
        scores[1][name] = ssim(image, scene.images[i])
        scores[2][name] = volume.fog_share(scene.cameras[i], backend=backend)
    return scores


@torch.no_grad()
def _render_view(model: _Model, lv: _Level, view: int, backend, prune: float = 0.0) -> torch.Tensor:
    alpha, values = model.volumes(prune)
    h, w = lv.images.shape[-2:]
    return model.render(alpha, values, lv.H_mpi_from_cam[view], lv.basis[view], (h, w), backend).clamp(0, 1)


def _psnr_view(model: _Model, lv: _Level, view: int, backend, prune: float = 0.0) -> float:
    return psnr(_render_view(model, lv, view, backend, prune).cpu().numpy(), lv.images[view].cpu().numpy())


def _evaluate(model: _Model, lv: _Level, views: list[int], backend) -> float:
    return float(np.mean([_psnr_view(model, lv, v, backend) for v in views]))


# ----------------------------------------------------------------------------- CLI


def load_fit_scene(spec: str, scale: float = 1.0, device: str = "cpu") -> Scene:
    """The scene ``nvos fit`` was pointed at: a capture folder or ``synthetic:PRESET[:SIZE[:SEED]]`` (generated on
    ``device``; ``nvos.io.open_scene``, imported only here)."""
    if scale <= 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    if not str(spec).startswith("synthetic:") and not Path(spec).exists():
        raise FileNotFoundError(f"{spec}: no such capture folder (or use synthetic:PRESET[:SIZE])")
    try:
        from .io import open_scene
    except ImportError as e:
        raise ValueError(f"reading scenes needs nvos.io.open_scene, which is not available ({e})") from None
    return open_scene(spec, scale, device=device)


def add_fit_flags(parser, skip: tuple[str, ...] = ()) -> None:
    """Both fits' settings as flags, less ``skip``: every :class:`FitConfig` field, then the grid fit's own
    (:class:`~nvos.fit_grid.GridFitConfig` fields the MPI fit lacks) in a group; a field of both is one flag
    (their defaults agree)."""
    from .config import add_options
    from .fit_grid import GridFitConfig, grid_options

    add_options(parser, FitConfig, skip=skip)
    grid_only = grid_options()
    add_options(parser.add_argument_group("grid fit (with --volume grid; the fit options above named in both apply "
                                          "to both)"),
                GridFitConfig, skip=tuple(f.name for f in fields(GridFitConfig) if f.name not in grid_only))


def fit_config_from_flags(args, kind: str):
    """The fit settings of volume ``kind`` (``mpi``: :class:`FitConfig`, ``grid``: ``GridFitConfig``) from the
    flags of :func:`add_fit_flags` (fields a command set itself, absent from ``args``, keep their defaults).

    Raises:
        ValueError: a flag of the other kind was set away from its default (a mistake, not something to
            ignore).
    """
    from .config import from_args
    from .fit_grid import GridFitConfig

    config_class, other_class, other = (GridFitConfig, FitConfig, "mpi") if kind == "grid" else (
        FitConfig, GridFitConfig, "grid")
    own = {f.name for f in fields(config_class)}
    defaults = {f.name: f.default for f in fields(other_class) if f.name not in own}
    given = [n for n, d in defaults.items() if getattr(args, n, d) != d]
    if given:
        flags = ", ".join("--" + n.replace("_", "-") for n in given)
        raise ValueError(f"{flags} apply only to --volume {other}, not --volume {kind}")
    return from_args(config_class, args)


def register(subparsers) -> None:
    """Add ``nvos fit`` to the CLI (``--volume mpi``, the default, or ``grid``: :mod:`nvos.fit_grid`)."""
    from .fit_grid import fit_grid

    p = subparsers.add_parser(
        "fit", help="fit an MPI (or, --volume grid, a dense grid) to a capture's photos",
        description="Fit a multiplane image (MPI) in a reference view to the photos of a capture by gradient descent "
                    "through the differentiable compositing kernel, started from a plane-sweep cost volume and "
                    "refined coarse to fine. Shows held-out PSNR on the progress bar and writes the MPI (.npz) to "
                    "--out. With --volume grid it fits a dense density + colour grid on a world-space box instead "
                    "(for captures around an object; the grid options below).")
    p.add_argument("scene", metavar="SCENE", help="capture folder (LLFF poses_bounds.npy, IDR cameras_sphere.npz, "
                                                  "NeRF transforms.json) or synthetic:PRESET[:SIZE[:SEED]]")
    p.add_argument("--volume", choices=("mpi", "grid"), default="mpi",
                   help="what to fit: an MPI in the reference view, or a dense grid on a world box (default: mpi)")
    p.add_argument("--ref", default=None, help="reference view, index or name (default: the scene's reference)")
    p.add_argument("--scale", type=float, default=1.0, help="image scale for loading the capture (default: 1.0)")
    p.add_argument("--out", default=None, help="output volume file (default: mpi.npz; grid.npz with --volume grid)")
    add_fit_flags(p)

    def run(args) -> int:
        out = args.out or f"{args.volume}.npz"
        config = fit_config_from_flags(args, args.volume)
        fit_fn = fit_grid if args.volume == "grid" else fit
        config.check()
        scene = load_fit_scene(args.scene, args.scale, config.device)
        print(budget_line(config), flush=True)
        result = fit_fn(scene, args.ref, config)
        result.volume.save(out)
        scores = "  ".join(f"{k} {v:.2f} dB (SSIM {result.heldout_ssim[k]:.3f}, fog {result.heldout_fog[k]:.2f})"
                           for k, v in result.heldout_psnr.items()) or "none held out"
        if args.volume == "grid":
            lo, hi = (", ".join(f"{c:.3g}" for c in corner) for corner in result.info["box"])
            what = f"grid {'x'.join(map(str, result.volume.shape))} on the box ({lo}) .. ({hi})"
        else:
            d, hh, ww = result.volume.shape
            what = f"{d} planes x {hh}x{ww} (margin {result.info['margin']})"
        print(f"fitted {what} in {result.timings['total']:.1f} s, {result.info['steps']} steps; held-out PSNR: "
              f"{scores}; train PSNR {result.train_psnr:.2f} dB")
        print(f"wrote {out}")
        return 0

    p.set_defaults(run=run)
