"""Benchmark: Taichi and Warp kernels vs their torch twins (homography, march, composite, grid).

Standalone script over the public API (``nvos_kernels``). For each kernel and size it builds
seeded inputs on the device, checks each ``--backend`` (Taichi, Warp) against the torch twin,
then times them and the twin in turns, one call of each per round (warm-up, device
synchronised inside the timed region, median and spread), and reports achieved
GB/s against the device's measured copy bandwidth (a big ``torch.clone``), plus the torch
allocator's peak memory on CUDA. On CUDA the ``q-`` columns time ``--repeats`` back-to-back
calls synchronised once, against a clone timed the same way: what a pipeline sees, where the
host's launch work overlaps the GPU's instead of adding to it. A Taichi launch costs the host
~0.15 ms (H100: a 4×8×16 composite takes 188 µs synchronised, 151 µs per call queued; at paper
size the public composite 1,985 / 1,722 µs, the raw Taichi launch 1,897 / 1,719 µs, so the
wrapper's checks, dispatch and allocations add ~50–90 µs synchronised and nothing measurable
queued); the twin launches cheaply (queuing moves it by < 2 %). On the 2-core VM CPU a public
call costs 0.15–0.3 ms besides its kernel: the launch into Taichi's thread pool (~0.13 ms; every
top-level loop is one dispatch, ~0.1 ms even when empty), mostly argument handling and template
lookup, and ~20 µs per ndarray argument, against ~15–25 µs for a torch op.

Bytes counted (the minimum traffic; float32): transmittance reads alpha and writes T;
first_surface reads alpha and writes an int64 index; composite reads alpha and C values and
writes C + 1 channels; warps write their outputs and read the source once. Rays of another
camera count one voxel read per sample (perfect reuse of the bilinear taps). Alpha is drawn in
[0, 0.02] so that no ray becomes opaque: every ray crosses every plane (the worst case; early
termination and first_surface's early exit do not help).

Grid rows march a camera's rays (3 units from a box [-1, 1]³ that fills most of the view) through an
n³ grid, one sample per voxel length, σ·step drawn in [0, 0.02] for the same reason; bytes count
one voxel read per sample inside the box (perfect reuse of the trilinear taps) for the density and
each channel, the rays and the outputs. grid_march's depths are compared as sample indices (a
near-tie between two weights may flip a handful of rays); grid_samples' entries (no ray opaque:
every sample's taps above ``min_weight``, 24 B each) by what they render of random values per ray
and their opacity (an entry within rounding of ``min_weight`` may be kept by one backend only), and
timed without bandwidth. The sparse rows keep the density of a ball of radius 0.4 only (3 % of the
box) and march it without and with empty-space skipping (``grid_occupancy``, blocks of 8³); they
report times, not bandwidth.

The geodesic row: ``geodesic_to_seeds`` over the MPI's grid from one stroke across the middle plane,
edge lengths the contrast of a smooth random field (as a scene's: paths that wind little), run to
convergence (``tolerance=0``; selections stop at 1 % of ``contrast_falloff``); reported as time. The
resumed row adds a second stroke and starts from the first one's field (a correction: the work list on
the CPU and the frontier on CUDA visit only what the new stroke lowers, ``nvos_kernels._sweeps``).

Sizes:
    small  CPU-sized: 96×128 images, 32 planes, 16-px margin (MPI 128×160×32); cost volume
           3 views × 32 / 80 channels × 32 planes at 48×64.
    paper  1008×756 images, 192 planes, 200-px margin (MPI 1156×1408×192); cost volume
           3 views × 32 / 80 channels × 192 planes at 1/4 resolution (252×189).
    Grid rows: a 128³ grid (small) or the paper's 512³ (paper), rays of the image; the forward +
    backward rows use a camera of 1/4 the image's side at paper size (the twin's autograd keeps
    every sample's taps: estimated 10–15 GB there, not measured).

Usage:
    python benchmarks/kernels.py --size small --device cpu
    python benchmarks/kernels.py --size paper --device cuda --json out/kernels.json
    python benchmarks/kernels.py --backend warp --only composite
    python benchmarks/kernels.py --size small --device cpu --only grid
"""

from __future__ import annotations

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# isort: off
import nvos_kernels as K  # noqa: E402 - before torch, as in nvos: its OpenMP idle policy (nvos_kernels._openmp)

