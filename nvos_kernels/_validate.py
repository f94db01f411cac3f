"""Argument checks shared by the public kernel functions.

Every public function validates before it dispatches: type, rank, shape, dtype, device.
Errors are ``ValueError`` / ``TypeError`` naming the argument and what it got.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)
#: The most elements one array of a kernel backend's call may hold: Taichi's and Warp's kernels index arrays by
#: int32, so an element past it is read out of bounds (on CUDA an illegal memory access; a grid fit with
#: spherical harmonics of degree 2 at 406×512×434 voxels holds 27 channels, 2.4G elements, and crashed so).
MAX_KERNEL_ELEMENTS = 2**31 - 1


def tensor(
    name: str,
    x: object,
    *,
    ndim: int,
    layout: str,
    dtypes: Sequence[torch.dtype] = FLOAT_DTYPES,
    channels_last_ok: bool = False,
) -> torch.Tensor:
    """Check ``x`` is a tensor of rank ``ndim`` and one of ``dtypes``; return it contiguous (with
    ``channels_last_ok``, a (C, ...) tensor stored channels last, :func:`is_channels_last`, is returned as it is).

    ``layout`` names the axes for the error message, e.g. ``"(D, H, W)"``.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {layout}, got {type(x).__name__}")
    if x.ndim != ndim:
        raise ValueError(f"{name} must be {layout}, got shape {tuple(x.shape)}")
    if x.dtype not in dtypes:
        names = ", ".join(str(d).replace("torch.", "") for d in dtypes)
        raise ValueError(f"{name} must have dtype in ({names}), got {str(x.dtype).replace('torch.', '')}")
    if channels_last_ok and is_channels_last(x):
        return x
    return x.contiguous()


def is_channels_last(x: torch.Tensor) -> bool:
    """Whether the (C, ...) tensor ``x`` lies in memory with each element's C channels side by side: a view
    ``v.movedim(-1, 0)`` of a contiguous (..., C) ``v`` (C > 1). Kernels that read all of a voxel's channels at
    once then find them in the same cache lines."""
    return x.ndim > 1 and x.shape[0] > 1 and not x.is_contiguous() and x.movedim(0, -1).is_contiguous()


def channel_groups(name: str, values: torch.Tensor) -> list[slice]:
    """Slices of the first (channel) axis of ``values``, each of at most :data:`MAX_KERNEL_ELEMENTS` elements, that
    together cover it (one slice when the whole fits); a clear error when one channel alone does not fit."""
    per_channel = values[0].numel() if values.shape[0] else 0
    if per_channel > MAX_KERNEL_ELEMENTS:
        raise ValueError(f"{name} {tuple(values.shape)}: one channel holds {per_channel:,} elements, more than the "
                         f"kernels' int32 indices reach ({MAX_KERNEL_ELEMENTS:,}); use a smaller volume")
    step = max(1, MAX_KERNEL_ELEMENTS // max(per_channel, 1))
    return [slice(start, start + step) for start in range(0, max(values.shape[0], 1), step)]


def same_device(**tensors: torch.Tensor) -> torch.device:
    """All tensors on one device; return it."""
    devices = {name: t.device for name, t in tensors.items()}
    first = next(iter(devices.values()))
    if any(d != first for d in devices.values()):
        listing = ", ".join(f"{n} on {d}" for n, d in devices.items())
        raise ValueError(f"tensors must be on one device, got {listing}")
    return first


def same_dtype(**tensors: torch.Tensor) -> torch.dtype:
    """All tensors of one dtype; return it."""
    dtypes = {name: t.dtype for name, t in tensors.items()}
    first = next(iter(dtypes.values()))
    if any(d != first for d in dtypes.values()):
        listing = ", ".join(f"{n} is {str(d).replace('torch.', '')}" for n, d in dtypes.items())
        raise ValueError(f"tensors must share one dtype, got {listing}")
    return first


def homographies(name: str, H: object, planes: int | None = None, lead: tuple[int, ...] = ()) -> torch.Tensor:
    """Check a stack of 3×3 homographies of shape ``(*lead, D, 3, 3)``."""
    layout = "(" + ", ".join([*("MNKL"[: len(lead)]), "D", "3", "3"]) + ")"
    H = tensor(name, H, ndim=len(lead) + 3, layout=layout)
    if tuple(H.shape[-2:]) != (3, 3):
        raise ValueError(f"{name} must be {layout}, got shape {tuple(H.shape)}")
    if lead and tuple(H.shape[: len(lead)]) != lead:
        raise ValueError(f"{name} must be {layout} with leading dims {lead}, got shape {tuple(H.shape)}")
    if planes is not None and H.shape[-3] != planes:
        raise ValueError(f"{name} must hold one homography per plane (D={planes}), got shape {tuple(H.shape)}")
    return H


def size(name: str, hw: object) -> tuple[int, int]:
    """Check an output size ``(H, W)`` of non-negative ints."""
    try:
        h, w = (int(v) for v in hw)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (H, W) of ints, got {hw!r}") from None
    if h < 0 or w < 0:
        raise ValueError(f"{name} must be non-negative, got {(h, w)}")
    return h, w
