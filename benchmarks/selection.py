"""What the user waits for: one selection update, timed per stage.

After the volume is ready (a synthetic capture's ground-truth MPI, built untimed), one update
is: new strokes -> lift -> features of the scribble voxels -> train the classifier -> classify
every occupied voxel -> graph cut (post-processing) -> render the mask and cut-out in the test
view. Each update uses new scribbles (another generator seed). The first update is a warm-up
(kernel compilation); then ``--updates`` are timed, and each stage reports median and spread.

Two paths are run and compared on the same scribbles:

- plain: the straightforward path: ``SelectConfig()`` defaults (float32 inference, exact
  full-resolution graph cut) with the classifier's steps launched one by one (no CUDA graph);
- fast: the defaults (on a GPU each training step replays one CUDA graph) with
  ``--fast-precision`` autocast for the MLP inference, the classifier step budget
  ``--fast-max-steps`` and, with ``--paper-cut``, the paper's down-sampled cut instead of the
  full one.

The fast path must give the plain path's answer: the IoU between the two rendered test-view
masks is reported (goal ≥ 0.99).

    python benchmarks/selection.py --size small --device cpu
    python benchmarks/selection.py --size paper --device cuda --json out/select.json
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from dataclasses import replace

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._common import environment, print_table, stage_seconds, sync, with_parts, write_json  # noqa: E402
from nvos.config import add_options  # noqa: E402
from nvos.metrics import mask_metrics  # noqa: E402
from nvos.postprocess import PostprocessConfig, add_energy_options, energy_from_args  # noqa: E402
from nvos.scribbles import generate_scribbles  # noqa: E402
from nvos.select import SelectConfig, select  # noqa: E402
from nvos.synthetic import make_scene  # noqa: E402

STAGES = with_parts(("lift", "features", "train", "inference", "postprocess", "render"))


def one_update(scene, seed: int, config: SelectConfig, post: PostprocessConfig, device: str):
    """Run one update; return per-stage seconds, the test-view mask, the IoU against the truth and
    whether the classifier's steps ran as a CUDA graph."""
    ref, test = scene.reference, scene.test
    scribbles = generate_scribbles(scene.object_mask(ref), seed, view=ref)
    sync(device)
    t0 = time.perf_counter()
    selection = select(scene.gt_volume, scribbles, scene.cameras[ref], config, postprocess_config=post)
    t1 = time.perf_counter()
    mask = selection.render_mask(scene.cameras[test], backend=config.backend)  # returns numpy: synchronised
    t2 = time.perf_counter()
    times = stage_seconds(selection.info)
    times["render"] = t2 - t1
    times["update"] = t2 - t0
    iou = mask_metrics(mask, scene.object_mask(test))["iou"]
    return times, mask, iou, selection.info["train"]["cuda_graph"]


def summarise(runs: list[dict]) -> dict:
    out = {}
    for key in (*STAGES, "update"):
        values = [r[key] for r in runs if key in r]
        if values:
            out[key] = {"median_s": statistics.median(values), "min_s": min(values), "max_s": max(values)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="small", help="synthetic size: tiny, small, default, paper")
    parser.add_argument("--preset", default="easy")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--backend", default=None, help="kernel backend (default: NVOS_BACKEND, else taichi)")
    parser.add_argument("--updates", type=int, default=5, help="timed updates per path (after one warm-up)")
    parser.add_argument("--max-steps", type=int, default=400, help="classifier step budget")
    parser.add_argument("--fast-precision", default="bfloat16", help="fast path: MLP inference precision")
    add_options(parser, SelectConfig, only=("position_reach",))
    parser.add_argument("--fast-max-steps", type=int, default=150, help="fast path: classifier step budget")
    parser.add_argument("--paper-cut", action="store_true", help="fast path: the paper's down-sampled cut")
    parser.add_argument("--json", default=None, help="write the results here")
    add_energy_options(parser)
    args = parser.parse_args()
    energy = energy_from_args(args)

    device = args.device
    t = time.perf_counter()
    scene = make_scene(args.preset, args.size, device=device)
    build_s = time.perf_counter() - t
    d, h, w = scene.gt_volume.shape
    print(f"scene {args.preset}/{args.size}: {scene.gt_volume.kind} {d}×{h}×{w} = {d * h * w / 1e6:.1f}M voxels, "
          f"{int((scene.gt_volume.alpha >= 1e-3).sum()) / 1e6:.2f}M occupied; built in {build_s:.1f} s on {device}")
    base = dict(progress=False, backend=args.backend, max_steps=args.max_steps, position_reach=args.position_reach)
    paths = {
        "plain": (SelectConfig(**base, cuda_graph=False), energy),
        "fast": (SelectConfig(**{**base, "max_steps": args.fast_max_steps}, precision=args.fast_precision),
                 replace(energy, downsample=4, planes=20) if args.paper_cut else energy),
    }
    results, masks = {}, {}
    for name, (config, post) in paths.items():
        one_update(scene, 1000, config, post, device)  # warm-up: compile kernels, allocator
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        runs, ious, graphed = [], [], []
        for k in range(args.updates):
            times, mask, iou, graph = one_update(scene, k, config, post, device)
            runs.append(times)
            ious.append(iou)
            graphed.append(graph)
            masks.setdefault(name, []).append(mask)
        peak = (torch.cuda.max_memory_allocated() if device.startswith("cuda")
                else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
        results[name] = {"stages": summarise(runs), "test_iou_mean": float(np.mean(ious)), "peak_bytes": peak,
                         "cuda_graph": all(graphed),
                         "peak_kind": "torch CUDA allocator" if device.startswith("cuda") else "process max RSS"}
    agreement = [mask_metrics(f, p >= 0.5)["iou"] for f, p in zip(masks["fast"], masks["plain"], strict=True)]
    rows = []
    for stage in (*STAGES, "update"):
        row = {"stage": stage}
        for name in paths:
            s = results[name]["stages"].get(stage)
            if s:
                row[f"{name}_ms"] = 1e3 * s["median_s"]
                row[f"{name}_spread"] = f"{1e3 * s['min_s']:.0f}–{1e3 * s['max_s']:.0f}"
        rows.append(row)
    print_table(rows, [("stage", "stage"), ("plain_ms", "plain ms (median)"), ("plain_spread", "min–max"),
                       ("fast_ms", "fast ms (median)"), ("fast_spread", "min–max")])
    for name in paths:
        r = results[name]
        print(f"{name}: mean test IoU {r['test_iou_mean']:.3f}, peak {r['peak_bytes'] / 2**30:.2f} GiB "
              f"({r['peak_kind']}), classifier steps as a CUDA graph: {r['cuda_graph']}")
    print(f"fast vs plain test-view mask IoU: min {min(agreement):.4f}, mean {np.mean(agreement):.4f}")
    if args.json:
        write_json(args.json, {"env": environment(device), "args": vars(args), "voxels": d * h * w,
                               "scene_build_s": build_s, "results": results, "fast_vs_plain_iou": agreement})


if __name__ == "__main__":
    main()