# isort: on
import torch  # noqa: E402
from _common import (  # noqa: E402
    contrast_field,
    copy_bandwidth,
    environment,
    installed_backends,
    peak_memory,
    print_table,
    time_interleaved,
    time_queued,
    write_json,
)

SIZES = {
    # image (H, W), planes, margin, cost-volume (H, W), cost-volume planes
    "small": dict(image=(96, 128), planes=32, margin=16, cv=(48, 64), cv_planes=32, grid=128, grid_grad_scale=1),
    "paper": dict(image=(756, 1008), planes=192, margin=200, cv=(189, 252), cv_planes=192, grid=512,
                  grid_grad_scale=4),
}
F32 = 4


def camera_h(d: int, image_hw, margin: int, device) -> torch.Tensor:
    """MPI pixels from the pixels of a camera near the reference: zoom + plane-dependent parallax."""
    h, w = image_hw
    H = torch.zeros((d, 3, 3), dtype=torch.float64)
    for k in range(d):
        par = 12.0 * k / max(d - 1, 1)  # up to 12 px of parallax between the nearest and farthest
        s = 0.98
        H[k] = torch.tensor(
            [
                [s, 0.01, margin + (1 - s) * w / 2 + par],
                [-0.01, s, margin + (1 - s) * h / 2 - 0.5 * par],
                [0, 0, 1],
            ]
        )
    return H.float().to(device)


