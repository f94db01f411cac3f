"""Plane-sweep warping of source images onto the fronto-parallel planes of a reference view.

Convention:
    ``H_src_from_ref[d]`` maps reference pixels to source pixels for plane ``d``:
    ``p = H @ (u, v, 1)``, sample at ``(x, y) = (p0/p2, p1/p2)``; ``u``/``x`` is the column,
    ``v``/``y`` the row, pixel centres at integer coordinates. For a plane at depth ``z`` in
    the reference camera, ``H = K_src (R_rel + t_rel n^T / z) K_ref^-1`` with ``n = (0, 0, 1)``
    (``nvos.camera.plane_homography``). Sampling is bilinear; neighbours outside the source
    image contribute zero, and a sample is valid when ``0 <= x <= W_src - 1``,
    ``0 <= y <= H_src - 1`` and ``p2 > 0``.
"""

from __future__ import annotations

import torch

from . import _validate as check
from ._backend import dispatch


def warp_planes(
    src: torch.Tensor,
    H_src_from_ref: torch.Tensor,
    out_hw: tuple[int, int],
    *,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp one source feature map onto D reference planes.

    ``out[c, d, v, u] = bilinear(src[c], H_src_from_ref[d] @ (u, v, 1))``

    Args:
        src: (C, H_src, W_src) source features.
        H_src_from_ref: (D, 3, 3) homographies, reference pixels -> source pixels.
        out_hw: (H, W) of the reference planes.
        backend: "taichi", "warp" or "torch" (default: ``NVOS_BACKEND``, else taichi).

    Returns:
        warped: (C, D, H, W), zero where invalid; valid: (D, H, W) bool.

    Example:
        >>> src = torch.rand(3, 4, 5); H = torch.eye(3).expand(2, 3, 3)
        >>> warped, valid = warp_planes(src, H, (4, 5), backend="torch")
        >>> bool(torch.allclose(warped[:, 1], src)) and bool(valid.all())
        True
    """
    src = check.tensor("src", src, ndim=3, layout="(C, H_src, W_src)")
    H = check.homographies("H_src_from_ref", H_src_from_ref)
    check.same_device(src=src, H_src_from_ref=H)
    check.same_dtype(src=src, H_src_from_ref=H)
    out_hw = check.size("out_hw", out_hw)
    empty = src.shape[1] * src.shape[2] == 0 or H.shape[0] * out_hw[0] * out_hw[1] == 0  # (C = 0 still has a mask)
    return dispatch("homography", "warp_planes", backend, empty=empty)(src, H, out_hw)


def warp_mean_var(
    src: torch.Tensor,
    H_src_from_ref: torch.Tensor,
    out_hw: tuple[int, int],
    *,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance over M views of source features warped onto D reference planes.

    With ``w_m = warp_planes(src[m], H_src_from_ref[m])`` (zero where invalid, as in MVSNeRF's
    cost volume): ``mean = (1/M) Σ_m w_m``, ``var = (1/M) Σ_m w_m² − mean²``. Fast backends
    never materialise the (M, C, D, H, W) stack.

    Args:
        src: (M, C, H_src, W_src) features of M source views (one size for all).
        H_src_from_ref: (M, D, 3, 3) homographies, reference pixels -> source pixels of view m.
        out_hw: (H, W) of the reference planes.

    Returns:
        mean, var: (C, D, H, W) each.
    """
    src = check.tensor("src", src, ndim=4, layout="(M, C, H_src, W_src)")
    H = check.homographies("H_src_from_ref", H_src_from_ref, lead=(src.shape[0],))
    check.same_device(src=src, H_src_from_ref=H)
    check.same_dtype(src=src, H_src_from_ref=H)
    if src.shape[0] == 0:
        raise ValueError("src must hold at least one view (M >= 1), got M = 0")
    out_hw = check.size("out_hw", out_hw)
    empty = src.numel() == 0 or H.shape[1] * out_hw[0] * out_hw[1] == 0
    return dispatch("homography", "warp_mean_var", backend, empty=empty)(src, H, out_hw)
