"""Benchmark: how far float32 rounding of sample coordinates alone moves the composite's gradients.

Renders the paper-size MPI (``kernels.py``'s camera, ``--planes`` of its 192 planes) into the
other camera and compares alpha/values gradients of (a) the torch twin as it is (homography
applied as one matmul), (b) the same twin with the homography applied as multiply-adds, the way
the kernels write it, and (c) the Taichi kernel. (a) and (b) are the same maths; they differ
only in how the products round, by an ulp of the coordinate on a fraction of the samples. Their
gradient gap is the floor under any kernel-vs-twin tolerance on camera-ray gradients
(``kernels.scattered_rtol``).

Usage:
    python benchmarks/gradient_conditioning.py            # CPU, 8 planes, ~15 s
    python benchmarks/gradient_conditioning.py --device cuda --planes 192
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# isort: off
import nvos_kernels as K  # noqa: E402 - before torch, as in nvos

# isort: on
import torch  # noqa: E402
from _common import environment, write_json  # noqa: E402
from kernels import SIZES, camera_h  # noqa: E402

import nvos_kernels._torch.composite as composite_twin  # noqa: E402
import nvos_kernels._torch.march as march_twin  # noqa: E402


def multiply_add_coords(H: torch.Tensor, out_hw):
    """``sampling.plane_coords`` with ``h0·u + h1·v + h2`` per row instead of a matmul."""
    h, w = out_hw
    v, u = torch.meshgrid(
        torch.arange(h, dtype=H.dtype, device=H.device), torch.arange(w, dtype=H.dtype, device=H.device), indexing="ij"
    )
    p = [H[:, i, 0, None, None] * u + H[:, i, 1, None, None] * v + H[:, i, 2, None, None] for i in range(3)]
    front = p[2] > 0
    z = torch.where(front, p[2], torch.ones_like(p[2]))
    return p[0] / z, p[1] / z, front


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--planes", type=int, default=8)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)
    cfg = SIZES["paper"]
    (ih, iw), mg, d = cfg["image"], cfg["margin"], args.planes
    mh, mw = ih + 2 * mg, iw + 2 * mg
    g = torch.Generator(device=args.device).manual_seed(0)
    alpha = (torch.rand((d, mh, mw), generator=g, device=args.device) * 0.02).requires_grad_()
    values = torch.rand((3, d, mh, mw), generator=g, device=args.device).requires_grad_()
    H = camera_h(d, (ih, iw), mg, args.device)

    def gradients(backend):
        alpha.grad = values.grad = None
        image, opacity = K.composite(alpha, values, H, (ih, iw), backend=backend)
        (image.sum() + opacity.sum()).backward()
        return alpha.grad.clone(), values.grad.clone()

    x, y, _ = composite_twin.plane_coords(H, (ih, iw))
    x2, y2, _ = multiply_add_coords(H, (ih, iw))
    moved = float(((x != x2) | (y != y2)).float().mean())
    twin = gradients("torch")
    composite_twin.plane_coords = march_twin.plane_coords = multiply_add_coords  # values' and alpha's samples
    twin_madd = gradients("torch")
    taichi = gradients("taichi")
    env = environment(args.device)
    print(f"# MPI {d}×{mh}×{mw} into camera {ih}×{iw}, device {env['device']}")
    print(
        f"coordinates that differ between matmul and multiply-add: {100 * moved:.3f} % "
        f"(max |Δx| {float((x - x2).abs().max()):.3g} px)"
    )
    rows = []
    for name, i in (("alpha", 0), ("values", 1)):
        row = {
            "gradient": name,
            "max_abs": float(twin[i].abs().max()),
            "twin_vs_twin_madd": float((twin[i] - twin_madd[i]).abs().max()),
            "taichi_vs_twin": float((taichi[i] - twin[i]).abs().max()),
            "taichi_vs_twin_madd": float((taichi[i] - twin_madd[i]).abs().max()),
        }
        rows.append(row)
        print(
            f"d/d{name}: max|g| {row['max_abs']:.3g}; max|Δ| twin vs twin (multiply-add) "
            f"{row['twin_vs_twin_madd']:.3g}, Taichi vs twin {row['taichi_vs_twin']:.3g}, "
            f"Taichi vs twin (multiply-add) {row['taichi_vs_twin_madd']:.3g}"
        )
    if args.json:
        write_json(
            args.json,
            {"benchmark": "gradient_conditioning", "planes": d, "coords_moved": moved, **env, "results": rows},
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
