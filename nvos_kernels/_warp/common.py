"""Warp helpers shared by the kernel families: launching on torch tensors, homography taps.

Sampling follows the torch twin's ``nvos_kernels._torch.sampling`` operation for operation,
exactly as the Taichi helpers (``nvos_kernels._taichi.common``) do:

- ``p = H @ (u, v, 1)``; behind the camera (``p2 <= 0``) the sample is invalid.
- ``(x, y) = (p0/p2, p1/p2)`` clamped to ``[-2, W+1] × [-2, H+1]`` before ``floor`` (so the
  integer maths cannot overflow), bilinear taps in the order (y0,x0), (y0,x1), (y1,x0),
  (y1,x1); a tap outside the image weighs zero; the sample is valid when
  ``0 <= x <= W-1`` and ``0 <= y <= H-1`` and zero (all four weights zero) otherwise.

The ``wp.func`` helpers and the kernels are generic (``typing.Any`` arrays); each kernel module
declares one overload per float type (float32, float64) with :func:`overloads`, so one source
gives both and nothing is compiled per call.

Interop: tensors are wrapped with ``wp.from_torch`` (zero copy) and, on CUDA, kernels are
launched on torch's current stream, so they order with the surrounding torch work without any
synchronisation.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from .._backend import BackendError, homography_or_identity, warp_init  # noqa: F401 - for the kernel modules

#: Composite stops marching a ray once its transmittance falls below this (as the Taichi backend).
T_STOP = 1e-6

WP_FLOAT = {torch.float32: wp.float32, torch.float64: wp.float64}

# Hand-written adjoints only (composite's backward is its own kernel): no adjoint code to compile.
wp.set_module_options({"enable_backward": False})


def init(device: torch.device) -> None:
    """Initialise Warp (once per process) for work on ``device``."""
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"the Warp backend runs on cpu and cuda tensors, got {device}")
    if not getattr(init, "_logged", False):
        if hasattr(wp, "LOG_WARNING"):  # recent Warp: no "module loaded" lines on first use
            wp.config.log_level = wp.LOG_WARNING
        init._logged = True
    warp_init()
    if device.type == "cpu" and not wp.is_cpu_available():
        raise BackendError(
            "Warp's CPU backend is not available here (its CPU compiler library, warp-clang, did not load); "
            "use backend='taichi' or 'torch' for CPU tensors"
        )
    if device.type == "cuda" and not wp.is_cuda_available():
        raise BackendError("Warp sees no CUDA device here; use backend='taichi' or 'torch' for CUDA tensors")


def array(t: torch.Tensor) -> wp.array:
    """Zero-copy Warp view of a contiguous tensor (bool is viewed as uint8)."""
    if t.dtype == torch.bool:
        t = t.view(torch.uint8)
    return wp.from_torch(t, requires_grad=False)


def launch(kernel, dim: tuple[int, ...], inputs: list, device: torch.device) -> None:
    """Launch ``kernel`` over ``dim`` on ``device``; tensors in ``inputs`` are wrapped zero copy.

    On CUDA the launch goes on torch's current stream. Nothing is launched for an empty ``dim``.
    """
    if any(n == 0 for n in dim):
        return
    args = [array(x) if isinstance(x, torch.Tensor) else x for x in inputs]
    if device.type == "cuda":
        stream = _stream(torch.cuda.current_stream(device))
        wp.launch(kernel, dim=dim, inputs=args, device=stream.device, stream=stream)
    else:
        wp.launch(kernel, dim=dim, inputs=args, device="cpu")


_streams: dict[int, wp.Stream] = {}


def _stream(torch_stream: torch.cuda.Stream) -> wp.Stream:
    """The Warp stream on ``torch_stream``, made once per CUDA stream (registering one per launch
    would add a driver call to every launch)."""
    key = torch_stream.cuda_stream
    if key not in _streams:
        _streams[key] = wp.stream_from_torch(torch_stream)
    return _streams[key]


def overloads(kernel, **arrays) -> None:
    """Declare ``kernel``'s float32 and float64 overloads.

    ``arrays`` maps each generic argument to its array constructor and rank, e.g.
    ``alpha=3`` for ``wp.array3d`` (every generic argument shares the one float type).
    """
    for dt in (wp.float32, wp.float64):
        wp.overload(kernel, {name: wp.array(dtype=dt, ndim=ndim) for name, ndim in arrays.items()})


@wp.func
def taps(H: wp.array3d(dtype=Any), d: int, u: int, v: int, hs: int, ws: int):
    """Bilinear taps of output pixel (column u, row v) through homography ``H[d]``.

    Returns:
        ``ix = (x0, x1, y0, y1)`` clamped into the image (safe to read), the four weights in tap
        order (zero outside the image and for invalid samples), and ``valid``.
    """
    one = H.dtype(1.0)
    fu = H.dtype(u)
    fv = H.dtype(v)
    p0 = H[d, 0, 0] * fu + H[d, 0, 1] * fv + H[d, 0, 2]
    p1 = H[d, 1, 0] * fu + H[d, 1, 1] * fv + H[d, 1, 2]
    p2 = H[d, 2, 0] * fu + H[d, 2, 1] * fv + H[d, 2, 2]
    front = p2 > H.dtype(0.0)
    z = wp.where(front, p2, one)
    x = p0 / z
    y = p1 / z
    wmax = H.dtype(ws - 1)
    hmax = H.dtype(hs - 1)
    valid = front and x >= H.dtype(0.0) and x <= wmax and y >= H.dtype(0.0) and y <= hmax
    lo = H.dtype(-2.0)
    x = wp.where(front, wp.clamp(x, lo, H.dtype(ws + 1)), lo)
    y = wp.where(front, wp.clamp(y, lo, H.dtype(hs + 1)), lo)
    fx0 = wp.floor(x)
    fy0 = wp.floor(y)
    fx = x - fx0
    fy = y - fy0
    x0 = int(fx0)
    y0 = int(fy0)
    inx0 = x0 >= 0 and x0 < ws
    inx1 = x0 + 1 >= 0 and x0 + 1 < ws
    iny0 = y0 >= 0 and y0 < hs
    iny1 = y0 + 1 >= 0 and y0 + 1 < hs
    wx0 = one - fx
    wy0 = one - fy
    # weight * inside, then * valid: the twin's exact operations (multiplying by 0 or 1).
    ok = H.dtype(wp.where(valid, 1.0, 0.0))
    w = wp.vector(
        wx0 * wy0 * H.dtype(wp.where(inx0 and iny0, 1.0, 0.0)) * ok,
        fx * wy0 * H.dtype(wp.where(inx1 and iny0, 1.0, 0.0)) * ok,
        wx0 * fy * H.dtype(wp.where(inx0 and iny1, 1.0, 0.0)) * ok,
        fx * fy * H.dtype(wp.where(inx1 and iny1, 1.0, 0.0)) * ok,
    )
    ix = wp.vec4i(
        wp.clamp(x0, 0, ws - 1), wp.clamp(x0 + 1, 0, ws - 1), wp.clamp(y0, 0, hs - 1), wp.clamp(y0 + 1, 0, hs - 1)
    )
    return ix, w, valid


@wp.func
def bilerp3(img: wp.array3d(dtype=Any), k: int, ix: wp.vec4i, w: Any):
    """Sample ``img[k]`` of a (K, H, W) array at the taps from :func:`taps`."""
    s = w[0] * img[k, ix[2], ix[0]]
    s += w[1] * img[k, ix[2], ix[1]]
    s += w[2] * img[k, ix[3], ix[0]]
    s += w[3] * img[k, ix[3], ix[1]]
    return s


@wp.func
def bilerp4(img: wp.array4d(dtype=Any), i: int, j: int, ix: wp.vec4i, w: Any):
    """Sample ``img[i, j]`` of a (I, J, H, W) array at the taps from :func:`taps`."""
    s = w[0] * img[i, j, ix[2], ix[0]]
    s += w[1] * img[i, j, ix[2], ix[1]]
    s += w[2] * img[i, j, ix[3], ix[0]]
    s += w[3] * img[i, j, ix[3], ix[1]]
    return s


@wp.func
def scatter3(img: wp.array3d(dtype=Any), k: int, ix: wp.vec4i, w: Any, g: Any):
    """Adjoint of :func:`bilerp3`: atomically add ``w * g`` to the four taps of ``img[k]``."""
    zero = img.dtype(0.0)
    if w[0] != zero:
        wp.atomic_add(img, k, ix[2], ix[0], w[0] * g)
    if w[1] != zero:
        wp.atomic_add(img, k, ix[2], ix[1], w[1] * g)
    if w[2] != zero:
        wp.atomic_add(img, k, ix[3], ix[0], w[2] * g)
    if w[3] != zero:
        wp.atomic_add(img, k, ix[3], ix[1], w[3] * g)


@wp.func
def scatter4(img: wp.array4d(dtype=Any), i: int, j: int, ix: wp.vec4i, w: Any, g: Any):
    """Adjoint of :func:`bilerp4`: atomically add ``w * g`` to the four taps of ``img[i, j]``."""
    zero = img.dtype(0.0)
    if w[0] != zero:
        wp.atomic_add(img, i, j, ix[2], ix[0], w[0] * g)
    if w[1] != zero:
        wp.atomic_add(img, i, j, ix[2], ix[1], w[1] * g)
    if w[2] != zero:
        wp.atomic_add(img, i, j, ix[3], ix[0], w[2] * g)
    if w[3] != zero:
        wp.atomic_add(img, i, j, ix[3], ix[1], w[3] * g)


@wp.func
def sample3(img: wp.array3d(dtype=Any), H: wp.array3d(dtype=Any), use_h: int, d: int, v: int, u: int):
    """Plane ``d`` of ``img`` on ray (v, u): the voxel itself, or a bilinear sample through ``H[d]``."""
    s = img.dtype(0.0)
    if use_h != 0:
        ix, w, ok = taps(H, d, u, v, img.shape[1], img.shape[2])
        s = bilerp3(img, d, ix, w)
    else:  # explicit branches: the camera's rays may lie outside alpha's (H, W)
        s = img[d, v, u]
    return s
