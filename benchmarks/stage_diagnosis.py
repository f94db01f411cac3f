"""Where a selection goes right or wrong: the test-view IoU after each stage of ours.

For every scene × scribble style × variant, ours is run up to each stage in turn and scored in the
held-out test view (the selection is deterministic, so each run is the earlier one's prefix):

- ``classifier``: the MLP's probability > 0.5 (no post-processing);
- ``cut``: the exact 3D graph cut (classifier and scribble-distance unaries, contrast pairwise);
- ``connected``: only what the foreground strokes reach (through solid voxels);
- ``refined``: the multi-view refinement and its second cut: ours, as ``nvos eval`` scores it.

A stage that lowers the IoU is where to look; a stage that lowers it but raises the final one is
part of a cascade (the refinement starts from the connected selection).

With ``--views``, also one row per view the multi-view refinement uses (default settings, views
with a ground-truth mask): the connected selection's mask rendered there and its GrabCut refinement
(before the agreement guard), each scored against that view's ground truth; the refined mask's IoU
with the rendered one (what the agreement guard tests); what GrabCut added to the rendered mask and what it
took away, each as a share of the rendered mask's pixels and with the share of them it got right (added
pixels in the ground truth, removed ones outside it); and the overlap of the photo's colour
histograms (8 bins a channel) inside the rendered mask and in the band around it (Bhattacharyya
coefficient: 1 when colour cannot tell them apart). Scenes, sizes and fits are
``real_eval.py``'s (same options, same cache). Variants change settings of the selection
(``SelectConfig`` fields) or of its graph cut (``pp.`` + ``PostprocessConfig`` fields):

    python benchmarks/stage_diagnosis.py --scenes statue,dtu_scan24 --out bench-stages
    python benchmarks/stage_diagnosis.py --synthetic --scenes camouflage_fitted --variant "weak_seeds=pp.w2:1"
    python benchmarks/stage_diagnosis.py --scenes statue --styles outline --views
    python benchmarks/stage_diagnosis.py --scenes dtu_scan24 --stages refined --seed 1 --variant paper=frequencies:8,10

Writes ``<out>/stage_diagnosis.json`` and, per run, ``<out>/<scene>/<style>/<variant>.png``: the test
view after each stage (green: right foreground, red: false foreground, blue: missed).
"""

# ruff: noqa: E402 - imports follow the sys.path fix below
from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE] + [_HERE]

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import environment, parse_variant, print_table, write_json
from real_eval import runs, scene_options

from nvos.demo import evaluate_view
from nvos.evaluate import ground_truth, obtain_volume, reference_scribbles
from nvos.io import open_scene, scene_masks
from nvos.io_utils import to_uint8, write_png
from nvos.metrics import mask_metrics
from nvos.multiview import grown, multiview_votes, refinement_photos
from nvos.postprocess import PostprocessConfig
from nvos.select import SelectConfig, Selector, refine_removal

#: stage -> the settings that stop ours after it
STAGES = {
    "classifier": {"postprocess": False, "connected": False, "refine_views": 0},
    "cut": {"connected": False, "refine_views": 0},
    "connected": {"refine_views": 0},
    "refined": {},
}
SETTINGS = {"": SelectConfig, "pp": PostprocessConfig}


