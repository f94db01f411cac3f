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
   strokes are definite. Where GrabCut takes pixels away from the rendered mask (not under a
   background stroke), the view's vote keeps them at ``1 − removal``: at ``removal`` 0 the
   refinement only adds to the selection, which in an MPI is where it is right (it removes the
   parts of an object that share the backdrop's colours far more often than fog);
3. splat the view's vote back onto the voxels with the rendering weights (:meth:`Volume.splat`).

Steps 1 and 3 go through each view's :class:`~nvos.volumes.RenderingOperator` (the view's rendering as a
sparse matrix and its transpose), which a :class:`~nvos.select.Selector` keeps between corrections.
Several views may carry strokes: each is refined with its own strokes definite.

A voxel's vote is ``Σ_views splat(refined) / Σ_views splat(1)``: the share of its rendering
weight, over the views, that falls on refined-foreground pixels. Voxels with enough rendering
weight (``min_weight``, summed over the views) take their vote as foreground probability, the
others the classifier's probability where it agrees with the views where they look, else the label the
graph cut and the connectivity gave them (:func:`nvos.select.unseen_probability`); the graph cut then runs
again on that probability. The views
disagree where one of them refined wrongly, and the vote settles it by weight: no single view's
2D mistake becomes the selection.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch

from .camera import Camera, by_distance
from .postprocess import HARD, solve
from .scribbles import Scribbles
from .timing import synchronize
from .volumes import RenderingOperator, Volume


