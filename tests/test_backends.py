"""Backend start-up: what happens when a framework cannot run on the tensors' device."""

from __future__ import annotations

import os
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


OPENMP_SCRIPT = """
import os, sys
{first}
import torch
print("GOMP_SPINCOUNT=" + str(os.environ.get("GOMP_SPINCOUNT")))
"""


@pytest.mark.parametrize(
    ("first", "user", "want"),
    [
        ("import nvos_kernels", {}, "10000"),  # before torch: idle workers spin briefly
        ("import nvos", {}, "10000"),
        ("import torch; import nvos_kernels", {}, "None"),  # too late to matter: left alone
        ("import nvos_kernels", {"GOMP_SPINCOUNT": "5"}, "5"),  # the user's choice stands
        ("import nvos_kernels", {"OMP_WAIT_POLICY": "ACTIVE"}, "None"),
    ],
)
def test_openmp_idle_policy_is_set_only_before_torch_and_never_over_the_user(first, user, want):
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")} | user
    script = OPENMP_SCRIPT.format(first=first)
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True, env=env
    )
    assert f"GOMP_SPINCOUNT={want}" in out.stdout


def test_calls_with_nothing_to_compute_still_check_the_backend_asked_for():
    import nvos_kernels as K

    empty = torch.zeros((0, 4, 5))
    assert K.transmittance(empty, backend="taichi").shape == (0, 4, 5)  # answered by the twin
    with pytest.raises(ValueError, match="backend must be one of"):
        K.transmittance(empty, backend="tachi")


@pytest.mark.parametrize("value, want", [(None, True), ("1", True), ("0", False), (" 0 ", False)])
def test_taichi_fast_math_follows_its_environment_variable(monkeypatch, value, want):
    from nvos_kernels._backend import taichi_fast_math

    if value is None:
        monkeypatch.delenv("NVOS_TAICHI_FAST_MATH", raising=False)
    else:
        monkeypatch.setenv("NVOS_TAICHI_FAST_MATH", value)
    assert taichi_fast_math() is want


def test_taichi_fast_math_rejects_other_values_by_name(monkeypatch):
    from nvos_kernels._backend import BackendError, taichi_fast_math

    monkeypatch.setenv("NVOS_TAICHI_FAST_MATH", "off")
    with pytest.raises(BackendError, match="NVOS_TAICHI_FAST_MATH must be 0 or 1, got 'off'"):
        taichi_fast_math()
