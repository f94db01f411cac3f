"""Multi-view refinement: the 3D selection checked against the photos of the capture.

A volume fitted from photos puts some of an object's opacity in the wrong place (fog in front of
it, a shell behind it), and the classifier extrapolates far from the strokes; so a selection that
is right where the strokes are can leak into the backdrop or miss parts of the object in other
views. The photos still show where the object's edges are. For each capture view (the scribbled
one and those nearest to it, or for a volume that renders every side faithfully, a grid, views
spread all around it: :func:`refinement_photos`; never a view held out for scoring):

1. render the selection's mask into the view (``Σ_d T_d α_d m_d``);
2. refine it against that view's photo with GrabCut initialised by the rendered mask: probable
   foreground where the mask is ≥ 0.5, probable background elsewhere, definite background
   beyond a band around the mask (``band`` × the image's short side); on the scribbled view the
   strokes are definite;
3. splat the refined mask back onto the voxels with the rendering weights (:meth:`Volume.splat`).

Steps 1 and 3 go through each view's :class:`~nvos.volumes.RenderingOperator` (the view's rendering as a
sparse matrix and its transpose), which a :class:`~nvos.select.Selector` keeps between corrections.
Several views may carry strokes: each is refined with its own strokes definite.

A voxel's vote is ``Σ_views splat(refined) / Σ_views splat(1)``: the share of its rendering
weight, over the views, that falls on refined-foreground pixels. Voxels with enough rendering
weight (``min_weight``, summed over the views) take their vote as foreground probability, the
others keep the classifier's; the graph cut then runs again on that probability. The views
disagree where one of them refined wrongly, and the vote settles it by weight: no single view's
2D mistake becomes the selection.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch

from .camera import Camera, by_distance
from .scribbles import Scribbles
from .volumes import RenderingOperator, Volume


def refine_mask(image: np.ndarray, mask: np.ndarray, scribbles: Scribbles | None, band: float, core: float,
                iterations: int, seed: int = 0, *, size: int = 0) -> np.ndarray:
    """(H, W) bool: a rendered soft ``mask`` refined against ``image`` (module docstring, step 2);
    views larger than ``size`` pixels on their longer side are refined at that size and the result
    resized back (0: at full size)."""
    h, w = mask.shape
    if 0 < size < max(h, w):
        small = (max(1, round(w * size / max(h, w))), max(1, round(h * size / max(h, w))))

        def shrink(a, interpolation=cv2.INTER_AREA):
            return cv2.resize(a.astype(np.float32), small, interpolation=interpolation)

        strokes = None
        if scribbles is not None:
            positive = shrink(scribbles.positive, cv2.INTER_NEAREST) > 0
            strokes = Scribbles(positive, (shrink(scribbles.negative, cv2.INTER_NEAREST) > 0) & ~positive)
        refined = refine_mask(shrink(image), shrink(mask), strokes, band, core, iterations, seed)
        return cv2.resize(refined.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) >= 0.5
    fg = mask >= 0.5
    if not fg.any():
        return fg
    near = grown(fg, band)
    inner = cv2.erode(fg.astype(np.uint8), _disc(core * min(h, w))) > 0
    trimap = np.where(inner, cv2.GC_FGD, np.where(fg, cv2.GC_PR_FGD, np.where(near, cv2.GC_PR_BGD, cv2.GC_BGD)))
    trimap = trimap.astype(np.uint8)
    if scribbles is not None:
        trimap[scribbles.positive] = cv2.GC_FGD
        trimap[scribbles.negative] = cv2.GC_BGD
    if not (trimap == cv2.GC_BGD).any() and not (trimap == cv2.GC_PR_BGD).any():
        return fg  # the mask covers the whole view: nothing to learn a background from
    bgr = cv2.cvtColor((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(seed)
    cv2.grabCut(bgr, trimap, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)


def refinement_photos(views: list[tuple[Camera, np.ndarray]], cameras: Camera | list[Camera], k: int,
                      spread: bool = False) -> list[tuple[Camera, np.ndarray]]:
    """The views to refine for strokes on ``cameras`` (one camera or several), ``k`` in all (more when more
    views are stroked): every view that is one of ``cameras`` (a stroked view: its strokes are definite
    there), then the views nearest to any of them, or with ``spread`` the views farthest from every one
    chosen so far (farthest-point sampling of the camera centres: views all around the object, for a volume
    that renders every side faithfully, :attr:`Volume.any_viewpoint`)."""
    cameras = [cameras] if isinstance(cameras, Camera) else list(cameras)
    own = [c for c, _ in views]
    stroked = [i for i, c in enumerate(own) if any(c.same_as(s) for s in cameras)]
    rank = {i: r for r, i in enumerate(by_distance(own, cameras[0].center))}
    centres = np.stack([c.center for c in own]) if own else np.zeros((0, 3))
    # distance of each view to the nearest stroked camera (ties: by distance to the first one)
    gap = np.array([min(float(np.linalg.norm(c.center - s.center)) for s in cameras) for c in own])
    if not spread:
        others = sorted((i for i in range(len(views)) if i not in stroked), key=lambda i: (gap[i], rank[i]))
        return [views[i] for i in (stroked + others)[:max(k, len(stroked))]]
    chosen = list(stroked)
    gap[chosen] = -1.0
    while len(chosen) < min(max(k, len(stroked)), len(views)):
        far = max((i for i in range(len(views)) if i not in chosen), key=lambda i: (gap[i], -rank[i]))
        chosen.append(far)
        gap = np.minimum(gap, np.linalg.norm(centres - centres[far], axis=1))
        gap[chosen] = -1.0
    return [views[i] for i in chosen]


def multiview_votes(volume: Volume, labels: torch.Tensor, views: list[tuple[Camera, np.ndarray]],
                    scribbled: list[tuple[Camera, Scribbles]] | None, *, band: float = 0.15, core: float = 0.03,
                    iterations: int = 5, agreement: float = 0.0, size: int = 0, seed: int = 0,
                    backend: str | None = None, operators: list[RenderingOperator] | None = None,
                    ) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """Steps 1–3 of the module docstring over ``views`` (camera, (H, W, 3) photo in [0, 1]).

    Args:
        labels: (D, H', W') bool selection to refine.
        scribbled: the stroked views' cameras and strokes (definite labels where such a view is refined).
        band, core, iterations: :func:`refine_mask`'s settings.
        agreement: a view whose refined mask overlaps its rendered one by less than this IoU votes
            with the rendered mask (refinement adjusts edges; a view it overturns is not trusted).
        size: refine views larger than this (longer side, pixels) at this size, the refined mask
            resized back (GrabCut costs ~2.5 s for a 1008×756 view on one CPU core, ~0.06 s at 160×120);
            0: at full size.
        operators: each view's :meth:`Volume.operator` (renders and splats), when the caller keeps them
            between selections; built here otherwise.

    Returns:
        vote (D, H', W') in [0, 1], rendering weight (D, H', W') summed over the views, and the
        refined 2D masks in the order of ``views``.
    """
    m = labels.to(volume.alpha.dtype).unsqueeze(0)
    votes = torch.zeros(volume.shape, dtype=volume.alpha.dtype, device=volume.device)
    weight = torch.zeros_like(votes)
    operators = operators or [volume.operator(camera, backend=backend) for camera, _ in views]
    rendered = [op.render(m)[0].cpu().numpy() for op in operators]

    def refine(i: int) -> np.ndarray:
        camera, image = views[i]
        strokes = next((s for c, s in scribbled or [] if camera.same_as(c)), None)
        mask = refine_mask(image, rendered[i], strokes, band, core, iterations, seed, size=size)
        kept = rendered[i] >= 0.5
        if agreement > 0 and (mask & kept).sum() < agreement * max((mask | kept).sum(), 1):
            return kept
        return mask

    # GrabCut runs on the CPU and releases the GIL: the views are refined in parallel.
    with ThreadPoolExecutor(max_workers=max(1, min(len(views), os.cpu_count() or 1))) as pool:
        refined = list(pool.map(refine, range(len(views))))
    for op, mask in zip(operators, refined, strict=True):
        votes += op.splat(torch.from_numpy(mask)[None].to(volume.device))[0]
        weight += op.coverage()
    vote = torch.where(weight > 0, votes / weight.clamp_min(1e-12), 0)
    return vote, weight, refined


def grown(mask: np.ndarray, share: float) -> np.ndarray:
    """(H, W) bool: ``mask`` dilated by a disc of ``share`` × the image's short side (the refinement's band)."""
    h, w = mask.shape
    return cv2.dilate(mask.astype(np.uint8), _disc(share * min(h, w))) > 0


def _disc(radius: float) -> np.ndarray:
    r = max(1, round(radius))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
