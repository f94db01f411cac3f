"""Timing and reporting helpers shared by the benchmark scripts.

    from _common import Timer, copy_bandwidth, environment, peak_memory, print_table, write_json

- :func:`time_fn` warms up, synchronises the device inside the timed region (torch and, once it
  is initialised, Taichi), and returns median, spread (min, max, interquartile range) of
  ``repeats`` runs; :func:`time_interleaved` does so for several functions run in turns;
  :func:`time_queued` times back-to-back calls synchronised once (a pipeline's view).
- :func:`copy_bandwidth` measures the device's copy bandwidth (a big ``torch.clone``; bytes read
  + written), the yardstick for "achieved GB/s".
- :func:`peak_memory` is the torch-allocator peak during one call on CUDA (None on the CPU).
- :func:`environment` is what every JSON records: commit (and whether the tree was dirty),
  device, library versions.
- :func:`parse_variant` reads a variant ``name=key:value,...`` of settings dataclasses (the ablation scripts'
  ``--variant``).
- :func:`installed_backends` keeps the ``--backend`` list's backends that are installed here and
  says which it skipped, so a default that names an optional backend (Warp) still times the rest.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from dataclasses import fields
from typing import Any

# isort: off
import nvos_kernels  # before torch where a script imports this first, as nvos does (its _openmp)
# isort: on
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sync(device: str | torch.device) -> None:
    """Wait for all queued work on ``device``: torch's stream and Taichi's (if initialised)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
    try:
        from nvos_kernels._backend import taichi_arch

        if taichi_arch() is not None:
            import taichi as ti

            ti.sync()
    except ImportError:  # pragma: no cover - taichi not installed
        pass


def stage_seconds(info: dict[str, Any]) -> dict[str, float]:
    """A selection's seconds per stage (``info["timings"]``) with the parts of its stages beside them
    (``postprocess.energy``, ``multiview.grabcut``, ...: :class:`nvos.select.Selector`'s ``stage_parts``)."""
    times = dict(info["timings"])
    for stage, parts in info.get("stage_parts", {}).items():
        times.update({f"{stage}.{part}": seconds for part, seconds in parts.items()})
    return times


#: the parts :class:`nvos.select.Selector` times within a stage (its ``stage_parts``)
STAGE_PARTS = {"postprocess": ("energy", "cut", "connected"), "postprocess_multiview": ("energy", "cut", "connected"),
               "multiview": ("render", "grabcut", "splat")}


def with_parts(stages: tuple[str, ...]) -> tuple[str, ...]:
    """``stages`` with each stage that has parts (:data:`STAGE_PARTS`: the graph-cut stages, the multi-view
    refinement) followed by them (:func:`stage_seconds`)."""
    return tuple(name for stage in stages for name in (stage, *(f"{stage}.{p}" for p in STAGE_PARTS.get(stage, ()))))


def time_fn(fn: Callable[[], Any], device: str, *, warmup: int = 2, repeats: int = 10) -> dict:
    """Median and spread of ``repeats`` synchronised runs of ``fn`` after ``warmup`` runs."""
    return time_interleaved({"fn": fn}, device, warmup=warmup, repeats=repeats)["fn"]


def time_interleaved(fns: dict[str, Callable[[], Any]], device: str, *, warmup: int = 2,
                     repeats: int = 10) -> dict[str, dict]:
    """:func:`time_fn` for several functions, one run of each per round, each round in a rotated order.

    On a shared machine, load comes and goes within seconds; functions timed side by side
    meet the same load, so their ratio holds where blocks of runs timed one after the other
    can differ by 2× (the 2-core VM CPU: ``benchmarks/RESULTS.md ## kernels``).
    """
    names = list(fns)
    for name in names:
        for _ in range(warmup):
            fns[name]()
    sync(device)
    times = {name: [] for name in names}
    for i in range(repeats):
        for name in names[i % len(names):] + names[: i % len(names)]:
            sync(device)
            t0 = time.perf_counter()
            fns[name]()
            sync(device)
            times[name].append(time.perf_counter() - t0)
    return {name: _spread(t) for name, t in times.items()}


def time_queued(fn: Callable[[], Any], device: str, *, warmup: int = 2, calls: int = 10) -> float:
    """Seconds per call of ``calls`` back-to-back calls, the device synchronised before and after only.

    What a pipeline sees: the host's work for the next launch (argument checks, allocation, a
    framework's argument marshalling — ~0.15 ms for a Taichi launch) overlaps the device's work,
    which a call synchronised on its own (:func:`time_fn`) adds to the kernel's time.
    """
    for _ in range(warmup):
        fn()
    sync(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    sync(device)
    return (time.perf_counter() - t0) / calls


def _spread(times: list[float]) -> dict:
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "iqr_s": q[2] - q[0],
        "repeats": len(times),
    }


