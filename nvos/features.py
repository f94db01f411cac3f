"""Per-voxel features for the classifier: ``v = [v_MVS; v_IBR; v_XYZ]``.

- ``v_IBR``: the volume's own values ``[α, colour coefficients]`` (4 for an RGB MPI).
- ``v_XYZ``: positional encoding of the voxel's normalised grid position
  (:meth:`~nvos.volumes.Volume.normalised_positions`: grid axes 0, 1, 2 as z, y, x),
  ``γ(p) = (sin(2⁰πp), cos(2⁰πp), …, sin(2^{L−1}πp), cos(2^{L−1}πp))`` with the volume's
  :attr:`~nvos.volumes.Volume.position_frequencies` ``L``: the paper's MPI encoding has 40 dims for
  (x, y) (10 frequencies, sin and cos) and 16 for z (8); an :class:`~nvos.volumes.MPI` here 6 and 6
  (its attribute says why), a grid the paper's; ``x = u'/(W'−1)``, ``y = v'/(H'−1)``,
  ``z = d/(D−1)`` (plane index: uniform in disparity). ``frequencies`` overrides them per selection
  (:func:`parse_frequencies`).
- ``v_MVS``: multi-view image features (a separate module; absent here means not used).

Features are computed on the fly for any set of voxels, so inference over the whole volume
never holds all of them at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from .volumes import Volume, voxel_indices

FEATURE_NAMES = ("mvs", "ibr", "xyz")


def parse_features(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"ibr,xyz"`` -> ``("ibr", "xyz")``, validated, in canonical order."""
    names = [s.strip().lower() for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    unknown = sorted(set(names) - set(FEATURE_NAMES))
    if unknown:
        raise ValueError(f"unknown feature(s) {unknown}; choose from {list(FEATURE_NAMES)}")
    if not names:
        raise ValueError(f"at least one feature is needed; choose from {list(FEATURE_NAMES)}")
    return tuple(n for n in FEATURE_NAMES if n in names)


#: largest positional-encoding frequency count a selection accepts (2^15 π: far beyond any grid's Nyquist rate)
MAX_FREQUENCIES = 16


def parse_frequencies(text: str) -> tuple[int, int] | None:
    """``'ALONG,ACROSS'`` -> (along, across) frequency counts of ``v_XYZ`` (grid axis 0; axes 1 and 2); empty ->
    None (the volume's :attr:`~nvos.volumes.Volume.position_frequencies`)."""
    if not text.strip():
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(p.isdigit() and 1 <= int(p) <= MAX_FREQUENCIES for p in parts):
        raise ValueError(f"frequencies must be 'ALONG,ACROSS': two whole numbers from 1 to {MAX_FREQUENCIES} "
                         f"(the paper's: 8,10), got {text!r}")
    return int(parts[0]), int(parts[1])


def positional_encoding(p: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(N, k) coordinates in [0, 1] -> (N, 2·k·frequencies): sin/cos of ``2^i π p``."""
    scales = (2.0 ** torch.arange(frequencies, device=p.device, dtype=p.dtype)) * torch.pi
    angles = p.unsqueeze(-1) * scales  # (N, k, L)
    return torch.stack([angles.sin(), angles.cos()], dim=-1).reshape(p.shape[0], -1)


class VoxelFeatures:
    """Assembles the chosen features for voxels of one volume, given by flat or (N, 3) grid indices.

    Args:
        volume: the volume.
        use: feature names from :data:`FEATURE_NAMES`.
        mvs: the multi-view features (required when ``"mvs"`` is used): a (C_mvs, D, H', W')
            volume on its grid, or a sampler (e.g. :class:`nvos.mvs.MVSVolume`): a callable
            taking (N, 3) indices (d, y, x) to (N, C_mvs) features, with attribute ``channels``.
        frequencies: ``v_XYZ``'s (along, across) frequency counts; default the volume's.
    """

    def __init__(self, volume: Volume, use: Sequence[str] = ("ibr", "xyz"), mvs: torch.Tensor | Any | None = None,
                 frequencies: tuple[int, int] | None = None):
        self.use = parse_features(use)
        self.frequencies = frequencies or volume.position_frequencies
        if "mvs" in self.use and mvs is None:
            raise ValueError("feature 'mvs' needs the multi-view feature volume (MVSNeRF weights)")
        self.volume = volume
        self.mvs = mvs
        self.shape = volume.shape

    @property
    def dim(self) -> int:
        """Length of one feature vector."""
        n = 0
        if "mvs" in self.use:
            n += self.mvs.channels if callable(self.mvs) else self.mvs.shape[0]  # type: ignore[union-attr]
        if "ibr" in self.use:
            n += 1 + self.volume.color.shape[0]
        return n + self.position_dim

    @property
    def position_dim(self) -> int:
        """Length of ``v_XYZ``, the last columns of a feature vector (0 when it is not used)."""
        if "xyz" not in self.use:
            return 0
        along, across = self.frequencies
        return 2 * along + 4 * across

    def at(self, index: torch.Tensor) -> torch.Tensor:
        """Features of voxels at (N, 3) integer indices (d, y, x): (N, dim) float32."""
        index = index.to(self.volume.device).long()
        d, y, x = index.unbind(-1)
        parts = []
        if "mvs" in self.use:
            if callable(self.mvs):  # a sampler: features computed on demand, never a dense volume
                parts.append(self.mvs(index).float())
            else:
                parts.append(self.mvs[:, d, y, x].T.float())  # type: ignore[index]
        if "ibr" in self.use:
            parts.append(self.volume.alpha[d, y, x].unsqueeze(1).float())
            parts.append(self.volume.color[:, d, y, x].T.float())
        if "xyz" in self.use:
            p = self.volume.normalised_positions(index)  # (N, 3) in [0, 1] per grid axis
            along, across = self.frequencies
            parts.append(positional_encoding(p[:, [2, 1]], across))
            parts.append(positional_encoding(p[:, :1], along))
        return torch.cat(parts, dim=1)

    def flat(self, flat_index: torch.Tensor) -> torch.Tensor:
        """Features of voxels at flat indices into the (D, H', W') grid."""
        return self.at(voxel_indices(flat_index, self.shape))
