"""Benchmark `nvos.fit`: fit an MPI to a capture, report time, held-out PSNR and peak memory.

    python benchmarks/fit.py --scene ../shared/data/llff/fern --factor 4 --ref image012 \
        --holdout image001 --planes 64 --time-limit 240 --device cuda --json fit.json

``--scene`` is a capture folder read by ``nvos.io.load_scene`` (LLFF: ``images_<factor>/``) or
``synthetic:PRESET[:SIZE]``. Every option of ``nvos fit`` (``FitConfig``) is a flag here too; the
defaults here are fern's NVOS task (reference image012, test view image001 held out) with a
time limit.

Prints one table row and writes JSON (commit, device, versions, settings, results); with
``--pictures DIR`` also the held-out view's photo and rendering side by side as PNG.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
# benchmarks/ holds scripts named like stdlib modules (select.py): keep it behind the stdlib on the path.
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
sys.path.insert(0, os.path.dirname(_HERE))
sys.path.append(_HERE)

from _common import environment, print_table, write_json  # noqa: E402

from nvos.config import add_options, from_args  # noqa: E402
from nvos.fit import FitConfig, fit, render_fitted  # noqa: E402
from nvos.io import load_scene, open_scene  # noqa: E402
from nvos.scene import Scene  # noqa: E402


def load(spec: str, factor: int) -> Scene:
    if spec.startswith("synthetic:"):
        return open_scene(spec)
    return load_scene(spec, factor=factor)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="../shared/data/llff/fern")
    p.add_argument("--factor", type=int, default=4, help="LLFF images_<factor> folder")
    p.add_argument("--ref", default="image012")
    p.add_argument("--json", default=None)
    p.add_argument("--pictures", default=None, help="folder for the held-out view PNGs")
    add_options(p, FitConfig)
    p.set_defaults(holdout="image001", time_limit=240.0, steps=100000)
    args = p.parse_args()
    config = from_args(FitConfig, args)
    t = time.perf_counter()
    scene = load(args.scene, args.factor)
    t_read = time.perf_counter() - t
    result = fit(scene, args.ref, config)
    info = result.info
    row = dict(scene=args.scene.rstrip("/").split("/")[-1], size=f"{scene.size[1]}x{scene.size[0]}",
               mpi="x".join(map(str, info["shape"])), margin=info["margin"], steps=info["steps"],
               optimise_s=result.timings["optimise"], total_s=result.timings["total"],
               heldout_psnr=float(np.mean(list(result.heldout_psnr.values()))) if result.heldout_psnr else None,
               train_psnr=result.train_psnr,
               peak_gb=info.get("peak_cuda_bytes", 0) / 1e9 if "peak_cuda_bytes" in info else None)
    if config.device.startswith("cuda"):
        import torch

        free, total = torch.cuda.mem_get_info()
        # torch's peak misses Taichi's own CUDA memory pool; what the process holds now includes it.
        row["reserved_gb"] = torch.cuda.max_memory_reserved() / 1e9
        row["device_used_gb"] = (total - free) / 1e9
    print_table([row], [(k, k) for k in row])
    print("history (step, level, s, PSNR):", [(s, lv, round(t, 1), round(q, 2)) for s, lv, t, q in result.history])
    if args.json:
        write_json(args.json, dict(environment(config.device), read_s=t_read, config=asdict(config),
                                   result=row, heldout_psnr=result.heldout_psnr, timings=result.timings, info=info,
                                   history=result.history))
    if args.pictures:
        from nvos.io_utils import write_png

        for name in result.heldout_psnr:
            i = scene.names.index(name)
            img = render_fitted(result.volume, scene.cameras[i], backend=config.backend)
            img = img.cpu().numpy().transpose(1, 2, 0)
            write_png(Path(args.pictures) / f"{name}_photo_vs_fit.png", np.concatenate([scene.images[i], img], 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