def sweep_h(m: int, d: int, hw, device) -> torch.Tensor:
    """(M, D, 3, 3) plane-sweep homographies K (R + t n^T / z) K^-1 of M neighbouring views."""
    h, w = hw
    f = 0.8 * w
    Kc = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    Ki = torch.linalg.inv(Kc)
    # A sub-pixel principal-point offset: without it the middle view samples exactly on the source's
    # last column, where rounding (FMA or not) decides validity and the twins differ by a whole sample.
    Kc = Kc + torch.tensor([[0, 0, 0.37], [0, 0, 0.21], [0, 0, 0]], dtype=torch.float64)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    depths = 1.0 / torch.linspace(1.0, 0.1, d, dtype=torch.float64)  # uniform in disparity
    out = torch.zeros((m, d, 3, 3), dtype=torch.float64)
    for i in range(m):
        a = 0.02 * (i - (m - 1) / 2)
        R = torch.tensor(
            [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64
        )
        t = torch.tensor([0.1 * (i - (m - 1) / 2), 0.03 * i, 0.0], dtype=torch.float64)
        for k, z in enumerate(depths):
            out[i, k] = Kc @ (R + torch.outer(t, n) / z) @ Ki
    return out.float().to(device)


def grid_rays(image_hw, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) origins and unit directions of a pinhole camera 3 units from the box [-1, 1]³, looking at it."""
    h, w = image_hw
    eye = torch.tensor([0.6, -0.5, -3.0], dtype=torch.float64)
    forward = -eye / eye.norm()
    right = torch.linalg.cross(forward, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    f = 1.1 * max(h, w)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    d = forward + ((u - (w - 1) / 2) / f)[..., None] * right + ((v - (h - 1) / 2) / f)[..., None] * down
    d = (d / d.norm(dim=-1, keepdim=True)).reshape(-1, 3)
    return eye.expand_as(d).float().contiguous().to(device), d.float().to(device)


def box_samples(origins: torch.Tensor, directions: torch.Tensor, step: float) -> int:
    """Samples inside the box [-1, 1]³ over all rays (slab test; no direction component is 0 here)."""
    ta, tb = (-1 - origins) / directions, (1 - origins) / directions
    t_in = torch.minimum(ta, tb).amax(dim=1).clamp(min=0)
    t_out = torch.maximum(ta, tb).amin(dim=1)
    return int(((t_out - t_in).clamp(min=0) / step).sum())


def cases(size: str, device: str):
    """(name, family, make) with make() -> (call(backend), bytes, measure_memory[, rtol])."""
    cfg = SIZES[size]
    (ih, iw), d, mg = cfg["image"], cfg["planes"], cfg["margin"]
    mh, mw = ih + 2 * mg, iw + 2 * mg
    (ch, cw), cd = cfg["cv"], cfg["cv_planes"]
    g = torch.Generator(device=device).manual_seed(0)

    def alpha():
        return torch.rand((d, mh, mw), generator=g, device=device) * 0.02

    def march(kind, use_h):
        def make():
            a = alpha()
            H, hw = (camera_h(d, (ih, iw), mg, device), (ih, iw)) if use_h else (None, None)
            rays = (hw[0] * hw[1]) if use_h else (mh * mw)
            if kind == "transmittance":
                nbytes = 2 * d * rays * F32
                return (lambda b: K.transmittance(a, H, hw, backend=b)), nbytes, False
            nbytes = d * rays * F32 + rays * 8
            return (lambda b: K.first_surface(a, 0.01, H, hw, backend=b)), nbytes, False

        return make

    def comp(c, use_h, grad=False):
        def make():
            a = alpha()
            v = torch.rand((c, d, mh, mw), generator=g, device=device)
            H, hw = (camera_h(d, (ih, iw), mg, device), (ih, iw)) if use_h else (None, None)
            rays = (hw[0] * hw[1]) if use_h else (mh * mw)
            nbytes = (1 + c) * d * rays * F32 + (1 + c) * rays * F32
            if not grad:
                return (lambda b: K.composite(a, v, H, hw, backend=b)), nbytes, False
            ar, vr = a.requires_grad_(), v.requires_grad_()
            rtol = scattered_rtol(max(mh, mw)) if use_h else RTOL

            def fwd_bwd(b):
                ar.grad = vr.grad = None
                image, opacity = K.composite(ar, vr, H, hw, backend=b)
                (image.sum() + opacity.sum()).backward()
                return ar.grad, vr.grad

            # no peak memory here: the previous call's .grad buffers, freed inside, would skew it
            return fwd_bwd, None, False, rtol

        return make

    def warp(c):
        def make():
            src = torch.randn((c, ch, cw), generator=g, device=device)
            H = sweep_h(1, cd, (ch, cw), device)[0]
            nbytes = c * cd * ch * cw * F32 + cd * ch * cw + src.numel() * F32
            return (lambda b: K.warp_planes(src, H, (ch, cw), backend=b)), nbytes, True

        return make

    def mean_var(c, m=3):
        def make():
            src = torch.randn((m, c, ch, cw), generator=g, device=device)
            H = sweep_h(m, cd, (ch, cw), device)
            nbytes = 2 * c * cd * ch * cw * F32 + src.numel() * F32
            return (lambda b: K.warp_mean_var(src, H, (ch, cw), backend=b)), nbytes, True

        return make

    def geodesic(resumed=False):
        def make():
            seeds, lengths = contrast_field((d, mh, mw), device, g)
            if not resumed:
                return (lambda b: K.geodesic_to_seeds(seeds, lengths, backend=b)), 0, True
            # a correction: a second stroke (down the left quarter of a nearer plane) added to the first one's
            initial = K.geodesic_to_seeds(seeds, lengths)  # the default backend: the twin is slow at the paper size
            more = seeds.clone()
            more[d // 4, mh // 4 : 3 * mh // 4, mw // 4] = True
            return (lambda b: K.geodesic_to_seeds(more, lengths, initial=initial, backend=b)), 0, True

        return make

    n = cfg["grid"]
    lo, hi, step = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 2.0 / n

    def grid_density(sparse):
        density = torch.rand((n, n, n), generator=g, device=device) * (0.02 / step)
        if sparse:  # a ball of radius 0.4 off the centre
            c = (torch.arange(n, device=device) + 0.5) * step - 1
            r2 = (c - 0.1)[:, None, None] ** 2 + (c + 0.05)[None, :, None] ** 2 + c[None, None, :] ** 2
            density = density * (r2 < 0.4**2)
        return density

    def sample_index(depth):
        """Depths as sample indices (-1: none), for the check."""
        return torch.where(torch.isinf(depth), -1, torch.round(depth / step - 0.5)).long()

    def rendered(values, rays):
        """The check of grid_samples' entries: what they render of random ``values`` and their opacity, per ray
        (entry counts may differ by those within rounding of ``min_weight``; the order is the same)."""
        def view(entries):
            ray, voxel, weight, _ = entries
            image = weight.new_zeros(rays).index_add_(0, ray, values[voxel] * weight)
            return image, weight.new_zeros(rays).index_add_(0, ray, weight)

        return view

    def grid(kind, c=3, grad=False, sparse=False, skip=False, last=False):
        def make():
            density = grid_density(sparse)
            values = None if kind == "march" else torch.rand((c, n, n, n), generator=g, device=device)
            if last:  # stored channels last: a sample's channels in the same cache lines
                values = K.channels_last(values)
            if kind == "samples":
                values = torch.rand((1, n, n, n), generator=g, device=device)  # for the check only
            occupancy = K.grid_occupancy(density, 0.0, 8) if skip else None
            scale = cfg["grid_grad_scale"] if grad else 1
            origins, directions = grid_rays((ih // scale, iw // scale), device)
            rays = origins.shape[0]
            channels = 1 if kind == "march" else 1 + c
            outputs = 5 if kind == "march" else 1 + c
            samples = box_samples(origins, directions, step)
            nbytes = None if sparse else (channels * samples + rays * (8 + outputs)) * F32
            args = (lo, hi, origins, directions, 0.0, 10.0, step)
            if kind == "samples":
                def entries(b):
                    return K.grid_samples(density, *args, min_weight=1e-5, occupancy=occupancy, backend=b)

                return entries, None, False, RTOL, rendered(values[0].reshape(-1), rays)
            if kind == "march":
                def call(b):
                    r = K.grid_march(density, *args, occupancy=occupancy, backend=b)
                    return (r.transmittance, r.opacity, r.max_weight, sample_index(r.max_weight_depth),
                            sample_index(r.first_depth))

                return call, nbytes, False
            if not grad:
                def render(b):
                    return K.grid_composite(density, values, *args, occupancy=occupancy, backend=b)

                return render, nbytes, False
            dr, vr = density.requires_grad_(), values.requires_grad_()

            def fwd_bwd(b):
                dr.grad = vr.grad = None
                image, opacity = K.grid_composite(dr, vr, *args, occupancy=occupancy, backend=b)
                (image.sum() + opacity.sum()).backward()
                return dr.grad, vr.grad

            # gradients are atomic sums in any order, gathered through trilinear taps (see scattered_rtol)
            return fwd_bwd, None, False, scattered_rtol(n)

        return make

    def total_variation(c):
        def make():
            x = K.channels_last(torch.randn((c, n, n, n), generator=g, device=device))

            def call(b):  # a fresh gradient each call (the fill is part of the time and of the bytes)
                grad = torch.zeros_like(x)
                K.total_variation_grad(x, grad, 1e-5, backend=b)
                return grad

            return call, 3 * x.numel() * F32, True  # x read once (its neighbours from cache), grad filled and updated

        return make

    mpi = f"{d}×{mh}×{mw}"
    cam = f"{d}×{ih}×{iw}"
    gh, gw = ih // cfg["grid_grad_scale"], iw // cfg["grid_grad_scale"]
    cv = f"{cd}×{ch}×{cw}"
    return [
        ("transmittance", f"ref rays, MPI {mpi}", march("transmittance", False)),
        ("first_surface", f"ref rays, MPI {mpi}", march("first_surface", False)),
        ("transmittance", f"camera rays {cam}", march("transmittance", True)),
        ("first_surface", f"camera rays {cam}", march("first_surface", True)),
        ("composite", f"ref view, C=3, MPI {mpi}", comp(3, False)),
        ("composite", f"camera {cam}, C=3", comp(3, True)),
        ("composite fwd+bwd", f"ref view, C=3, MPI {mpi}", comp(3, False, grad=True)),
        ("composite fwd+bwd", f"camera {cam}, C=3", comp(3, True, grad=True)),
        ("geodesic_to_seeds", f"MPI {mpi}, smooth contrast, one stroke, exact", geodesic()),
        ("geodesic_to_seeds resumed", f"MPI {mpi}, a second stroke added, exact", geodesic(resumed=True)),
        ("warp_planes", f"C=32, {cv}", warp(32)),
        ("warp_mean_var", f"M=3, C=32, {cv}", mean_var(32)),
        ("warp_mean_var", f"M=3, C=80, {cv}", mean_var(80)),
        ("grid_march", f"camera {ih}×{iw}, grid {n}³", grid("march")),
        ("grid_composite", f"camera {ih}×{iw}, C=3, grid {n}³", grid("composite")),
        ("grid_composite fwd+bwd", f"camera {gh}×{gw}, C=3, grid {n}³", grid("composite", grad=True)),
        ("grid_composite fwd+bwd", f"camera {gh}×{gw}, C=12, grid {n}³", grid("composite", 12, grad=True)),
        ("grid_composite fwd+bwd", f"camera {gh}×{gw}, C=12 channels last, grid {n}³",
         grid("composite", 12, grad=True, last=True)),
        ("grid_samples", f"camera {ih}×{iw}, grid {n}³, min_weight 1e-5", grid("samples")),
        ("total_variation_grad", f"C=12 channels last, grid {n}³", total_variation(12)),
        ("grid_composite", f"sparse ball, camera {ih}×{iw}, C=3, grid {n}³", grid("composite", sparse=True)),
        ("grid_composite", f"sparse ball, occupancy 8³, camera {ih}×{iw}, C=3, grid {n}³",
         grid("composite", sparse=True, skip=True)),
    ]


#: Normwise relative tolerance against the twin (float32).
RTOL = 1e-4


def scattered_rtol(extent: int) -> float:
    """Tolerance of gradients gathered through bilinear taps at sample coordinates up to ``extent`` px.

    A float32 coordinate near ``extent`` carries one ulp of 2^(⌊log2 extent⌋ − 23) px (1.2e-4 px
    at 1408). Implementations that round the homography product differently (a matmul in the
    twin, multiply-adds in the kernels, fused ones where the compiler contracts them) disagree by
    an ulp on a share of the samples (15 % on the paper's camera), and each such tap weight moves
    by as much: two twins that differ only there give alpha gradients 8.5e-4 apart at max|g| 3.8
    (2.2 ulp relative), the Taichi kernel and the twin 1.1e-3 (2.4 ulp) on the CPU and 5.5e-4 on
    the H100 (``benchmarks/gradient_conditioning.py``). Not fast math: with ``fast_math=False``
    the H100's gap stays 5.2e-4. Four ulps, relative to max|g|.
    """
    return max(RTOL, 4 * 2.0 ** (math.floor(math.log2(extent)) - 23))


def compare(got, want, rtol: float = RTOL) -> tuple[bool, float]:
    """(ok, worst) over all outputs, normwise: max|a − b| <= 1e-5 + rtol · max|b| (float32; the
    gradients with homographies are atomic sums in any order, see :func:`scattered_rtol`);
    bool/int outputs: the fraction that differ (rounding at a threshold may move a handful of
    first hits)."""
    got = got if isinstance(got, tuple) else (got,)
    want = want if isinstance(want, tuple) else (want,)
    ok, worst = True, 0.0
    for a, b in zip(got, want, strict=True):
        if a.shape != b.shape or a.dtype != b.dtype:
            return False, float("inf")
        if a.numel() == 0:
            continue
        if a.dtype.is_floating_point:
            diff = float((a - b).abs().max())
            worst = max(worst, diff)
            ok &= diff <= 1e-5 + rtol * float(b.abs().max())
        else:
            frac = float((a != b).float().mean())
            worst = max(worst, frac)
            ok &= frac < 1e-5
    return ok, worst


def run_case(name, what, make, device, bandwidth, args, queued_bandwidth=None) -> dict:
    """Check each backend against the twin, then time them and the twin (and their peak memory)."""
    call, nbytes, measure_mem, *tolerance = make()
    view = tolerance.pop(1) if len(tolerance) > 1 else (lambda out: out)  # what the check compares of an output
    fast = [b for b in args.backends if b != "torch"]
    want = view(call("torch"))
    row = {"kernel": name, "case": what, "matches_twin": True, "max_diff": 0.0, "bytes": nbytes}
    for b in fast:
        got = call(b)
        ok, diff = compare(view(got), want, *tolerance)
        row["matches_twin"] &= ok
        row["max_diff"] = max(row["max_diff"], diff)
        row[f"{b}_matches_twin"], row[f"{b}_max_diff"] = ok, diff
        outs = got if isinstance(got, tuple) else (got,)
        row["out_MiB"] = sum(t.numel() * t.element_size() for t in outs) / 2**20
        del got
    del want
    timings = time_interleaved(
        {b: (lambda b=b: call(b)) for b in (*fast, "torch")}, device, warmup=args.warmup, repeats=args.repeats
    )
    for b, t in timings.items():
        row[f"{b}_ms"] = 1e3 * t["median_s"]
        row[f"{b}_spread_ms"] = [1e3 * t["min_s"], 1e3 * t["max_s"]]
        if nbytes:
            row[f"{b}_GBps"] = nbytes / t["median_s"] / 1e9
            row[f"{b}_pct_copy"] = 100 * row[f"{b}_GBps"] / bandwidth
        if measure_mem and not args.no_memory:
            peak = peak_memory(lambda b=b: call(b), device)
            row[f"{b}_peak_MiB"] = None if peak is None else peak / 2**20
    for b in fast:
        row[f"{b}_speedup"] = row["torch_ms"] / row[f"{b}_ms"]
    row["speedup"] = row[f"{fast[0]}_speedup"] if fast else None  # the first --backend's
    if queued_bandwidth:  # the device runs asynchronously: back-to-back calls hide the host's launch work
        for b in (*fast, "torch"):
            row[f"{b}_queued_ms"] = 1e3 * time_queued(lambda b=b: call(b), device, warmup=1, calls=args.repeats)
            if nbytes:
                row[f"{b}_queued_pct_copy"] = 100 * nbytes / (row[f"{b}_queued_ms"] / 1e3) / 1e9 / queued_bandwidth
        for b in fast:
            row[f"{b}_queued_speedup"] = row["torch_queued_ms"] / row[f"{b}_queued_ms"]
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--size", choices=list(SIZES), default="small")
    p.add_argument("--json", metavar="PATH", help="write results here")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--only", help="comma-separated substrings of kernel names to run")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    p.add_argument("--backend", default="taichi,warp",
                   help="comma list of backends timed beside the torch twin; those not installed are skipped")
    args = p.parse_args(argv)
    args.backends, skipped = installed_backends(args.backend)

    device = args.device
    env = environment(device)
    bandwidth = copy_bandwidth(device)
    queued_bandwidth = copy_bandwidth(device, queued=True) if torch.device(device).type == "cuda" else None
    print(f"# kernels, size {args.size}, device {env['device']}, commit {env['commit']}")
    print(f"# measured copy bandwidth: {bandwidth:.1f} GB/s (torch clone, read + write)")
    if queued_bandwidth:
        print(f"# queued (back-to-back calls): {queued_bandwidth:.1f} GB/s; the q- columns are timed so")
    rows, failed = [], []
    for name, what, make in cases(args.size, device):
        if args.only and not any(s in name for s in args.only.split(",")):
            continue
        try:
            row = run_case(name, what, make, device, bandwidth, args, queued_bandwidth)
        except Exception as e:  # noqa: BLE001 - e.g. the twin running out of memory: report, go on
            row = {"kernel": name, "case": what, "matches_twin": None, "error": f"{type(e).__name__}: {e}"}
            print(f"{name} ({what}): {row['error']}")
        if not row.get("matches_twin"):
            failed.append(f"{name} ({what})")
        rows.append(row)
        print_table([row], COLUMNS)
        if torch.device(device).type == "cuda":
            torch.cuda.empty_cache()
        if args.json:  # after every case, so that a run cut short keeps what it measured
            payload = {
                "benchmark": "kernels",
                "size": args.size,
                "copy_GBps": bandwidth,
                "queued_copy_GBps": queued_bandwidth,
                "backends": args.backends,
                "skipped_backends": skipped,
                **env,
            }
            write_json(args.json, {**payload, "results": rows})
    print()
    print_table(rows, COLUMNS)
    for b, why in skipped.items():
        print(f"# not timed: {b}: {why}")
    if failed:
        print("MISMATCH or error against the torch twin:", "; ".join(failed))
        return 1
    return 0


COLUMNS = [
    ("kernel", "kernel"),
    ("case", "case"),
    ("matches_twin", "ok"),
    ("taichi_ms", "taichi ms"),
    ("torch_ms", "torch ms"),
    ("speedup", "×"),
    ("warp_ms", "warp ms"),
    ("warp_speedup", "warp ×"),
    ("taichi_GBps", "taichi GB/s"),
    ("taichi_pct_copy", "% copy"),
    ("warp_GBps", "warp GB/s"),
    ("warp_pct_copy", "warp % copy"),
    ("torch_GBps", "torch GB/s"),
    ("taichi_queued_ms", "q-taichi ms"),
    ("torch_queued_ms", "q-torch ms"),
    ("taichi_queued_speedup", "q-×"),
    ("taichi_queued_pct_copy", "q-% copy"),
    ("out_MiB", "out MiB"),
    ("taichi_peak_MiB", "taichi MiB"),
    ("warp_peak_MiB", "warp MiB"),
    ("torch_peak_MiB", "torch MiB"),
]

if __name__ == "__main__":
    sys.exit(main())
