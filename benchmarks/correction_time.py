"""What the user waits for after a corrective stroke: one correction on a ready volume, timed per stage.

A synthetic capture's exact volume (any size, ``paper`` = 1408×1156×192 MPI on a GPU) and its photos are
ready (built untimed); a :class:`nvos.select.Selector` with every photo but the test view's (the multi-view
refinement's views) selects from the reference view's generated strokes (round 0, "fresh", after one
warm-up selection on a throw-away selector that compiles the kernels). Then each of ``--corrections``
rounds adds one stroke on a capture view and selects again with the same selector, reusing what it kept
(lifted surfaces, rendering operators, pairwise edges, the classifier as a warm start, the occupied
voxels' features): strokes in -> selection -> the corrected view's mask rendered. The strokes are not
the simulated user's (:mod:`nvos.corrections`: an exact volume leaves it little to correct) but of the
same kind and size: one ``sparse``-style generated stroke from the view's ground-truth mask, foreground
and background in turn, on the capture views nearest the reference in turn.

    python benchmarks/correction_time.py --size default --device cpu               # the CPU goal: <= 1.5 s
    python benchmarks/correction_time.py --size paper --device cuda --json out/correction_time.json  # <= 0.3 s
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._common import environment, print_table, stage_seconds, sync, with_parts, write_json  # noqa: E402
from nvos.camera import by_distance  # noqa: E402
from nvos.config import add_options  # noqa: E402
from nvos.corrections import Correction, add_stroke  # noqa: E402
from nvos.metrics import mask_metrics  # noqa: E402
from nvos.postprocess import add_energy_options, energy_from_args  # noqa: E402
from nvos.scribbles import generate_scribbles  # noqa: E402
from nvos.select import SelectConfig, Selector  # noqa: E402
from nvos.synthetic import make_scene  # noqa: E402

STAGES = with_parts(("lift", "features", "train", "inference", "postprocess", "multiview", "postprocess_multiview",
                     "render"))


def timed(selector: Selector, strokes, camera, device: str) -> tuple[dict[str, float], object]:
    """One selection from ``strokes`` and ``camera``'s mask rendered: per-stage seconds and the selection."""
    sync(device)
    t0 = time.perf_counter()
    selection = selector.select(strokes)
    t1 = time.perf_counter()
    selection.render_mask(camera, backend=selector.config.backend)  # returns numpy: synchronised
    t2 = time.perf_counter()
    return {**stage_seconds(selection.info), "render": t2 - t1, "total": t2 - t0}, selection


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="default", help="synthetic size: tiny, small, default, paper")
    parser.add_argument("--preset", default="easy")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--backend", default=None, help="kernel backend (default: NVOS_BACKEND, else taichi)")
    parser.add_argument("--corrections", type=int, default=6, help="timed corrections after the fresh selection")
    add_options(parser, SelectConfig, only=("refine_views", "position_reach"))
    parser.add_argument("--json", default=None, help="write the results here")
    add_energy_options(parser)
    args = parser.parse_args()
    if args.corrections < 1:
        parser.error("--corrections must be >= 1")

    device = args.device
    t = time.perf_counter()
    scene = make_scene(args.preset, args.size, device=device)
    build_s = time.perf_counter() - t
    volume, ref, test = scene.gt_volume, scene.reference, scene.test
    d, h, w = volume.shape
    print(f"scene {args.preset}/{args.size}: {volume.kind} {d}×{h}×{w} = {d * h * w / 1e6:.1f}M voxels, "
          f"{int((volume.alpha >= 1e-3).sum()) / 1e6:.2f}M occupied, {len(scene)} views of {scene.size[1]}×"
          f"{scene.size[0]}; built in {build_s:.1f} s on {device}")
    config = SelectConfig(progress=False, backend=args.backend, refine_views=args.refine_views,
                          position_reach=args.position_reach)
    photos = scene.photos(without=test)
    first = [(scene.cameras[ref], generate_scribbles(scene.object_mask(ref), 0, view=ref))]
    # warm-up: kernels compiled (the masks' composites too, into the reference camera and into another: 0.3-1.5 s
    # on this CPU), allocator primed
    energy = energy_from_args(args)
    warm = Selector(volume, config, photos=photos, postprocess_config=energy).select(first)
    for camera in (scene.cameras[ref], scene.cameras[test]):
        warm.render_mask(camera, backend=config.backend)

    selector = Selector(volume, config, photos=photos, postprocess_config=energy)
    fresh, _ = timed(selector, first, scene.cameras[ref], device)
    print("fresh selection: " + ", ".join(f"{stage} {v:.2f} s" for stage, v in fresh.items()), flush=True)
    views = [v for v in by_distance(scene.cameras, scene.cameras[ref].center) if v not in (ref, test)]
    strokes, runs, ious = first, [], []
    for k in range(args.corrections):
        view = views[k % len(views)]
        drawn = generate_scribbles(scene.object_mask(view), 100 + k, view=view, style="sparse")
        kind = "foreground" if k % 2 == 0 else "background"
        stroke = drawn.positive if kind == "foreground" else drawn.negative
        strokes = add_stroke(strokes, scene.cameras[view], Correction(view, kind, stroke, 0, int(stroke.sum())))
        times, selection = timed(selector, strokes, scene.cameras[view], device)
        runs.append(times)
        mask = selection.render_mask(scene.cameras[test], backend=config.backend)
        ious.append(mask_metrics(mask, scene.object_mask(test))["iou"])
        split = ", ".join(f"{stage} {times[stage]:.2f}" for stage in STAGES if stage in times)
        print(f"correction {k + 1} ({kind} stroke on view {scene.names[view]}): {times['total']:.3f} s ({split}), "
              f"test IoU {ious[-1]:.3f}", flush=True)

    rows = []
    for stage in (*STAGES, "total"):
        values = [r[stage] for r in runs if stage in r]
        if values:
            rows.append({"stage": stage, "fresh_ms": 1e3 * fresh.get(stage, 0.0),
                         "median_ms": 1e3 * statistics.median(values),
                         "spread": f"{1e3 * min(values):.0f}–{1e3 * max(values):.0f}"})
    print_table(rows, [("stage", "stage"), ("fresh_ms", "fresh ms"), ("median_ms", "correction ms (median)"),
                       ("spread", "min–max")])
    peak = torch.cuda.max_memory_allocated() if device.startswith("cuda") else None
    if args.json:
        write_json(args.json, {"env": environment(device), "args": vars(args), "voxels": d * h * w,
                               "scene_build_s": build_s, "fresh": fresh, "corrections": runs, "test_iou": ious,
                               "peak_gpu_bytes": peak})
    return 0


if __name__ == "__main__":
    sys.exit(main())
