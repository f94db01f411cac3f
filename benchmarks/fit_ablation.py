"""The fit's ablation: each change to `nvos fit`, one at a time, by what it renders and what it selects.

For every scene × fit variant: held-out PSNR and SSIM (mean over the held-out views), the fog share
(the held-out views' rendering weight carried by voxels with α < 0.1, :meth:`nvos.volumes.MPI.fog_share`),
the fit's seconds and steps and, on CUDA, its peak memory. Scenes with masks (the synthetic presets)
also get the selection's test-view IoU on the fitted MPI per scribble style, beside the same selection
on the exact MPI: a fit that renders better must not select worse.

    python benchmarks/fit_ablation.py --out bench-fit                                   # CPU, ~40 min on 2 cores
    python benchmarks/fit_ablation.py --paper --device cuda --scenes fern,flower --out bench-fit-gpu
    python benchmarks/fit_ablation.py --scenes fern --variants default,earlier --holdout every8
    python benchmarks/fit_ablation.py --variant "strong=distortion:0.05,sample_color:0.1"   # a variant of your own

Scenes: ``easy``, ``occlusion``, ``camouflage`` (synthetic, test view held out), ``fern`` and ``flower``
(LLFF at 252×189, the standard protocol: every 8th view held out). Fits are cached (``$NVOS_CACHE_DIR``
or ``<out>/cache``): a rerun reuses them. Writes ``<out>/fit_ablation.json`` after every fit.
"""

# ruff: noqa: E402 - imports follow the sys.path fix below
from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE] + [_HERE]

import argparse
import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import ROOT, environment, parse_variant, print_table, write_json

from nvos.evaluate import EvalConfig, obtain_volume, run_eval
from nvos.fit import FitConfig, score_views
from nvos.io import open_scene
from nvos.scribbles import SCRIBBLE_STYLES
from nvos.select import SelectConfig

#: name -> changes to the default FitConfig, each one change (``earlier``: the default before the distortion prior
#: and the softer start, both at once, and before the coarser copies)
VARIANTS = {
    "default": {},
    "earlier": {"distortion": 0.0, "init_max_alpha": 0.999, "pyramid": 0},
    "no_pyramid": {"pyramid": 0},
    "no_distortion": {"distortion": 0.0},
    "init_0.999": {"init_max_alpha": 0.999},
    "sample_color": {"sample_color": 0.01},
    "c2f_grid": {"c2f": "grid"},
}
#: name -> (scene spec relative to --data, or synthetic:, CPU scale, --paper scale, holdout). LLFF on the CPU at
#: 252×189; with --paper fern at 1008×756 (images_4), flower at 504×378 (the largest ../shared holds).
SCENES = {
    "easy": ("synthetic:easy", 1.0, 1.0, "test"),
    "occlusion": ("synthetic:occlusion", 1.0, 1.0, "test"),
    "camouflage": ("synthetic:camouflage", 1.0, 1.0, "test"),
    "fern": ("llff/fern", 0.25, 1.0, "every8"),
    "flower": ("llff/flower", 0.5, 1.0, "every8"),
}


