"""The selection pipeline: strokes on one or several views -> a per-voxel selection of the volume.

1. Lift: each view's stroke pixels go to the voxel of largest rendering weight ``T·α`` along
   their rays in that view's camera (or, the paper's rule, the first voxel after which the
   transmittance is below γ); pixels whose ray is (nearly) empty are dropped. The views' voxels
   are united; a voxel reached by strokes of both kinds is dropped from both. Background strokes
   on the reference view also label every voxel carrying ≥ ``background_share`` of their pixels'
   rendering weight (by volume: in an MPI, not in a grid).
2. Features ``v_IBR`` + ``v_XYZ`` (+ ``v_MVS`` when given) per voxel (:mod:`nvos.features`).
3. Classifier: MLP trained on the lifted voxels (:mod:`nvos.classifier`); with ``position_reach``, a
   second MLP on the features without ``v_XYZ``, which answers far from every stroke.
4. Inference over every non-empty voxel (alpha ≥ ``min_alpha``), in chunks; empty voxels
   are background: nothing there renders. Near the strokes the MLP on every feature answers, far
   from them the one without position: a position encoding interpolates between strokes but
   guesses beyond them (a short stroke on a large object splits space around it), where the
   voxel's look still carries the strokes' evidence.
5. Post-processing: the exact graph cut, then only the parts 6-connected to the foreground strokes'
   voxels — through voxels of α ≥ ``connected_alpha`` (0.3 in an MPI), so the faint fog a fit leaves between
   objects joins nothing (fog within ``connected_grow`` steps of a kept part stays with it).
6. With the capture's photos: multi-view refinement (:mod:`nvos.multiview`): the selection
   rendered into every stroked capture view and the views nearest them, refined against each
   photo (strokes definite), voted back into the voxels, and cut again.

Corrections: a :class:`Selector` keeps what the next selection of its volume can reuse — each
stroked view's lift surface, each refined view's rendering operator, the cut's pairwise edges
and per-kind scribble distances — and, when the new strokes contain the previous ones (strokes
were added, as a correction does), starts the classifier from the previous one
(``update_steps`` Adam steps on all strokes instead of the held-out run and a retraining).
:func:`select` is one selection by a fresh :class:`Selector`.

A :class:`Selection` renders its mask and cut-out into any camera and saves to ``.npz``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .camera import Camera
from .classifier import VoxelMLP, predict, train_classifier
from .config import option
from .features import VoxelFeatures, parse_features, parse_frequencies
from .multiview import multiview_votes, refinement_photos
from .postprocess import EnergyTerms, PostprocessConfig, connected_to_seeds, refine
from .scribbles import Scribbles
from .selection import SELECTION_FORMAT, Lifted, Selection
from .timing import synchronize
from .volumes import LIFT_RULES, RenderingOperator, Volume, flat_indices, voxel_indices

__all__ = ["LIFT_RULES", "SELECTION_FORMAT", "Lifted", "SelectConfig", "Selection", "Selector", "Strokes", "lift",
           "lift_views", "select"]


#: the classifier's agreement with the refinement's views (IoU of their foregrounds over the voxels the views see)
#: from which the voxels no view sees keep its probability (:func:`unseen_probability`); measured on the fitted
#: captures (``benchmarks/RESULTS.md``, "What no view sees"): statue sparse 0.06 / 0.19, `camouflage` 0.24–0.38, DTU's
#: grid 0.46–0.49, DTU's MPI 0.54–0.85
CLASSIFIER_TRUST = 0.5


@dataclass
class SelectConfig:
    """Settings of one selection (each field is also a CLI option)."""

    fenced: float = option(4.0, "regions that background strokes fence off from every foreground stroke (outside a "
                                "loop around the object) are background: this many times the drawn stroke pixels "
                                "of them are sampled as background strokes; 0: off")
    lift: str = option("weight", "lifting rule: 'weight' (each stroke pixel to its ray's voxel of largest rendering "
                                 "weight T*alpha), 'median' (where the ray's summed weight reaches half its opacity) "
                                 "or 'first-surface' (the paper's: first voxel after which T < gamma)")
    gamma: float = option(0.01, "lifting: transmittance threshold of the first-surface rule (paper: 0.01)")
    background_share: float = option(-1.0, "lifting: background strokes on the reference view also label every "
                                           "voxel that carries at least this share of a stroked pixel's rendering "
                                           "weight (what the pixel shows is not the object, faint voxels in front of "
                                           "the surface included); 0: only each pixel's lifted voxel; -1: by volume, "
                                           "0.2 in an MPI (a reference pixel's ray is one column of voxels), 0 in a "
                                           "grid (a pixel's samples spread over trilinear taps, the object's border "
                                           "among them)")
    features: str = option("ibr,xyz", "classifier input, any of mvs,ibr,xyz")
    frequencies: str = option("", "v_XYZ positional encoding: frequency counts 'ALONG,ACROSS' (grid axis 0: an MPI's "
                                  "planes; axes 1 and 2); empty: the volume's (the paper's 8,10)")
    position_reach: float = option(-1.0, "classifier: how far v_XYZ reaches from the strokes. A second MLP learns "
                                         "the strokes without v_XYZ, and a voxel's probability blends from the MLP "
                                         "on every feature (at a stroke voxel) to that one (far from every stroke), "
                                         "weight exp(-(d / (reach * s))^2 / 2): d the voxel's distance to the "
                                         "nearest stroke voxel, s the foreground stroke voxels' spread about their "
                                         "centre (position interpolates between strokes and guesses beyond them); "
                                         "0: one MLP on every feature everywhere (the paper's); -1: by volume, 1 in "
                                         "an MPI, 0 in a grid (where a look-alike of the object far from the "
                                         "strokes takes the label)")
    min_alpha: float = option(1e-3, "voxels more transparent than this are empty: background, not classified")
    max_steps: int = option(400, "classifier: most Adam steps (a 10%% held-out split picks the number)")
    update_steps: int = option(100, "corrections: when the strokes only grew since the last selection, the "
                                    "classifier starts from the last one and trains this many Adam steps on all "
                                    "strokes (no held-out run); 0: train afresh every time")
    lr: float = option(1e-3, "classifier: Adam learning rate")
    seed: int = option(0, "classifier initialisation and held-out split")
    precision: str = option("float32", "classifier inference: float32, or bfloat16 / float16 autocast (fast path)")
    cuda_graph: bool = option(True, "classifier training on a GPU: replay each step as one captured CUDA graph")
    postprocess: bool = option(True, "clean the labels with the exact 3D graph cut")
    connected: bool = option(True, "keep only the parts of the selection 6-connected to a foreground stroke's voxels")
    connected_alpha: float = option(-1.0, "connectivity after the first cut joins parts only through voxels of at "
                                          "least this alpha (a fit's faint fog between objects does not; after the "
                                          "multi-view refinement, through every selected voxel); 0: always through "
                                          "every selected voxel; -1: by volume, 0.3 in an MPI, 0.1 in a grid")
    connected_grow: int = option(2, "connectivity: selected voxels below connected_alpha stay within this many "
                                    "6-steps of a kept part")
    refine_views: int = option(8, "multi-view refinement: capture views (the stroked ones and the nearest others; "
                                  "in a grid, others spread around the object) whose photos refine the selection "
                                  "when photos are given; 0: off")
    refine_rounds: int = option(-1, "multi-view refinement: rounds of it, each from the last round's selection (its "
                                    "views' masks rendered again, refined, voted, cut); -1: by volume, 1 in an "
                                    "MPI, 3 in a grid (views all around, each round reaching more of what the "
                                    "strokes' view does not show)")
    refine_band: float = option(0.15, "multi-view refinement: beyond this share of the image's short side around "
                                      "the rendered mask, pixels are definite background")
    refine_core: float = option(0.03, "multi-view refinement: the rendered mask eroded by this share of the "
                                      "image's short side is definite foreground")
    refine_iterations: int = option(5, "multi-view refinement: GrabCut iterations per view")
    refine_prior: float = option(0.0, "multi-view refinement: weight of the rendered mask in each view's GrabCut "
                                      "energy (a unary beside the colour models); 0: OpenCV's GrabCut, which only "
                                      "starts from it")
    refine_size: int = option(320, "multi-view refinement: views larger than this (longer side, pixels) are refined "
                                   "at this size (GrabCut's time grows with the pixels); 0: full size")
    refine_agreement: float = option(-1.0, "multi-view refinement: a view whose refined mask overlaps the rendered "
                                           "one by less than this IoU keeps the rendered mask; 0: every view votes; "
                                           "-1: by volume, 0.7 in an MPI (views near the stroked one), 0.5 in a grid "
                                           "(views all around, which see what no stroke reached)")
    refine_removal: float = option(-1.0, "multi-view refinement: the weight of a view's refinement where it takes "
                                         "pixels away from the rendered mask (no background stroke there): 1 as "
                                         "where it adds, 0: the refinement only adds; -1: by volume, 0 in an MPI, "
                                         "1 in a grid")
    classifier_trust: float = option(CLASSIFIER_TRUST, "multi-view refinement: the classifier's agreement with "
                                     "the views (IoU over the voxels they see) from which the voxels no view sees keep "
                                     "its probability rather than the graph cut's labels (unseen_probability); 0: "
                                     "always its probability, above 1: always the labels")
    refine_min_weight: float = option(0.05, "multi-view refinement: voxels with less rendering weight, summed over "
                                            "the views, keep the classifier's probability or the graph cut's label "
                                            "(unseen_probability)")
    backend: str | None = option(None, "kernel backend: taichi, warp or torch (default: $NVOS_BACKEND, else taichi)")
    progress: bool = option(True, "show progress bars")

    def __post_init__(self) -> None:
        for name in ("fenced", "min_alpha", "update_steps", "connected_grow", "refine_views",
                     "refine_band", "refine_core", "refine_prior", "refine_size", "refine_min_weight",
                     "classifier_trust"):
            if not getattr(self, name) >= 0:  # also NaN
                raise ValueError(f"SelectConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (self.refine_rounds == -1 or self.refine_rounds >= 1):
            raise ValueError(f"SelectConfig.refine_rounds must be -1 (by volume) or >= 1, got {self.refine_rounds!r}")
        for name in ("max_steps", "lr", "refine_iterations"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SelectConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"SelectConfig.gamma must be in (0, 1), got {self.gamma!r}")
        for name in ("background_share", "refine_agreement", "refine_removal", "connected_alpha"):  # by volume at -1
            value = getattr(self, name)
            if not (value == -1 or 0 <= value <= 1):
                raise ValueError(f"SelectConfig.{name} must be in [0, 1] or -1 (by volume), got {value!r}")
        if not (self.position_reach == -1 or self.position_reach >= 0):
            raise ValueError(f"SelectConfig.position_reach must be >= 0 or -1 (by volume), got {self.position_reach!r}")


#: Strokes on several views: (the camera they were drawn in, its scribbles) per view.
Strokes = Sequence[tuple[Camera, Scribbles]]


def lift(volume: Volume, scribbles: Scribbles, camera: Camera, gamma: float = 0.01, *, rule: str = "weight",
         min_opacity: float = 0.5, background_share: float = 0.0, backend: str | None = None) -> Lifted:
    """Lift scribble pixels of ``camera``'s view to the volume's voxels, one voxel per pixel.

    Rules:
        ``weight``: the voxel of largest rendering weight ``T_d α_d`` along the pixel's ray —
        where what the pixel shows sits, also when the volume is semi-transparent (a fitted
        object rarely stops a ray on its own); rays whose opacity ``Σ T_d α_d`` stays below
        ``min_opacity`` are empty space.
        ``median``: where the ray's weight, summed front to back, reaches half its opacity — inside
        a faint object spread over several voxels, where an opaque voxel behind it can carry the
        largest single weight (``benchmarks/RESULTS.md``: better on the fitted ``camouflage``, worse
        with sparse strokes elsewhere; not the default).
        ``first-surface`` (the paper's): the first voxel after which ``T < γ``; right on opaque
        volumes, far behind the surface where a fit left it semi-transparent.

    With ``background_share`` > 0 the background strokes drawn in the volume's reference camera also label
    every voxel whose rendering weight in their pixels (:meth:`Volume.splat` of the stroke mask) reaches that
    share: a pixel that shows no object shows none of its voxels either, and a fit's faint voxels in front of
    the backdrop are not the object (``benchmarks/RESULTS.md`` ``## evaluation``). Not in other views: there a
    fitted MPI can render the photo's background with the object's voxels (a far view of an object-centric
    capture), and labelling its rays made such corrections worse (``## corrections``). A foreground stroke's
    voxel stays foreground.

    Raises:
        ValueError: wrong scribble size, empty scribbles, unknown rule, or every scribble of a kind
        in empty space.
    """
    return lift_views(volume, [(camera, scribbles)], gamma, rule=rule, min_opacity=min_opacity,
                      background_share=background_share, backend=backend)


def lift_views(volume: Volume, strokes: Strokes, gamma: float = 0.01, *, rule: str = "weight", min_opacity: float = 0.5,
               background_share: float = 0.0, backend: str | None = None,
               surfaces: Callable[[Camera], torch.Tensor] | None = None,
               splat: Callable[[Camera, torch.Tensor], torch.Tensor] | None = None) -> Lifted:
    """:func:`lift` of every view's strokes, united: a voxel reached by both kinds (from any views) is dropped.

    One view must carry strokes of both kinds; of several, each needs one stroke of either kind and all
    of them together both kinds (a correction on another view is one stroke).

    Args:
        strokes: (camera, scribbles drawn in it) per view.
        surfaces: ``camera -> (H, W, 3)`` :meth:`Volume.surface_voxels` (a cache of them); default: computed.
        background_share: :func:`lift`'s.
        splat: ``(camera, (1, H, W) pixels) -> (1, *shape)`` :meth:`Volume.splat` (e.g. by a kept
            :class:`RenderingOperator`); default: the volume's.

    Raises:
        ValueError: no views, a scribble image of the wrong size, a view without strokes, no stroke of a
        kind over all views, an unknown rule, or every stroke pixel of a kind in empty space.
    """
    if rule not in LIFT_RULES:  # before any work: the volume would say so only after the first view
        raise ValueError(f"unknown lift rule {rule!r}; choose from {', '.join(LIFT_RULES)}")
    if not strokes:
        raise ValueError("no strokes: give at least one (camera, scribbles) view")
    for camera, scribbles in strokes:
        scribbles.check(camera.size, both=len(strokes) == 1)
    empty_rule = (f"rays with opacity < {min_opacity}" if rule != "first-surface"
                  else f"no voxel along their rays reaches transmittance < {gamma}")
    keys: dict[str, list[torch.Tensor]] = {"foreground": [], "background": []}
    drawn, dropped = {"foreground": 0, "background": 0}, {"foreground": 0, "background": 0}
    for camera, scribbles in strokes:
        surface = surfaces(camera) if surfaces else volume.surface_voxels(camera, rule, gamma, min_opacity,
                                                                        backend=backend)
        for kind, mask in (("foreground", scribbles.positive), ("background", scribbles.negative)):
            v, u = np.nonzero(mask)
            voxel = surface[v, u]
            hit = voxel[:, 0] >= 0
            drawn[kind] += len(v)
            dropped[kind] += int((~hit).sum())
            keys[kind].append(flat_indices(voxel[hit], volume.shape))
    for kind, name in (("foreground", "pos"), ("background", "neg")):
        if drawn[kind] == 0:
            raise ValueError(f"the {kind} scribbles are empty on every view: draw at least one {kind} ({name}) stroke")
        if drawn[kind] == dropped[kind]:
            raise ValueError(f"all {drawn[kind]} {kind} scribble pixels hit empty space ({empty_rule}); "
                             f"draw them on the object / scene content")
    # Flat voxel indices, sorted and unique: the (d, y, x) order, far cheaper than unique(dim=0).
    fg_keys, bg_keys = (torch.unique(torch.cat(keys[k])) for k in ("foreground", "background"))
    # A voxel reached by both kinds of strokes is ambiguous: drop it from both.
    both_fg, both_bg = torch.isin(fg_keys, bg_keys), torch.isin(bg_keys, fg_keys)
    fg_keys, bg_keys = fg_keys[~both_fg], bg_keys[~both_bg]
    if len(fg_keys) == 0:
        raise ValueError("every foreground scribble voxel is also a background scribble voxel")
    if background_share > 0:  # and every voxel carrying a share of the reference view's background pixels, but fg's
        splat = splat or (lambda c, x: volume.splat(c, x, backend=backend))
        rays = [bg_keys]
        for camera, scribbles in strokes:
            if scribbles.negative.any() and volume.is_reference(camera):
                weight = splat(camera, torch.from_numpy(scribbles.negative).to(volume.device, torch.float32)[None])
                rays.append(torch.nonzero(weight.reshape(-1) >= background_share).flatten().to(bg_keys.device))
        bg_keys = torch.unique(torch.cat(rays))
        bg_keys = bg_keys[~torch.isin(bg_keys, fg_keys)]
    return Lifted(voxel_indices(fg_keys, volume.shape).to(volume.device),
                  voxel_indices(bg_keys, volume.shape).to(volume.device), dropped)


def as_strokes(scribbles: Scribbles | Strokes, camera: Camera | None, volume: Volume) -> list[tuple[Camera, Scribbles]]:
    """Strokes on several views from either form :func:`select` takes (one view's scribbles with its
    camera, default the volume's reference camera; or a list of (camera, scribbles))."""
    if isinstance(scribbles, Scribbles):
        return [(camera or volume.camera, scribbles)]
    if camera is not None:
        raise ValueError("camera is for one view's scribbles; strokes on several views carry their own cameras")
    views = list(scribbles)
    for i, view in enumerate(views):
        if not (isinstance(view, tuple | list) and len(view) == 2 and isinstance(view[0], Camera)
                and isinstance(view[1], Scribbles)):
            raise ValueError(f"strokes[{i}] must be a (Camera, Scribbles) pair, got {type(view).__name__}")
    return [(c, s) for c, s in views]


def _contains(strokes: Strokes, earlier: Strokes) -> bool:
    """Whether every stroke pixel of ``earlier`` is still in ``strokes``, with its kind, on the same view."""
    def covered(camera: Camera, old: Scribbles) -> bool:
        return any(c.same_as(camera) and s.size == old.size and not (old.positive & ~s.positive).any()
                   and not (old.negative & ~s.negative).any() for c, s in strokes)

    return all(covered(c, s) for c, s in earlier)


#: largest feature matrix of the occupied voxels a :class:`Selector` keeps between selections (bytes): the
#: ``default`` synthetic presets' fitted MPIs need ~100 MB (400K voxels x 63 floats), the paper's size far more
FEATURE_CACHE_BYTES = 512 << 20


class Selector:
    """Selections of one volume from strokes on any number of views; each :meth:`select` reuses the work of
    the ones before (module docstring, "Corrections").

    Args:
        volume: the scene volume.
        config: settings (defaults: :class:`SelectConfig`).
        mvs: optional multi-view feature volume (C, D, H', W') or sampler, for the ``mvs`` feature.
        postprocess_config: energy weights of the graph cut (when ``config.postprocess``).
        photos: optional capture views as (camera, (H, W, 3) photo in [0, 1]) for the multi-view
            refinement (:mod:`nvos.multiview`); never a view held out for scoring.
    """

    def __init__(self, volume: Volume, config: SelectConfig | None = None, *, mvs: torch.Tensor | None = None,
                 postprocess_config: PostprocessConfig | None = None,
                 photos: list[tuple[Camera, np.ndarray]] | None = None):
        self.volume = volume
        self.config = config or SelectConfig()
        self.use = parse_features(self.config.features)
        if "mvs" in self.use and mvs is None:
            raise ValueError("features include 'mvs' but no multi-view feature volume was given")
        self.features = VoxelFeatures(volume, self.use, mvs, parse_frequencies(self.config.frequencies))
        # the features of the MLP without v_XYZ: the first columns (0: one MLP, position_reach off or nothing else)
        appearance = self.features.dim - self.features.position_dim
        self.reach = position_reach(self.config, volume)
        self.appearance_dim = appearance if self.reach > 0 and 0 < appearance < self.features.dim else 0
        self.photos = list(photos or [])
        self.postprocess_config = postprocess_config or PostprocessConfig()
        self.terms = EnergyTerms(volume, self.postprocess_config, backend=self.config.backend)
        self.empty = volume.alpha < self.config.min_alpha  # empty voxels stay background: nothing there renders
        self.occupied = torch.nonzero(~self.empty.reshape(-1)).flatten()
        solid = connected_alpha(self.config, volume)
        self.solid = volume.alpha >= solid if solid > 0 else None
        self._surfaces: list[tuple[Camera, torch.Tensor]] = []
        self._operators: list[tuple[Camera, RenderingOperator]] = []
        # the last strokes and MLPs (every feature; without v_XYZ or None)
        self._last: tuple[list[tuple[Camera, Scribbles]], tuple[VoxelMLP, VoxelMLP | None]] | None = None
        self._features: torch.Tensor | None = None  # the occupied voxels' features (occupied_features)

    def occupied_features(self) -> tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]:
        """``(feature function, rows)`` for :func:`~nvos.classifier.predict` over the occupied voxels: their
        features kept from the first selection when they fit :data:`FEATURE_CACHE_BYTES` (a correction then
        only runs the classifier), else built chunk by chunk from the flat voxel indices."""
        if self._features is None:
            dim = self.features.at(torch.zeros((1, 3), dtype=torch.long)).shape[1]
            if len(self.occupied) * dim * 4 > FEATURE_CACHE_BYTES:
                return self.features.flat, self.occupied
            self._features = self.features.flat(self.occupied)
        features = self._features
        return (lambda rows: features[rows]), torch.arange(len(self.occupied), device=self.occupied.device)

    def surface(self, camera: Camera) -> torch.Tensor:
        """:meth:`Volume.surface_voxels` of ``camera`` by the configured rule, computed once per camera."""
        c = self.config
        return _cached(self._surfaces, camera, lambda: self.volume.surface_voxels(
            camera, c.lift, c.gamma, backend=c.backend))

    def operator(self, camera: Camera) -> RenderingOperator:
        """:meth:`Volume.operator` of ``camera``, built once per camera."""
        return _cached(self._operators, camera, lambda: self.volume.operator(camera, backend=self.config.backend))

    def select(self, strokes: Scribbles | Strokes, camera: Camera | None = None,
               on_stage: Callable[[str, int, int], None] | None = None) -> Selection:
        """Select the object the strokes mark: one view's ``Scribbles`` drawn in ``camera`` (default: the
        volume's reference camera), or a list of (camera, scribbles) per view.

        ``on_stage`` is called as ``on_stage(name, done, total)`` after each stage (progress for UIs).
        """
        strokes = as_strokes(strokes, camera, self.volume)
        config, volume = self.config, self.volume
        photos = refinement_photos(self.photos, [c for c, _ in strokes], config.refine_views,
                                   spread=volume.any_viewpoint) if self.photos and config.refine_views > 0 else []
        timings: dict[str, float] = {}
        cleans = config.postprocess or config.connected
        rounds = refine_rounds(config, volume) if photos else 0
        total = 4 + int(cleans) + (1 + int(cleans)) * rounds
        stages = tqdm(total=total, desc="select", disable=not config.progress, leave=False)
        done = 0

        def stage(name: str, t0: float) -> float:
            nonlocal done
            synchronize(volume.device)
            timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0  # a stage run again adds up
            stages.set_postfix_str(name)
            stages.update(1)
            done += 1
            if on_stage:
                on_stage(name, done, total)
            return time.perf_counter()

        t = time.perf_counter()
        # Per view: what its photo is refined with (strokes and what they fence off, module nvos.multiview),
        # and what is lifted (the strokes and a sample of what they fence off, as background).
        definite, lifted_views = [], []
        for cam, scribbles in strokes:
            if config.fenced > 0 and scribbles.positive.any() and scribbles.negative.any():
                drawn = int(scribbles.positive.sum() + scribbles.negative.sum())
                fenced = scribbles.fenced_off()
                definite.append((cam, Scribbles(scribbles.positive, scribbles.negative | fenced, scribbles.view)))
                scribbles = scribbles.with_fenced_background(round(config.fenced * drawn), config.seed, fenced)
            else:
                definite.append((cam, scribbles))
            lifted_views.append((cam, scribbles))
        lifted = lift_views(volume, lifted_views, config.gamma, rule=config.lift,
                            background_share=background_share(config, volume), backend=config.backend,
                            surfaces=self.surface,
                            splat=lambda c, pixels: self.operator(c).splat(pixels))
        t = stage("lift", t)

        index = torch.cat([lifted.foreground, lifted.background])
        labels = torch.cat([torch.ones(len(lifted.foreground)), torch.zeros(len(lifted.background))]).to(volume.device)
        x = self.features.at(index)
        t = stage("features", t)

        warm = self._last is not None and config.update_steps > 0 and _contains(strokes, self._last[0])
        starts = self._last[1] if warm else (None, None)

        def train(features: torch.Tensor, init: VoxelMLP | None):
            return train_classifier(features, labels, max_steps=config.update_steps if warm else config.max_steps,
                                    lr=config.lr, seed=config.seed, cuda_graph=config.cuda_graph, init=init)

        net, report = train(x, starts[0])
        k = self.appearance_dim
        appearance = train(x[:, :k].contiguous(), starts[1])[0] if k else None
        t = stage("train", t)

        occupied = self.occupied
        probability = torch.zeros(volume.shape, dtype=torch.float32, device=volume.device)
        with tqdm(total=len(occupied) * (2 if k else 1), desc="classify voxels", unit="vox", unit_scale=True,
                  disable=not config.progress, leave=False) as bar:
            features, rows = self.occupied_features()
            p = predict(net, features, rows, progress=bar.update, precision=config.precision)
            if appearance is not None:
                far = predict(appearance, lambda r: features(r)[:, :k], rows, progress=bar.update,
                              precision=config.precision)
                p = torch.lerp(far, p, self.position_weight(lifted, occupied))
            probability.view(-1)[occupied] = p
        t = stage("inference", t)

        info: dict[str, Any] = dict(
            features=list(self.use), config=asdict(config), timings=timings, train=asdict(report),
            position_reach=self.reach if appearance is not None else 0.0,  # what -1 chose; 0: one MLP
            scribble_voxels={"foreground": len(lifted.foreground), "background": len(lifted.background)},
            scribble_pixels_in_empty_space=lifted.dropped, occupied_voxels=len(occupied),
            strokes=[{"view": s.view, "foreground_pixels": int(s.positive.sum()),
                      "background_pixels": int(s.negative.sum())} for _, s in strokes],
            update={"warm_start": warm},
        )
        selection = Selection(volume, probability, probability > 0.5, info, strokes=strokes)

        def clean(solid: torch.Tensor | None, name: str) -> None:  # the graph cut, then what the fg strokes reach
            parts: dict[str, float] = {}
            if config.postprocess:
                selection.labels = refine(selection, lifted, fixed_bg=self.empty, terms=self.terms)
                parts.update(info["graph_cut"]["seconds"])  # the energy's terms, the cut
            if config.connected:
                t0 = time.perf_counter()
                selection.labels = connected_to_seeds(selection.labels, lifted.foreground, solid,
                                                      config.connected_grow, backend=config.backend)
                parts["connected"] = time.perf_counter() - t0
            info.setdefault("stage_parts", {})[name] = parts

        if cleans:
            clean(self.solid, "postprocess")
            t = stage("postprocess", t)
        if config.postprocess:
            info["postprocess"] = asdict(self.postprocess_config)
        agreement, removal = refine_agreement(config, volume), refine_removal(config, volume)
        for round_ in range(rounds):
            vote, weight, _ = multiview_votes(volume, selection.labels, photos, definite, band=config.refine_band,
                                              core=config.refine_core, iterations=config.refine_iterations,
                                              agreement=agreement, removal=removal, size=config.refine_size,
                                              seed=config.seed, prior=config.refine_prior, backend=config.backend,
                                              operators=[self.operator(c) for c, _ in photos],
                                              seconds=info.setdefault("stage_parts", {}).setdefault("multiview", {}))
            seen = (weight >= config.refine_min_weight) & ~self.empty
            if round_ == 0:
                unseen, trust = unseen_probability(probability, selection.labels, vote, seen,
                                                   config.classifier_trust)
            else:  # what no view sees keeps the label the first round gave it
                unseen = selection.labels.to(probability.dtype)
            selection.probability = torch.where(seen, vote.float(), unseen)
            selection.labels = (selection.probability > 0.5) & ~self.empty
            info["multiview"] = {"views": len(photos), "voted_voxels": int(seen.sum()), "agreement": agreement,
                                 "removal": removal, "classifier_trust": trust, "rounds": round_ + 1}
            t = stage("multiview", t)
            if cleans:
                clean(None, "postprocess_multiview")  # the votes put the label where the photos show it
                t = stage("postprocess_multiview", t)
        stages.close()
        info["selected_voxels"] = int(selection.labels.sum())
        self._last = (strokes, (net, appearance))
        return selection

    def position_weight(self, lifted: Lifted, voxels: torch.Tensor) -> torch.Tensor:
        """The share of the MLP on every feature in the probability of the voxels at flat indices ``voxels``
        (``position_reach``): ``exp(−½ (d / (reach · s))²)``, ``d`` each voxel's metric distance to the nearest
        stroke voxel (the graph cut's seed distances, :meth:`EnergyTerms.seed_distance`), ``s``
        :func:`spread` of the foreground stroke voxels."""
        d = torch.minimum(self.terms.seed_distance("foreground", lifted.foreground).reshape(-1)[voxels],
                          self.terms.seed_distance("background", lifted.background).reshape(-1)[voxels])
        scale = (self.reach * spread(self.volume, lifted.foreground)).clamp_min(1e-6)
        return torch.exp(-0.5 * (d / scale).square())


def spread(volume: Volume, voxels: torch.Tensor) -> torch.Tensor:
    """Root-mean-square metric distance (:meth:`Volume.axis_coordinates`' units) of (N, 3) voxels from their mean."""
    points = torch.stack([axis[voxels[:, i].to(axis.device)] for i, axis in enumerate(volume.axis_coordinates())], 1)
    return (points - points.mean(0)).square().sum(1).mean().sqrt()


def unseen_probability(probability: torch.Tensor, labels: torch.Tensor, vote: torch.Tensor, seen: torch.Tensor,
                       threshold: float = CLASSIFIER_TRUST) -> tuple[torch.Tensor, float]:
    """The foreground probability of the voxels the multi-view refinement does not see (``~seen``), and the
    classifier's trust: the IoU of its foreground (``probability`` > ½) with the views' (``vote`` ≥ ½) over the
    ``seen`` voxels. A classifier that agrees with the photos where they look (trust ≥ ``threshold``)
    keeps its probability where they do not, and the second graph cut decides there again; one that does not —
    a short stroke's classifier that calls most of the scene foreground — is replaced by the ``labels`` the
    graph cut and the connectivity made of it, which it would otherwise bring back wherever no view looks
    (through the fog the second connectivity follows)."""
    said, shown = probability[seen] > 0.5, vote[seen] >= 0.5
    trust = float((said & shown).sum()) / max(float((said | shown).sum()), 1.0)
    return (probability if trust >= threshold else labels.to(probability.dtype)), trust


#: the multi-view refinement's agreement guard when ``refine_agreement`` is -1: with the views nearest the stroked
#: one (an MPI), a refined mask that overturns the rendered one is a GrabCut mistake more often than not; with views
#: spread around a grid, a far view shows parts of the object no stroke reached, where the rendered mask is
#: rightly incomplete and its refinement must be free to add more (measured: ``benchmarks/RESULTS.md``, grid volumes)
AGREEMENT_NEARBY, AGREEMENT_AROUND = 0.7, 0.5


#: the background rays' share when ``background_share`` is -1: in an MPI each reference pixel's ray is one column of
#: voxels (measured on the fitted presets and real captures, two stroke draws: +0.09 over 15 cells each); in a grid a
#: pixel's samples spread over trilinear taps, and a background stroke along the object labels its border (the exact
#: ``orbit`` grid, generated / outline strokes: 0.952 / 0.933 without, 0.871 / 0.549 with; ``benchmarks/RESULTS.md``)
SHARE_MPI, SHARE_GRID = 0.2, 0.0


def background_share(config: SelectConfig, volume: Volume) -> float:
    """The lift's background-ray share for ``volume`` (``config.background_share``, -1: by volume, :data:`SHARE_MPI`
    or :data:`SHARE_GRID`)."""
    return _by_volume(config.background_share, volume, SHARE_MPI, SHARE_GRID)


#: the classifier's reach of ``v_XYZ`` when ``position_reach`` is -1: in an MPI the features without position answer
#: far from the strokes (the fitted presets and real captures, two stroke draws: DTU outline +0.07 on both, its sparse
#: +0.07 / +0.30, statue sparse −0.43 / +0.19, the rest −0.015 … +0.006); in a grid one MLP on every feature (the
#: exact ``orbit``, whose look-alike sphere in the target's texture the colour alone selects: generated 0.952 → 0.445;
#: ``benchmarks/RESULTS.md``, ``### the classifier's reach of position``)
REACH_MPI, REACH_GRID = 1.0, 0.0


def position_reach(config: SelectConfig, volume: Volume) -> float:
    """The classifier's reach of ``v_XYZ`` for ``volume`` (``config.position_reach``, -1: by volume,
    :data:`REACH_MPI` or :data:`REACH_GRID`)."""
    return _by_volume(config.position_reach, volume, REACH_MPI, REACH_GRID)


#: the connectivity's solid voxels when ``connected_alpha`` is -1: in an MPI α ≥ 0.3 (fitted with the coarse copies, its
#: objects are solid well above that, and a capture's denser fog — the statue's lawn — joins the object at 0.1:
#: statue sparse 0.169 -> 0.692, the other 26 cells of three stroke draws −0.054 … +0.012); in a grid 0.1 (its fits
#: carry more fog inside the object: DTU's fitted grid at 0.3 loses 0.03 / 0.04 / 0.14; ``benchmarks/RESULTS.md``,
#: connectivity)
SOLID_MPI, SOLID_GRID = 0.3, 0.1


def connected_alpha(config: SelectConfig, volume: Volume) -> float:
    """The connectivity's solid-voxel alpha for ``volume`` (``config.connected_alpha``, -1: by volume,
    :data:`SOLID_MPI` or :data:`SOLID_GRID`)."""
    return _by_volume(config.connected_alpha, volume, SOLID_MPI, SOLID_GRID)


def refine_agreement(config: SelectConfig, volume: Volume) -> float:
    """The agreement guard of the multi-view refinement for ``volume`` (``config.refine_agreement``, -1: by
    volume, :data:`AGREEMENT_NEARBY` or :data:`AGREEMENT_AROUND`)."""
    return _by_volume(config.refine_agreement, volume, AGREEMENT_NEARBY, AGREEMENT_AROUND)


#: the weight of the multi-view refinement's removals when ``refine_removal`` is -1: in an MPI, refined in the views
#: nearest the stroked one, what GrabCut takes away from the rendered mask is mostly object (the statue: 12–31 % of
#: the removed pixels outside the object) and what it adds mostly right (DTU: 76–100 %); in a grid, refined from
#: views all around, its removals take the fit's fog off the backdrop (``benchmarks/RESULTS.md``, the multi-view
#: refinement's removals)
REMOVAL_MPI, REMOVAL_GRID = 0.0, 1.0


#: the multi-view refinement's rounds when ``refine_rounds`` is -1: in an MPI one (its views near the stroked one
#: see what it saw: a second round moved 18 fitted cells by −0.003 … +0.003); in a grid three (views all around:
#: each round's votes render the next round's masks more of the object; DTU's fitted grid, two stroke draws, 5 of
#: 6 cells +0.03 … +0.15, sparse seed 0 −0.135; the exact ``orbit`` outline +0.05 / +0.13; ``benchmarks/RESULTS.md``,
#: grid volumes)
ROUNDS_MPI, ROUNDS_GRID = 1, 3


def refine_rounds(config: SelectConfig, volume: Volume) -> int:
    """The multi-view refinement's rounds for ``volume`` (``config.refine_rounds``, -1: by volume, :data:`ROUNDS_MPI`
    or :data:`ROUNDS_GRID`)."""
    return int(_by_volume(config.refine_rounds, volume, ROUNDS_MPI, ROUNDS_GRID))


def refine_removal(config: SelectConfig, volume: Volume) -> float:
    """The weight of the multi-view refinement's removals for ``volume`` (``config.refine_removal``, -1: by volume,
    :data:`REMOVAL_MPI` or :data:`REMOVAL_GRID`)."""
    return _by_volume(config.refine_removal, volume, REMOVAL_MPI, REMOVAL_GRID)


def _by_volume(setting: float, volume: Volume, mpi: float, grid: float) -> float:
    """``setting``, or at -1 the value for ``volume``'s kind: ``mpi`` for a volume seen from near its reference
    camera, ``grid`` for one seen from any viewpoint."""
    if setting >= 0:
        return setting
    return grid if volume.any_viewpoint else mpi


def _cached(cache: list, camera: Camera, make: Callable[[], Any]) -> Any:
    """The value kept for ``camera`` in ``cache`` ((camera, value) pairs), made and kept when there is none."""
    for c, value in cache:
        if c.same_as(camera):
            return value
    value = make()
    cache.append((camera, value))
    return value


def select(volume: Volume, scribbles: Scribbles | Strokes, camera: Camera | None = None,
           config: SelectConfig | None = None, mvs: torch.Tensor | None = None,
           postprocess_config: PostprocessConfig | None = None,
           on_stage: Callable[[str, int, int], None] | None = None,
           photos: list[tuple[Camera, np.ndarray]] | None = None) -> Selection:
    """Select the object the strokes mark (one :meth:`Selector.select`; keep a :class:`Selector` for corrections).

    Args:
        volume: the scene volume.
        scribbles: strokes drawn on ``camera``'s view, or strokes on several views: a list of
            (camera, scribbles) pairs (``camera`` then stays ``None``).
        camera: the view the scribbles were drawn on (default: the volume's reference camera).
        config: settings (defaults: :class:`SelectConfig`).
        mvs: optional multi-view feature volume (C, D, H', W') for the ``mvs`` feature.
        postprocess_config: energy weights of the graph cut (when ``config.postprocess``).
        on_stage: called as ``on_stage(name, done, total)`` after each stage (progress for UIs).
        photos: optional capture views as (camera, (H, W, 3) photo in [0, 1]) — the stroked views'
            among them — for the multi-view refinement (:mod:`nvos.multiview`); never a view held
            out for scoring.

    Returns:
        A :class:`Selection` (its ``strokes``: every view's strokes).
    """
    selector = Selector(volume, config, mvs=mvs, postprocess_config=postprocess_config, photos=photos)
    return selector.select(scribbles, camera, on_stage)
