"""Benchmark `nvos.fit_grid`: fit a dense grid to a capture, report time, held-out PSNR / SSIM / fog, memory.

    python benchmarks/fit_grid.py --scene ../shared/data/dtu/scan24 --scale 0.25 --holdout test \
        --time-limit 300 --json fit_grid.json --pictures pictures/

``--scene`` is a capture folder read by ``nvos.io.open_scene`` at ``--scale`` (DTU's IDR layout, LLFF,
NeRF, COLMAP) or ``synthetic:PRESET[:SIZE]``. Every option of ``nvos fit --volume grid``
(``GridFitConfig``) is a flag here too; ``--holdout test`` holds out the scene's test view, as
``nvos eval`` does.

Prints one table row and writes JSON (commit, device, versions, settings, results); with
``--pictures DIR`` also each held-out view's photo, rendering and opacity side by side as PNG; with
``--out FILE`` the fitted grid. ``--profile N`` instead times N steps at the final resolution with every channel
composited from the start (``upsample_at ''``, ``sh_from 0``; after a short warm-up fit that compiles the kernels)
under torch's profiler and prints each op's share of a step (the device's time on CUDA).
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
from nvos.fit import fitted_photo  # noqa: E402
from nvos.fit_grid import GridFitConfig, fit_grid  # noqa: E402
from nvos.io import SYNTHETIC_PREFIX, open_scene  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="../shared/data/dtu/scan24")
    p.add_argument("--scale", type=float, default=None,
                   help="image scale a capture on disk is read at (default 0.25; synthetic scenes: pick a size)")
    p.add_argument("--ref", default=None, help="the grid's reference view (default: the scene's)")
    p.add_argument("--json", default=None)
    p.add_argument("--pictures", default=None, help="folder for the held-out views' photo | rendering | opacity PNGs")
    p.add_argument("--out", default=None, help="also write the fitted grid (.npz) here")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="profile N steps at the final resolution instead of fitting")
    add_options(p, GridFitConfig)
    args = p.parse_args()
    config = from_args(GridFitConfig, args)
    t = time.perf_counter()
    scale = args.scale if args.scale is not None else 1.0 if args.scene.startswith(SYNTHETIC_PREFIX) else 0.25
    scene = open_scene(args.scene, scale, device=config.device)  # a synthetic scene made where it is fitted
    t_read = time.perf_counter() - t
    if args.profile:
        return profile_steps(scene, args.ref, config, args.profile)
    result = fit_grid(scene, args.ref, config)
    info = result.info
    mean = (lambda d: float(np.mean(list(d.values()))) if d else None)  # noqa: E731
    row = dict(scene=args.scene.rstrip("/").split("/")[-1], size=f"{scene.size[1]}x{scene.size[0]}",
               grid="x".join(map(str, info["shape"])), kept=info["kept"], steps=info["steps"],
               optimise_s=result.timings["optimise"], total_s=result.timings["total"],
               heldout_psnr=mean(result.heldout_psnr), heldout_ssim=mean(result.heldout_ssim),
               heldout_fog=mean(result.heldout_fog), train_psnr=result.train_psnr,
               peak_gb=info["peak_cuda_bytes"] / 1e9 if "peak_cuda_bytes" in info else None)
    if "heldout_psnr_without_gain" in info:  # --exposure: the held-out views also as the grid renders them
        row["heldout_psnr_without_gain"] = mean(info["heldout_psnr_without_gain"])
    if config.device.startswith("cuda"):
        import torch

        free, total = torch.cuda.mem_get_info()
        # torch's peak misses Taichi's own CUDA memory pool; what the process holds now includes it.
        row["reserved_gb"] = torch.cuda.max_memory_reserved() / 1e9
        row["device_used_gb"] = (total - free) / 1e9
    print_table([row], [(k, k) for k in row])
    print("box:", info["box"], "background:", [round(c, 3) for c in info["background"]])
    print("history (step, level, s, PSNR):", [(s, lv, round(t, 1), round(q, 2)) for s, lv, t, q in result.history])
    if args.json:
        write_json(args.json, dict(environment(config.device), read_s=t_read, config=asdict(config), result=row,
                                   heldout_psnr=result.heldout_psnr, heldout_ssim=result.heldout_ssim,
                                   heldout_fog=result.heldout_fog, timings=result.timings, info=info,
                                   history=result.history))
    if args.out:
        result.volume.save(args.out)
    if args.pictures:
        from nvos.io_utils import write_png

        for name in result.heldout_psnr:
            i = scene.names.index(name)
            gain = info.get("heldout_gain", {}).get(name)  # --exposure: the gain it was scored at
            img = fitted_photo(result.volume, scene.cameras[i], backend=config.backend,
                               gain=None if gain is None else lambda _, g=gain: np.asarray(g))
            opacity = result.volume.render(scene.cameras[i], backend=config.backend)[1].cpu().numpy()
            row = np.concatenate([scene.images[i], img, np.repeat(opacity[..., None], 3, 2)], 1)
            write_png(Path(args.pictures) / f"{name}_photo_grid_opacity.png", row)
    return 0


def profile_steps(scene, ref, config: GridFitConfig, steps: int) -> int:
    """Print torch's profile of ``steps`` grid-fit steps at the final resolution, every channel composited."""
    import dataclasses

    import torch
    from torch.profiler import ProfilerActivity, profile

    base = dict(steps=steps, time_limit=0, upsample_at="", sh_from=0.0, eval_every=0, progress=False)
    fit_grid(scene, ref, dataclasses.replace(config, **{**base, "steps": 3}))  # compiles the kernels
    cuda = config.device.startswith("cuda")
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        result = fit_grid(scene, ref, dataclasses.replace(config, **base))
        if cuda:
            torch.cuda.synchronize()
    print(f"{steps} steps, grid {result.info['shape']}: {result.timings['optimise'] / steps * 1e3:.1f} ms a step")
    key = "self_cuda_time_total" if cuda else "self_cpu_time_total"
    print(prof.key_averages().table(sort_by=key, row_limit=25, max_name_column_width=60))
    return 0


if __name__ == "__main__":
    sys.exit(main())