def refine_mask(image: np.ndarray, mask: np.ndarray, scribbles: Scribbles | None, band: float, core: float,
                iterations: int, seed: int = 0, *, size: int = 0, prior: float = 0.0,
                cut: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """(H, W) bool: a rendered soft ``mask`` refined against ``image`` (module docstring, step 2);
    views larger than ``size`` pixels on their longer side are refined at that size and the result
    resized back (0: at full size). With ``prior`` > 0 the rendered mask stays in the energy
    (:func:`grabcut_with_prior`, its graph cuts by ``cut``); 0: OpenCV's GrabCut, which uses it only to start."""
    h, w = mask.shape
    if 0 < size < max(h, w):
        small = (max(1, round(w * size / max(h, w))), max(1, round(h * size / max(h, w))))

        def shrink(a, interpolation=cv2.INTER_AREA):
            return cv2.resize(a.astype(np.float32), small, interpolation=interpolation)

        strokes = None
        if scribbles is not None:
            positive = shrink(scribbles.positive, cv2.INTER_NEAREST) > 0
            strokes = Scribbles(positive, (shrink(scribbles.negative, cv2.INTER_NEAREST) > 0) & ~positive)
        refined = refine_mask(shrink(image), shrink(mask), strokes, band, core, iterations, seed, prior=prior, cut=cut)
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
    if prior > 0:
        return grabcut_with_prior(bgr, trimap, mask, prior, iterations, seed, cut)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(seed)
    cv2.grabCut(bgr, trimap, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)


#: GrabCut's pairwise weight (Rother et al. 2004, as OpenCV's): γ · exp(−β ‖Δcolour‖²) between 4-neighbours
GRABCUT_GAMMA = 50.0
#: the rendered mask's probability is clamped to [ε, 1 − ε] in the prior (at most −log ε ≈ 3.9 nats × prior)
PRIOR_EPSILON = 0.02


def grabcut_with_prior(bgr: np.ndarray, trimap: np.ndarray, mask: np.ndarray, prior: float, iterations: int,
                       seed: int, cut: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None
                       ) -> np.ndarray:
    """(H, W) bool: GrabCut whose energy keeps the rendered soft ``mask`` m as a unary beside the colour models,
    ``U_p(fg) = −log p_fg(c_p) − prior · log m_p``, ``U_p(bg) = −log p_bg(c_p) − prior · log(1 − m_p)``
    (m clamped to [ε, 1 − ε], :data:`PRIOR_EPSILON`), with GrabCut's contrast-sensitive pairwise term, the
    ``trimap``'s definite pixels fixed. OpenCV's GrabCut uses the rendered mask only to start: where the two
    colour models overlap (an object the colour of what is behind it) its cut follows the photo's edges
    anywhere, while here the volume's answer stands unless the colours argue against it. ``iterations`` rounds
    of: the two 5-component Gaussian mixtures fitted to the current labels (OpenCV's initialisation), the exact
    cut of the energy (``cut(cost_fg, cost_bg, edges)`` → labels, the edges laid out as
    :func:`nvos.postprocess.solve`'s for a one-plane grid)."""
    if cut is None:
        raise ValueError("grabcut_with_prior: a graph cut (cut=) is needed when prior > 0")
    h, w = trimap.shape
    pixels = bgr.reshape(-1, 3).astype(np.float64)
    m = np.clip(mask.astype(np.float64), PRIOR_EPSILON, 1 - PRIOR_EPSILON).reshape(-1)
    fixed_fg, fixed_bg = (trimap == cv2.GC_FGD).reshape(-1), (trimap == cv2.GC_BGD).reshape(-1)
    edges = _grabcut_edges(bgr)
    labels = (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)
    for _ in range(max(1, iterations)):
        if not labels.any() or labels.all():
            break  # one colour model would have no pixels
        state = np.where(labels, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
        state[fixed_fg.reshape(h, w)], state[fixed_bg.reshape(h, w)] = cv2.GC_FGD, cv2.GC_BGD
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(seed)
        cv2.grabCut(bgr, state, None, bgd, fgd, 0, cv2.GC_INIT_WITH_MASK)  # 0 iterations: the models only
        cost_fg = _mixture_cost(pixels, fgd) - prior * np.log(m)
        cost_bg = _mixture_cost(pixels, bgd) - prior * np.log1p(-m)
        least = np.minimum(cost_fg, cost_bg)  # −log of a peaked density is negative: the cut needs costs >= 0
        cost_fg, cost_bg = cost_fg - least, cost_bg - least
        cost_fg[fixed_bg], cost_bg[fixed_fg] = HARD, HARD
        cost_fg[fixed_fg], cost_bg[fixed_bg] = 0.0, 0.0
        new = cut(cost_fg.reshape(h, w).astype(np.float32), cost_bg.reshape(h, w).astype(np.float32), edges)
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def _mixture_cost(pixels: np.ndarray, model: np.ndarray) -> np.ndarray:
    """(N,) −log of the density of each (N, 3) colour under an OpenCV GrabCut model (1, 65): 5 weights, 5
    means, 5 covariances (3×3, row-major)."""
    k = 5
    weights, means, covs = model[0, :k], model[0, k:4 * k].reshape(k, 3), model[0, 4 * k:].reshape(k, 3, 3)
    density = np.zeros(len(pixels))
    for weight, mean, cov in zip(weights, means, covs, strict=True):
        if weight <= 0:
            continue
        cov = cov + 0.01 * np.eye(3) if np.linalg.det(cov) <= 1e-12 else cov  # as OpenCV does for a singular one
        d = pixels - mean
        maha = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
        density += weight * np.exp(-0.5 * maha) / np.sqrt((2 * np.pi) ** 3 * np.linalg.det(cov))
    return -np.log(np.maximum(density, 1e-300))


def _grabcut_edges(bgr: np.ndarray) -> np.ndarray:
    """(3, H, W) float32 GrabCut pairwise weights of a one-plane grid: [unused, +y, +x] as
    :func:`nvos.postprocess.solve` lays them out, ``β = 1 / (2 ⟨‖Δc‖²⟩)`` over the image's 4-neighbours."""
    c = bgr.astype(np.float64)
    dy, dx = ((np.diff(c, axis=a) ** 2).sum(-1) for a in (0, 1))
    mean = (dy.sum() + dx.sum()) / max(dy.size + dx.size, 1)
    beta = 0.5 / mean if mean > 0 else 0.0
    edges = np.zeros((3, *bgr.shape[:2]), np.float32)
    edges[1, :-1] = GRABCUT_GAMMA * np.exp(-beta * dy)
    edges[2, :, :-1] = GRABCUT_GAMMA * np.exp(-beta * dx)
    return edges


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
                    iterations: int = 5, agreement: float = 0.0, removal: float = 1.0, size: int = 0, seed: int = 0,
                    prior: float = 0.0, backend: str | None = None, operators: list[RenderingOperator] | None = None,
                    seconds: dict[str, float] | None = None,
                    ) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """Steps 1–3 of the module docstring over ``views`` (camera, (H, W, 3) photo in [0, 1]).

    Args:
        labels: (D, H', W') bool selection to refine.
        scribbled: the stroked views' cameras and strokes (definite labels where such a view is refined).
        band, core, iterations: :func:`refine_mask`'s settings.
        agreement: a view whose vote (≥ 0.5) overlaps its rendered mask by less than this IoU votes
            with the rendered mask (refinement adjusts edges; a view it overturns is not trusted).
        removal: the vote where a view's refinement removes pixels of its rendered mask that no
            background stroke covers is ``1 − removal`` (1: background, as GrabCut says; 0: foreground,
            the refinement only adds).
        size: refine views larger than this (longer side, pixels) at this size, the refined mask
            resized back (GrabCut costs ~2.5 s for a 1008×756 view on one CPU core, ~0.06 s at 160×120);
            0: at full size.
        prior: weight of the rendered mask in each view's refinement (:func:`grabcut_with_prior`, its cuts
            by :func:`nvos.postprocess.solve` on the volume's device); 0: OpenCV's GrabCut.
        operators: each view's :meth:`Volume.operator` (renders and splats), when the caller keeps them
            between selections; built here otherwise.
        seconds: filled with the seconds of its parts, when given: ``render`` (the rendering operators built
            when not given, the masks rendered and copied to the host), ``grabcut`` (the views refined),
            ``splat`` (the refined masks voted back into the volume).

    Returns:
        vote (D, H', W') in [0, 1], rendering weight (D, H', W') summed over the views, and each
        view's vote ((H, W) float32 in [0, 1]: its refined mask, removals weighted) in the order of ``views``.
    """
    t = time.perf_counter()
    seconds = {} if seconds is None else seconds
    m = labels.to(volume.alpha.dtype).unsqueeze(0)
    votes = torch.zeros(volume.shape, dtype=volume.alpha.dtype, device=volume.device)
    weight = torch.zeros_like(votes)
    operators = operators or [volume.operator(camera, backend=backend) for camera, _ in views]
    rendered = [op.render(m)[0].cpu().numpy() for op in operators]
    seconds["render"], t = time.perf_counter() - t, time.perf_counter()

    def refine(i: int) -> np.ndarray:
        camera, image = views[i]
        strokes = next((s for c, s in scribbled or [] if camera.same_as(c)), None)
        refined = refine_mask(image, rendered[i], strokes, band, core, iterations, seed, size=size, prior=prior,
                              cut=cut)
        kept = rendered[i] >= 0.5
        removed = kept & ~refined & ~(strokes.negative if strokes is not None else False)
        vote = (refined + (1.0 - removal) * removed).astype(np.float32)
        mask = vote >= 0.5
        if agreement > 0 and (mask & kept).sum() < agreement * max((mask | kept).sum(), 1):
            return kept.astype(np.float32)
        return vote

    cut = plane_cut(volume.device, backend)
    # GrabCut runs on the CPU and releases the GIL: the views are refined in parallel (one at a time with the
    # prior, whose cuts are kernel launches).
    workers = 1 if prior > 0 else max(1, min(len(views), os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        refined = list(pool.map(refine, range(len(views))))
    seconds["grabcut"], t = time.perf_counter() - t, time.perf_counter()
    for op, view_vote in zip(operators, refined, strict=True):
        votes += op.splat(torch.from_numpy(view_vote)[None].to(volume.device))[0]
        weight += op.coverage()
    vote = torch.where(weight > 0, votes / weight.clamp_min(1e-12), 0)
    synchronize(volume.device)
    seconds["splat"] = time.perf_counter() - t
    return vote, weight, refined


def plane_cut(device: str | torch.device, backend: str | None = None
              ) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """:func:`grabcut_with_prior`'s graph cut: ``(cost_fg, cost_bg (H, W), edges (3, H, W)) → (H, W) bool`` by
    :func:`nvos.postprocess.solve` on a one-plane grid on ``device``."""
    def cut(cost_fg: np.ndarray, cost_bg: np.ndarray, edges: np.ndarray) -> np.ndarray:
        on_device = lambda a: torch.from_numpy(a).unsqueeze(-3).to(device)  # noqa: E731  (one plane)
        labels, _, _ = solve(on_device(cost_fg), on_device(cost_bg), on_device(edges), backend=backend)
        return labels[0].cpu().numpy()

    return cut


def grown(mask: np.ndarray, share: float) -> np.ndarray:
    """(H, W) bool: ``mask`` dilated by a disc of ``share`` × the image's short side (the refinement's band)."""
    h, w = mask.shape
    return cv2.dilate(mask.astype(np.uint8), _disc(share * min(h, w))) > 0


def _disc(radius: float) -> np.ndarray:
    r = max(1, round(radius))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
