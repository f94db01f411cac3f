"""Benchmark: exact grid min cut, PyMaxflow (Boykov–Kolmogorov, CPU) vs nvos_kernels.maxflow_grid.

Standalone script over the public API. For every size and energy it builds the capacities,
solves once with PyMaxflow where asked (the reference flow), then runs ours: a warm-up (compiles
the Taichi kernels), then ``--repeats`` timed runs with the device synchronised inside the timed
region. It checks the flow against PyMaxflow first (relative difference printed; > 1e-5 is
flagged), and reports median and spread, iteration counts and peak memory.

Energies:
    random   source, sink ~ U[0, 1], edges ~ U[0, 0.5] (hard, unstructured).
    smooth   post-processing-like: unary from a blurred random field p (source = p, sink = 1 - p,
             i.e. labelling cost 1 - probability) and a contrast-sensitive pairwise term
             ``0.5 * exp(-(p_q - p_p)^2 / 0.01)``.
    pipeline the real post-processing energy of nvos (``nvos.postprocess``: classifier unary,
             scribble-distance unary, contrast pairwise, empty voxels hard background) of a
             selection on the synthetic ``easy`` scene; the grid is that scene's MPI, so use it
             with ``--size synthetic:small`` / ``synthetic:default`` / ``synthetic:paper``. The
             whole grid is solved (no reduction), as PyMaxflow is given it.

Sizes (Z, Y, X): 1m = 20×224×224, 8m = 20×578×704 (the paper's down-sampled 704×578×20),
full = 192×1156×1408 (the full MPI, 312M voxels; GPU only, PyMaxflow skipped by default).

Usage:
    python benchmarks/maxflow.py --size 1m --energy smooth,random --device cpu
    python benchmarks/maxflow.py --size 8m,full --device cuda --json out.json
    python benchmarks/maxflow.py --size 1m --energy smooth --backend taichi,warp
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import torch

_HERE = os.path.dirname(os.path.abspath(__file__))
# this file is named like PyMaxflow's module ``maxflow``: keep its folder off the import path
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
sys.path.insert(0, os.path.dirname(_HERE))

from nvos_kernels import maxflow_grid  # noqa: E402
from nvos_kernels.maxflow import pymaxflow_grid  # noqa: E402

sys.path.insert(0, _HERE)  # only for _common (which imports no ``maxflow``), then off the path again
from _common import installed_backends  # noqa: E402

sys.path.remove(_HERE)

SIZES = {"tiny": (8, 32, 32), "1m": (20, 224, 224), "8m": (20, 578, 704), "full": (192, 1156, 1408)}


def pipeline_energy(size: str, device: str):
    """(source, sink, edges) of nvos's post-processing energy on a synthetic selection."""
    from nvos import postprocess as pp
    from nvos.scribbles import generate_scribbles
    from nvos.select import SelectConfig, lift, select
    from nvos.synthetic import make_scene

    scene = make_scene("easy", size, device=device)
    ref = scene.reference
    scribbles = generate_scribbles(scene.object_mask(ref), 0, view=ref)
    sel = select(scene.gt_volume, scribbles, scene.cameras[ref], SelectConfig(progress=False, postprocess=False))
    lifted = lift(scene.gt_volume, scribbles, scene.cameras[ref])
    p = sel.probability
    cost_fg, cost_bg, edges = pp._energy_terms(scene.gt_volume, lifted, 1 - p, p, pp.PostprocessConfig(), None)
    empty = scene.gt_volume.alpha < SelectConfig().min_alpha
    cost_fg = cost_fg + empty * pp.hard_gap(cost_fg - cost_bg, pp.incident_weight(edges))
    return cost_bg.contiguous(), cost_fg.contiguous(), edges.contiguous()


