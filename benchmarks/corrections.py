"""Corrections from any view: test-view IoU per round, strokes to 85 / 90 % IoU, and the time of one correction.

The protocol of :mod:`nvos.corrections` through ``nvos eval --rounds`` (:func:`nvos.evaluate.run_eval`) on
the scenes of ``real_eval.py`` (the real masked captures in ``../shared/data`` at its CPU or paper
size, the synthetic presets exact and fitted with ``--synthetic``; fitted MPIs come from the same
cache): round 0 is the selection from the generated strokes on the reference view, each round after
it adds one corrective stroke on the capture view with the most wrong pixels (never the test view)
and selects again with the session's :class:`nvos.select.Selector` (the correction reuses the last
selection's work). ``graph_cut_3d`` is corrected the same way (it takes strokes on several views,
without reuse); the 2D baselines run on the reference photo and cannot take a second view.

Reported per scene and scribble style:
- the test-view IoU of every round, and NoC@85 / NoC@90 (corrections until the IoU reaches it; a
  run that never does within ``--rounds`` counts as ``--rounds``, and is named);
- the mean change of the IoU per correction and the largest drop;
- the seconds of one correction per stage (median over the rounds after round 0: strokes in ->
  the corrected view's mask rendered), beside the fresh selection's (round 0).

    python benchmarks/corrections.py --synthetic --out bench-corrections                 # CPU sizes
    python benchmarks/corrections.py --device cuda --paper --synthetic --out bench-corrections-gpu

Writes ``<out>/corrections.json`` (rows, rounds, environment) after every run, and each run's
``metrics.json`` and pictures under ``<out>/<scene>/<style>/``.
"""

# ruff: noqa: E402 - imports follow the sys.path fix below
from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE] + [_HERE]

import argparse
import statistics
from pathlib import Path

import numpy as np
from _common import environment, print_table
from real_eval import runs, scene_options

from nvos.corrections import strokes_to_iou
from nvos.evaluate import EvalConfig, run_eval
from nvos.io_utils import write_json
from nvos.select import SelectConfig

STAGES = ("lift", "features", "train", "inference", "postprocess", "multiview", "postprocess_multiview")


def summarise(scene: str, style: str, method: str, entry: dict, limit: int) -> dict:
    """One table row of a method's rounds (module docstring)."""
    rounds = entry["rounds"]
    ious = [r["iou"] for r in rounds]
    changes = np.diff(ious) if len(ious) > 1 else np.zeros(0)
    corrections = [r for r in rounds[1:] if r["seconds"] is not None]

    def median(values):
        return statistics.median(values) if values else None

    row = dict(scene=scene, style=style, method=method, ious=ious, noc85=strokes_to_iou(rounds, 0.85, limit),
               noc90=strokes_to_iou(rounds, 0.90, limit), reached90=max(ious) >= 0.90,
               mean_change=float(changes.mean()) if len(changes) else None,
               worst_drop=float(min(0.0, changes.min())) if len(changes) else None,
               fresh_s=entry["seconds"], correction_s=median([r["seconds"] for r in corrections]),
               views=[r["view"] for r in rounds])
    for stage in STAGES:
        row[f"fresh_{stage}"] = (entry.get("timings") or {}).get(stage)
        row[f"correction_{stage}"] = median([r["timings"][stage] for r in corrections if stage in r["timings"]])
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scene_options(p, "bench-corrections")
    p.add_argument("--rounds", type=int, default=10, help="corrective strokes after round 0")
    p.add_argument("--methods", default="ours,graph_cut_3d", help="methods to correct (ours and the 3D graph cut "
                                                                   "take strokes on several views)")
    p.add_argument("--json", default=None, help="where to write the rows (default: <out>/corrections.json)")
    args = p.parse_args()
    cache = os.environ.get("NVOS_CACHE_DIR") or str(Path(args.out) / "cache")
    rows = []
    for name, spec, scale, fit, fitted, kind in runs(args):
        for style in args.styles.split(","):
            out = Path(args.out) / name / style
            config = EvalConfig(out=str(out), scale=scale, device=args.device, fit=fitted, volume=kind,
                                scribble_style=style,
                                scribble_seed=args.seed, methods=args.methods, cache_dir=cache, rounds=args.rounds)
            result = run_eval(spec, config, SelectConfig(progress=False), fit_config=fit)
            for method, entry in result.items():
                if not method.startswith("_") and entry.get("rounds"):
                    rows.append(summarise(name, style, method, entry, args.rounds))
                    print_table(rows[-1:], COLUMNS)
            write_json(args.json or Path(args.out) / "corrections.json", {"rows": rows, "args": vars(args),
                                                                           **environment(args.device)})
    print_table(rows, COLUMNS)
    for method in sorted({r["method"] for r in rows}):
        mine = [r for r in rows if r["method"] == method]
        never = [f"{r['scene']}/{r['style']}" for r in mine if not r["reached90"]]
        changes = [r["mean_change"] for r in mine if r["mean_change"] is not None]
        print(f"{method}: NoC@90 mean {np.mean([r['noc90'] for r in mine]):.2f}, max {max(r['noc90'] for r in mine)}; "
              f"mean IoU change per correction {np.mean(changes):+.4f}; never 0.90 in {args.rounds} rounds: "
              f"{', '.join(never) or 'none'}")
    return 0


COLUMNS = [("scene", "scene"), ("style", "style"), ("method", "method"), ("noc85", "NoC@85"), ("noc90", "NoC@90"),
           ("mean_change", "mean dIoU"), ("worst_drop", "worst drop"), ("fresh_s", "fresh s"),
           ("correction_s", "correction s")]

if __name__ == "__main__":
    sys.exit(main())
