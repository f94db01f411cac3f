"""The voxel classifier f_θ: an MLP trained with BCE on the lifted scribble voxels.

Training follows the paper: Adam (lr 1e-3), 10 % of the labelled voxels held out to pick
the number of steps with the lowest held-out loss (evaluated every 10 steps; the held-out run
stops after 100 steps without improvement), then a fresh network retrained on all of them
for that many steps. Steps draw random mini-batches of 1024 voxels. Foreground and
background are weighted equally whatever their counts. Inference runs over voxels in chunks.

On a GPU each step is ~40 small kernels, so launching them costs more than running them; with
``cuda_graph=True`` one step (batch gather, forward, backward, Adam) is captured once as a CUDA
graph and replayed. The batches are drawn up front either way, so both paths take the same steps.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from torch import nn


class VoxelMLP(nn.Module):
    """``in -> 128 -> 128 -> 1`` with ReLU; outputs a logit."""

    def __init__(self, in_dim: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                                 nn.ReLU(inplace=True), nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


@dataclass
class TrainReport:
    """What training did: steps chosen on the held-out split, its loss, and sample counts."""

    steps: int
    held_out_loss: float
    held_out_accuracy: float
    positives: int
    negatives: int
    cuda_graph: bool = False  # whether the steps ran as a replayed CUDA graph


def _weighted_bce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    pos = labels.sum().clamp_min(1)
    neg = (1 - labels).sum().clamp_min(1)
    weight = torch.where(labels > 0.5, 0.5 / pos, 0.5 / neg)
    return (nn.functional.binary_cross_entropy_with_logits(logits, labels, reduction="none") * weight).sum()


@contextlib.contextmanager
def _single_threaded(device: torch.device) -> Iterator[None]:
    """One intra-op thread on the CPU: the batches are small (thousands of voxels), so splitting
    each op over threads costs more in synchronisation than it gains — and on a loaded machine
    the threads' barriers make every op wait for a time slice (measured: minutes instead of
    seconds for 800 steps at load 10 on 2 cores)."""
    if device.type != "cpu":
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_classifier(features: torch.Tensor, labels: torch.Tensor, *, max_steps: int = 400, lr: float = 1e-3,
                     held_out: float = 0.1, eval_every: int = 10, patience: int = 100, batch_size: int = 1024,
                     seed: int = 0, cuda_graph: bool = False, progress: Callable[[int], None] | None = None,
                     init: VoxelMLP | None = None) -> tuple[VoxelMLP, TrainReport]:
    """Train the MLP on labelled voxels (Adam on random mini-batches).

    Args:
        features: (N, F) float32.
        labels: (N,) 1 for foreground, 0 for background.
        max_steps: upper bound on optimisation steps.
        held_out: fraction held out to choose the number of steps.
        eval_every: steps between held-out evaluations.
        patience: stop the held-out run after this many steps without a better held-out loss.
        batch_size: voxels per step (all of them when there are fewer).
        seed: initialisation and split.
        progress: called with the number of steps done, for progress bars.
        cuda_graph: on a CUDA device, replay each step as a captured CUDA graph (falls back to
            launching the kernels one by one where capture is not possible).
        init: warm start (a correction: the strokes grew, the object did not change): a copy of this
            network trains ``max_steps`` steps on all the voxels, without the held-out run.

    Returns:
        The retrained network (eval mode) and a :class:`TrainReport`.
    """
    with _single_threaded(features.device):
        return _train(features, labels, max_steps, lr, held_out, eval_every, patience, batch_size, seed, progress,
                      cuda_graph, init)


def _train(features, labels, max_steps, lr, held_out, eval_every, patience, batch_size, seed, progress, cuda_graph,
           init):
    labels = labels.float()
    n = len(labels)
    positives, negatives = int(labels.sum()), int(n - labels.sum())
    if positives == 0 or negatives == 0:
        raise ValueError(f"training needs foreground and background voxels, got {positives} and {negatives}")
    if init is not None:
        net, graphed = _fit(features, labels, max_steps, lr, batch_size, seed, progress, cuda_graph, init=init)
        net.eval()
        return net, TrainReport(max_steps, float("nan"), float("nan"), positives, negatives, graphed)
    gen = torch.Generator().manual_seed(seed)
    # Stratified split: hold out 10 % of each class (at least one of each when it has two or more).
    held = torch.zeros(n, dtype=torch.bool)
    for cls in (0.0, 1.0):
        idx = torch.nonzero(labels.cpu() == cls).flatten()
        k = int(round(held_out * len(idx))) if len(idx) > 1 else 0
        k = max(k, 1) if len(idx) > 1 else 0
        held[idx[torch.randperm(len(idx), generator=gen)[:k]]] = True
    held = held.to(features.device)
    train_x, train_y = features[~held], labels[~held]
    val_x, val_y = features[held], labels[held]

    best = {"steps": max_steps, "loss": float("inf"), "acc": float("nan")}

    def on_eval(step: int, net: VoxelMLP) -> bool:
        with torch.no_grad():
            logits = net(val_x)
            loss = float(_weighted_bce(logits, val_y))
        if loss < best["loss"] - 1e-6:
            best.update(steps=step, loss=loss, acc=float(((logits > 0).float() == val_y).float().mean()))
        return step - best["steps"] >= patience  # stop: the held-out loss has not improved for a while

    if len(val_y) > 0 and 0 < float(val_y.sum()) < len(val_y):
        _fit(train_x, train_y, max_steps, lr, batch_size, seed, progress, cuda_graph, on_eval, eval_every)
    net, graphed = _fit(features, labels, best["steps"], lr, batch_size, seed, progress, cuda_graph)
    net.eval()
    return net, TrainReport(best["steps"], best["loss"], best["acc"], positives, negatives, graphed)


def _fit(x, y, steps, lr, batch_size, seed, progress, cuda_graph, on_eval=None, eval_every=0, init=None):
    """A fresh MLP (or a copy of ``init``) trained for ``steps`` Adam steps on random mini-batches (the
    whole set if smaller).

    Returns the network and whether its steps ran as a CUDA graph.
    """
    def fresh() -> VoxelMLP:
        if init is not None:
            return copy.deepcopy(init).train()
        torch.manual_seed(seed)
        return VoxelMLP(x.shape[1]).to(x.device)

    net = fresh()
    batches = None
    if len(y) > batch_size and steps > 0:  # every step's batch, drawn on the data's device up front
        gen = torch.Generator(device=x.device).manual_seed(seed + 1)
        batches = torch.randint(len(y), (steps, batch_size), generator=gen, device=x.device)
    step, graphed = None, False
    if cuda_graph and x.is_cuda and steps > 0:
        try:
            step, graphed = _graphed_step(net, x, y, batches, lr), True
        except RuntimeError:  # capture not possible here (driver, allocator settings): launch one by one
            net = fresh()  # the failed capture may have stepped the first one
    if step is None:
        step = _eager_step(net, x, y, batches, lr)
    for k in range(steps):
        step(k)
        if on_eval is not None and (k + 1) % eval_every == 0 and on_eval(k + 1, net):
            break
        if progress:
            progress(1)
    return net, graphed


def _step_loss(net: VoxelMLP, x: torch.Tensor, y: torch.Tensor, index: torch.Tensor | None) -> torch.Tensor:
    bx, by = (x, y) if index is None else (x[index], y[index])
    return _weighted_bce(net(bx), by)


def _eager_step(net, x, y, batches, lr) -> Callable[[int], None]:
    opt = torch.optim.Adam(net.parameters(), lr=lr, fused=x.is_cuda)  # fused: one launch per step on a GPU

    def step(k: int) -> None:
        opt.zero_grad(set_to_none=True)
        _step_loss(net, x, y, None if batches is None else batches[k]).backward()
        opt.step()

    return step


def _graphed_step(net, x, y, batches, lr) -> Callable[[int], None]:
    """One training step captured as a CUDA graph; calling it with ``k`` replays step ``k``.

    The graph reads its batch from a static index buffer that each call fills with batch ``k``
    (one device-to-device copy) before the replay. Adam is capturable (its step count lives on
    the device). Capture needs one warm-up step on a side stream, which is undone (weights and
    Adam state restored) so the graph starts from the same state as the one-by-one path.
    """
    opt = torch.optim.Adam(net.parameters(), lr=lr, fused=True, capturable=True)
    index = None if batches is None else batches[0].clone()

    def step() -> None:
        _step_loss(net, x, y, index).backward()
        opt.step()

    start = [p.detach().clone() for p in net.parameters()]
    side = torch.cuda.Stream(x.device)
    side.wait_stream(torch.cuda.current_stream(x.device))
    with torch.cuda.stream(side):
        opt.zero_grad(set_to_none=True)
        step()
    torch.cuda.current_stream(x.device).wait_stream(side)
    with torch.no_grad():  # undo the warm-up step
        for p, p0 in zip(net.parameters(), start, strict=True):
            p.copy_(p0)
        for state in opt.state.values():
            for value in state.values():
                value.zero_()
    opt.zero_grad(set_to_none=True)
    graph = torch.cuda.CUDAGraph()
    # thread_local: other threads' CUDA work (the web server's renders) neither breaks the
    # capture nor is refused while it runs.
    with torch.cuda.graph(graph, capture_error_mode="thread_local"):
        step()

    def replay(k: int) -> None:
        if index is not None:
            index.copy_(batches[k])
        graph.replay()

    return replay


PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16, "float16": torch.float16}


@torch.no_grad()
def predict(net: VoxelMLP, feature_fn: Callable[[torch.Tensor], torch.Tensor], flat_index: torch.Tensor,
            chunk: int | None = None, progress: Callable[[int], None] | None = None,
            precision: str = "float32") -> torch.Tensor:
    """Foreground probability of the voxels at ``flat_index``, features built chunk by chunk.

    ``chunk``: voxels per pass (default 2^13 on the CPU, where a pass's activations then stay in the cache:
    2.0x faster than 2^18 passes on the 2-core VM, ``benchmarks/RESULTS.md`` ``## corrections``; 2^21 on a GPU).
    ``precision``: ``float32``, or ``bfloat16`` / ``float16`` to run the MLP under autocast.
    """
    chunk = chunk or (1 << 21 if flat_index.device.type == "cuda" else 1 << 13)
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    dtype = PRECISIONS[precision]
    out = torch.empty(len(flat_index), dtype=torch.float32, device=flat_index.device)
    for start in range(0, len(flat_index), chunk):
        idx = flat_index[start : start + chunk]
        with torch.autocast(flat_index.device.type, dtype=dtype, enabled=dtype is not None):
            logits = net(feature_fn(idx))
        out[start : start + len(idx)] = torch.sigmoid(logits.float())
        if progress:
            progress(len(idx))
    return out
