"""Benchmark: tune the Taichi march and composite kernels' compile-time constants.

``march``: every (planes loaded per step — ``UNROLL_*``, the same for both kernels here —,
``BLOCK_DIM`` threads per block) pair; ``composite``: every forward (``UNROLL``, ``BLOCK_DIM``)
pair; both families also for every ``--lanes`` (reference rays per thread,
``common.CPU_LANES`` / ``GPU_LANES``). Each build is rebuilt from the production source, checked
against the torch twin on reference rays, and timed alone (outputs allocated once, outside the
timed region) beside yardsticks on the same shape: ``torch.clone`` (the reference for "% of
copy"), a plain Taichi copy kernel (what a Taichi ndarray loop reaches here) and, for the
composite, which mostly reads, ``torch.sum`` over alpha and the values (what reading alone
reaches). On CUDA each is also timed queued (back-to-back calls synchronised once, against a
clone timed so), which leaves out the host's ~0.15 ms per Taichi launch. GB/s counts the
minimum traffic, as ``benchmarks/kernels.py`` does: transmittance reads alpha and writes T;
first_surface reads alpha and writes one int64 per ray; composite reads alpha and C values and
writes C + 1 channels. Alpha is drawn in [0, 0.02], so every ray crosses every plane. The
yardsticks are timed in the same run because machines of one kind differ: two H200s ran the same
composite 18 % apart, so only figures of one run compare.

Usage:
    python benchmarks/kernel_tuning.py --device cuda --size paper --json out/tuning.json
    python benchmarks/kernel_tuning.py --device cpu --size small --unroll 1,4 --block-dim default
"""

import argparse
import itertools
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# isort: off
import nvos_kernels  # noqa: E402, F401 - before torch, as in nvos: its OpenMP idle policy (nvos_kernels._openmp)

# isort: on
import torch  # noqa: E402
from _common import environment, print_table, time_fn, time_queued, write_json  # noqa: E402
from kernels import F32, SIZES  # noqa: E402

import nvos_kernels._torch.composite as composite_twin  # noqa: E402
import nvos_kernels._torch.march as march_twin  # noqa: E402
from nvos_kernels._taichi import common, composite, march  # noqa: E402

CHANNELS = 3


def taichi_copy():
    """A plain 3-D Taichi copy kernel over ndarrays: the ceiling for a loop of this shape."""
    import taichi as ti

    @ti.kernel
    def copy(src: ti.types.ndarray(dtype=ti.f32, ndim=3), dst: ti.types.ndarray(dtype=ti.f32, ndim=3)):
        for d, v, u in ti.ndrange(src.shape[0], src.shape[1], src.shape[2]):
            dst[d, v, u] = src[d, v, u]

    return copy


def rebuild(module, **constants):
    """``module``'s kernels compiled with ``constants`` (module globals read at compile time)."""
    for name, value in constants.items():
        setattr(module, name, value)
    module._kernels.cache_clear()
    return module._kernels(common.ti_dtype(torch.empty(0)))


DEFAULT_LANES = (common.CPU_LANES, common.GPU_LANES)


def use_lanes(lanes: int | None) -> None:
    """Reference rays per thread for the next builds (None: the production defaults)."""
    common.CPU_LANES, common.GPU_LANES = DEFAULT_LANES if lanes is None else (lanes, lanes)


