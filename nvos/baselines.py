"""Baselines of the NVOS evaluation, each a :class:`~nvos.select.Selection` scored like ours.

- ``projected_scribbles``: the foreground scribbles themselves, lifted into the volume and
  rendered into the test view.
- ``graph_cut_2d``: LazySnapping (Li et al. 2004) on the *reference* image: the fg and bg
  scribble colours are each clustered with K-means (64 clusters); a pixel's unary is
  ``E(fg) = d_F / (d_F + d_B)``, ``E(bg) = d_B / (d_F + d_B)`` with ``d_F`` / ``d_B`` its colour
  distance to the nearest fg / bg cluster centre, scribble pixels are hard constraints; the
  pairwise term between 4-neighbours is ``λ exp(−‖c_p − c_q‖² / (2 σ²))`` with colours in
  0–255 and σ = 10, λ = 50 (LazySnapping weighs smoothness far above its [0, 1] unary; on the
  small synthetic presets' reference views λ = 1 gave IoU 0.20 / 0.55 on easy / camouflage,
  λ = 50 gave 0.58 / 0.80: we report the baseline at the stronger setting). Solved exactly with
  ``nvos_kernels.maxflow_grid`` on a 1-plane grid.
- ``grabcut``: OpenCV ``cv2.grabCut`` on the reference image in mask mode, 10 iterations:
  fg scribbles are definite foreground, bg scribbles definite background, every other pixel
  starts as probable background.
- ``graph_cut_3d``: :func:`nvos.postprocess.graph_cut_baseline` (the post-processing MRF
  with the nearest-scribble ``v_IBR`` distance as unary) on the lifted scribbles.

Carrying a 2D mask into other views (``projected_scribbles``, ``graph_cut_2d``, ``grabcut``):
the mask on the scribbled view is lifted through the volume — every mask pixel labels the voxel
where its ray first gets opaque (the ``first-surface`` rule, T < γ) and every voxel in front of
it on the same ray (:meth:`~nvos.volumes.Volume.in_front`: they hold the rest of that pixel's opacity) — and
the labelled voxels are rendered like any selection. What the scribbled view does not see
(the object's back, what hides behind an occluder) is never selected: the weakness of 2D
methods that the 3D ones do not have.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .camera import Camera
from .config import option
from .postprocess import HARD, PostprocessConfig, graph_cut_baseline, solve
from .scribbles import Scribbles
from .select import SelectConfig, Selection, Strokes, as_strokes, lift, lift_views
from .volumes import Volume

BASELINES = ("projected_scribbles", "graph_cut_2d", "grabcut", "graph_cut_3d")
#: Baselines that run on the one scribbled photo: strokes on a second view mean nothing to them.
SINGLE_VIEW = ("projected_scribbles", "graph_cut_2d", "grabcut")


@dataclass
class BaselineConfig:
    """Settings of the baselines (defaults as DESIGN.md defines them)."""

    clusters: int = option(64, "2D graph cut: K-means clusters per scribble kind (LazySnapping: 64)")
    sigma: float = option(10.0, "2D graph cut: colour sigma of the pairwise term, in 0-255 units")
    smoothness: float = option(50.0, "2D graph cut: lambda, weight of the pairwise term (unaries lie in [0, 1])")
    grabcut_iterations: int = option(10, "GrabCut iterations")
    lift: str = option("weight", "3D graph cut: lifting rule of the scribbles (as the selection's --lift)")
    gamma: float = option(0.01, "lifting: transmittance threshold of the first-surface voxel")
    seed: int = option(0, "seed of K-means")


def lift_mask(volume: Volume, mask: np.ndarray, camera: Camera, gamma: float = 0.01, *,
              backend: str | None = None) -> torch.Tensor:
    """(*shape) bool voxels of a 2D mask on ``camera``'s view (see the module docstring)."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != camera.size:
        raise ValueError(f"mask is {mask.shape} but the view is {camera.size}")
    labels = torch.zeros(volume.shape, dtype=torch.bool, device=volume.device)
    if not mask.any():
        return labels
    background = ~mask
    if not background.any():  # lift wants both kinds: spare one corner pixel of a full-frame mask
        mask, background = mask.copy(), np.zeros_like(mask)
        mask[0, 0], background[0, 0] = False, True
    lifted = lift(volume, Scribbles(mask, background), camera, gamma, rule="first-surface", backend=backend)
    hit = torch.zeros(volume.shape, dtype=torch.bool, device=volume.device)
    hit[tuple(lifted.foreground.T)] = True
    return volume.in_front(camera, hit)


def as_selection(volume: Volume, labels: torch.Tensor, info: dict) -> Selection:
    return Selection(volume, labels.float(), labels, info)


