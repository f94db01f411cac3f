"""Corrections from any view: the simulated user, rounds of corrections, and strokes-to-IoU (NoC).

The protocol (``nvos eval --rounds K``, ``benchmarks/corrections.py``), after the interactive
segmentation literature's clicks-to-IoU, with strokes:

- Round 0 is the selection from the initial strokes on the reference view.
- After each selection the simulated user looks at every capture view that has a ground-truth
  mask, never the test view, and picks the one with the most wrong pixels (the rendered mask
  thresholded at 0.5 against the ground truth). There it draws one corrective stroke: in the
  largest missed region (object not selected) a foreground stroke, or in the largest false region
  (selected, not the object) a background stroke, whichever region is larger; the stroke runs
  along the region's medial axis with the generator's brush and stays inside the region
  (:func:`nvos.scribbles.medial_stroke`, :func:`nvos.scribbles.default_brush`).
- A region counts where a brush-wide stroke fits (its area is that of the largest 8-connected part
  of the errors eroded by the brush radius): a person does not paint a one-pixel sliver along an
  edge, and such slivers are mostly what the volume cannot show from that viewpoint (at a
  disocclusion the reference-view MPI renders the occluder where the photo shows the object; on
  the exact ``occlusion`` preset a stroke there lifted onto the occluder and cost 0.28 test IoU).
  A view whose errors are all slivers is passed over for the next one by wrong pixels.
- The stroke joins that view's strokes (a new view when it is the first there), and the object
  is selected again from all strokes. Each round records the corrections so far (``strokes``),
  the view the last one was drawn on and the test view's IoU.
- NoC@t (:func:`strokes_to_iou`): the corrections needed until the test-view IoU reaches t; 0
  when round 0 does; a run that never reaches t within its rounds counts as ``limit``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .camera import Camera
from .metrics import binarize, mask_metrics
from .scene import Scene
from .scribbles import Scribbles, default_brush, dilate, erode, largest_component, medial_stroke
from .selection import Selection

KINDS = ("foreground", "background")


@dataclass
class Correction:
    """One corrective stroke: where, which kind, and the error it answers.

    Attributes:
        view: index of the capture view it is drawn on.
        kind: ``"foreground"`` (inside a missed region) or ``"background"`` (inside a false region).
        stroke: (H, W) bool stroke pixels.
        wrong_pixels: wrong pixels of that view before the stroke.
        region_pixels: pixels of the region the stroke is drawn in.
    """

    view: int
    kind: str
    stroke: np.ndarray
    wrong_pixels: int
    region_pixels: int


def corrective_stroke(predicted: dict[int, np.ndarray], truth: dict[int, np.ndarray],
                      brush: int | None = None) -> Correction | None:
    """The simulated user's next stroke (module docstring), or ``None`` when no view has an error a stroke fits in.

    Args:
        predicted: view index -> (H, W) rendered mask (bool, or float thresholded at 0.5).
        truth: view index -> (H, W) ground-truth mask, for every view of ``predicted``.
        brush: stroke radius (default: the generator's for the view's size).
    """
    if not predicted:
        raise ValueError("the simulated user needs at least one view with a ground-truth mask (not the test view)")
    wrong = {}
    for v, mask in predicted.items():
        pred, gt = binarize(mask), binarize(truth[v])
        if pred.shape != gt.shape:
            raise ValueError(f"view {v}: rendered mask {pred.shape} and ground truth {gt.shape} differ in size")
        wrong[v] = (pred, gt, int((pred ^ gt).sum()))
    for view in sorted(wrong, key=lambda v: (-wrong[v][2], v)):  # most wrong pixels first; ties: the lowest index
        pred, gt, n_wrong = wrong[view]
        if n_wrong == 0:
            return None
        radius = default_brush(gt.shape) if brush is None else brush
        errors = {"foreground": gt & ~pred, "background": pred & ~gt}
        cores = {k: largest_component(erode(e, radius)) for k, e in errors.items()}  # where a stroke fits
        kind = max(KINDS, key=lambda k: int(cores[k].sum()))
        if cores[kind].any():
            region = dilate(cores[kind], radius) & errors[kind]
            return Correction(view, kind, medial_stroke(region, radius), n_wrong, int(region.sum()))
    return None


def add_stroke(strokes: list[tuple[Camera, Scribbles]], camera: Camera, correction: Correction
               ) -> list[tuple[Camera, Scribbles]]:
    """``strokes`` with the correction added to the strokes of ``camera``'s view (a new view if it has none);
    the stroke wins over an earlier stroke of the other kind on the same pixels."""
    stroke, foreground = correction.stroke, correction.kind == "foreground"

    def added(s: Scribbles) -> Scribbles:
        if foreground:
            return Scribbles(s.positive | stroke, s.negative & ~stroke, s.view)
        return Scribbles(s.positive & ~stroke, s.negative | stroke, s.view)

    at = next((i for i, (c, _) in enumerate(strokes) if c.same_as(camera)), None)
    if at is None:
        empty = np.zeros_like(stroke)
        return [*strokes, (camera, added(Scribbles(empty, empty, correction.view)))]
    return [(c, added(s) if i == at else s) for i, (c, s) in enumerate(strokes)]


def run_rounds(select: Callable[[list[tuple[Camera, Scribbles]]], Selection], strokes: list[tuple[Camera, Scribbles]],
               scene: Scene, test: int, rounds: int, *, views: list[int] | None = None, first: Selection | None = None,
               backend: str | None = None, on_round: Callable[[dict], None] | None = None) -> list[dict[str, Any]]:
    """Round 0 and ``rounds`` corrections (module docstring).

    Args:
        select: strokes on several views -> a selection (e.g. :meth:`nvos.select.Selector.select`).
        strokes: the initial strokes (camera, scribbles) per view.
        scene: the capture, with ground-truth masks (``scene.masks``) on ``views`` and ``test``.
        test: the scored view; the user never draws there.
        views: the views the user looks at (default: every view but ``test``).
        first: round 0's selection when the caller made it already.
        on_round: called with each round's record as it is made.

    Returns:
        One record per round: ``strokes`` (corrections so far), ``view`` (name of the view the last stroke
        went to; round 0: the initial strokes' first view), ``kind``, ``iou`` (test view), ``seconds`` (the
        selection, and for a correction the rendering of the corrected view's mask: strokes in -> mask
        on screen; ``None`` for a ``first`` given), ``timings`` (the selection's stages).
    """
    if scene.masks is None:
        raise ValueError("corrections need ground-truth masks: the scene has none")
    if rounds < 0:
        raise ValueError(f"rounds must be >= 0, got {rounds}")
    views = [v for v in (range(len(scene)) if views is None else views) if v != test]
    strokes = list(strokes)
    records: list[dict[str, Any]] = []
    selection, correction = first, None
    for k in range(rounds + 1):
        t0 = time.perf_counter()
        if selection is None:
            selection = select(strokes)
        if correction is not None:  # what the user waits for: the corrected view's mask on screen
            selection.render_mask(scene.cameras[correction.view], backend=backend)
        seconds = None if k == 0 and first is not None else time.perf_counter() - t0
        masks = {v: selection.render_mask(scene.cameras[v], backend=backend) for v in views}
        test_mask = selection.render_mask(scene.cameras[test], backend=backend)
        record = {"strokes": k, "view": scene.names[correction.view if correction else _view_index(strokes, scene)],
                  "kind": correction.kind if correction else "initial", "iou": mask_metrics(test_mask,
                                                                                            scene.masks[test])["iou"],
                  "seconds": seconds, "timings": dict(selection.info.get("timings", {}))}
        if correction is not None:
            record["wrong_pixels"] = correction.wrong_pixels
        records.append(record)
        if on_round:
            on_round(record)
        if k == rounds:
            break
        correction = corrective_stroke(masks, {v: scene.masks[v] for v in views})
        if correction is None:  # every view the user sees is right: nothing left to correct
            break
        strokes = add_stroke(strokes, scene.cameras[correction.view], correction)
        selection = None
    return records


def _view_index(strokes: list[tuple[Camera, Scribbles]], scene: Scene) -> int:
    camera = strokes[0][0]
    return next((i for i, c in enumerate(scene.cameras) if c.same_as(camera)), strokes[0][1].view)


def strokes_to_iou(records: list[dict[str, Any]], threshold: float, limit: int) -> int:
    """NoC@threshold: the corrections of the first round whose IoU reaches ``threshold``, else ``limit``."""
    return next((r["strokes"] for r in records if r["iou"] >= threshold), limit)
