"""The selection pipeline: scribbles on a view -> a per-voxel selection of the MPI.

1. Lift: each scribble pixel goes to the voxel of largest rendering weight ``T·α`` along its
   ray (or, the paper's rule, the first voxel after which the transmittance is below γ);
   pixels whose ray is (nearly) empty are dropped.
2. Features ``v_IBR`` + ``v_XYZ`` (+ ``v_MVS`` when given) per voxel (:mod:`nvos.features`).
3. Classifier: MLP trained on the lifted voxels (:mod:`nvos.classifier`).
4. Inference over every non-empty voxel (alpha ≥ ``min_alpha``), in chunks; empty voxels
   are background: nothing there renders.
5. Optional post-processing (graph cut), when available.
6. With the capture's photos: multi-view refinement (:mod:`nvos.multiview`): the selection
   rendered into the nearest views, refined against each photo, voted back into the voxels,
   and cut again.

A :class:`Selection` renders its mask and cut-out into any camera and saves to ``.npz``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .camera import Camera
from .classifier import predict, train_classifier
from .config import option
from .features import VoxelFeatures, parse_features
from .multiview import multiview_votes, nearest_photos
from .postprocess import PostprocessConfig, connected_to_seeds, refine
from .scribbles import Scribbles
from .selection import SELECTION_FORMAT, Lifted, Selection
from .volume import MPI

__all__ = ["LIFT_RULES", "SELECTION_FORMAT", "Lifted", "SelectConfig", "Selection", "lift", "select"]


@dataclass
class SelectConfig:
    """Settings of one selection (each field is also a CLI option)."""

    fenced: float = option(4.0, "regions that background strokes fence off from every foreground stroke (outside a "
                                "loop around the object) are background: this many times the drawn stroke pixels "
                                "of them are sampled as background strokes; 0: off")
    lift: str = option("weight", "lifting rule: 'weight' (each stroke pixel to its ray's voxel of largest rendering "
                                 "weight T*alpha) or 'first-surface' (the paper's: first voxel after which T < gamma)")
    gamma: float = option(0.01, "lifting: transmittance threshold of the first-surface rule (paper: 0.01)")
    features: str = option("ibr,xyz", "classifier input, any of mvs,ibr,xyz")
    min_alpha: float = option(1e-3, "voxels more transparent than this are empty: background, not classified")
    max_steps: int = option(400, "classifier: most Adam steps (a 10%% held-out split picks the number)")
    lr: float = option(1e-3, "classifier: Adam learning rate")
    seed: int = option(0, "classifier initialisation and held-out split")
    precision: str = option("float32", "classifier inference: float32, or bfloat16 / float16 autocast (fast path)")
    cuda_graph: bool = option(True, "classifier training on a GPU: replay each step as one captured CUDA graph")
    postprocess: bool = option(True, "clean the labels with the exact 3D graph cut")
    connected: bool = option(True, "keep only the parts of the selection 6-connected to a foreground stroke's voxels")
    refine_views: int = option(8, "multi-view refinement: capture views (the scribbled one and the nearest others) "
                                  "whose photos refine the selection when photos are given; 0: off")
    refine_band: float = option(0.15, "multi-view refinement: beyond this share of the image's short side around "
                                      "the rendered mask, pixels are definite background")
    refine_core: float = option(0.03, "multi-view refinement: the rendered mask eroded by this share of the "
                                      "image's short side is definite foreground")
    refine_iterations: int = option(5, "multi-view refinement: GrabCut iterations per view")
    refine_size: int = option(320, "multi-view refinement: views larger than this (longer side, pixels) are refined "
                                   "at this size (GrabCut's time grows with the pixels); 0: full size")
    refine_agreement: float = option(0.7, "multi-view refinement: a view whose refined mask overlaps the rendered "
                                          "one by less than this IoU keeps the rendered mask; 0: every view votes")
    refine_min_weight: float = option(0.05, "multi-view refinement: voxels with less rendering weight, summed over "
                                            "the views, keep the classifier's probability")
    backend: str | None = option(None, "kernel backend: taichi, warp or torch (default: $NVOS_BACKEND, else taichi)")
    progress: bool = option(True, "show progress bars")


#: How a stroke pixel finds its voxel (``SelectConfig.lift``).
LIFT_RULES = ("weight", "first-surface")


def lift(mpi: MPI, scribbles: Scribbles, camera: Camera, gamma: float = 0.01, *, rule: str = "weight",
         min_opacity: float = 0.5, backend: str | None = None) -> Lifted:
    """Lift scribble pixels of ``camera``'s view to MPI voxels, one voxel per pixel.

    Rules:
        ``weight``: the voxel of largest rendering weight ``T_d α_d`` along the pixel's ray —
        where what the pixel shows sits, also when the volume is semi-transparent (a fitted
        object rarely stops a ray on its own); rays whose opacity ``Σ T_d α_d`` stays below
        ``min_opacity`` are empty space.
        ``first-surface`` (the paper's): the first voxel after which ``T < γ``; right on opaque
        volumes, far behind the surface where a fit left it semi-transparent.

    Raises:
        ValueError: wrong scribble size, empty scribbles, unknown rule, or every scribble of a kind
        in empty space.
    """
    scribbles.check(camera.size)
    if rule == "weight":
        weights = mpi.rendering_weights(camera, backend=backend)
        first = weights.argmax(dim=0)
        first = torch.where(weights.sum(0) >= min_opacity, first, -1).cpu()
        empty_rule = f"rays with opacity < {min_opacity}"
    elif rule == "first-surface":
        first = mpi.first_surface(camera, gamma, backend=backend).cpu()
        empty_rule = f"no voxel along their rays reaches transmittance < {gamma}"
    else:
        raise ValueError(f"unknown lift rule {rule!r}; choose from {', '.join(LIFT_RULES)}")
    reference = mpi.is_reference(camera)
    H = None if reference else mpi.H_mpi_from_cam(camera).double().cpu()
    d_planes, h, w = mpi.shape
    keys, dropped = {}, {}
    for kind, mask in (("foreground", scribbles.positive), ("background", scribbles.negative)):
        v, u = np.nonzero(mask)
        d = first[v, u]
        hit = d >= 0
        dropped[kind] = int((~hit).sum())
        if not hit.any():
            raise ValueError(f"all {len(v)} {kind} scribble pixels hit empty space ({empty_rule}); "
                             f"draw them on the object / scene content")
        d, u, v = d[hit], torch.from_numpy(u)[hit], torch.from_numpy(v)[hit]
        if reference:
            x, y = u + mpi.offset, v + mpi.offset
        else:
            p = H[d] @ torch.stack([u.double(), v.double(), torch.ones_like(u, dtype=torch.float64)], 1).unsqueeze(-1)
            x, y = (p[:, 0, 0] / p[:, 2, 0]).round().long(), (p[:, 1, 0] / p[:, 2, 0]).round().long()
            x, y = x.clamp(0, w - 1), y.clamp(0, h - 1)
        # Flat voxel indices, sorted and unique: the (d, y, x) order, far cheaper than unique(dim=0).
        keys[kind] = torch.unique((d.long() * h + y.long()) * w + x.long())
    # A voxel reached by both kinds of strokes is ambiguous: drop it from both.
    fg_keys, bg_keys = keys["foreground"], keys["background"]
    both_fg, both_bg = torch.isin(fg_keys, bg_keys), torch.isin(bg_keys, fg_keys)
    fg_keys, bg_keys = fg_keys[~both_fg], bg_keys[~both_bg]
    if len(fg_keys) == 0:
        raise ValueError("every foreground scribble voxel is also a background scribble voxel")

    def voxels(k: torch.Tensor) -> torch.Tensor:
        return torch.stack([k // (h * w), k // w % h, k % w], 1)

    fg, bg = voxels(fg_keys), voxels(bg_keys)
    return Lifted(fg.to(mpi.device), bg.to(mpi.device), dropped)


def select(mpi: MPI, scribbles: Scribbles, camera: Camera | None = None, config: SelectConfig | None = None,
           mvs: torch.Tensor | None = None, postprocess_config: PostprocessConfig | None = None,
           on_stage: Callable[[str, int, int], None] | None = None,
           photos: list[tuple[Camera, np.ndarray]] | None = None) -> Selection:
    """Select the object the scribbles mark.

    Args:
        mpi: the scene volume.
        scribbles: strokes drawn on ``camera``'s view.
        camera: the view the scribbles were drawn on (default: the MPI's reference camera).
        config: settings (defaults: :class:`SelectConfig`).
        mvs: optional multi-view feature volume (C, D, H', W') for the ``mvs`` feature.
        postprocess_config: energy weights of the graph cut (when ``config.postprocess``).
        on_stage: called as ``on_stage(name, done, total)`` after each stage (progress for UIs).
        photos: optional capture views as (camera, (H, W, 3) photo in [0, 1]) — the scribbled view's
            among them — for the multi-view refinement (:mod:`nvos.multiview`); never a view held
            out for scoring.

    Returns:
        A :class:`Selection`.
    """
    config = config or SelectConfig()
    camera = camera or mpi.camera
    use = parse_features(config.features)
    if "mvs" in use and mvs is None:
        raise ValueError("features include 'mvs' but no multi-view feature volume was given")
    photos = nearest_photos(photos, camera, config.refine_views) if photos and config.refine_views > 0 else []
    timings: dict[str, float] = {}
    cleans = config.postprocess or config.connected
    total = 4 + int(cleans) + (1 + int(cleans)) * bool(photos)
    stages = tqdm(total=total, desc="select", disable=not config.progress, leave=False)

    def stage(name: str, t0: float) -> float:
        if mpi.device.type == "cuda":
            torch.cuda.synchronize(mpi.device)  # stage times must include the GPU's work
        timings[name] = time.perf_counter() - t0
        stages.set_postfix_str(name)
        stages.update(1)
        if on_stage:
            on_stage(name, len(timings), total)
        return time.perf_counter()

    t = time.perf_counter()
    definite = scribbles  # what the scribbled view's photo is refined with (module nvos.multiview)
    if config.fenced > 0:
        drawn = int(scribbles.positive.sum() + scribbles.negative.sum())
        fenced = scribbles.fenced_off()
        definite = Scribbles(scribbles.positive, scribbles.negative | fenced, scribbles.view)
        scribbles = scribbles.with_fenced_background(round(config.fenced * drawn), config.seed, fenced)
    lifted = lift(mpi, scribbles, camera, config.gamma, rule=config.lift, backend=config.backend)
    t = stage("lift", t)

    feats = VoxelFeatures(mpi, use, mvs)
    index = torch.cat([lifted.foreground, lifted.background])
    labels = torch.cat([torch.ones(len(lifted.foreground)), torch.zeros(len(lifted.background))]).to(mpi.device)
    x = feats.at(index)
    t = stage("features", t)

    net, report = train_classifier(x, labels, max_steps=config.max_steps, lr=config.lr, seed=config.seed,
                                   cuda_graph=config.cuda_graph)
    t = stage("train", t)

    occupied = torch.nonzero(mpi.alpha.reshape(-1) >= config.min_alpha).flatten()
    probability = torch.zeros(mpi.shape, dtype=torch.float32, device=mpi.device)
    with tqdm(total=len(occupied), desc="classify voxels", unit="vox", unit_scale=True,
              disable=not config.progress, leave=False) as bar:
        probability.view(-1)[occupied] = predict(net, feats.flat, occupied, progress=bar.update,
                                                 precision=config.precision)
    t = stage("inference", t)

    info: dict[str, Any] = dict(
        features=list(use), config=asdict(config), timings=timings, train=asdict(report),
        scribble_voxels={"foreground": len(lifted.foreground), "background": len(lifted.background)},
        scribble_pixels_in_empty_space=lifted.dropped, occupied_voxels=len(occupied),
    )
    selection = Selection(mpi, probability, probability > 0.5, info)
    empty = mpi.alpha < config.min_alpha  # empty voxels stay background: nothing there renders

    def clean() -> None:  # the graph cut, then only what the foreground strokes reach
        if config.postprocess:
            selection.labels = refine(selection, lifted, postprocess_config, empty, backend=config.backend)
        if config.connected:
            selection.labels = connected_to_seeds(selection.labels, lifted.foreground)

    if cleans:
        clean()
        t = stage("postprocess", t)
    if config.postprocess:
        info["postprocess"] = asdict(postprocess_config or PostprocessConfig())
    if photos:
        vote, weight, _ = multiview_votes(mpi, selection.labels, photos, (camera, definite), band=config.refine_band,
                                          core=config.refine_core, iterations=config.refine_iterations,
                                          agreement=config.refine_agreement, size=config.refine_size,
                                          seed=config.seed, backend=config.backend)
        seen = weight >= config.refine_min_weight
        selection.probability = torch.where(seen & ~empty, vote.float(), probability)
        selection.labels = (selection.probability > 0.5) & ~empty
        info["multiview"] = {"views": len(photos), "voted_voxels": int(seen.sum())}
        t = stage("multiview", t)
        if cleans:
            clean()
            t = stage("postprocess_multiview", t)
    stages.close()
    info["selected_voxels"] = int(selection.labels.sum())
    return selection
