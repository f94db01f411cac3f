"""Where a geodesic field's time goes on CUDA: the line sweeps against the frontier of ``geodesic_to_seeds``.

A pass of line sweeps (``nvos_kernels/_taichi/distance.py``, ``sweep="lines"``) is six of them, each axis
each way, one thread per grid line. At the paper's MPI size one field of them did not finish within 90 s on
an H200 (``benchmarks/RESULTS.md`` ``### geodesic_to_seeds``), and a correction's two cuts, which hold it,
took 14 of its 15 s. This times each of the six sweeps once from the seeds, then runs the passes to
convergence (tolerance 0.01, as selections use, or ``--time-limit``) with all six sweeps and with the z and
y sweeps only (the x sweeps walk a row a thread, neighbouring threads a row apart in memory), then the
frontier (``sweep="frontier"``, CUDA's default: rounds of parallel relaxation of the voxels the last round
lowered, ``nvos_kernels._sweeps``; exact) from scratch and resumed from its own field with a second stroke
added, as a correction does; each line-sweep field is compared with the exact one. The field is
``kernels.py``'s: edge lengths the contrast of a smooth random ``[α, RGB]`` field, one stroke across the
middle plane.

    python benchmarks/geodesic_sweeps.py --size paper --device cuda --json out/geodesic_sweeps.json
    python benchmarks/geodesic_sweeps.py --size 32,128,160 --device cpu     # a check that it runs
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._common import contrast_field, environment, print_table, sync, write_json  # noqa: E402

SIZES = {"paper": (192, 1156, 1408), "small": (32, 128, 160)}
ALL_SWEEPS = [(axis, up) for axis in (0, 1, 2) for up in (1, 0)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="paper", help="paper, small, or D,H,W")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--max-passes", type=int, default=80)
    p.add_argument("--time-limit", type=float, default=120.0, help="seconds per converging run (then it stops)")
    p.add_argument("--spans", default="", help="comma-separated frontier spans (mean edge lengths) to time "
                                              "(default: nvos_kernels._sweeps.FRONTIER_SPAN)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    shape = SIZES.get(args.size) or tuple(int(n) for n in args.size.split(","))
    if len(shape) != 3:
        raise SystemExit(f"--size {args.size!r}: expected paper, small or D,H,W")
    device = torch.device(args.device)
    from nvos_kernels._backend import taichi_init
    from nvos_kernels._taichi.distance import _sweep_kernels
    from nvos_kernels._taichi.distance import geodesic_to_seeds as geodesic

    taichi_init(device)
    lines = _sweep_kernels()[1]
    seeds, lengths = contrast_field(shape, device)
    start = torch.where(seeds, 0.0, float("inf")).contiguous()
    changed = torch.zeros(1, dtype=torch.int32, device=device)
    warm = start.clone()
    for axis, up in ALL_SWEEPS:  # compile
        lines(warm, lengths, axis, up, 0.0, changed)
    rows = []
    # the frontier (CUDA's default, exact) first, at each span: from scratch, then resumed from that field with a
    # second stroke added, as a correction does; its rounds and epochs read off the state
    import nvos_kernels._sweeps as sweeps

    spans = [float(x) for x in args.spans.split(",")] if args.spans else [sweeps.FRONTIER_SPAN]
    states: list = []
    run_frontier = sweeps.Frontier.run

    def counted(state, round_):
        run_frontier(state, round_)
        states.append(state)

    sweeps.Frontier.run = counted
    tiny = (slice(0, 2), slice(0, 4), slice(0, 4))
    geodesic(start[tiny].contiguous(), lengths[(slice(None), *tiny)].contiguous(), 1, 0.0, sweep="frontier")  # compile
    later = seeds.clone()
    later[shape[0] // 4, shape[1] // 4, shape[2] // 4: shape[2] // 2] = True
    exact = None
    for span in spans:
        sweeps.FRONTIER_SPAN = span
        sync(device)
        t = time.perf_counter()
        exact = geodesic(start, lengths, 1, 0.0, sweep="frontier")
        sync(device)
        rows.append({"run": f"frontier, span {span:g}, from scratch", "seconds": time.perf_counter() - t,
                     "rounds": states[-1].rounds, "epochs": states[-1].epoch})
        print(rows[-1], flush=True)
        resumed_start = torch.minimum(torch.where(later, 0.0, float("inf")), exact)
        sync(device)
        t = time.perf_counter()
        resumed = geodesic(resumed_start, lengths, 1, 0.0, sweep="frontier")
        sync(device)
        rows.append({"run": f"frontier, span {span:g}, resumed: a second stroke", "seconds": time.perf_counter() - t,
                     "rounds": states[-1].rounds, "epochs": states[-1].epoch,
                     "lowered": float((resumed < exact).float().mean())})
        print(rows[-1], flush=True)
    sweeps.Frontier.run = run_frontier
    field = start.clone()
    for axis, up in ALL_SWEEPS:
        sync(device)
        t = time.perf_counter()
        lines(field, lengths, axis, up, 0.0, changed)
        sync(device)
        rows.append({"run": f"one sweep, axis {'zyx'[axis]} {'up' if up else 'down'}",
                     "seconds": time.perf_counter() - t})
        print(rows[-1], flush=True)
    for name, sweeps_run in (("6 sweeps a pass", ALL_SWEEPS), ("z, y sweeps only", ALL_SWEEPS[:4])):
        field = start.clone()
        t = time.perf_counter()
        passes = 0
        while passes < args.max_passes and time.perf_counter() - t < args.time_limit:
            changed.zero_()
            for axis, up in sweeps_run:
                lines(field, lengths, axis, up, 0.01, changed)
            passes += 1
            if int(changed.item()) == 0:
                break
        sync(device)
        rows.append({"run": name, "seconds": time.perf_counter() - t, "passes": passes,
                     "converged": int(changed.item()) == 0, "max_diff": float((field - exact).abs().max())})
        print(rows[-1], flush=True)
    print_table(rows, [("run", "run"), ("seconds", "s"), ("rounds", "rounds"), ("epochs", "epochs"),
                       ("passes", "passes"), ("converged", "converged"), ("max_diff", "max |Δ| vs exact"),
                       ("lowered", "voxels lowered")])
    if args.json:
        write_json(args.json, {"shape": list(shape), "rows": rows, **environment(args.device)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