def colour_distance_to_clusters(pixels: np.ndarray, samples: np.ndarray, clusters: int, seed: int) -> np.ndarray:
    """(N,) distance of each pixel colour to the nearest of ``clusters`` K-means centres of ``samples``."""
    k = max(1, min(clusters, len(samples)))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    _, _, centres = cv2.kmeans(samples.astype(np.float32), k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    d = torch.cdist(torch.from_numpy(pixels.astype(np.float32)), torch.from_numpy(centres))
    return d.amin(1).numpy()


def lazy_snapping(image: np.ndarray, scribbles: Scribbles, config: BaselineConfig | None = None, *,
                  backend: str | None = None, device: str | torch.device = "cpu") -> np.ndarray:
    """(H, W) bool LazySnapping mask of an (H, W, 3) float image in [0, 1] (module docstring); the cut runs on
    ``device`` (the volume's: a process's Taichi runs on one device)."""
    config = config or BaselineConfig()
    scribbles.check(image.shape[:2])
    h, w = image.shape[:2]
    rgb = image.reshape(-1, 3).astype(np.float64) * 255
    pos, neg = scribbles.positive.reshape(-1), scribbles.negative.reshape(-1)
    d_f = colour_distance_to_clusters(rgb, rgb[pos], config.clusters, config.seed)
    d_b = colour_distance_to_clusters(rgb, rgb[neg], config.clusters, config.seed + 1)
    total = np.maximum(d_f + d_b, 1e-9)
    cost_fg, cost_bg = d_f / total, d_b / total
    cost_fg[pos], cost_bg[pos] = 0, HARD
    cost_fg[neg], cost_bg[neg] = HARD, 0
    img = torch.from_numpy(image.astype(np.float64) * 255)
    edges = torch.zeros((3, 1, h, w), dtype=torch.float32)
    for axis in (0, 1):  # axis 0: +y (rows), 1: +x (columns)
        diff = img.diff(dim=axis)
        weight = config.smoothness * torch.exp(-(diff**2).sum(-1) / (2 * config.sigma**2))
        edges[axis + 1, 0].narrow(axis, 0, weight.shape[axis]).copy_(weight)
    as_grid = lambda c: torch.from_numpy(c.reshape(1, h, w)).float().to(device)  # noqa: E731
    labels, _, _ = solve(as_grid(cost_fg), as_grid(cost_bg), edges.to(device), backend=backend)
    return labels[0].cpu().numpy()


def grabcut(image: np.ndarray, scribbles: Scribbles, config: BaselineConfig | None = None) -> np.ndarray:
    """(H, W) bool OpenCV GrabCut mask in mask mode (module docstring)."""
    config = config or BaselineConfig()
    scribbles.check(image.shape[:2])
    mask = np.full(image.shape[:2], cv2.GC_PR_BGD, np.uint8)
    mask[scribbles.positive] = cv2.GC_FGD
    mask[scribbles.negative] = cv2.GC_BGD
    bgr = cv2.cvtColor((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(config.seed)
    cv2.grabCut(bgr, mask, None, bgd, fgd, config.grabcut_iterations, cv2.GC_INIT_WITH_MASK)
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


def run_baseline(name: str, volume: Volume, image: np.ndarray, scribbles: Scribbles | Strokes, camera: Camera | None,
                 config: BaselineConfig | None = None, *, backend: str | None = None) -> Selection:
    """One baseline by name (:data:`BASELINES`) as a :class:`Selection` of ``volume``.

    Args:
        name: which baseline.
        volume: the scene volume.
        image: (H, W, 3) float in [0, 1], the scribbled view's photo (2D methods run on it).
        scribbles: strokes on ``camera``'s view, or (camera, scribbles) per view (``camera`` None); the
            :data:`SINGLE_VIEW` methods take one view only.
        camera: the scribbled view.

    Returns:
        A selection; 2D methods keep their own mask on the scribbled view in ``info["mask_2d"]``.
    """
    config = config or BaselineConfig()
    strokes = as_strokes(scribbles, camera, volume)
    if name in SINGLE_VIEW and len(strokes) > 1:
        raise ValueError(f"{name} runs on one photo: it cannot take strokes on {len(strokes)} views")
    camera, scribbles = strokes[0]
    if name != "graph_cut_3d":
        scribbles.check(camera.size)
    t0 = time.perf_counter()
    two_d: dict[str, Callable[[], np.ndarray]] = {
        "projected_scribbles": lambda: scribbles.positive,
        "graph_cut_2d": lambda: lazy_snapping(image, scribbles, config, backend=backend, device=volume.device),
        "grabcut": lambda: grabcut(image, scribbles, config),
    }
    if name in two_d:
        mask = two_d[name]()
        labels = lift_mask(volume, mask, camera, config.gamma, backend=backend)
        info = {"method": name, "mask_2d": mask}
    elif name == "graph_cut_3d":
        lifted = lift_views(volume, strokes, config.gamma, rule=config.lift, backend=backend)
        empty = volume.alpha < SelectConfig().min_alpha  # as in ours: nothing there renders
        # the paper's energy: its seed term fades with distance only
        labels = graph_cut_baseline(volume, lifted, PostprocessConfig.paper(), empty, backend=backend)
        info = {"method": name}
    else:
        raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}")
    info["timings"] = {"total": time.perf_counter() - t0}
    return as_selection(volume, labels, info)