def mean(d: dict) -> float | None:
    return float(np.mean(list(d.values()))) if d else None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="bench-fit", help="output folder")
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scenes")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    p.add_argument("--variant", action="append", default=[], help="an extra variant name=key:value,... (repeatable)")
    p.add_argument("--styles", default=",".join(SCRIBBLE_STYLES), help="scribble styles of the selections")
    p.add_argument("--data", default=str(Path(ROOT).parent / "shared" / "data"), help="folder of the LLFF captures")
    p.add_argument("--device", default="cpu")
    p.add_argument("--paper", action="store_true", help="LLFF at full size (fern 1008x756), 64 planes (GPU)")
    p.add_argument("--planes", type=int, default=None, help="MPI planes (default: FitConfig's 64; 32 for LLFF at "
                                                             "CPU size)")
    p.add_argument("--steps", type=int, default=200, help="optimisation steps per fit (the same for every variant, "
                                                          "whatever the machine's load)")
    p.add_argument("--time-limit", type=float, default=0.0, help="seconds of fitting per fit (0: no limit)")
    p.add_argument("--holdout", default=None, help="held-out views for every scene (default: each scene's)")
    p.add_argument("--seeds", type=int, default=1, help="fits per scene and variant, with fit seeds 0..N-1: a "
                                                        "selection on a fitted MPI moves with the fit's seed")
    p.add_argument("--json", default=None, help="where to write the rows (default: <out>/fit_ablation.json)")
    args = p.parse_args()
    known = {name: {"": changes} for name, changes in VARIANTS.items()}

    def variant(text: str) -> tuple[str, dict]:
        name, changes = parse_variant(text, known, {"": FitConfig}, "a fit setting (see nvos fit --help)")
        return name, changes[""]

    variants = [variant(v) for v in args.variants.split(",") if v] + [variant(v) for v in args.variant]
    cache = os.environ.get("NVOS_CACHE_DIR") or str(Path(args.out) / "cache")
    path = args.json or str(Path(args.out) / "fit_ablation.json")
    rows = []
    for name in filter(None, args.scenes.split(",")):
        if name not in SCENES:
            raise SystemExit(f"unknown scene {name!r} (known: {', '.join(SCENES)})")
        spec, cpu_scale, paper_scale, holdout = SCENES[name]
        scale = paper_scale if args.paper else cpu_scale
        synthetic = spec.startswith("synthetic:")
        if not synthetic:
            spec = str(Path(args.data) / spec)
            if not Path(spec).is_dir():
                print(f"skipped {name}: {spec} is absent")
                continue
        scene = open_scene(spec, scale, device=args.device)
        planes = args.planes or (FitConfig.planes if synthetic or args.paper else 32)
        base = FitConfig(planes=planes, steps=args.steps, time_limit=args.time_limit, holdout=args.holdout or holdout,
                         progress=False)
        exact = {}
        for (variant, changes), seed in itertools.product(variants, range(args.seeds)):
            fit_config = replace(base, **changes, seed=seed)
            mpi, report = obtain_volume(scene, spec, scene.reference, fit=True, fit_config=fit_config, scale=scale,
                                     cache_dir=cache, device=args.device)
            info = report.get("fit_info", {})
            if "heldout_fog" not in report:  # cached before the fit scored them
                held = [scene.names.index(n) for n in info.get("holdout", report.get("heldout_psnr", {}))]
                _, report["heldout_ssim"], report["heldout_fog"] = score_views(mpi, scene, held)
            row = dict(scene=name, variant=variant, seed=seed, psnr=mean(report.get("heldout_psnr", {})),
                       ssim=mean(report["heldout_ssim"]), fog=mean(report["heldout_fog"]),
                       seconds=report.get("fit_seconds"), steps=info.get("steps"),
                       peak_gb=info["peak_cuda_bytes"] / 1e9 if "peak_cuda_bytes" in info else None,
                       heldout=len(report.get("heldout_psnr", {})))
            if synthetic:
                for style in filter(None, args.styles.split(",")):
                    row[f"iou_{style}"] = selection_iou(spec, style, f"{variant}/{seed}", args, cache, fit_config)
                    if style not in exact:
                        exact[style] = selection_iou(spec, style, "exact", args, cache, None)
                    row[f"exact_{style}"] = exact[style]
            rows.append(row)
            print_table([row], [(k, k) for k in row])
            write_json(path, {"rows": rows, **environment(args.device)})
    columns = [(k, k) for k in dict.fromkeys(k for r in rows for k in r)]
    print_table(rows, columns)
    if args.seeds > 1:
        print(f"\nmeans over the {args.seeds} fit seeds:")
        print_table(seed_means(rows), [c for c in columns if c[0] != "seed"])
    return 0


def seed_means(rows: list[dict]) -> list[dict]:
    """One row per scene and variant: the mean of every number over the fit seeds."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["variant"]), []).append(r)
    return [{k: (float(np.mean([g[k] for g in group])) if isinstance(v, float) else v)
             for k, v in group[0].items() if k != "seed"} for group in groups.values()]


def selection_iou(spec: str, style: str, variant: str, args, cache: str, fit_config: FitConfig | None) -> float:
    """Test-view IoU of ours with ``style`` strokes on the MPI fitted with ``fit_config`` (None: the exact MPI)."""
    config = EvalConfig(out=str(Path(args.out) / spec.replace(":", "_") / style / variant), device=args.device,
                        fit=fit_config is not None, scribble_style=style, methods="ours", cache_dir=cache)
    result = run_eval(spec, config, SelectConfig(progress=False), fit_config=fit_config)
    return result["ours"]["iou"]


if __name__ == "__main__":
    sys.exit(main())
