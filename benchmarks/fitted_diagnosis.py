"""Why selections on a fitted MPI fail: the fitted volume against the exact one, voxel by voxel.

A synthetic preset is fitted from its photos on the exact MPI's own grid (same planes and margin),
so the two compare one to one:

- lift: where the reference view's stroke pixels land under each rule (``weight``, ``first-surface``),
  as planes behind the exact MPI's surface (its first-surface voxel: the exact volume is opaque);
- fog: the share of the test view's rendering weight carried by voxels with α < 0.1, and the share
  of non-empty voxels (α ≥ 0.01);
- oracle: the exact ground-truth voxel labels rendered through each volume into the test view (IoU):
  what perfect voxel labels would score on that volume.

    python benchmarks/fitted_diagnosis.py --preset easy --time-limit 120 --cache cache
    python benchmarks/fitted_diagnosis.py --preset orbit --grid FITTED.npz   # a grid fitted to orbit (eval's cache)

For ``orbit`` (its exact volume a grid) the fitted grid's voxels need not line up with the exact one's: the oracle
gives each fitted voxel the label of the exact voxel its centre lies in, and scores it in the reference and test view.
"""

# ruff: noqa: E402 - imports follow the sys.path fix below
from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE] + [_HERE]

import argparse

import numpy as np
import torch
from _common import environment, write_json

from nvos.evaluate import obtain_volume
from nvos.fit import FitConfig
from nvos.metrics import mask_metrics
from nvos.scribbles import SCRIBBLE_STYLES, generate_scribbles
from nvos.select import LIFT_RULES, lift
from nvos.selection import Selection
from nvos.synthetic import make_scene
from nvos.volumes import Grid, load_volume


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="easy")
    p.add_argument("--time-limit", type=float, default=120.0, help="seconds of fitting (CPU)")
    p.add_argument("--cache", default="cache", help="folder of fitted MPIs (reused)")
    p.add_argument("--json", default=None)
    p.add_argument("--grid", default=None, help="orbit: a fitted grid (.npz) to score the oracle on")
    args = p.parse_args()
    scene = make_scene(args.preset)
    if args.grid:
        return grid_oracle(scene, load_volume(args.grid), args.json)
    exact, ref, test = scene.gt_volume, scene.reference, scene.test
    fitted, info = obtain_volume(scene, f"synthetic:{args.preset}", ref, fit=True,
                              fit_config=FitConfig(time_limit=args.time_limit), cache_dir=args.cache)
    if fitted.shape != exact.shape or fitted.offset != exact.offset:
        raise SystemExit(f"the fit's grid {fitted.shape} (margin {fitted.offset}) is not the exact MPI's "
                         f"{exact.shape} (margin {exact.offset}): voxels do not compare one to one")
    truth = exact.first_surface(scene.cameras[ref]).cpu()
    out = {"preset": args.preset, "heldout_psnr": info.get("heldout_psnr"), "lift": {}, "fog": {}, "oracle_iou": {}}
    for style in SCRIBBLE_STYLES:
        strokes = generate_scribbles(scene.object_mask(ref), 0, view=ref, style=style)
        for rule in LIFT_RULES:
            lifted = lift(fitted, strokes, scene.cameras[ref], rule=rule)
            for kind in ("foreground", "background"):
                d, y, x = getattr(lifted, kind).cpu().T
                behind = (d - truth[y - fitted.offset, x - fitted.offset]).float()
                out["lift"][f"{style}/{rule}/{kind}"] = {"within_2_planes": float((behind.abs() <= 2).float().mean()),
                                                         "median_planes_behind": float(behind.median())}
    labels = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    for name, mpi in (("exact", exact), ("fitted", fitted)):
        out["fog"][name] = {"weight_share_alpha_below_0.1": mpi.fog_share(scene.cameras[test]),
                            "non_empty_share": float((mpi.alpha >= 0.01).float().mean())}
        mask, _ = Selection(mpi, labels.float(), labels, {}).render(scene.cameras[test])
        out["oracle_iou"][name] = mask_metrics(mask, scene.object_mask(test))["iou"]
    for key, v in out["lift"].items():
        print(f"lift {key:<40} within 2 planes {v['within_2_planes']:.3f}   median {v['median_planes_behind']:+.0f}")
    for name in ("exact", "fitted"):
        f = out["fog"][name]
        print(f"{name:<7} fog share {f['weight_share_alpha_below_0.1']:.3f}   non-empty {f['non_empty_share']:.3f}   "
              f"oracle IoU {out['oracle_iou'][name]:.3f}")
    write_json(args.json or os.path.join(args.cache, f"fitted_diagnosis_{args.preset}.json"),
               {**out, **environment("cpu")})
    return 0


def grid_oracle(scene, fitted: Grid, json_path: str | None) -> int:
    """The exact grid's target label carried to each fitted voxel (the exact voxel its centre lies in), rendered
    into the reference and test views; the fog shares of both grids in the test view."""
    exact = scene.gt_volume
    centres = fitted.world_points(np.indices(fitted.shape).reshape(3, -1).T)
    n = np.array(exact.shape)
    cell = np.floor((centres - exact.lo) / exact.edge).astype(np.int64)
    inside = np.all((cell >= 0) & (cell < n), -1)
    cell = np.clip(cell, 0, n - 1)
    truth = scene.gt_voxel_ids == scene.target
    carried = torch.from_numpy((truth[cell[:, 0], cell[:, 1], cell[:, 2]] & inside).reshape(fitted.shape))
    out = {"preset": scene.preset, "fitted_shape": list(fitted.shape), "exact_shape": list(exact.shape),
           "fitted_voxel": float(fitted.edge.min()), "exact_voxel": float(exact.edge.min()), "oracle_iou": {},
           "fog": {}}
    for name, volume, labels in (("exact", exact, torch.from_numpy(truth)), ("fitted", fitted, carried)):
        out["fog"][name] = volume.fog_share(scene.cameras[scene.test])
        for view in (scene.reference, scene.test):
            mask = Selection(volume, labels.float(), labels, {}).render_mask(scene.cameras[view])
            out["oracle_iou"][f"{name}/{scene.names[view]}"] = mask_metrics(mask, scene.object_mask(view))["iou"]
    print(f"voxel edge: fitted {out['fitted_voxel']:.4f}, exact {out['exact_voxel']:.4f}")
    for key, v in out["oracle_iou"].items():
        print(f"oracle IoU {key:<16} {v:.3f}")
    print(f"fog share in the test view: exact {out['fog']['exact']:.3f}, fitted {out['fog']['fitted']:.3f}")
    if json_path:
        write_json(json_path, {**out, **environment("cpu")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
