"""The selection's data types, shared by the pipeline (:mod:`nvos.select`) and the graph cut
(:mod:`nvos.postprocess`): lifted scribble voxels and a per-voxel selection of a volume, with its
rendering and its ``.npz`` file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .camera import Camera
from .scribbles import Scribbles
from .volumes import Volume, load_npz, save_npz, volume_from_arrays

SELECTION_FORMAT = "nvos-selection"


@dataclass
class Lifted:
    """Scribble voxels: (N, 3) int64 indices (d, y, x) into the volume's grid, deduplicated."""

    foreground: torch.Tensor
    background: torch.Tensor
    dropped: dict[str, int] = field(default_factory=dict)  # scribble pixels that hit empty space, per kind


@dataclass
class Selection:
    """A per-voxel selection of a volume (:class:`~nvos.volumes.Volume`).

    Attributes:
        volume: the volume it selects in.
        probability: (D, H', W') float32 foreground probability: the classifier's, or the multi-view
            vote where the capture views see the voxel (0 for empty voxels).
        labels: (D, H', W') bool final selection (after post-processing when enabled).
        info: what was done: features used, training report, timings in seconds, counts.
        cameras: optional cameras of the capture (e.g. the scene's views), saved with the selection
            so exports can render per-view masks in them; ``None`` when unknown.
        camera_names: optional names of ``cameras`` (file stems of per-view exports).
        strokes: the strokes it was selected from, (camera, scribbles) per view (``Scribbles.view``: the
            capture view's index, −1 for a novel view); ``None`` when unknown (older files).
    """

    volume: Volume
    probability: torch.Tensor
    labels: torch.Tensor
    info: dict[str, Any] = field(default_factory=dict)
    cameras: list[Camera] | None = None
    camera_names: list[str] | None = None
    strokes: list[tuple[Camera, Scribbles]] | None = None

    def render(self, camera: Camera, *, backend: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mask and cut-out of the selection as seen from ``camera``.

        The mask is ``Σ_d T_d α_d m_d`` with the transmittance of the whole scene, so what
        hides the object in that view hides its mask too; the cut-out is ``Σ_d T_d α_d m_d c_d``
        (the visible object on black).

        Returns:
            mask (H, W) float32 in [0, 1]; cutout (H, W, 3) float32.
        """
        m = self.labels.to(self.volume.alpha.dtype).unsqueeze(0)
        values = torch.cat([m, m * self.volume.color[:3]], dim=0)
        image, _ = self.volume.render(camera, values, backend=backend)
        image = image.cpu().numpy()
        return image[0], np.clip(image[1:].transpose(1, 2, 0), 0, 1)

    def render_mask(self, camera: Camera, *, backend: str | None = None) -> np.ndarray:
        """The mask of :meth:`render` alone, (H, W) float32 in [0, 1]: one value a voxel composited, not four (a
        paper-size MPI's cut-out values alone are 3.7 GB)."""
        image, _ = self.volume.render(camera, self.labels.to(self.volume.alpha.dtype).unsqueeze(0), backend=backend)
        return image[0].cpu().numpy()

    def save(self, path: str | os.PathLike) -> Path:
        """Write the selection with its volume to one ``.npz`` (no pickle), atomically."""
        arrays = dict(
            format=np.array(SELECTION_FORMAT), version=np.array(1),
            probability=self.probability.cpu().numpy().astype(np.float16),
            labels=np.packbits(self.labels.cpu().numpy().reshape(-1)),
            info=np.array(json.dumps(self.info, default=str)),
            **self.volume.arrays(),
        )
        if self.cameras:  # optional arrays: files without them load as before (cameras=None)
            arrays.update(_camera_arrays("camera", self.cameras))
            if self.camera_names:
                arrays["camera_names"] = np.array([str(n) for n in self.camera_names])
        if self.strokes:  # optional too: every view's camera and its masks, bit-packed one after the other
            cameras = [c for c, _ in self.strokes]
            arrays.update(_camera_arrays("stroke", cameras),
                          stroke_view=np.array([s.view for _, s in self.strokes], np.int64),
                          stroke_positive=np.packbits(np.concatenate([s.positive.ravel() for _, s in self.strokes])),
                          stroke_negative=np.packbits(np.concatenate([s.negative.ravel() for _, s in self.strokes])))
        return save_npz(path, arrays)

    @staticmethod
    def load(path: str | os.PathLike, device: str | torch.device = "cpu") -> Selection:
        """Read a selection written by :meth:`save`."""
        f = load_npz(path, SELECTION_FORMAT, ["probability", "labels"])
        volume = volume_from_arrays(f, path, device)
        n = int(np.prod(volume.shape))
        bits = np.unpackbits(f["labels"])
        if f["probability"].shape != volume.shape or len(bits) < n:
            raise ValueError(f"{path}: selection arrays do not match the volume's shape {volume.shape}")
        labels = torch.from_numpy(bits[:n].reshape(volume.shape).astype(bool)).to(device)
        prob = torch.from_numpy(f["probability"].astype(np.float32)).to(device)
        info = json.loads(str(f["info"])) if "info" in f else {}
        cameras = names = strokes = None
        if "camera_K" in f:
            cameras = _cameras_from(f, "camera", path)
            names = [str(n) for n in f["camera_names"]] if "camera_names" in f else None
        if "stroke_K" in f:
            strokes = []
            views = _cameras_from(f, "stroke", path)
            sizes = [c.height * c.width for c in views]
            try:
                masks = [np.unpackbits(f[f"stroke_{kind}"])[: sum(sizes)].astype(bool) for kind in ("positive",
                                                                                                  "negative")]
                starts = np.cumsum([0, *sizes])
                for i, c in enumerate(views):
                    pos, neg = (m[starts[i] : starts[i + 1]].reshape(c.size) for m in masks)
                    strokes.append((c, Scribbles(pos, neg, int(f["stroke_view"][i]))))
            except (KeyError, ValueError, IndexError) as e:
                raise ValueError(f"{path}: invalid strokes in selection file: {e}") from None
        return Selection(volume, prob, labels, info, cameras, names, strokes)


def _camera_arrays(prefix: str, cameras: list[Camera]) -> dict[str, np.ndarray]:
    return {f"{prefix}_K": np.stack([c.K for c in cameras]), f"{prefix}_R": np.stack([c.R for c in cameras]),
            f"{prefix}_t": np.stack([c.t for c in cameras]), f"{prefix}_size": np.array([c.size for c in cameras])}


def _cameras_from(f: dict[str, np.ndarray], prefix: str, path) -> list[Camera]:
    try:
        return [Camera(K, R, t, int(w), int(h)) for K, R, t, (h, w) in
                zip(f[f"{prefix}_K"], f[f"{prefix}_R"], f[f"{prefix}_t"], f[f"{prefix}_size"], strict=True)]
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: invalid {prefix} cameras in selection file: {e}") from None
