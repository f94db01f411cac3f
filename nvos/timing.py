"""Wall-clock timing of work that may still be queued on a GPU."""

from __future__ import annotations

import torch


def synchronize(device: torch.device | str) -> None:
    """Wait for ``device``'s queued kernels: a stage's seconds must include the GPU's work (no-op on the CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
