"""Benchmark: tune the Taichi march kernels (planes loaded per step × threads per block).

Rebuilds ``nvos_kernels._taichi.march`` for every (``UNROLL``, ``BLOCK_DIM``) pair, checks each
build against the torch twin on reference rays, and times the kernel alone (outputs allocated
once, outside the timed region) beside two yardsticks on the same bytes: ``torch.clone`` and a
plain Taichi copy kernel (the best a Taichi ndarray loop reaches here). GB/s counts the minimum
traffic, as ``benchmarks/kernels.py`` does: transmittance reads alpha and writes T;
first_surface reads alpha and writes one int64 per ray. Alpha is drawn in [0, 0.02], so every
ray crosses every plane.

Usage:
    python benchmarks/march_tuning.py --device cuda --size paper --json out/march_tuning.json
    python benchmarks/march_tuning.py --device cpu --size small --unroll 1,4 --block-dim default
"""

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import environment, print_table, time_fn, write_json  # noqa: E402
from kernels import F32, SIZES  # noqa: E402

import nvos_kernels._torch.march as twin  # noqa: E402
from nvos_kernels._taichi import common, march  # noqa: E402


def taichi_copy():
    """A plain 3-D Taichi copy kernel over ndarrays: the ceiling for a loop of this shape."""
    import taichi as ti

    @ti.kernel
    def copy(src: ti.types.ndarray(dtype=ti.f32, ndim=3), dst: ti.types.ndarray(dtype=ti.f32, ndim=3)):
        for d, v, u in ti.ndrange(src.shape[0], src.shape[1], src.shape[2]):
            dst[d, v, u] = src[d, v, u]

    return copy


def build(unroll: int, block_dim: int | None):
    """The march kernels compiled with ``unroll`` planes per step and ``block_dim`` threads."""
    march.UNROLL, march.BLOCK_DIM = unroll, block_dim
    march._kernels.cache_clear()
    return march._kernels(common.ti_dtype(torch.empty(0)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--size", choices=list(SIZES), default="small")
    p.add_argument("--unroll", default="1,2,4,8,16", help="comma list of planes per step")
    p.add_argument("--block-dim", default="default,64,128,256,512", help="comma list ('default': Taichi's)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)

    device = args.device
    cfg = SIZES[args.size]
    d, mg = cfg["planes"], cfg["margin"]
    mh, mw = cfg["image"][0] + 2 * mg, cfg["image"][1] + 2 * mg
    g = torch.Generator(device=device).manual_seed(0)
    alpha = torch.rand((d, mh, mw), generator=g, device=device) * 0.02
    rays = mh * mw
    bytes_t = 2 * d * rays * F32
    bytes_f = d * rays * F32 + rays * 8
    common.init(alpha.device)
    env = environment(device)
    print(f"# march tuning, size {args.size} (MPI {d}×{mh}×{mw}), device {env['device']}, commit {env['commit']}")

    out_t = torch.empty_like(alpha)
    out_f = torch.empty((mh, mw), dtype=torch.long, device=device)
    clone_s = time_fn(alpha.clone, device, repeats=args.repeats)["median_s"]
    copy = taichi_copy()
    tcopy_s = time_fn(lambda: copy(alpha, out_t), device, repeats=args.repeats)["median_s"]
    assert torch.equal(out_t, alpha), "the Taichi copy kernel copied wrongly"
    yard = bytes_t / clone_s / 1e9
    print(
        f"# torch.clone {1e3 * clone_s:.3f} ms = {yard:.0f} GB/s; Taichi copy kernel "
        f"{1e3 * tcopy_s:.3f} ms = {bytes_t / tcopy_s / 1e9:.0f} GB/s ({100 * clone_s / tcopy_s:.0f} % of clone)"
    )

    want_t = twin.transmittance(alpha, None, None)
    want_f = twin.first_surface(alpha, 0.01, None, None)
    h = common.dummy_h(alpha)
    rows, failed = [], []
    for unroll in (int(x) for x in args.unroll.split(",")):
        for bd in args.block_dim.split(","):
            block_dim = None if bd == "default" else int(bd)
            transmittance, first_surface = build(unroll, block_dim)
            transmittance(alpha, h, False, out_t)
            first_surface(alpha, 0.01, h, False, out_f)
            ok = (
                bool(torch.allclose(out_t, want_t, rtol=1e-5, atol=1e-6))
                and float((out_f != want_f).float().mean()) < 1e-5
            )
            if not ok:
                failed.append(f"unroll {unroll} block {bd}")
            tt = time_fn(lambda f=transmittance: f(alpha, h, False, out_t), device, repeats=args.repeats)["median_s"]
            tf = time_fn(lambda f=first_surface: f(alpha, 0.01, h, False, out_f), device, repeats=args.repeats)[
                "median_s"
            ]
            rows.append(
                {
                    "unroll": unroll,
                    "block_dim": bd,
                    "ok": ok,
                    "transmittance_ms": 1e3 * tt,
                    "transmittance_pct_clone": 100 * bytes_t / tt / 1e9 / yard,
                    "first_surface_ms": 1e3 * tf,
                    "first_surface_pct_clone": 100 * bytes_f / tf / 1e9 / yard,
                }
            )
            print_table(rows[-1:], COLUMNS)
    print()
    print_table(rows, COLUMNS)
    if args.json:
        write_json(
            args.json,
            {
                "benchmark": "march_tuning",
                "size": args.size,
                "clone_GBps": yard,
                "taichi_copy_GBps": bytes_t / tcopy_s / 1e9,
                **env,
                "results": rows,
            },
        )
    if failed:
        print("MISMATCH against the torch twin:", "; ".join(failed))
        return 1
    return 0


COLUMNS = [
    ("unroll", "unroll"),
    ("block_dim", "block"),
    ("ok", "ok"),
    ("transmittance_ms", "T ms"),
    ("transmittance_pct_clone", "T % clone"),
    ("first_surface_ms", "first ms"),
    ("first_surface_pct_clone", "first % clone"),
]

if __name__ == "__main__":
    sys.exit(main())