def errors_picture(image: np.ndarray, mask: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: ``image`` tinted green where the mask is right foreground, red where it is false, blue
    where it misses the ground truth."""
    out = to_uint8(image).astype(np.float64)
    pred = mask >= 0.5
    for region, colour in ((pred & gt, (0, 160, 0)), (pred & ~gt, (200, 0, 0)), (~pred & gt, (0, 0, 220))):
        out[region] = 0.5 * out[region] + 0.5 * np.asarray(colour)
    return out.astype(np.uint8)


def colour_overlap(image: np.ndarray, mask: np.ndarray, band: float) -> float:
    """Bhattacharyya coefficient of ``image``'s colour histograms (8 bins a channel) inside ``mask`` and in the
    band of ``band`` × the short side around it: 1 when colour cannot tell the two apart."""
    near = grown(mask, band)
    q = np.clip((image * 8).astype(int), 0, 7)
    bins = q[..., 0] * 64 + q[..., 1] * 8 + q[..., 2]
    inside, around = (np.bincount(bins[m], minlength=512).astype(float) for m in (mask, near & ~mask))
    return float(np.sqrt(inside / max(inside.sum(), 1) * around / max(around.sum(), 1)).sum())


def _share(part: np.ndarray, whole: np.ndarray) -> float:
    """``part``'s pixels as a share of ``whole``'s (NaN when ``whole`` is empty)."""
    n = int(whole.sum())
    return float(part.sum()) / n if n else float("nan")


def refinement_views(scene, volume, photos, scribbles, select_config: SelectConfig) -> list[dict]:
    """One row per view the multi-view refinement uses that has a ground-truth mask (module docstring)."""
    ref = scene.reference
    strokes = [(scene.cameras[ref], scribbles)]
    selector = Selector(volume, replace(select_config, refine_views=0), photos=photos)
    labels = selector.select(strokes).labels
    views = refinement_photos(photos, [scene.cameras[ref]], select_config.refine_views,
                              spread=volume.any_viewpoint)
    _, _, refined = multiview_votes(volume, labels, views, strokes, band=select_config.refine_band,
                                    core=select_config.refine_core, iterations=select_config.refine_iterations,
                                    size=select_config.refine_size, seed=select_config.seed,
                                    prior=select_config.refine_prior,
                                    removal=refine_removal(select_config, volume),
                                    operators=[selector.operator(c) for c, _ in views])
    masked, rows = set(scene_masks(scene)), []
    for (camera, image), vote in zip(views, refined, strict=True):
        mask = vote >= 0.5
        index = next(i for i, c in enumerate(scene.cameras) if c.same_as(camera))
        if index not in masked:
            continue
        rendered = selector.operator(camera).render(labels.float().unsqueeze(0))[0].cpu().numpy() >= 0.5
        gt = scene.masks[index].astype(bool)
        overlap = colour_overlap(image, rendered, select_config.refine_band)
        added, removed, area = mask & ~rendered, rendered & ~mask, max(int(rendered.sum()), 1)
        rows.append(dict(view=scene.names[index], rendered=mask_metrics(rendered, gt)["iou"],
                         refined=mask_metrics(mask, gt)["iou"], agreement=mask_metrics(mask, rendered)["iou"],
                         added=float(added.sum()) / area, added_right=_share(added & gt, added),
                         removed=float(removed.sum()) / area, removed_right=_share(removed & ~gt, removed),
                         colour_overlap=overlap))
    return rows


def diagnose(spec: str, scale: float, fit, fitted: bool, kind: str, styles: list[str],
             variants: list[tuple[str, dict]], *, cache: str, device: str = "cpu", seed: int = 0,
             pictures: Path | None = None, views: bool = False,
             stages: tuple[str, ...] = tuple(STAGES)) -> tuple[list[dict], list[dict]]:
    """Per style and variant, a row of the test-view IoU after each of ``stages`` (of :data:`STAGES`); with
    ``views``, per style the rows of :func:`refinement_views`."""
    scene = open_scene(spec, scale, device=device)
    ref, test = scene.reference, scene.test
    volume, info = obtain_volume(scene, spec, ref, fit=fitted, kind=kind, fit_config=fit, scale=scale,
                                 cache_dir=cache, device=device)
    photos = scene.photos(without=test)
    gt = ground_truth(scene, test)
    rows, view_rows = [], []
    for style in styles:
        scribbles, _ = reference_scribbles(scene, ref, None, seed, style)
        if views:
            view_rows += [dict(style=style, **r) for r in
                          refinement_views(scene, volume, photos, scribbles, SelectConfig(progress=False))]
        for name, changes in variants:
            select_config = SelectConfig(progress=False, **changes[""])
            postprocess_config = PostprocessConfig(**changes["pp"])
            row, strip = dict(style=style, variant=name, heldout_psnr=info.get("heldout_psnr")), []
            for stage in stages:
                stop = STAGES[stage]
                selector = Selector(volume, replace(select_config, **stop), photos=photos,
                                    postprocess_config=postprocess_config)
                selection = selector.select([(scene.cameras[ref], scribbles)])
                metrics, mask, _ = evaluate_view(selection, scene.images[test], gt, scene.cameras[test])
                row[stage] = metrics["iou"]
                if "multiview" in selection.info:
                    row["trust"] = selection.info["multiview"]["classifier_trust"]
                strip.append(errors_picture(scene.images[test], mask, gt))
            rows.append(row)
            if pictures is not None:
                write_png(pictures / style / f"{name}.png", np.concatenate(strip, axis=1))
    return rows, view_rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scene_options(p, "bench-stages")
    p.add_argument("--variant", action="append", default=[],
                   help="name=key:value,... : a variant beside the default (repeatable); keys are SelectConfig fields "
                        "(nvos select --help) or pp.<PostprocessConfig field>")
    p.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated stages to score ({', '.join(STAGES)})")
    p.add_argument("--views", action="store_true", help="also the multi-view refinement's views, one row each")
    p.add_argument("--json", default=None, help="where to write the rows (default: <out>/stage_diagnosis.json)")
    args = p.parse_args()
    variants = [("default", {"": {}, "pp": {}})] + [
        parse_variant(v, {}, SETTINGS, "a selection setting (SelectConfig field, or pp.<PostprocessConfig field>)")
        for v in args.variant]
    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    if not stages or set(stages) - set(STAGES):
        raise SystemExit(f"--stages {args.stages!r}: expected a comma list of {', '.join(STAGES)}")
    cache = os.environ.get("NVOS_CACHE_DIR") or str(Path(args.out) / "cache")
    path = args.json or str(Path(args.out) / "stage_diagnosis.json")
    rows, view_rows = [], []
    for name, spec, scale, fit, fitted, kind in runs(args):
        found, views = diagnose(spec, scale, fit, fitted, kind, args.styles.split(","), variants, cache=cache,
                                device=args.device, seed=args.seed, pictures=Path(args.out) / name, views=args.views,
                                stages=stages)
        rows += [dict(scene=name, **r) for r in found]
        view_rows += [dict(scene=name, **r) for r in views]
        if views:
            print_table(view_rows[-len(views):], VIEW_COLUMNS)
        print_table(rows[-len(found):], columns(stages))
        write_json(path, {"rows": rows, "views": view_rows, **environment(args.device)})  # partial results
    if view_rows:
        print_table(view_rows, VIEW_COLUMNS)
    print_table(rows, columns(stages))
    return 0


def columns(stages: tuple[str, ...]) -> list[tuple[str, str]]:
    trust = [("trust", "classifier trust")] if "refined" in stages else []
    return [("scene", "scene"), ("style", "style"), ("variant", "variant"), *((stage, stage) for stage in stages),
            *trust]


VIEW_COLUMNS = [("scene", "scene"), ("style", "style"), ("view", "view"), ("rendered", "rendered IoU"),
                ("refined", "refined IoU"), ("agreement", "refined vs rendered"), ("added", "added"),
                ("added_right", "of it right"), ("removed", "removed"), ("removed_right", "of it right"),
                ("colour_overlap", "colour overlap")]

if __name__ == "__main__":
    sys.exit(main())
