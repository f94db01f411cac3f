"""Warp composite family: front-to-back over-compositing with early termination.

Same signature and results as :mod:`nvos_kernels._torch.composite`, within
``T_STOP · max|values|``: a ray stops once its transmittance falls below
:data:`.common.T_STOP` (1e-6, as the Taichi backend), so the planes behind contribute nothing.

Forward: one thread per output pixel and block of ``CB`` channels marches the planes, the
channel sums held in registers. Backward (a Warp kernel behind the module-level
:class:`CompositeFunction`, the maths of ``nvos_kernels._taichi.composite``): one thread per
pixel recomputes the transmittance front to back (keeping ``T_d`` in a (D, H, W) scratch), then
walks back to front with the suffix

    S_d = Σ_{k>d} Π_{d<j<k} (1 − α_j) α_k (g·v_k),   S_{d−1} = α_d (g·v_d) + (1 − α_d) S_d,

    dL/dα_d = T_d (g·v_d − S_d),   dL/dv_d = T_d α_d g

(``g·v`` includes the opacity gradient as a channel of ones). No division by ``1 − α_d``, so
fully opaque planes are exact; the backward also covers the planes just behind the stopping
point (until their own transmittance, counted from there, falls below ``T_STOP``). With
homographies the sample gradients are scattered to the four bilinear taps with atomic adds.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from .. import _autograd
from . import common
from .common import T_STOP, bilerp3, bilerp4, scatter3, scatter4, taps

#: Channels per thread in the forward pass (accumulators held in registers).
CB = wp.constant(4)
_T_STOP = wp.constant(T_STOP)

wp.set_module_options({"enable_backward": False})


@wp.func
def plane_taps(H: wp.array3d(dtype=Any), use_h: int, d: int, v: int, u: int, hs: int, ws: int):
    """Taps of plane ``d`` on ray (v, u); unused (zero weights) without a homography."""
    ix = wp.vec4i(u, u, v, v)
    w = wp.vector(H.dtype(0.0), H.dtype(0.0), H.dtype(0.0), H.dtype(0.0))
    if use_h != 0:
        ix, w, ok = taps(H, d, u, v, hs, ws)
    return ix, w


@wp.func
def alpha_at(alpha: wp.array3d(dtype=Any), use_h: int, d: int, v: int, u: int, ix: wp.vec4i, w: Any):
    """Alpha of plane ``d`` on ray (v, u): the voxel, or the sample at taps (ix, w)."""
    a = alpha.dtype(0.0)
    if use_h != 0:
        a = bilerp3(alpha, d, ix, w)
    else:
        a = alpha[d, v, u]
    return a


@wp.func
def value_at(values: wp.array4d(dtype=Any), use_h: int, c: int, d: int, v: int, u: int, ix: wp.vec4i, w: Any):
    """Channel ``c`` of plane ``d`` on ray (v, u), as :func:`alpha_at`."""
    x = values.dtype(0.0)
    if use_h != 0:
        x = bilerp4(values, c, d, ix, w)
    else:
        x = values[c, d, v, u]
    return x


@wp.kernel
def _forward(
    alpha: wp.array3d(dtype=Any),
    values: wp.array4d(dtype=Any),
    H: wp.array3d(dtype=Any),
    use_h: int,
    image: wp.array3d(dtype=Any),
    opacity: wp.array2d(dtype=Any),
):
    b, v, u = wp.tid()
    planes = alpha.shape[0]
    hs = alpha.shape[1]
    ws = alpha.shape[2]
    channels = values.shape[0]
    one = alpha.dtype(1.0)
    acc = wp.vector(length=CB, dtype=alpha.dtype)
    op = alpha.dtype(0.0)
    t = one
    for d in range(planes):
        ix, w = plane_taps(H, use_h, d, v, u, hs, ws)
        a = alpha_at(alpha, use_h, d, v, u, ix, w)
        weight = t * a
        for k in range(CB):
            c = b * CB + k
            if c < channels:
                acc[k] += weight * value_at(values, use_h, c, d, v, u, ix, w)
        op += weight
        t *= one - a
        if t < alpha.dtype(_T_STOP):
            break
    for k in range(CB):
        c = b * CB + k
        if c < channels:
            image[c, v, u] = acc[k]
    if b == 0:
        opacity[v, u] = op


@wp.kernel
def _backward(
    alpha: wp.array3d(dtype=Any),
    values: wp.array4d(dtype=Any),
    H: wp.array3d(dtype=Any),
    use_h: int,
    g_image: wp.array3d(dtype=Any),
    g_opacity: wp.array2d(dtype=Any),
    t_scratch: wp.array3d(dtype=Any),
    g_alpha: wp.array3d(dtype=Any),
    g_values: wp.array4d(dtype=Any),
):
    v, u = wp.tid()
    planes = alpha.shape[0]
    hs = alpha.shape[1]
    ws = alpha.shape[2]
    channels = values.shape[0]
    one = alpha.dtype(1.0)
    t_stop = alpha.dtype(_T_STOP)
    # Front to back: T_d, and the last plane whose gradient is not negligible.
    t = one
    behind = one  # transmittance counted from the forward's stopping plane
    stopped = bool(False)  # noqa: UP018 - Warp needs a dynamic variable to mutate in a loop
    last = int(planes - 1)
    for d in range(planes):
        ix, w = plane_taps(H, use_h, d, v, u, hs, ws)
        a = alpha_at(alpha, use_h, d, v, u, ix, w)
        t_scratch[d, v, u] = t
        t *= one - a
        if stopped:
            behind *= one - a
            if behind < t_stop:
                last = d
                break
        elif t < t_stop:
            stopped = True
    # Back to front with the suffix sum S_d (no division by 1 - alpha).
    s = alpha.dtype(0.0)
    for i in range(last + 1):
        d = last - i
        ix, w = plane_taps(H, use_h, d, v, u, hs, ws)
        a = alpha_at(alpha, use_h, d, v, u, ix, w)
        td = t_scratch[d, v, u]
        gv = g_opacity[v, u]
        for c in range(channels):
            gv += g_image[c, v, u] * value_at(values, use_h, c, d, v, u, ix, w)
        ga = td * (gv - s)
        weight = td * a
        if use_h != 0:
            scatter3(g_alpha, d, ix, w, ga)
            for c in range(channels):
                scatter4(g_values, c, d, ix, w, weight * g_image[c, v, u])
        else:
            g_alpha[d, v, u] = ga
            for c in range(channels):
                g_values[c, d, v, u] = weight * g_image[c, v, u]
        s = a * gv + (one - a) * s


common.overloads(_forward, alpha=3, values=4, H=3, image=3, opacity=2)
common.overloads(_backward, alpha=3, values=4, H=3, g_image=3, g_opacity=2, t_scratch=3, g_alpha=3, g_values=4)


def _composite(alpha, values, H, out_hw):
    c = values.shape[0]
    image = alpha.new_empty((c, *out_hw))  # the kernel writes every pixel: no fill pass
    opacity = alpha.new_empty(tuple(out_hw))
    H_k, use_h = common.homography_or_identity(alpha, H)
    blocks = max((c + CB - 1) // CB, 1)
    common.launch(_forward, (blocks, *out_hw), [alpha, values, H_k, int(use_h), image, opacity], alpha.device)
    return image, opacity


def _composite_backward(alpha, values, H, out_hw, g_image, g_opacity):
    g_alpha = torch.zeros_like(alpha)  # the walk stops at each ray's last plane; camera rays scatter-add
    g_values = torch.zeros_like(values)
    H_k, use_h = common.homography_or_identity(alpha, H)
    t_scratch = alpha.new_empty((alpha.shape[0], *out_hw))
    common.launch(
        _backward,
        out_hw,
        [alpha, values, H_k, int(use_h), g_image, g_opacity, t_scratch, g_alpha, g_values],
        alpha.device,
    )
    return g_alpha, g_values


CompositeFunction, composite = _autograd.differentiable_composite("Warp", common.init, _composite, _composite_backward)
