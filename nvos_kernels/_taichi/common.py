"""Taichi helpers shared by the kernel families: plane homographies and bilinear taps.

Everything here follows the torch twin's ``nvos_kernels._torch.sampling`` operation for
operation (same clamps, same tap order), so results agree to rounding:

- ``p = H @ (u, v, 1)``; behind the camera (``p2 <= 0``) the sample is invalid.
- ``(x, y) = (p0/p2, p1/p2)`` clamped to ``[-2, W+1] × [-2, H+1]`` before ``floor`` (so the
  integer maths cannot overflow), bilinear taps in the order (y0,x0), (y0,x1), (y1,x0),
  (y1,x1); a tap outside the image weighs zero; the sample is valid when
  ``0 <= x <= W-1`` and ``0 <= y <= H-1`` and zero (all four weights zero) otherwise.

The ``ti.func`` helpers are dtype-generic: they take the float type of their arguments, so
one kernel factory per dtype (``functools.cache`` over a ``ti`` dtype) gives float32 and
float64 kernels from one source.
"""

import functools

import taichi as ti
import torch

from .._backend import dummy_h, homography_or_identity, taichi_arch, taichi_init  # noqa: F401 - for the kernels

#: Composite stops marching a ray once its transmittance falls below this.
T_STOP = 1e-6

TI_DTYPE = {torch.float32: ti.f32, torch.float64: ti.f64}

#: Adjacent rays one CPU thread marches together where rays run along the plane axis: their
#: loads and products are contiguous, so LLVM vectorises them (on the 2-core VM CPU at the small
#: benchmark size the transmittance kernel alone took 0.64 ms against 1.26 ms with one ray per
#: thread; 8 or 32 lanes were no better than 16, and a row-at-a-time layout, planes outer, was
#: 1.7× slower). A GPU thread takes ``GPU_LANES``: 2 or 4 rays per thread lowered the H100's
#: transmittance to 70 % and 44 % of the copy bandwidth, the composite unchanged (swept by
#: ``benchmarks/kernel_tuning.py``; ``benchmarks/RESULTS.md ## kernels``).
CPU_LANES = 16
GPU_LANES = 1


def lanes(use_h: bool) -> int:
    """Rays per thread, read at compile time: ``CPU_LANES`` or ``GPU_LANES`` for reference rays, else 1."""
    if use_h:
        return 1
    return CPU_LANES if taichi_arch() == "cpu" else GPU_LANES


def ragged(width: int, use_h: bool) -> bool:
    """Whether ``width`` rays leave columns over after whole groups of :func:`lanes`.

    Kernels compile their one-by-one loop for those columns only then, as a template argument:
    on the CPU every top-level loop is a dispatch to Taichi's thread pool (~0.1 ms on the 2-core
    VM, waking its sleeping workers), even when its range is empty.
    """
    return width % lanes(use_h) != 0


def init(device: torch.device):
    """Initialise Taichi for ``device`` (once per process) and return the ``taichi`` module."""
    return taichi_init(device)


def ti_dtype(t: torch.Tensor):
    """The Taichi float type of a float32/float64 tensor."""
    return TI_DTYPE[t.dtype]


def cached_per_dtype(factory):
    """``factory(dt)`` builds kernels for one Taichi float type; build each once per process."""
    return functools.cache(factory)


@ti.func
def load_h(H: ti.template(), d):
    """Homography ``d`` of a (D, 3, 3) array as a 3×3 matrix."""
    return ti.Matrix(
        [
            [H[d, 0, 0], H[d, 0, 1], H[d, 0, 2]],
            [H[d, 1, 0], H[d, 1, 1], H[d, 1, 2]],
            [H[d, 2, 0], H[d, 2, 1], H[d, 2, 2]],
        ]
    )


@ti.func
def load_h4(H: ti.template(), m, d):
    """Homography ``(m, d)`` of a (M, D, 3, 3) array as a 3×3 matrix."""
    return ti.Matrix(
        [
            [H[m, d, 0, 0], H[m, d, 0, 1], H[m, d, 0, 2]],
            [H[m, d, 1, 0], H[m, d, 1, 1], H[m, d, 1, 2]],
            [H[m, d, 2, 0], H[m, d, 2, 1], H[m, d, 2, 2]],
        ]
    )