def copy_bandwidth(device: str, nbytes: int | None = None, repeats: int = 10, *, queued: bool = False) -> float:
    """Device copy bandwidth in GB/s: ``2 * nbytes / t`` for ``x.clone()`` (read + write).

    ``t``: the median synchronised call (:func:`time_fn`), or with ``queued`` the per-call time
    of back-to-back calls (:func:`time_queued`).
    """
    if nbytes is None:
        nbytes = (2 << 30) if torch.device(device).type == "cuda" else (256 << 20)
    x = torch.empty(nbytes // 4, dtype=torch.float32, device=device).fill_(1.0)
    if queued:
        t = time_queued(x.clone, device, calls=repeats)
    else:
        t = time_fn(x.clone, device, warmup=2, repeats=repeats)["median_s"]
    return 2 * nbytes / t / 1e9


def peak_memory(fn: Callable[[], Any], device: str) -> int | None:
    """Peak bytes the torch allocator held *above what was allocated before* during ``fn()``.

    Includes the outputs while they are alive inside the call. CUDA only (None elsewhere).
    Taichi's own runtime pool (fixed, allocated once at init) is not counted.
    """
    if torch.device(device).type != "cuda":
        return None
    sync(device)
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    out = fn()
    sync(device)
    peak = torch.cuda.max_memory_allocated() - base
    del out
    return peak


def installed_backends(requested: str) -> tuple[list[str], dict[str, str]]:
    """The backends of the comma list ``requested`` that can run here, in order, and ``{name: why}``
    of those skipped (each also printed); a clear ``SystemExit`` when none is left.

    Example:
        >>> installed_backends("taichi,warp")  # doctest: +SKIP
        # skipped backend warp: not installed (pip install nvos[warp])
        (['taichi'], {'warp': 'not installed (pip install nvos[warp])'})
    """
    status = nvos_kernels.available_backends()
    names = [b.strip().lower() for b in requested.split(",") if b.strip()]
    unknown = [b for b in names if b not in status]
    if unknown or not names:
        raise SystemExit(f"--backend {requested!r}: expected a comma list of {', '.join(status)}"
                         + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
    skipped = {b: status[b] for b in names if status[b] != "ok"}
    for b, why in skipped.items():
        print(f"# skipped backend {b}: {why}")
    kept = [b for b in names if b not in skipped]
    if not kept:
        raise SystemExit(f"--backend {requested!r}: none of these backends can run here ({skipped})")
    return kept, skipped


def parse_variant(text: str, known: dict[str, dict], settings: dict[str, type], what: str) -> tuple[str, dict]:
    """``(name, {prefix: changes})`` of ``text``: a name of ``known`` (name -> {prefix: changes}), or
    ``name=key:value,key:value`` with keys of the ``settings`` dataclasses (prefix -> class; a key is
    ``prefix.field``, or the bare field of the class whose prefix is ``""``), values of the field's type (a value
    may hold commas: ``frequencies:8,10``)."""
    if "=" not in text:
        if text not in known:
            raise SystemExit(f"unknown variant {text!r} (known: {', '.join(known)}; or name=key:value,...)")
        return text, known[text]
    name, spec = text.split("=", 1)
    changes: dict[str, dict] = {prefix: {} for prefix in settings}
    items: list[str] = []
    for piece in filter(None, spec.split(",")):  # a piece without ':' continues the value before it ("f:8,10")
        if ":" in piece or not items:
            items.append(piece)
        else:
            items[-1] += "," + piece
    for item in items:
        key, _, value = item.partition(":")
        prefix, _, field = key.rpartition(".")
        kinds = {f.name: type(f.default) for f in fields(settings[prefix])} if prefix in settings else {}
        if field not in kinds:
            raise SystemExit(f"variant {name!r}: {key!r} is not {what}")
        kind = kinds[field]
        changes[prefix][field] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return name, changes


def _git(*args: str) -> str | None:
    try:
        return subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def device_name(device: str) -> str:
    if torch.device(device).type == "cuda":
        return torch.cuda.get_device_name(torch.device(device))
    cpu = platform.processor() or platform.machine()
    return f"{cpu} ({os.cpu_count()} cores, {torch.get_num_threads()} torch threads)"


def environment(device: str) -> dict:
    """Commit, device and library versions, for the JSON of every benchmark."""
    versions = {"python": platform.python_version(), "torch": torch.__version__}
    for name in ("taichi", "warp", "numpy"):
        try:
            module = __import__(name)
            versions[name] = getattr(module, "__version__", None) or ".".join(map(str, module.version))
        except Exception:  # noqa: BLE001 - report whatever is missing as None
            versions[name] = None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "commit": _git("rev-parse", "HEAD"),
        "dirty": bool(status) if status is not None else None,
        "device": device_name(device),
        "device_arg": device,
        "cuda": torch.version.cuda,
        "host": platform.node(),
        "versions": versions,
        "openmp": {name: os.environ.get(name) for name in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "OMP_NUM_THREADS")},
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def write_json(path: str, payload: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(payload, f, indent=2, default=str)


def print_table(rows: list[dict], columns: list[tuple[str, str]]) -> None:
    """Print ``rows`` with ``columns`` = [(key, header)], each value formatted as given."""
    cells = [[h for _, h in columns]]
    for r in rows:
        cells.append([_fmt(r.get(k)) for k, _ in columns])
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    for i, row in enumerate(cells):
        print(
            "  ".join(
                c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(row, widths, strict=True))
            )
        )
        if i == 0:
            print("  ".join("-" * w for w in widths))


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def contrast_field(shape: tuple[int, int, int], device: torch.device | str, generator: torch.Generator | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(seeds, lengths)`` of the geodesic benchmarks: edge lengths ``|Δ|`` of a smooth random ``[α, RGB]`` field
    (natural scenes' contrast, not noise: noise makes every path wind), seeds a stroke across the middle plane."""
    d, h, w = shape
    g = generator or torch.Generator(device=device).manual_seed(0)
    coarse = torch.rand((1, 4, max(2, d // 8), max(2, h // 32), max(2, w // 32)), generator=g, device=device)
    field = torch.nn.functional.interpolate(coarse, size=tuple(shape), mode="trilinear")[0]
    lengths = torch.zeros((3, *shape), device=device)
    for axis in range(3):
        step = field.diff(dim=axis + 1).norm(dim=0) * 8
        lengths[axis].narrow(axis, 0, step.shape[axis]).copy_(step)
    seeds = torch.zeros(tuple(shape), dtype=torch.bool, device=device)
    seeds[d // 2, h // 2, w // 4 : 3 * w // 4] = True
    return seeds, lengths
