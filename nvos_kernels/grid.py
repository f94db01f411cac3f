"""Ray marching through a dense world-space voxel grid: transmittance, surfaces, compositing.

The grid volume (Plenoxels / DVGO style) beside the MPI: per-voxel density σ and values on an
axis-aligned box, sampled at fixed steps along arbitrary rays.

Convention:
    ``density`` is (X, Y, Z), ``values`` (C, X, Y, Z): index ``[i, j, k]`` runs along world x,
    y, z. The grid fills the box ``lo .. hi`` (world coordinates); voxel ``i`` is *centred* at
    ``lo + (i + 0.5) · (hi − lo) / n`` on each axis (``n`` voxels along it), so the box's faces
    lie half a voxel outside the outermost centres. Sampling is trilinear between voxel
    centres; in the outer half voxels the edge voxels' values hold (clamped), and outside the
    closed box everything is zero. σ is non-negative, in world units⁻¹ (not checked).

    Ray ``n`` starts at ``origins[n]`` and runs along ``directions[n]``, which need not be unit:
    they are normalised, so ``t``, ``near``, ``far``, ``step`` and every depth returned are world
    distances along the ray (the point of depth ``t`` is ``origin + t · direction / |direction|``;
    not a camera's z). Samples sit at ``t_k = near + (k + 0.5) · step`` for ``k = 0, 1, …`` while
    ``t_k < far`` (none when ``near >= far``), with

        ``α_k = 1 − exp(−σ(x_k) · step)``, ``T_0 = 1``, ``T_{k+1} = T_k (1 − α_k)``, ``w_k = T_k α_k``.

    Rays need not meet the box, and may start inside it. Only samples inside the box are
    visited (the others are exactly zero). The fast backends stop a ray once ``T < 1e-6`` (and,
    in :func:`grid_march`, below ``gamma``), which changes results by less than ``1e-6 ·
    max|values|``.

Empty-space skipping: :func:`grid_occupancy` marks blocks of ``block³`` voxels; a sample is
*skipped* (α = 0, nothing read) when the block of its lower trilinear tap is empty. A block is
empty when no voxel its samples can read (its own and the next voxel along each axis) has
density above ``threshold``, so with ``threshold = 0`` skipping changes nothing, and otherwise a
ray's skipped optical depth is at most ``τ = threshold · step · (samples skipped)``: its
transmittance rises by at most ``1 − e^{−τ}`` and the composite moves by at most
``2 max|values| (1 − e^{−τ})``. Sample positions never change. Skipped samples are not part of
the computation: they add nothing to the gradients (with ``threshold = 0`` the density
gradients of an empty block's voxels are then zero where the unskipped composite's are not).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from . import _validate as check
from ._backend import dispatch, in_channel_groups


class GridMarch(NamedTuple):
    """Result of :func:`grid_march`, one entry per ray (all (N,), the density's dtype).

    Attributes:
        transmittance: ``T_K``, what is left after the last sample.
        opacity: ``Σ_k w_k`` (``= 1 − T_K`` up to rounding).
        max_weight_depth: ``t_k`` of the sample of largest weight ``w_k = T_k α_k`` (the first
            such sample on ties; ``inf`` where every weight is 0). nvos's default lift rule: a
            stroke's pixel goes to this sample.
        max_weight: that weight (0 where none).
        first_depth: ``t_k`` of the first sample after which ``T_{k+1} < gamma`` (the paper's
            lift rule, γ = 0.01); ``inf`` where the ray never gets that opaque.
    """

    transmittance: torch.Tensor
    opacity: torch.Tensor
    max_weight_depth: torch.Tensor
    max_weight: torch.Tensor
    first_depth: torch.Tensor


class GridOccupancy(NamedTuple):
    """Which blocks of a grid may hold density, from :func:`grid_occupancy`.

    Attributes:
        occupied: (⌈X/block⌉, ⌈Y/block⌉, ⌈Z/block⌉) bool, on the density's device.
        block: voxels per block edge.
        threshold: the density a voxel had to exceed to make its blocks occupied.
    """

    occupied: torch.Tensor
    block: int
    threshold: float


def grid_occupancy(density: torch.Tensor, threshold: float = 0.0, block: int = 8) -> GridOccupancy:
    """Coarse occupancy of a density grid, for empty-space skipping in :func:`grid_march` and
    :func:`grid_composite`.

    ``occupied[b] = max { density[v] : v ∈ [b·block, (b + 1)·block] on each axis } > threshold``

    (the block's voxels and the next one along each axis: a sample whose lower trilinear tap lies
    in block ``b`` reads only those). A few whole-grid torch ops (max pooling) on any device; no
    backend.

    Args:
        density: (X, Y, Z) non-negative density.
        threshold: non-negative; 0 skips only where the density is exactly zero.
        block: voxels per block edge, >= 1.

    Returns:
        :class:`GridOccupancy`.

    Example:
        >>> d = torch.zeros(16, 8, 8); d[12, 3, 3] = 1.0
        >>> grid_occupancy(d, 0.0, 8).occupied.flatten().tolist()
        [False, True]
    """
    density = check.tensor("density", density, ndim=3, layout="(X, Y, Z)")
    if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"threshold must be a non-negative number, got {threshold!r}")
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ValueError(f"block must be an int >= 1, got {block!r}")
    blocks = [-(-n // block) for n in density.shape]
    if density.numel() == 0:
        return GridOccupancy(torch.zeros(blocks, dtype=torch.bool, device=density.device), block, float(threshold))
    # Pad each axis with zeros to blocks·block + 1 voxels: block b's window is then [b·block, (b+1)·block].
    pad = []
    for n, nb in zip(reversed(density.shape), reversed(blocks), strict=True):
        pad += [0, nb * block + 1 - n]
    padded = torch.nn.functional.pad(density.detach(), pad)
    peak = torch.nn.functional.max_pool3d(padded[None, None], kernel_size=block + 1, stride=block)[0, 0]
    return GridOccupancy(peak > threshold, block, float(threshold))


def _box(lo: object, hi: object) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    out = []
    for name, v in (("lo", lo), ("hi", hi)):
        try:
            xyz = tuple(float(c) for c in (v.tolist() if isinstance(v, torch.Tensor) else v))  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be 3 world coordinates (x, y, z), got {v!r}") from None
        if len(xyz) != 3 or not all(map(math.isfinite, xyz)):
            raise ValueError(f"{name} must be 3 finite world coordinates (x, y, z), got {xyz}")
        out.append(xyz)
    if not all(b > a for a, b in zip(*out, strict=True)):
        raise ValueError(f"hi must exceed lo on every axis, got lo={out[0]}, hi={out[1]}")
    return out[0], out[1]


def _per_ray(name: str, x: object, n: int, like: torch.Tensor) -> torch.Tensor:
    """A scalar or an (N,) tensor, as an (N,) tensor of ``like``'s dtype and device."""
    if isinstance(x, torch.Tensor):
        if x.ndim == 0:
            x = x.reshape(1)
        x = check.tensor(name, x, ndim=1, layout="(N,) or a scalar")
        check.same_device(**{name: x, "density": like})
        check.same_dtype(**{name: x, "density": like})
        if x.shape[0] == 1 and n != 1:
            return x.expand(n).contiguous()
        if x.shape[0] != n:
            raise ValueError(f"{name} must be (N,) with N={n} (one per ray) or a scalar, got {tuple(x.shape)}")
        return x
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"{name} must be a number or a torch.Tensor (N,), got {type(x).__name__}")
    return torch.full((n,), float(x), dtype=like.dtype, device=like.device)


