"""Time and peak memory of building ``v_MVS`` for a paper-size MPI (192 × 1156 × 1408).

The geometry is the NVOS/NeX setting: 1008 × 756 images, a 200-pixel margin, 192 planes; the
capture is nvos's synthetic camera grid with random images (the cost is independent of content),
and the MPI's alpha/colour are not needed (zero-stride stand-ins). Checks first that the Taichi
cost volume equals the torch twin's on a crop, then times ``nvos.mvs.mvs_volume`` (image
encoder + cost volume + U-Net) and sampling ``--sample`` voxels from the result.

    python benchmarks/mvs_features.py --device cuda --json mvs_features.json
"""

# ruff: noqa: E402 - imports follow the sys.path fix below
from __future__ import annotations

import os
import sys

# Look for _common in this folder last, so no file here can shadow a standard-library module.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE] + [_HERE]

import argparse

import numpy as np
import torch
from _common import ROOT, environment, peak_memory, print_table, time_fn, write_json

from nvos.mvs import cost_volume, mvs_grid, mvs_volume, source_views
from nvos.networks import load_mvs_network, resolve_weights
from nvos.synthetic import camera_grid
from nvos.volumes import MPI, disparity_depths


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--height", type=int, default=756)
    p.add_argument("--width", type=int, default=1008)
    p.add_argument("--planes", type=int, default=192)
    p.add_argument("--offset", type=int, default=200)
    p.add_argument("--mvs-weights", default=None)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sample", type=int, default=1 << 24, help="voxels sampled from the volume in the timing")
    p.add_argument("--backend", default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    dev = args.device
    weights = resolve_weights(args.mvs_weights) or os.path.join(ROOT, "..", "shared", "data", "weights",
                                                                 "mvsnerf-v0.tar")
    net = load_mvs_network(weights, dev)
    cameras, ref = camera_grid(args.height, args.width)
    rng = np.random.default_rng(0)
    images = rng.random((len(cameras), args.height, args.width, 3), dtype=np.float32)
    d, hp, wp = args.planes, args.height + 2 * args.offset, args.width + 2 * args.offset
    zero = torch.zeros((), device=dev)
    mpi = MPI(zero.expand(d, hp, wp), zero.expand(3, d, hp, wp), disparity_depths(1.8, 8.0, d), cameras[ref],
              args.offset)

    # Correctness first: Taichi (or the chosen backend) vs the torch twin on 8 planes.
    idx = source_views(cameras, ref, 2)
    grid = mvs_grid(mpi)
    grid.depths = grid.depths[::24]
    got = cost_volume(net, images[idx], [cameras[i] for i in idx], grid, backend=args.backend, device=dev)
    want = cost_volume(net, images[idx], [cameras[i] for i in idx], grid, backend="torch", device=dev)
    err = float((got - want).abs().max())
    rel = err / max(float(want.abs().max()), 1e-12)
    print(f"cost volume, {args.backend or 'default'} backend vs torch twin on {len(grid.depths)} planes: "
          f"max |diff| {err:.2e} ({rel:.1e} of max |value| {float(want.abs().max()):.3g})")
    assert rel < 1e-4, (err, rel)  # float32 one-pass variance of large values: relative, not absolute
    del got, want

    build = lambda: mvs_volume(mpi, images, cameras, ref, net, backend=args.backend)  # noqa: E731
    vol = build()
    t_build = time_fn(build, dev, warmup=1, repeats=args.repeats)
    mem = peak_memory(build, dev)
    index = torch.stack([torch.randint(0, n, (args.sample,), device=dev) for n in (d, hp, wp)], 1)
    t_sample = time_fn(lambda: vol(index), dev, warmup=1, repeats=args.repeats)
    rows = [
        dict(step="build v_MVS (encoder + cost volume + U-Net)", median_s=t_build["median_s"],
             min_s=t_build["min_s"], max_s=t_build["max_s"], peak_gib=None if mem is None else mem / 2**30),
        dict(step=f"sample {args.sample:,} voxels (trilinear, 8 ch)", median_s=t_sample["median_s"],
             min_s=t_sample["min_s"], max_s=t_sample["max_s"], peak_gib=None),
    ]
    print(f"MPI {d} × {hp} × {wp}; MVS grid {list(vol.grid.shape)}; views {vol.info['views']}; "
          f"stages of the last build {vol.info['timings']}")
    print_table(rows, [("step", "step"), ("median_s", "median s"), ("min_s", "min s"), ("max_s", "max s"),
                       ("peak_gib", "peak GiB")])
    if args.json:
        write_json(args.json, dict(benchmark="mvs_features", mpi=[d, hp, wp], grid=list(vol.grid.shape),
                                   check_max_abs_diff=err, check_max_rel_diff=rel, rows=rows,
                                   stages=vol.info["timings"],
                                   environment=environment(dev)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
