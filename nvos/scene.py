"""A multi-view capture: images, cameras, depth bounds, optional ground-truth masks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Camera


@dataclass
class Scene:
    """Photos of one scene with their cameras.

    Attributes:
        images: (N, H, W, 3) float32 RGB in [0, 1].
        cameras: N cameras, one per image (all of size H × W).
        near, far: depth bounds of the content, in the cameras' units.
        names: N view names (file stems).
        masks: optional (N, H, W) bool ground-truth object masks (evaluation only).
        reference: the default reference view index.
        test: the default held-out test view index.
    """

    images: np.ndarray
    cameras: list[Camera]
    near: float
    far: float
    names: list[str] = field(default_factory=list)
    masks: np.ndarray | None = None
    reference: int = 0
    test: int = 0

    def __post_init__(self) -> None:
        n = len(self.cameras)
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise ValueError(f"scene images must be (N, H, W, 3), got {self.images.shape}")
        if self.images.shape[0] != n:
            raise ValueError(f"scene has {self.images.shape[0]} images but {n} cameras")
        h, w = self.images.shape[1:3]
        bad = [i for i, c in enumerate(self.cameras) if c.size != (h, w)]
        if bad:
            raise ValueError(f"cameras {bad} do not match the image size {(h, w)}")
        if not self.names:
            self.names = [f"view{i:03d}" for i in range(n)]
        if len(self.names) != n:
            raise ValueError(f"scene has {n} views but {len(self.names)} names")
        if self.masks is not None and self.masks.shape != (n, h, w):
            raise ValueError(f"scene masks must be {(n, h, w)}, got {self.masks.shape}")
        for name, idx in (("reference", self.reference), ("test", self.test)):
            if not 0 <= idx < n:
                raise ValueError(f"{name} view index must be in [0, {n}), got {idx}")
        if not 0 < self.near < self.far:
            raise ValueError(f"scene depth bounds must satisfy 0 < near < far, got {self.near}, {self.far}")

    def __len__(self) -> int:
        return len(self.cameras)

    def photos(self, without: int | None = None) -> list[tuple[Camera, np.ndarray]]:
        """(camera, image) of every view, less view ``without`` (a view held out for scoring)."""
        return [(c, im) for i, (c, im) in enumerate(zip(self.cameras, self.images, strict=True)) if i != without]

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of every image."""
        return self.images.shape[1], self.images.shape[2]

    def view(self, name_or_index: int | str) -> int:
        """Index of a view given by index or by name."""
        if isinstance(name_or_index, str) and not name_or_index.lstrip("-").isdigit():
            if name_or_index not in self.names:
                raise ValueError(f"no view named {name_or_index!r}; views: {self.names[:5]}…")
            return self.names.index(name_or_index)
        i = int(name_or_index)
        if not 0 <= i < len(self):
            raise ValueError(f"view index must be in [0, {len(self)}), got {i}")
        return i