def _rays(density, lo, hi, origins, directions, near, far, step, occupancy):
    """Validated arguments of a backend call (directions normalised)."""
    density = check.tensor("density", density, ndim=3, layout="(X, Y, Z)")
    lo, hi = _box(lo, hi)
    origins = check.tensor("origins", origins, ndim=2, layout="(N, 3)")
    if origins.shape[1] != 3:
        raise ValueError(f"origins must be (N, 3), got shape {tuple(origins.shape)}")
    directions = check.tensor("directions", directions, ndim=2, layout="(N, 3)")
    if directions.shape != origins.shape:
        raise ValueError(
            f"directions must be (N, 3) like origins {tuple(origins.shape)}, got {tuple(directions.shape)}"
        )
    check.same_device(density=density, origins=origins, directions=directions)
    check.same_dtype(density=density, origins=origins, directions=directions)
    n = origins.shape[0]
    near = _per_ray("near", near, n, density)
    far = _per_ray("far", far, n, density)
    if isinstance(step, bool) or not isinstance(step, (int, float)) or not (math.isfinite(step) and step > 0):
        raise ValueError(f"step must be a positive number (world units), got {step!r}")
    if n:
        if not bool(torch.isfinite(origins).all()):
            raise ValueError("origins must be finite")
        if not bool(torch.isfinite(near).all()):
            raise ValueError("near must be finite")
        if bool(torch.isnan(far).any()):
            raise ValueError("far must not be NaN (+inf marches to the box's far side)")
        length = torch.linalg.vector_norm(directions, dim=1, keepdim=True)
        if not bool((torch.isfinite(length) & (length > 0)).all()):
            raise ValueError("directions must be finite and non-zero")
        directions = (directions / length).contiguous()
    return density, lo, hi, origins, directions, near, far, float(step), _occupancy(occupancy, density)