def ints(spec: str) -> list[int | None]:
    return [None if x == "default" else int(x) for x in spec.split(",")]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--size", choices=list(SIZES), default="small")
    p.add_argument("--family", default="march,composite", help="comma list of march, composite")
    p.add_argument("--unroll", default="1,2,4,8,16", help="march: comma list of planes per step")
    p.add_argument("--composite-unroll", default="1,2,4,8", help="composite: comma list of planes per step")
    p.add_argument(
        "--lanes",
        default="default",
        help="comma list of reference rays per thread ('default': "
        "common.CPU_LANES / GPU_LANES); transmittance and composite",
    )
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
    values = torch.rand((CHANNELS, d, mh, mw), generator=g, device=device)
    rays = mh * mw
    common.init(alpha.device)
    h = common.dummy_h(alpha)
    env = environment(device)
    print(f"# kernel tuning, size {args.size} (MPI {d}×{mh}×{mw}), device {env['device']}, commit {env['commit']}")

    out_t = torch.empty_like(alpha)
    clone_s = time_fn(alpha.clone, device, repeats=args.repeats)["median_s"]
    copy = taichi_copy()
    copy_s = time_fn(lambda: copy(alpha, out_t), device, repeats=args.repeats)["median_s"]
    assert torch.equal(out_t, alpha), "the Taichi copy kernel copied wrongly"
    yard = 2 * d * rays * F32 / clone_s / 1e9
    print(
        f"# torch.clone {1e3 * clone_s:.3f} ms = {yard:.0f} GB/s; Taichi copy kernel {1e3 * copy_s:.3f} ms "
        f"({100 * clone_s / copy_s:.0f} % of clone)"
    )

    cuda = torch.device(device).type == "cuda"
    queued_yard = 2 * d * rays * F32 / time_queued(alpha.clone, device, calls=args.repeats) / 1e9 if cuda else None

    def timed(fn, nbytes) -> dict:
        """ms and % of the clone's GB/s, synchronised per call; on CUDA also queued (``_common.time_queued``)."""
        t = time_fn(fn, device, repeats=args.repeats)["median_s"]
        out = {"ms": 1e3 * t, "pct_clone": 100 * nbytes / t / 1e9 / yard}
        if cuda:
            q = time_queued(fn, device, calls=args.repeats)
            out |= {"queued_ms": 1e3 * q, "queued_pct_clone": 100 * nbytes / q / 1e9 / queued_yard}
        return out

    rows = []
    families = args.family.split(",")
    if "march" in families:
        out_f = torch.empty((mh, mw), dtype=torch.long, device=device)
        want_t = march_twin.transmittance(alpha, None, None)
        want_f = march_twin.first_surface(alpha, 0.01, None, None)
        for unroll, block_dim, lanes in itertools.product(ints(args.unroll), ints(args.block_dim), ints(args.lanes)):
            use_lanes(lanes)
            ragged = common.ragged(mw, False)
            transmittance, first_surface = rebuild(
                march, UNROLL_TRANSMITTANCE=unroll, UNROLL_FIRST_SURFACE=unroll, BLOCK_DIM=block_dim
            )
            transmittance(alpha, h, False, out_t, ragged)
            first_surface(alpha, 0.01, h, False, out_f)
            ok = bool(torch.allclose(out_t, want_t, rtol=1e-5, atol=1e-6))
            ok &= float((out_f != want_f).float().mean()) < 1e-5
            t_times = timed(lambda f=transmittance, r=ragged: f(alpha, h, False, out_t, r), 2 * d * rays * F32)
            f_times = timed(lambda f=first_surface: f(alpha, 0.01, h, False, out_f), d * rays * F32 + rays * 8)
            common_keys = {"unroll": unroll, "block_dim": block_dim, "lanes": lanes, "ok": ok}
            rows += [
                {"kernel": "transmittance", **common_keys, **t_times},
                {"kernel": "first_surface", **common_keys, **f_times},
            ]
            print_table(rows[-2:], COLUMNS)
    if "composite" in families:
        image = torch.empty((CHANNELS, mh, mw), device=device)
        opacity = torch.empty((mh, mw), device=device)
        want = composite_twin.composite(alpha, values, None, None)
        nbytes = (1 + CHANNELS) * d * rays * F32 + (CHANNELS + 1) * rays * F32
        read = timed(lambda: (alpha.sum(), values.sum()), (1 + CHANNELS) * d * rays * F32)
        rows.append({"kernel": "yardstick: torch.sum of alpha, values", "ok": True, **read})
        print_table(rows[-1:], COLUMNS)
        grid = itertools.product(ints(args.composite_unroll), ints(args.block_dim), ints(args.lanes))
        for unroll, block_dim, lanes in grid:
            use_lanes(lanes)
            ragged = common.ragged(mw, False)
            forward = rebuild(composite, UNROLL=unroll, BLOCK_DIM=block_dim)[0]
            forward(alpha, values, h, False, CHANNELS, image, opacity, ragged)
            ok = bool(torch.allclose(image, want[0], atol=1e-5) and torch.allclose(opacity, want[1], atol=1e-5))
            times = timed(lambda f=forward, r=ragged: f(alpha, values, h, False, CHANNELS, image, opacity, r), nbytes)
            rows.append(
                {
                    "kernel": f"composite C={CHANNELS}",
                    "unroll": unroll,
                    "block_dim": block_dim,
                    "lanes": lanes,
                    "ok": ok,
                    **times,
                }
            )
            print_table(rows[-1:], COLUMNS)
    failed = [
        f"{r['kernel']} unroll {r.get('unroll')} block {r.get('block_dim')} lanes {r.get('lanes')}"
        for r in rows
        if not r["ok"]
    ]
    print()
    print_table(rows, COLUMNS)
    if args.json:
        write_json(
            args.json,
            {
                "benchmark": "kernel_tuning",
                "size": args.size,
                "clone_GBps": yard,
                "taichi_copy_pct_clone": 100 * clone_s / copy_s,
                **env,
                "results": rows,
            },
        )
    if failed:
        print("MISMATCH against the torch twin:", "; ".join(failed))
        return 1
    return 0


COLUMNS = [
    ("kernel", "kernel"),
    ("unroll", "unroll"),
    ("block_dim", "block"),
    ("lanes", "lanes"),
    ("ok", "ok"),
    ("ms", "ms"),
    ("pct_clone", "% of clone"),
    ("queued_ms", "queued ms"),
    ("queued_pct_clone", "queued % of clone"),
]

if __name__ == "__main__":
    sys.exit(main())
