"""Where a selection goes right or wrong: the test-view IoU after each stage of ours.

For every scene × scribble style × variant, ours is run up to each stage in turn and scored in the
held-out test view (the selection is deterministic, so each run is the earlier one's prefix):

- ``classifier``: the MLP's probability > 0.5 (no post-processing);
- ``cut``: the exact 3D graph cut (classifier and scribble-distance unaries, contrast pairwise);
- ``connected``: only what the foreground strokes reach (through solid voxels);
- ``refined``: the multi-view refinement and its second cut: ours, as ``nvos eval`` scores it.

A stage that lowers the IoU is where to look; a stage that lowers it but raises the final one is
part of a cascade (the refinement starts from the connected selection). Scenes, sizes and fits are
``real_eval.py``'s (same options, same cache). Variants change settings of the selection
(``SelectConfig`` fields) or of its graph cut (``pp.`` + ``PostprocessConfig`` fields):

    python benchmarks/stage_diagnosis.py --scenes statue,dtu_scan24 --out bench-stages
    python benchmarks/stage_diagnosis.py --synthetic --scenes camouflage_fitted --variant "weak_seeds=pp.w2:1"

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
from nvos.io import open_scene
from nvos.io_utils import to_uint8, write_png
from nvos.postprocess import PostprocessConfig
from nvos.select import SelectConfig, Selector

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


def diagnose(spec: str, scale: float, fit, fitted: bool, kind: str, styles: list[str],
             variants: list[tuple[str, dict]], *, cache: str, device: str = "cpu", seed: int = 0,
             pictures: Path | None = None) -> list[dict]:
    """One row per style and variant: the test-view IoU after each of :data:`STAGES`."""
    scene = open_scene(spec, scale)
    ref, test = scene.reference, scene.test
    volume, info = obtain_volume(scene, spec, ref, fit=fitted, kind=kind, fit_config=fit, scale=scale,
                                 cache_dir=cache, device=device)
    photos = scene.photos(without=test)
    gt = ground_truth(scene, test)
    rows = []
    for style in styles:
        scribbles, _ = reference_scribbles(scene, ref, None, seed, style)
        for name, changes in variants:
            select_config = SelectConfig(progress=False, **changes[""])
            postprocess_config = PostprocessConfig(**changes["pp"])
            row, strip = dict(style=style, variant=name, heldout_psnr=info.get("heldout_psnr")), []
            for stage, stop in STAGES.items():
                selector = Selector(volume, replace(select_config, **stop), photos=photos,
                                    postprocess_config=postprocess_config)
                selection = selector.select([(scene.cameras[ref], scribbles)])
                metrics, mask, _ = evaluate_view(selection, scene.images[test], gt, scene.cameras[test])
                row[stage] = metrics["iou"]
                strip.append(errors_picture(scene.images[test], mask, gt))
            rows.append(row)
            if pictures is not None:
                write_png(pictures / style / f"{name}.png", np.concatenate(strip, axis=1))
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scene_options(p, "bench-stages")
    p.add_argument("--variant", action="append", default=[],
                   help="name=key:value,... : a variant beside the default (repeatable); keys are SelectConfig fields "
                        "(nvos select --help) or pp.<PostprocessConfig field>")
    p.add_argument("--json", default=None, help="where to write the rows (default: <out>/stage_diagnosis.json)")
    args = p.parse_args()
    if not args.real:
        args.scenes = "-"
    variants = [("default", {"": {}, "pp": {}})] + [
        parse_variant(v, {}, SETTINGS, "a selection setting (SelectConfig field, or pp.<PostprocessConfig field>)")
        for v in args.variant]
    cache = os.environ.get("NVOS_CACHE_DIR") or str(Path(args.out) / "cache")
    path = args.json or str(Path(args.out) / "stage_diagnosis.json")
    rows = []
    for name, spec, scale, fit, fitted, kind in runs(args):
        found = diagnose(spec, scale, fit, fitted, kind, args.styles.split(","), variants, cache=cache,
                         device=args.device, seed=args.seed, pictures=Path(args.out) / name)
        rows += [dict(scene=name, **r) for r in found]
        print_table(rows[-len(found):], COLUMNS)
        write_json(path, {"rows": rows, **environment(args.device)})  # after every scene: partial results
    print_table(rows, COLUMNS)
    return 0


COLUMNS = [("scene", "scene"), ("style", "style"), ("variant", "variant"),
           *((stage, stage) for stage in STAGES)]

if __name__ == "__main__":
    sys.exit(main())
