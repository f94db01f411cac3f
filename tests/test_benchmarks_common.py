"""benchmarks/_common.py: the ``--backend`` list keeps what is installed and says what it skipped."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

# By file, not by putting benchmarks/ on sys.path: its maxflow.py would shadow PyMaxflow's module.
_spec = importlib.util.spec_from_file_location("_common", Path(__file__).parents[1] / "benchmarks" / "_common.py")
_common = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_common)

WITHOUT_WARP = {"taichi": "ok", "warp": "not installed (pip install nvos[warp])", "torch": "ok"}


@pytest.fixture
def no_warp(monkeypatch):
    monkeypatch.setattr(_common.nvos_kernels, "available_backends", lambda: dict(WITHOUT_WARP))


def test_missing_backend_is_skipped_with_a_message(no_warp, capsys):
    assert _common.installed_backends("taichi,warp") == (["taichi"], {"warp": WITHOUT_WARP["warp"]})
    assert "# skipped backend warp: not installed (pip install nvos[warp])" in capsys.readouterr().out
    assert _common.installed_backends(" Torch ,taichi") == (["torch", "taichi"], {})
    assert capsys.readouterr().out == ""


def test_nothing_left_or_unknown_is_a_clear_error(no_warp):
    with pytest.raises(SystemExit, match=r"--backend 'warp': none of these backends can run here"):
        _common.installed_backends("warp")
    with pytest.raises(SystemExit, match=r"--backend 'taichi,cuda': expected a comma list of taichi, warp, torch "
                                         r"\(unknown: cuda\)"):
        _common.installed_backends("taichi,cuda")
