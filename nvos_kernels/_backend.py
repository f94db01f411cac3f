"""Backend selection and lazy framework initialisation.

Importing ``nvos_kernels`` initialises no framework. A backend module is imported, and its
framework initialised, on the first call that needs it.

Backend choice for a call: the ``backend=`` argument, else the ``NVOS_BACKEND`` environment
variable, else ``"taichi"``. A family that has no implementation for the default backend runs
its torch twin; asking *explicitly* for a backend that a family lacks, or that is not installed,
is a clear error.

Taichi compiles with fast math (approximate ``exp`` / division) unless ``NVOS_TAICHI_FAST_MATH=0``.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import threading
from collections.abc import Callable
from typing import Any

import torch

from ._validate import channel_groups

BACKENDS = ("taichi", "warp", "torch")
DEFAULT_BACKEND = "taichi"

_PACKAGE_OF = {"taichi": "taichi", "warp": "warp", "torch": "torch"}
_lock = threading.RLock()
_taichi_arch: str | None = None
_warp_ready = False


class BackendError(RuntimeError):
    """A backend that was asked for cannot run here."""


def available_backends() -> dict[str, str]:
    """Which backends can run here, and why not where they cannot.

    Returns:
        ``{name: "ok" | reason}`` for every known backend. Nothing is initialised.
    """
    out = {}
    for name in BACKENDS:
        if importlib.util.find_spec(_PACKAGE_OF[name]) is None:
            out[name] = f"not installed (pip install {'nvos[warp]' if name == 'warp' else name})"
        else:
            out[name] = "ok"
    return out


def requested_backend(backend: str | None) -> tuple[str, bool]:
    """The backend a call asks for, and whether it was asked for explicitly."""
    if backend is not None:
        name, explicit = backend, True
    elif os.environ.get("NVOS_BACKEND"):
        name, explicit = os.environ["NVOS_BACKEND"], True
    else:
        name, explicit = DEFAULT_BACKEND, False
    name = name.lower()
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    return name, explicit


def dispatch(family: str, op: str, backend: str | None, *, empty: bool = False) -> Callable[..., Any]:
    """The implementation of ``family.op`` for the requested backend.

    Implementations live in ``nvos_kernels._<backend>.<family>`` as functions named ``op``.
    What is installed does not change within a process, so each answer is looked up once
    (the lookup costs ~0.1 ms, as much as a small kernel).

    ``empty``: the call has nothing to compute (an input or the output holds no element). The
    torch twin answers it, so that the fast backends only ever see launches with data (Taichi
    crashes on zero-size ndarrays) and each family decides once, in its public function, what
    an empty call returns; the requested backend is still checked.
    """
    name, explicit = requested_backend(backend)
    key = (family, op, name, explicit)
    fn = _resolved.get(key)
    if fn is None:
        fn = _resolved[key] = _resolve(family, op, name, explicit)
    return dispatch(family, op, "torch") if empty and name != "torch" else fn


def in_channel_groups(fn: Callable[..., tuple[torch.Tensor, torch.Tensor]], first: torch.Tensor,
                      values: torch.Tensor, *rest: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """``fn(first, values, *rest)`` → ``(image (C, ...), opacity)`` of a compositing kernel, called on groups of
    ``values``' channels small enough for the kernels' int32 indices (``_validate.channel_groups``; one call when
    they fit), the images concatenated: a channel's composite does not depend on the others, so the result and
    its gradients are those of one call."""
    groups = channel_groups("values", values)
    if len(groups) == 1:
        return fn(first, values, *rest)
    parts = [fn(first, values[group], *rest) for group in groups]
    return torch.cat([image for image, _ in parts]), parts[0][1]


#: dispatch's answers, by (family, op, backend, explicit).
_resolved: dict[tuple[str, str, str, bool], Callable[..., Any]] = {}


def _resolve(family: str, op: str, name: str, explicit: bool) -> Callable[..., Any]:
    if name != "torch":
        if available_backends()[name] != "ok":
            if explicit:
                raise BackendError(f"backend {name!r} is {available_backends()[name]}")
            name = "torch"
        else:
            fn = _find(name, family, op)
            if fn is not None:
                return fn
            if explicit:
                raise BackendError(f"backend {name!r} has no implementation of {family}.{op}")
            name = "torch"
    fn = _find("torch", family, op)
    if fn is None:  # pragma: no cover - every family has a torch twin
        raise BackendError(f"no torch implementation of {family}.{op}")
    return fn


def _find(backend: str, family: str, op: str) -> Callable[..., Any] | None:
    try:
        module = importlib.import_module(f"nvos_kernels._{backend}.{family}")
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith(f"nvos_kernels._{backend}"):
            return None
        raise
    return getattr(module, op, None)


def taichi_init(device: torch.device) -> Any:
    """Initialise Taichi once per process, on CUDA for CUDA tensors, else on the CPU.

    Taichi holds one arch per process; mixing devices afterwards is an error that says so.

    Returns:
        The ``taichi`` module.
    """
    global _taichi_arch
    import taichi as ti

    want = "cuda" if device.type == "cuda" else "cpu"
    with _lock:
        if _taichi_arch is None:
            arch = ti.cuda if want == "cuda" else ti.cpu
            ti.init(arch=arch, default_fp=ti.f32, offline_cache=True, log_level=ti.WARN,
                    fast_math=taichi_fast_math())
            if want == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:
                # ti.init falls back to the CPU when it cannot start on CUDA; CUDA tensors on CPU
                # kernels would crash, so say so instead.
                ti.reset()
                raise BackendError(
                    "Taichi could not start on CUDA here (it fell back to the CPU: driver or build without "
                    "CUDA?); use backend='warp' or 'torch' for CUDA tensors, or keep the data on the CPU"
                )
            _taichi_arch = want
        elif _taichi_arch != want:
            raise BackendError(
                f"Taichi was initialised for {_taichi_arch!r} in this process and cannot run on "
                f"{want!r} tensors; keep all tensors on one device or use backend='torch'/'warp'"
            )
    return ti


def taichi_fast_math() -> bool:
    """Whether Taichi compiles with fast math: ``NVOS_TAICHI_FAST_MATH`` (``1`` / ``0``), default on."""
    value = os.environ.get("NVOS_TAICHI_FAST_MATH", "1").strip()
    if value not in ("0", "1"):
        raise BackendError(f"NVOS_TAICHI_FAST_MATH must be 0 or 1, got {value!r}")
    return value == "1"


def taichi_arch() -> str | None:
    """The arch Taichi was initialised with in this process (``"cpu"``/``"cuda"``), or None."""
    return _taichi_arch


def warp_init() -> Any:
    """Initialise Warp once per process. Returns the ``warp`` module."""
    global _warp_ready
    import warp as wp

    with _lock:
        if not _warp_ready:
            wp.init()
            _warp_ready = True
    return wp


def dummy_h(like: torch.Tensor) -> torch.Tensor:
    """A (1, 3, 3) identity stand-in for kernels launched without homographies (read, never written).

    Shared by the Taichi and Warp backends; one per dtype and device, made once (not per call).
    """
    return _identity_h(like.dtype, like.device)


def homography_or_identity(like: torch.Tensor, H: torch.Tensor | None) -> tuple[torch.Tensor, bool]:
    """``(H, True)``, or without a homography ``(dummy_h(like), False)``: a kernel's array and use flag."""
    return (H, True) if H is not None else (dummy_h(like), False)


@functools.cache
def _identity_h(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    h = torch.eye(3, dtype=dtype, device=device).view(1, 3, 3)
    if device.type == "cuda":  # later launches may run on other streams: let it exist first
        torch.cuda.synchronize(device)
    return h
