"""The paper's Table 3 feature ablation on nvos's synthetic presets.

Rows (as in the NVOS paper, Table 3): w/o MVS, w/o IBR, w/o XYZ, w/o post-processing, full
(``mvs,ibr,xyz`` + graph cut). For every preset of ``nvos.synthetic.FORWARD_PRESETS`` at ``--size``,
one scene, ``--seeds`` generated scribble sets on the reference view; each row is scored on
the held-out test view (IoU, Acc; NVOS protocol) and the table gives mean ± std over seeds.
``v_MVS`` is built once per scene with the MVSNeRF checkpoint (``--mvs-weights``, else
``$NVOS_MVS_WEIGHTS``, else ``../shared/data/weights/mvsnerf-v0.tar``).

    python benchmarks/ablation.py --json benchmarks/ablation.json            # everything
    python benchmarks/ablation.py --presets easy --seeds 0 --size small      # quick look

Extra rows for investigating ``v_MVS`` (``--extra``): ``MVS only``, and ``full, MVS 128
planes`` (cost volume resampled to MVSNeRF's training plane count).
"""

# ruff: noqa: E402 - imports follow the sys.path fix below
from __future__ import annotations

import os
import sys

# Look for _common in this folder last, so no file here can shadow a standard-library module.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE] + [_HERE]

import argparse
import dataclasses
import statistics
import time

import torch
from _common import ROOT, environment, print_table, write_json

from nvos.demo import evaluate_view
from nvos.mvs import mvs_volume
from nvos.networks import load_mvs_network, resolve_weights
from nvos.scribbles import generate_scribbles
from nvos.select import SelectConfig, select
from nvos.synthetic import FORWARD_PRESETS, make_scene

ROWS = [  # name, features, post-processing, cost-volume planes (None: the MPI's)
    ("w/o MVS", "ibr,xyz", True, None),
    ("w/o IBR", "mvs,xyz", True, None),
    ("w/o XYZ", "mvs,ibr", True, None),
    ("w/o post-processing", "mvs,ibr,xyz", False, None),
    ("full", "mvs,ibr,xyz", True, None),
]
EXTRA_ROWS = [
    ("MVS only", "mvs", True, None),
    ("full, MVS 128 planes", "mvs,ibr,xyz", True, 128),
]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default=",".join(FORWARD_PRESETS),
                   help="comma-separated synthetic presets (v_MVS lies on an MPI's planes: the forward-facing ones)")
    p.add_argument("--size", default="default", help="synthetic size: tiny, small, default, or HxWxPLANESxOFFSET")
    p.add_argument("--seeds", default="0,1,2", help="scribble seeds")
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--mvs-weights", default=None, help="MVSNeRF checkpoint")
    p.add_argument("--extra", action="store_true", help="also the investigation rows (MVS only, 128 planes)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", default=None, help="kernel backend (default: $NVOS_BACKEND, else taichi)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default; 1 is much "
                   "faster for the small classifier when the cores are shared)")
    p.add_argument("--rows", default=None, help="only these rows (comma-separated names, e.g. 'w/o MVS,full')")
    p.add_argument("--json", default=None, help="write results here")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    weights = resolve_weights(args.mvs_weights) or os.path.join(ROOT, "..", "shared", "data", "weights",
                                                                 "mvsnerf-v0.tar")
    net = load_mvs_network(weights, args.device)
    rows = ROWS + (EXTRA_ROWS if args.extra else [])
    if args.rows:
        wanted = [r.strip() for r in args.rows.split(",")]
        unknown = set(wanted) - {r[0] for r in ROWS + EXTRA_ROWS}
        if unknown:
            p.error(f"unknown rows {sorted(unknown)}")
        rows = [r for r in ROWS + EXTRA_ROWS if r[0] in wanted]
    size = tuple(int(v) for v in args.size.split("x")) if "x" in args.size else args.size
    seeds = [int(s) for s in args.seeds.split(",")]
    runs, table = [], []
    t_start = time.perf_counter()
    for preset in args.presets.split(","):
        scene = make_scene(preset, size, args.scene_seed, device=args.device)
        ref, test = scene.reference, scene.test
        mpi = scene.gt_volume
        volumes = {}
        for planes in sorted({r[3] for r in rows}, key=lambda x: x or 0):
            t0 = time.perf_counter()
            volumes[planes] = mvs_volume(mpi, scene.images, scene.cameras, ref, net, planes=planes,
                                         backend=args.backend)
            print(f"{preset}: v_MVS ({planes or 'MPI'} planes) built in {time.perf_counter() - t0:.1f} s, "
                  f"views {volumes[planes].info['views']}", flush=True)
        per_row: dict[str, list[dict]] = {r[0]: [] for r in rows}
        for seed in seeds:
            scribbles = generate_scribbles(scene.object_mask(ref), seed, view=ref)
            for name, features, post, planes in rows:
                cfg = dataclasses.replace(SelectConfig(), features=features, postprocess=post, progress=False,
                                          backend=args.backend)
                t0 = time.perf_counter()
                mvs = volumes[planes] if "mvs" in features else None
                sel = select(mpi, scribbles, scene.cameras[ref], cfg, mvs=mvs)
                m, _, _ = evaluate_view(sel, scene.images[test], scene.object_mask(test), scene.cameras[test],
                                        backend=args.backend)
                run = dict(preset=preset, seed=seed, row=name, features=sel.info["features"], postprocess=post,
                           mvs_planes=planes, iou=m["iou"], acc=m["acc"], seconds=time.perf_counter() - t0)
                runs.append(run)
                per_row[name].append(run)
                print(f"  {preset} seed {seed} {name:22s} IoU {m['iou']:.3f} Acc {m['acc']:.4f} "
                      f"({run['seconds']:.1f} s)", flush=True)
        for name, *_ in rows:
            ious = [r["iou"] for r in per_row[name]]
            accs = [r["acc"] for r in per_row[name]]
            table.append(dict(preset=preset, row=name, iou=statistics.mean(ious),
                              iou_std=statistics.pstdev(ious), acc=statistics.mean(accs), n=len(ious)))
    for name, *_ in rows:  # mean over presets
        sel_rows = [t for t in table if t["row"] == name and t["preset"] != "mean"]
        table.append(dict(preset="mean", row=name, iou=statistics.mean(t["iou"] for t in sel_rows),
                          iou_std=float("nan"), acc=statistics.mean(t["acc"] for t in sel_rows),
                          n=sum(t["n"] for t in sel_rows)))
    print()
    print_table(table, [("preset", "preset"), ("row", "row"), ("iou", "IoU"), ("iou_std", "± (seeds)"),
                        ("acc", "Acc"), ("n", "runs")])
    print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        write_json(args.json, dict(benchmark="ablation", size=args.size, seeds=seeds, weights=str(weights),
                                   environment=environment(args.device), table=table, runs=runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