@ti.func
def taps(h, u, v, hs: ti.i32, ws: ti.i32):
    """Bilinear taps of output pixel (column u, row v) through homography ``h``.

    Returns:
        ix (x0, x1) and iy (y0, y1) clamped into the image (safe to read), the four weights
        ``w`` in tap order (zero outside the image and for invalid samples), and ``valid``.
    """
    p0 = h[0, 0] * u + h[0, 1] * v + h[0, 2]
    p1 = h[1, 0] * u + h[1, 1] * v + h[1, 2]
    p2 = h[2, 0] * u + h[2, 1] * v + h[2, 2]
    front = p2 > 0
    z = ti.select(front, p2, 1)
    x = p0 / z
    y = p1 / z
    valid = front and x >= 0 and x <= ws - 1 and y >= 0 and y <= hs - 1
    x = ti.select(front, ti.math.clamp(x, -2, ws + 1), -2)
    y = ti.select(front, ti.math.clamp(y, -2, hs + 1), -2)
    fx0 = ti.floor(x)
    fy0 = ti.floor(y)
    fx = x - fx0
    fy = y - fy0
    x0 = ti.cast(fx0, ti.i32)
    y0 = ti.cast(fy0, ti.i32)
    inx0 = x0 >= 0 and x0 < ws
    inx1 = x0 + 1 >= 0 and x0 + 1 < ws
    iny0 = y0 >= 0 and y0 < hs
    iny1 = y0 + 1 >= 0 and y0 + 1 < hs
    wx0 = 1 - fx
    wy0 = 1 - fy
    # weight * inside, then * valid: the twin's exact operations (multiplying by 0 or 1).
    w = (
        ti.Vector(
            [
                wx0 * wy0 * (inx0 and iny0),
                fx * wy0 * (inx1 and iny0),
                wx0 * fy * (inx0 and iny1),
                fx * fy * (inx1 and iny1),
            ]
        )
        * valid
    )
    ix = ti.Vector([ti.math.clamp(x0, 0, ws - 1), ti.math.clamp(x0 + 1, 0, ws - 1)])
    iy = ti.Vector([ti.math.clamp(y0, 0, hs - 1), ti.math.clamp(y0 + 1, 0, hs - 1)])
    return ix, iy, w, valid


@ti.func
def bilerp3(img: ti.template(), k, ix, iy, w):
    """Sample ``img[k]`` of a (K, H, W) array at the taps from :func:`taps`."""
    s = w[0] * img[k, iy[0], ix[0]]
    s += w[1] * img[k, iy[0], ix[1]]
    s += w[2] * img[k, iy[1], ix[0]]
    s += w[3] * img[k, iy[1], ix[1]]
    return s


@ti.func
def bilerp4(img: ti.template(), i, j, ix, iy, w):
    """Sample ``img[i, j]`` of a (I, J, H, W) array at the taps from :func:`taps`."""
    s = w[0] * img[i, j, iy[0], ix[0]]
    s += w[1] * img[i, j, iy[0], ix[1]]
    s += w[2] * img[i, j, iy[1], ix[0]]
    s += w[3] * img[i, j, iy[1], ix[1]]
    return s


@ti.func
def scatter3(img: ti.template(), k, ix, iy, w, g):
    """Adjoint of :func:`bilerp3`: atomically add ``w * g`` to the four taps of ``img[k]``."""
    if w[0] != 0:
        img[k, iy[0], ix[0]] += w[0] * g
    if w[1] != 0:
        img[k, iy[0], ix[1]] += w[1] * g
    if w[2] != 0:
        img[k, iy[1], ix[0]] += w[2] * g
    if w[3] != 0:
        img[k, iy[1], ix[1]] += w[3] * g


@ti.func
def scatter4(img: ti.template(), i, j, ix, iy, w, g):
    """Adjoint of :func:`bilerp4`: atomically add ``w * g`` to the four taps of ``img[i, j]``."""
    if w[0] != 0:
        img[i, j, iy[0], ix[0]] += w[0] * g
    if w[1] != 0:
        img[i, j, iy[0], ix[1]] += w[1] * g
    if w[2] != 0:
        img[i, j, iy[1], ix[0]] += w[2] * g
    if w[3] != 0:
        img[i, j, iy[1], ix[1]] += w[3] * g