def _occupancy(occupancy: object, density: torch.Tensor) -> GridOccupancy | None:
    if occupancy is None:
        return None
    if not isinstance(occupancy, GridOccupancy):
        raise TypeError(f"occupancy must be a GridOccupancy from grid_occupancy(), got {type(occupancy).__name__}")
    want = tuple(-(-n // occupancy.block) for n in density.shape)
    occupied = occupancy.occupied
    if not isinstance(occupied, torch.Tensor) or occupied.dtype != torch.bool or tuple(occupied.shape) != want:
        got = tuple(occupied.shape) if isinstance(occupied, torch.Tensor) else type(occupied).__name__
        raise ValueError(
            f"occupancy.occupied must be bool {want} (density {tuple(density.shape)} in blocks of "
            f"{occupancy.block}), got {got}"
        )
    if occupied.device != density.device:
        raise ValueError(f"occupancy must be on density's device {density.device}, got {occupied.device}")
    return occupancy._replace(occupied=occupied.contiguous())


def _no_samples(density: torch.Tensor, origins: torch.Tensor) -> bool:
    """Nothing to march: no rays, or no voxels."""
    return origins.shape[0] == 0 or density.numel() == 0


def grid_march(
    density: torch.Tensor,
    lo,
    hi,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near,
    far,
    step: float,
    *,
    gamma: float = 0.01,
    occupancy: GridOccupancy | None = None,
    backend: str | None = None,
) -> GridMarch:
    """Transmittance, opacity and surface depths along rays through a density grid.

    ``T_K = Π_k (1 − α_k)``, ``opacity = Σ_k w_k``, the sample of largest ``w_k = T_k α_k``,
    and the first sample ``k`` with ``T_{k+1} < γ`` (conventions: the module docstring).

    Args:
        density: (X, Y, Z) non-negative density σ (world units⁻¹).
        lo, hi: the box's corners, 3 world coordinates each (a sequence or a (3,) tensor).
        origins: (N, 3) ray origins (world).
        directions: (N, 3) ray directions, any non-zero length (normalised here).
        near, far: (N,) or scalars: each ray samples ``near < t < far`` (``far`` may be +inf).
        step: distance between samples (world units), > 0.
        gamma: transmittance threshold of ``first_depth``, in (0, 1].
        occupancy: optional :func:`grid_occupancy` of ``density``: samples in empty blocks are skipped.

    Returns:
        :class:`GridMarch` of (N,) tensors.

    Example:
        >>> d = torch.full((2, 2, 2), 2.0)
        >>> r = grid_march(d, (0, 0, 0), (1, 1, 1), torch.tensor([[-1.0, 0.5, 0.5]]),
        ...                torch.tensor([[1.0, 0.0, 0.0]]), 0.0, 3.0, 0.25, backend="torch")
        >>> round(r.transmittance.item(), 4), r.max_weight_depth.item()  # exp(-2 · 1), the first sample inside
        (0.1353, 1.125)
    """
    if not 0 < float(gamma) <= 1:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    density, lo, hi, origins, directions, near, far, step, occupancy = _rays(
        density, lo, hi, origins, directions, near, far, step, occupancy
    )
    fn = dispatch("grid", "grid_march", backend, empty=_no_samples(density, origins))
    return GridMarch(*fn(density, lo, hi, origins, directions, near, far, step, float(gamma), occupancy))


def channels_last(values: torch.Tensor) -> torch.Tensor:
    """The (C, X, Y, Z) ``values`` stored channels last: a view ``v.permute(3, 0, 1, 2)`` of a contiguous
    (X, Y, Z, C) copy ``v`` (``values`` itself when already so), the layout in which :func:`grid_composite` reads a
    sample's channels from the same cache lines. Elementwise torch ops and Adam keep the layout, as does the
    gradient autograd accumulates for a leaf made so.

    Example:
        >>> v = channels_last(torch.zeros(3, 4, 5, 6)); v.shape, v.stride()
        (torch.Size([3, 4, 5, 6]), (1, 90, 18, 3))
    """
    values = check.tensor("values", values, ndim=4, layout="(C, X, Y, Z)", channels_last_ok=True)
    if check.is_channels_last(values) or values.shape[0] <= 1:
        return values
    return values.permute(1, 2, 3, 0).contiguous().permute(3, 0, 1, 2)


def grid_composite(
    density: torch.Tensor,
    values: torch.Tensor,
    lo,
    hi,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near,
    far,
    step: float,
    *,
    occupancy: GridOccupancy | None = None,
    depths: bool = False,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite per-voxel values front to back along rays through a density grid.

    ``image[c, n] = Σ_k w_k values[c](x_k)``, ``opacity[n] = Σ_k w_k``, ``w_k = T_k α_k``
    (conventions: the module docstring). Differentiable with respect to ``density`` and
    ``values``; the gradient w.r.t. ``values`` is the splat (adjoint): ``∂L/∂values`` =
    ``Σ_{n,k} w_k (∂L/∂image[:, n]) ·`` the sample's trilinear weights on the voxels.

    With ``depths`` the image has two more rows after the values', ``Σ_k w_k t_k`` and
    ``Σ_k w_k t_k²`` (``t_k`` the sample's depth: its world distance along the ray): two channels
    whose value is the sample's depth, exact, differentiable with respect to ``density``, with
    nothing read or scattered for them (a ray's weighted depth and its spread, ``Σ w t² − (Σ w t)²
    / Σ w``, at the cost of the opacity).

    Args:
        density: (X, Y, Z) non-negative density σ (world units⁻¹).
        values: (C, X, Y, Z) per-voxel values (colour, mask, features). Stored channels last (a view
            ``v.permute(3, 0, 1, 2)`` of a contiguous (X, Y, Z, C) ``v``) they are read as they lie, and the
            Taichi kernels read a sample's channels from the same cache lines (forward + backward with 12
            channels: 1.27× faster on a 2-core CPU, 1.22× on an H200, ``benchmarks/RESULTS.md``); their
            gradient then comes in the same layout. Any other layout is made contiguous.
        lo, hi, origins, directions, near, far, step, occupancy: as in :func:`grid_march`.

    Returns:
        image: (C, N), with ``depths`` (C + 2, N); opacity: (N,).

    Example:
        >>> d = torch.full((2, 2, 2), 2.0); v = torch.ones(1, 2, 2, 2)
        >>> image, opacity = grid_composite(d, v, (0, 0, 0), (1, 1, 1), torch.tensor([[-1.0, 0.5, 0.5]]),
        ...                                 torch.tensor([[1.0, 0.0, 0.0]]), 0.0, 3.0, 0.25, backend="torch")
        >>> round(opacity.item(), 4), round(image.item(), 4)  # 1 - exp(-2 · 1)
        (0.8647, 0.8647)
    """
    values = check.tensor("values", values, ndim=4, layout="(C, X, Y, Z)", channels_last_ok=True)
    density, lo, hi, origins, directions, near, far, step, occupancy = _rays(
        density, lo, hi, origins, directions, near, far, step, occupancy
    )
    if tuple(values.shape[1:]) != tuple(density.shape):
        want = ", ".join(map(str, density.shape))
        raise ValueError(f"values must be (C, {want}) to match density, got {tuple(values.shape)}")
    check.same_device(density=density, values=values)
    check.same_dtype(density=density, values=values)
    if not isinstance(depths, bool):
        raise ValueError(f"depths must be True or False, got {depths!r}")
    fn = dispatch("grid", "grid_composite", backend, empty=_no_samples(density, origins))
    if depths and len(check.channel_groups("values", values)) > 1:  # the depth rows once, after every group's
        image, opacity = in_channel_groups(fn, density, values, lo, hi, origins, directions, near, far, step,
                                           occupancy, False)
        rows, _ = fn(density, values[:0], lo, hi, origins, directions, near, far, step, occupancy, True)
        return torch.cat([image, rows]), opacity
    return in_channel_groups(fn, density, values, lo, hi, origins, directions, near, far, step, occupancy, depths)


def total_variation_grad(x: torch.Tensor, grad: torch.Tensor, weight: float, *, backend: str | None = None) -> None:
    """Add the gradient of ``weight · TV(x)`` to ``grad`` in place, without an autograd graph.

    ``TV(x) = Σ_a n_a² · mean huber(x_{i+1} − x_i)`` over the three spatial axes ``a`` (``n_a``
    voxels along it; the mean over every difference along that axis, every channel's; Huber with
    δ = 1): DVGO's ``total_variation_add_grad`` prior, the same at every grid resolution. Each
    element's gradient, a term only where that neighbour exists (``m_a`` the number of differences
    along ``a``):

        ``weight · Σ_a (n_a² / m_a) · (clamp(x_i − x_{i−1}, −1, 1) − clamp(x_{i+1} − x_i, −1, 1))``

    The fast backends write each element once from its six neighbours (no atomics, no
    temporaries); the torch twin takes a few whole-grid ops per axis.

    Args:
        x: (X, Y, Z) or (C, X, Y, Z) float32/float64, contiguous or stored channels last
            (:func:`channels_last`).
        grad: the same shape, dtype, device and memory layout (a leaf's ``.grad``: autograd keeps the
            leaf's layout).
        weight: non-negative.

    Example:
        >>> x = torch.tensor([[[0.0, 0.5, 3.0]]]); g = torch.zeros_like(x)
        >>> total_variation_grad(x, g, 1.0, backend="torch"); g.flatten().tolist()  # 3² / 2 · (−0.5, 0.5 − 1, 1)
        [-2.25, -2.25, 4.5]
    """
    if not isinstance(x, torch.Tensor) or x.ndim not in (3, 4):
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"x must be a tensor (X, Y, Z) or (C, X, Y, Z), got {got}")
    x = check.tensor("x", x, ndim=x.ndim, layout="(C, X, Y, Z)", channels_last_ok=True)
    if not isinstance(grad, torch.Tensor) or grad.shape != x.shape or grad.stride() != x.stride():
        raise ValueError(f"grad must be a tensor of x's shape {tuple(x.shape)} and layout (strides {x.stride()}), "
                         f"got {tuple(grad.shape) if isinstance(grad, torch.Tensor) else type(grad).__name__}"
                         + (f" with strides {grad.stride()}" if isinstance(grad, torch.Tensor) else ""))
    check.same_device(x=x, grad=grad)
    check.same_dtype(x=x, grad=grad)
    if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
        raise ValueError(f"weight must be a non-negative number, got {weight!r}")
    spatial = range(x.ndim - 3, x.ndim)
    scales = [0.0] * x.ndim  # per axis of x: n² / m, 0 for the channel axis and axes of one voxel
    for a in spatial:
        n = x.shape[a]
        if n > 1 and weight:
            scales[a] = weight * n * n / (x.numel() // n * (n - 1))
    if not any(scales):
        return
    order = sorted(range(x.ndim), key=lambda a: -x.stride(a))  # axes outermost first in memory
    x4, g4 = x.permute(order), grad.permute(order)
    scales = [scales[a] for a in order]
    if x4.ndim == 3:
        x4, g4, scales = x4.unsqueeze(-1), g4.unsqueeze(-1), [*scales, 0.0]
    fn = dispatch("grid", "total_variation_grad", backend)
    rows = check.MAX_KERNEL_ELEMENTS // x4[0].numel() - 2  # slabs of the outermost axis in the kernels' int32 reach
    if rows < 1:
        raise ValueError(f"x {tuple(x.shape)}: three slices of its outermost axis in memory hold "
                         f"{3 * x4[0].numel():,} elements, more than the kernels' int32 indices reach "
                         f"({check.MAX_KERNEL_ELEMENTS:,})")
    for first in range(0, x4.shape[0], rows):
        last = min(first + rows, x4.shape[0])
        lo, hi = max(first - 1, 0), min(last + 1, x4.shape[0])  # a halo row each side: the neighbours read
        fn(x4[lo:hi], g4[lo:hi], scales, first - lo, last - lo)


def grid_samples(
    density: torch.Tensor,
    lo,
    hi,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near,
    far,
    step: float,
    *,
    min_weight: float = 1e-5,
    occupancy: GridOccupancy | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The composite along rays as sparse entries: what :func:`grid_composite` sums, written out.

    One entry per (sample, trilinear tap) whose ``w_k · b`` (rendering weight × tap coefficient)
    exceeds ``min_weight``, so ``image[c, n] = Σ_{entries of ray n} weight · values[c].flat[voxel]``
    up to the dropped entries (a rendering operator built once per camera).

    Entries come ray-major (ray 0's first), each ray's front to back (by sample), a sample's taps in
    the order x, y, z, low then high along each (as the twin's ``taps``); every backend writes
    this order, but entries within rounding of ``min_weight`` may be kept by one and not another.
    The fast backends march each ray twice (count its entries, then write them at its offset in
    the exclusive prefix sum of the counts) and stop a ray once ``T ≤ min_weight``: no later entry
    can exceed it, so, unlike :func:`grid_composite`, the result has no early-termination error.

    Args:
        density, lo, hi, origins, directions, near, far, step, occupancy: as in :func:`grid_march`.
        min_weight: entries of at most this weight are left out (a number ≥ 0).

    Returns:
        ray (M,) int64, voxel (M,) int64 flat index into (X, Y, Z), weight (M,), depth (M,) ``t_k``
        of the entry's sample (the density's dtype).

    Example:
        >>> d = torch.full((2, 1, 1), 2.0)
        >>> ray, voxel, weight, depth = grid_samples(d, (0, 0, 0), (1, 1, 1), torch.tensor([[-1.0, 0.5, 0.5]]),
        ...                                          torch.tensor([[1.0, 0.0, 0.0]]), 0.0, 3.0, 0.5,
        ...                                          backend="torch")
        >>> voxel.tolist(), depth.tolist()  # samples at x = 0.25 (voxel 0) and 0.75 (voxel 1)
        ([0, 1], [1.25, 1.75])
    """
    if isinstance(min_weight, bool) or not isinstance(min_weight, (int, float)) or not (
        math.isfinite(min_weight) and min_weight >= 0
    ):
        raise ValueError(f"min_weight must be a finite number >= 0, got {min_weight!r}")
    density, lo, hi, origins, directions, near, far, step, occupancy = _rays(
        density, lo, hi, origins, directions, near, far, step, occupancy
    )
    fn = dispatch("grid", "grid_samples", backend, empty=_no_samples(density, origins))
    return fn(density, lo, hi, origins, directions, near, far, step, float(min_weight), occupancy)


__all__ = ["GridMarch", "GridOccupancy", "channels_last", "grid_composite", "grid_march", "grid_occupancy",
           "grid_samples", "total_variation_grad"]
