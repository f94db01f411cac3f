"""Selections on fitted volumes: every masked scene × scribble style × method in one table.

The NVOS protocol (``nvos eval``) on each scene, with the scene's documented reference and test
views and an MPI fitted from its photos with the test view held out (cached: a rerun reuses the
fits). Per scene and scribble style (``generated``, ``outline``, ``sparse``: :mod:`nvos.scribbles`)
every method is scored in the test view and in the reference view the strokes were drawn on
(IoU), with the seconds of the selection itself. ``ours`` is the default pipeline; the ablation
rows are ours with parts switched off:

- ``ours_paper``: the paper's lift (first voxel after which T < γ), positional encoding (8 / 10
  frequencies) and graph-cut energy (the scribble pull fades with distance only), no multi-view refinement;
- ``ours_no_multiview``: the rendering-weight lift, no multi-view refinement.

Scenes: the real masked captures in ``../shared/data`` (SPIn-NeRF statue; DTU scan 24 in an MPI
and, as ``dtu_scan24_grid``, in a dense grid; absent ones are skipped and named) and, with
``--synthetic``, the synthetic presets on their exact MPI and on an MPI fitted to their photos
(``--fit``), so a fitted row stands beside its exact one.

    python benchmarks/real_eval.py --out bench-real                       # CPU sizes, ~30 min on 2 cores
    python benchmarks/real_eval.py --synthetic --styles generated --out bench-real
    python benchmarks/real_eval.py --device cuda --paper --out bench-real-gpu   # 1008 px wide, 64 planes

Writes ``<out>/real_eval.json`` (rows + environment) and each run's ``metrics.json`` and pictures
under ``<out>/<scene>/<style>/``.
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

from _common import ROOT, environment, print_table, write_json

from nvos.baselines import BASELINES
from nvos.evaluate import EvalConfig, run_eval
from nvos.fit import FitConfig
from nvos.fit_grid import GridFitConfig
from nvos.postprocess import PAPER_ENERGY, PostprocessConfig
from nvos.scribbles import SCRIBBLE_STYLES
from nvos.select import SelectConfig

#: name -> (folder under --data, CPU scale, paper scale, extra fit settings, volume kind). The statue's masks are
#: 504x378 (``images_2/label``): its "paper" size is that, the largest with ground truth. DTU is an object-centric
#: capture (cameras on an arc around the object): it runs in an MPI, as the paper's LLFF branch would, and in a
#: dense grid (``nvos fit --volume grid``), the representation for such captures.
REAL_SCENES = {
    "statue": ("spinnerf/statue", 0.25, 1.0, {}, "mpi"),
    "dtu_scan24": ("dtu/scan24", 0.125, 0.5, {"max_margin": 48}, "mpi"),
    "dtu_scan24_grid": ("dtu/scan24", 0.125, 0.5, {}, "grid"),
}
SYNTHETIC = ("easy", "occlusion", "camouflage")
#: ablation rows: name -> changes to the selection's settings (``pp``: to its graph-cut energy's)
OURS_VARIANTS = {
    "ours": {},
    "ours_no_multiview": {"refine_views": 0},
    "ours_paper": {"lift": "first-surface", "background_share": 0.0, "refine_views": 0, "frequencies": "8,10",
                   "position_reach": 0.0,
                   "pp": dict(PAPER_ENERGY)},
}


def runs(args) -> list[tuple[str, str, float, FitConfig | GridFitConfig | None, bool, str]]:
    """(scene name, spec, scale, fit settings, fit?, volume kind) for every scene asked for.

    The scenes in :data:`REAL_SCENES` run unless ``--scenes`` names others; ``--volume`` keeps those of one kind.
    MPI fits: 32 planes, 300 steps or ``--time-limit`` s on the CPU (both × ``--upscale``); 64 planes, 3000 steps
    or ``--paper-time-limit`` s at the paper's size. Grid fits: the ``default`` preset in ``--grid-time-limit`` s
    on the CPU, the ``paper`` preset (512 voxels) in ``--paper-time-limit`` s.
    """
    out = []
    k = args.upscale
    if not k > 0:
        raise SystemExit(f"--upscale must be > 0, got {k}")
    if not 0 < args.stored_scale <= 1:
        raise SystemExit(f"--stored-scale must be in (0, 1], got {args.stored_scale}")
    mpi_fit = (FitConfig(planes=64, steps=3000, time_limit=args.paper_time_limit) if args.paper
               else FitConfig(planes=32, steps=round(300 * k), time_limit=args.time_limit * k))
    grid_fit = (GridFitConfig(preset="paper", time_limit=args.paper_time_limit) if args.paper
                else GridFitConfig(time_limit=args.grid_time_limit))
    for name, (folder, cpu_scale, paper_scale, extra, kind) in REAL_SCENES.items():
        if not args.real or args.scenes and name not in args.scenes.split(","):
            continue
        if args.volume and kind != args.volume:
            continue
        folder = Path(args.data) / folder
        if not folder.is_dir():
            print(f"skipped {name}: {folder} is absent")
            continue
        fit = replace(grid_fit if kind == "grid" else mpi_fit, **extra)
        scale = (paper_scale if args.paper else cpu_scale * k) / args.stored_scale
        out.append((name, str(folder), scale, fit, True, kind))
    if args.synthetic:
        named = [n for n in args.scenes.split(",") if n.split("_")[0] in SYNTHETIC]  # e.g. easy_fitted: only those
        for preset in SYNTHETIC:
            for name, fit, fitted in ((f"{preset}_exact", None, False),
                                      (f"{preset}_fitted", FitConfig(time_limit=args.synthetic_time_limit), True)):
                if (not named or name in named) and args.volume in ("", "mpi"):
                    out.append((name, f"synthetic:{preset}", 1.0, fit, fitted, "mpi"))
    return out


def scene_options(p: argparse.ArgumentParser, out: str) -> None:
    """The options that choose the scenes, their sizes and fits (:func:`runs`), shared with corrections.py."""
    p.add_argument("--out", default=out, help="output folder (also the MPI cache unless $NVOS_CACHE_DIR)")
    p.add_argument("--scenes", default="", help=f"comma-separated real scenes (default: {','.join(REAL_SCENES)}); "
                                                "naming synthetic ones (easy_fitted, ...) keeps only those")
    p.add_argument("--styles", default=",".join(SCRIBBLE_STYLES), help="comma-separated scribble styles")
    p.add_argument("--synthetic", action="store_true", help="also the synthetic presets, exact and fitted")
    p.add_argument("--real", action=argparse.BooleanOptionalAction, default=True, help="the real captures")
    p.add_argument("--data", default=str(Path(ROOT).parent / "shared" / "data"), help="folder of the real captures")
    p.add_argument("--stored-scale", type=float, default=1.0,
                   help="the captures under --data were stored resized by this factor (benchmarks/resized_capture.py: "
                        "a copy a device run can carry); each scale is divided by it")
    p.add_argument("--device", default="cpu")
    p.add_argument("--paper", action="store_true", help="the paper's size (64 planes, 3000 steps; DTU 800x600, "
                                                        "statue 504x378: its masks' size; GPU)")
    p.add_argument("--time-limit", type=float, default=150.0, help="seconds of fitting per real capture (CPU)")
    p.add_argument("--upscale", type=float, default=1.0,
                   help="the real captures at this many times their CPU scale, with their MPI fits' steps and "
                        "--time-limit as many times longer (2: statue 252x189, DTU 400x300)")
    p.add_argument("--paper-time-limit", type=float, default=240.0, help="seconds of fitting per capture, --paper")
    p.add_argument("--synthetic-time-limit", type=float, default=120.0, help="seconds of fitting per preset")
    p.add_argument("--grid-time-limit", type=float, default=300.0, help="seconds of fitting per grid (CPU)")
    p.add_argument("--volume", default="", choices=("", "mpi", "grid"),
                   help="only the scenes selected in this kind of volume (default: both)")
    p.add_argument("--seed", type=int, default=0, help="scribble seed")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scene_options(p, "bench-real")
    p.add_argument("--json", default=None, help="where to write the rows (default: <out>/real_eval.json)")
    every = [*OURS_VARIANTS, *BASELINES]
    p.add_argument("--methods", default="", help=f"comma-separated rows to run (default: all): {', '.join(every)}")
    args = p.parse_args()
    wanted = [m.strip() for m in args.methods.split(",") if m.strip()] or every
    if unknown := sorted(set(wanted) - set(every)):
        p.error(f"--methods {args.methods!r}: unknown {unknown}; choose from {', '.join(every)}")
    cache = os.environ.get("NVOS_CACHE_DIR") or str(Path(args.out) / "cache")
    path = args.json or str(Path(args.out) / "real_eval.json")
    rows = []
    for name, spec, scale, fit, fitted, kind in runs(args):
        for style in args.styles.split(","):
            for variant, changes in OURS_VARIANTS.items():
                # the baselines run beside ours' default row, on the same volume and strokes
                candidates = ("ours", *BASELINES) if variant == "ours" else ("ours",)
                chosen = [m for m in candidates if (variant if m == "ours" else m) in wanted]
                if not chosen:
                    continue
                methods = ",".join(chosen)
                out = Path(args.out) / name / style / variant
                config = EvalConfig(out=str(out), scale=scale, device=args.device, fit=fitted, volume=kind,
                                    scribble_style=style, scribble_seed=args.seed, methods=methods, cache_dir=cache)
                changes = dict(changes)
                postprocess_config = PostprocessConfig(**changes.pop("pp", {}))
                select_config = SelectConfig(progress=False, **changes)
                try:
                    result = run_eval(spec, config, select_config, fit_config=fit,
                                      postprocess_config=postprocess_config)
                except ValueError as e:  # the method cannot select on this volume (e.g. no stroke reaches T < γ)
                    rows.append(dict(scene=name, style=style, method=variant, iou=None, error=str(e)))
                    print(f"{name} {style} {variant}: fails: {e}")
                    write_json(path, {"rows": rows, **environment(args.device)})
                    continue
                mpi = result["_run"]["volume"]
                for method, m in result.items():
                    if method.startswith("_"):
                        continue
                    rows.append(dict(scene=name, style=style, method=variant if method == "ours" else method,
                                     iou=m["iou"], ref_iou=m.get("reference_view", {}).get("iou"), acc=m["acc"],
                                     seconds=m["seconds"], heldout_psnr=mpi.get("heldout_psnr"),
                                     mpi=mpi["source"], shape=mpi["shape"]))
                print_table(rows[-len(result) + 1:], COLUMNS)
                write_json(path, {"rows": rows, **environment(args.device)})  # after every run: partial results
    print_table(rows, COLUMNS)
    return 0


COLUMNS = [("scene", "scene"), ("style", "style"), ("method", "method"), ("iou", "test IoU"),
           ("ref_iou", "ref IoU"), ("seconds", "s")]

if __name__ == "__main__":
    sys.exit(main())
