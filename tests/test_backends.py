"""Backend start-up: what happens when a framework cannot run on the tensors' device."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

SCRIPT = """
import torch
from nvos_kernels._backend import BackendError, taichi_init
try:
    taichi_init(torch.device("cuda"))
except BackendError as e:
    print("BackendError:", e)
"""


@pytest.mark.skipif(torch.cuda.is_available(), reason="Taichi starts on CUDA here: nothing falls back")
def test_taichi_that_falls_back_to_the_cpu_is_a_clear_error():
    # ti.init(arch=cuda) quietly starts on the CPU where it cannot use CUDA; CUDA tensors handed
    # to CPU kernels would crash the process, so nvos refuses. A fresh process: Taichi starts once.
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, check=True)
    assert "BackendError: Taichi could not start on CUDA here" in out.stdout