def make_energy(kind: str, shape, device: str, seed: int = 0, size: str = ""):
    """(source, sink, edges) float32 on ``device``."""
    if kind == "pipeline":
        if not size.startswith("synthetic:"):
            raise ValueError("energy 'pipeline' needs --size synthetic:<small|default|paper>")
        return pipeline_energy(size.split(":", 1)[1], device)
    g = torch.Generator(device=device).manual_seed(seed)
    if kind == "random":
        s = torch.rand(shape, generator=g, device=device)
        t = torch.rand(shape, generator=g, device=device)
        e = torch.rand((3, *shape), generator=g, device=device) * 0.5
        return s, t, e
    if kind != "smooth":
        raise ValueError(f"energy must be random, smooth or pipeline, got {kind!r}")
    f = torch.randn((1, 1, *shape), generator=g, device=device)
    for a in range(3):  # separable box blur, 9 voxels wide
        k = [1, 1, 1]
        k[a] = min(9, shape[a] if shape[a] % 2 else shape[a] - 1)
        f = torch.nn.functional.avg_pool3d(f, k, 1, [x // 2 for x in k], count_include_pad=False)
    f = f[0, 0]
    p = torch.sigmoid(f / f.std() * 2)
    del f
    e = torch.zeros((3, *shape), device=device)
    for a in range(3):
        n = shape[a]
        if n > 1:
            d = p.narrow(a, 1, n - 1) - p.narrow(a, 0, n - 1)
            e[a].narrow(a, 0, n - 1).copy_(0.5 * torch.exp(-(d * d) / 0.01))
            del d
    return p.contiguous(), (1 - p).contiguous(), e


def sync(device: str):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def versions():
    out = {"python": platform.python_version(), "torch": torch.__version__}
    from importlib.metadata import PackageNotFoundError, version

    for name in ("taichi", "warp-lang", "PyMaxflow", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def commit():
    try:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        return subprocess.check_output(["git", "rev-parse", "HEAD"], cwd=root, text=True).strip()
    except Exception:  # noqa: BLE001
        return os.environ.get("NVOS_COMMIT", "unknown")


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="1m", help=f"comma list of {list(SIZES)} or ZxYxX")
    ap.add_argument("--energy", default="smooth,random", help="comma list of smooth, random, pipeline")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--backend", default="taichi",
                    help="comma list of taichi, warp, torch (one row each); those not installed are skipped")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pymaxflow-max", type=float, default=2e7, help="skip PyMaxflow above this many voxels")
    ap.add_argument("--json", default=None, help="write results here")
    args = ap.parse_args(argv)

    rows = []
    print(f"device: {device_name(args.device)}  versions: {versions()}")
    # warm-up: compile kernels once (Taichi initialises for this device)
    backends, skipped = installed_backends(args.backend)
    for backend in backends:
        maxflow_grid(*make_energy("smooth", SIZES["tiny"], args.device), backend=backend)
    refs = {}
    for size in args.size.split(","):
        if size.startswith("synthetic:"):
            from nvos.synthetic import SIZES as SYNTHETIC_SIZES

            syn = SYNTHETIC_SIZES[size.split(":", 1)[1]]
            shape = (syn.planes, syn.height + 2 * syn.offset, syn.width + 2 * syn.offset)
        else:
            shape = SIZES[size] if size in SIZES else tuple(int(v) for v in size.split("x"))
        n = shape[0] * shape[1] * shape[2]
        for kind, backend in itertools.product(args.energy.split(","), backends):
            s, t, e = make_energy(kind, shape, args.device, size=size)
            row = dict(size=size, shape=list(shape), voxels=n, energy=kind, device=args.device, backend=backend)
            if n <= args.pymaxflow_max:
                if (size, kind) not in refs:  # once per grid, shared by the backends' rows
                    sc, tc, ec = s.cpu(), t.cpu(), e.cpu()
                    t0 = time.perf_counter()
                    ref = pymaxflow_grid(sc, tc, ec)
                    refs[(size, kind)] = (time.perf_counter() - t0, ref.flow)  # graph build + solve
                    del sc, tc, ec, ref
                row["pymaxflow_s"], row["pymaxflow_flow"] = refs[(size, kind)]
            times, res = [], None
            if args.device.startswith("cuda"):
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
            for _ in range(max(1, args.repeats)):
                res = None
                sync(args.device)
                t0 = time.perf_counter()
                res = maxflow_grid(s, t, e, backend=backend)
                sync(args.device)
                times.append(time.perf_counter() - t0)
            row.update(
                ours_flow=res.flow,
                ours_median_s=statistics.median(times),
                ours_min_s=min(times),
                ours_max_s=max(times),
                push_rounds=res.push_rounds,
                global_relabels=res.global_relabels,
                stats=res.stats,
                sink_fraction=float(res.sink_side.float().mean()),
            )
            if args.device.startswith("cuda"):
                row["peak_extra_gb"] = (torch.cuda.max_memory_allocated() - base) / 1e9
                row["inputs_gb"] = (s.numel() + t.numel() + e.numel()) * 4 / 1e9
            if "pymaxflow_flow" in row:
                row["flow_rel_diff"] = abs(res.flow - row["pymaxflow_flow"]) / max(
                    abs(row["pymaxflow_flow"]), 1e-30
                )
                row["speedup"] = row["pymaxflow_s"] / row["ours_median_s"]
            rows.append(row)
            flag = "" if row.get("flow_rel_diff", 0) <= 1e-5 else "  FLOW MISMATCH"
            nan = float("nan")
            print(
                f"{size:>5} {kind:>6} {backend:>6} {n:>11,d} vox | PyMaxflow {row.get('pymaxflow_s', nan):8.3f} s "
                f"| ours {row['ours_median_s']:8.3f} s [{row['ours_min_s']:.3f}, {row['ours_max_s']:.3f}] "
                f"| x{row.get('speedup', nan):6.1f} | rel diff {row.get('flow_rel_diff', nan):.1e} "
                f"| rounds {res.push_rounds} GR {res.global_relabels} {res.stats} "
                f"| peak +{row.get('peak_extra_gb', nan):.1f} GB{flag}",
                flush=True,
            )
            del s, t, e, res
            if args.device.startswith("cuda"):
                torch.cuda.empty_cache()
    if args.json:
        meta = dict(commit=commit(), device=device_name(args.device), versions=versions(), argv=sys.argv[1:],
                    skipped_backends=skipped)
        with open(args.json, "w") as f:
            json.dump(dict(meta=meta, rows=rows), f, indent=2)


if __name__ == "__main__":
    main()
