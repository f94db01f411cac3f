"""The volume interface: what the pipeline asks of a scene volume, whatever holds it.

A volume is a regular 3D grid of voxels, ``shape = (A, B, C)`` (an MPI: planes × rows × columns;
a dense grid: its three world axes), with a per-voxel opacity ``alpha`` in [0, 1] (what one voxel's
worth of ray keeps back) and colour coefficients ``color`` (C_color, A, B, C). Everything the
pipeline does goes through :class:`Volume`: the lift (where each pixel of a camera lands), the
classifier's features (voxel values, normalised positions), the graph cut's grid (edge lengths,
axis coordinates), rendering per-voxel values into any camera and its adjoint, world positions for
exports, novel views for paths, and files. :class:`RenderingOperator` is one camera's rendering as
a linear map, for any volume: its entries, or the volume's own march where they would not fit.

A second representation implements :class:`Volume` and registers its arrays' kind with
:func:`register`, so files of either load through :func:`volume_from_arrays`.
"""

from __future__ import annotations

import os
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from ..io_utils import atomic_write

#: How a pixel finds its voxel (:meth:`Volume.surface_voxels`).
LIFT_RULES = ("median", "weight", "first-surface")

#: the rendering operators' smallest entry (:meth:`Volume.operator`, the multi-view refinement's renders and splats):
#: a fitted grid's fog spreads each pixel's weight over ~1,000 trilinear taps above 1e-5, 600 above 1e-4, and
#: building 8 views' operators took most of a CPU selection (DTU's grid: the refinement 34.9 → 19.8 s, the
#: selection 64 → 45 s); at 1e-4 every selection measured beside one at 1e-5 stays within 0.002 IoU
#: (``benchmarks/RESULTS.md``, the multi-view refinement's operators)
OPERATOR_MIN_WEIGHT = 1e-4


class Volume(ABC):
    """A scene volume on a regular voxel grid (module docstring).

    Attributes (every implementation):
        alpha: (*shape) opacity per voxel in [0, 1], float32.
        color: (C, *shape) colour coefficients, the first 3 the base RGB in [0, 1].
        camera: the reference camera: the view strokes are drawn on by default, the centre of paths.
    """

    #: the ``volume`` tag of this kind's arrays (files, selections)
    kind: str = ""
    #: whether it renders the scene faithfully from any viewpoint around it (a world grid fitted to views all
    #: around), not only near one reference camera (an MPI): the multi-view refinement then takes views spread
    #: around the object instead of the nearest (:func:`nvos.multiview.refinement_photos`)
    any_viewpoint: bool = False
    #: frequencies of the classifier's positional encoding (``v_XYZ``) along grid axis 0 and along axes 1 and 2
    position_frequencies: tuple[int, int] = (8, 10)
    alpha: torch.Tensor
    color: torch.Tensor
    camera: Camera

    @property
    def shape(self) -> tuple[int, int, int]:
        """The grid's (A, B, C)."""
        return tuple(self.alpha.shape)  # type: ignore[return-value]

    @property
    def device(self) -> torch.device:
        return self.alpha.device

    @abstractmethod
    def to(self, device: str | torch.device) -> Volume:
        """The same volume on ``device``."""

    @abstractmethod
    def with_alpha(self, alpha: torch.Tensor) -> Volume:
        """The same geometry and colour with another opacity (masked exports: the object alone, or removed)."""

    # ---------------------------------------------------------------- rendering

    @abstractmethod
    def render(self, camera: Camera, values: torch.Tensor | None = None, alpha: torch.Tensor | None = None,
               *, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Composite per-voxel ``values`` (C, *shape) (default: the base colour) into ``camera`` with
        ``alpha`` (default: the volume's): image (C, H, W) and opacity (H, W). Differentiable in both."""

    @abstractmethod
    def operator(self, camera: Camera, min_weight: float = OPERATOR_MIN_WEIGHT, *, backend: str | None = None,
                 max_bytes: int | None = None) -> RenderingOperator:
        """:meth:`render` of values with the volume's own alpha into ``camera`` as one linear map, built once
        and reused: a :class:`SparseOperator` (entries of weight ``≤ min_weight`` left out,
        :data:`OPERATOR_MIN_WEIGHT`) where its entries fit ``max_bytes`` (:func:`operator_fits`), else a
        :class:`MarchingOperator`."""

    @abstractmethod
    def surface_voxels(self, camera: Camera, rule: str = "weight", gamma: float = 0.01, min_opacity: float = 0.5,
                       *, backend: str | None = None) -> torch.Tensor:
        """(H, W, 3) int64 (CPU): the voxel each pixel of ``camera`` lifts to, −1 for a ray through empty space.

        Rules: ``median``, the voxel where the ray's rendering weight ``T·α``, summed front to back, first
        reaches half the ray's opacity (the median of what the pixel shows: inside a semi-transparent object
        spread over several voxels, where one opaque voxel behind it can carry the largest single weight);
        ``weight``, the voxel of largest rendering weight along the ray; ``first-surface`` (the paper's), the
        first voxel after which ``T < gamma``. For ``median`` and ``weight`` rays of opacity below
        ``min_opacity`` are empty.
        """

    def splat(self, camera: Camera, pixels: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
        """(C, *shape): per-pixel values ``pixels`` (C, H, W) of ``camera`` spread onto the voxels their rays
        render (the adjoint of :meth:`render` in its values). Splatting ones gives each voxel's rendering
        weight in that view; a ratio of two splats is a weighted vote."""
        pixels = pixels.to(self.alpha)
        values = self.alpha.new_zeros((pixels.shape[0], *self.shape), requires_grad=True)
        with torch.enable_grad():
            image, _ = self.render(camera, values, backend=backend)
            (grad,) = torch.autograd.grad(image, values, grad_outputs=pixels)
        return grad

    def fog_share(self, camera: Camera, below: float = 0.1, *, backend: str | None = None) -> float:
        """Share of ``camera``'s rendering weight carried by voxels with α < ``below``: near 0 for a
        volume of crisp surfaces, large for a fitted "fog" that mixes many faint voxels per ray (the
        voxels that carry a selection's label into views where it does not belong)."""
        seen = self.splat(camera, torch.ones(1, *camera.size), backend=backend)[0]
        total = float(seen.sum())
        return float(seen[self.alpha < below].sum()) / total if total > 0 else 0.0

    def is_reference(self, camera: Camera) -> bool:
        """Whether ``camera`` is the volume's reference camera."""
        return self.camera.same_as(camera)

    @abstractmethod
    def in_front(self, camera: Camera, hit: torch.Tensor) -> torch.Tensor:
        """(*shape) bool: the ``hit`` voxels and every voxel in front of one along ``camera``'s rays (a 2D
        mask's generous transfer into the volume: each masked pixel's surface and what its ray crosses first)."""

    # ---------------------------------------------------------------- geometry

    @abstractmethod
    def normalised_positions(self, index: torch.Tensor) -> torch.Tensor:
        """(N, 3) float32 in [0, 1]: where voxels at (N, 3) indices sit in the volume's frame, per grid axis
        (the classifier's ``v_XYZ``)."""

    @abstractmethod
    def edge_lengths(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The metric distance from each voxel to its + neighbour along each grid axis, in units of
        :meth:`axis_coordinates`, each broadcastable to the shape shortened by one along its axis."""

    @abstractmethod
    def axis_coordinates(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each grid axis's voxel coordinates (1D, increasing) in one metric unit, for distances over the grid."""

    @abstractmethod
    def world_points(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) float64 world coordinates of (possibly fractional) grid positions (N, 3)."""

    def voxel_depths(self, camera: Camera) -> torch.Tensor:
        """Each voxel centre's depth along ``camera``'s optical axis, float32, broadcastable to :attr:`shape`
        (here from :meth:`world_points`, a plane of voxels at a time)."""
        d, h, w = self.shape
        jj, ii = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        plane = np.stack([np.zeros(h * w), jj.ravel(), ii.ravel()], 1)
        out = np.empty((d, h, w), np.float32)
        for k in range(d):
            plane[:, 0] = k
            out[k] = camera.to_camera(self.world_points(plane))[:, 2].reshape(h, w)
        return torch.from_numpy(out).to(self.device)

    @abstractmethod
    def camera_path(self, n: int = 12, radius: float | None = None) -> list[Camera]:
        """``n`` novel views around what the volume holds (documented per kind)."""

    # ---------------------------------------------------------------- files

    @abstractmethod
    def arrays(self) -> dict[str, np.ndarray]:
        """The volume and its geometry as numpy arrays, ``volume`` = :attr:`kind` among them (read back by
        :func:`volume_from_arrays`)."""

    @abstractmethod
    def save(self, path: str | os.PathLike) -> Path:
        """Write the volume as an ``.npz`` (no pickle), atomically."""


class RenderingOperator(ABC):
    """Rendering per-voxel values into one camera with the volume's own alpha, as a linear map, and its
    adjoint: what the multi-view refinement renders masks and votes back through, built once per camera
    and reused (:meth:`Volume.operator`). Two implementations: :class:`SparseOperator` (the map's
    entries, two ``index_add_`` a use) and :class:`MarchingOperator` (the volume's own composite and its
    adjoint, each use a march; for views whose entries would not fit the memory, :data:`OPERATOR_MEMORY_SHARE`).

    Attributes:
        camera: the camera it renders into.
        shape: the volume's grid shape.
    """

    camera: Camera
    shape: tuple[int, int, int]

    @abstractmethod
    def render(self, values: torch.Tensor) -> torch.Tensor:
        """(C, H, W) image of per-voxel ``values`` (C, *shape)."""

    @abstractmethod
    def splat(self, pixels: torch.Tensor) -> torch.Tensor:
        """(C, *shape): per-pixel values ``pixels`` (C, H, W) spread onto the voxels (the adjoint)."""

    @abstractmethod
    def _ones(self) -> torch.Tensor:
        """(1, H, W) ones on the operator's device and dtype."""

    def coverage(self) -> torch.Tensor:
        """``shape``: the splat of an all-ones image, each voxel's rendering weight summed over the camera's
        pixels (what a vote of the view is normalised by); computed once."""
        if getattr(self, "_coverage", None) is None:
            self._coverage = self.splat(self._ones())[0]
        return self._coverage


@dataclass(eq=False)
class SparseOperator(RenderingOperator):
    """:class:`RenderingOperator` as its entries.

    ``render(m)[p] = Σ_k weight_k · m[voxel_k]`` over the entries ``k`` of pixel ``p``, each entry a
    ray sample's rendering weight ``T α`` times its interpolation coefficient on one voxel around the
    sample: :meth:`Volume.render` of values with the volume's own alpha, as a matrix. :meth:`splat` is
    its transpose (:meth:`Volume.splat`). Entries below ``min_weight`` (of :meth:`Volume.operator`) are
    dropped, so both agree with the composite to that tolerance per sample. The pair costs two
    ``index_add_`` over the entries, where the composite's forward and backward each march every sample
    of every pixel.

    Attributes:
        pixel, voxel: (N,) flat pixel index into the (H, W) image, flat voxel index into the grid (kept as
            int32, :data:`ENTRY_BYTES` an entry with a float32 weight).
        weight: (N,) float rendering weight × interpolation coefficient.
    """

    camera: Camera
    shape: tuple[int, int, int]
    pixel: torch.Tensor
    voxel: torch.Tensor
    weight: torch.Tensor

    def __post_init__(self) -> None:
        if int(np.prod(self.shape)) >= 2**31 or self.camera.height * self.camera.width >= 2**31:
            raise ValueError(f"a grid of {self.shape} or a view of {self.camera.size} is past int32 indices")
        self.pixel, self.voxel = self.pixel.to(torch.int32), self.voxel.to(torch.int32)

    # index_select takes the int32 indices as they are; index_add_ gets them widened for the call (on the CPU,
    # torch 2.13, an int32 index makes it ~12× slower: 5.6 against 0.47 s for 90M entries)
    def render(self, values: torch.Tensor) -> torch.Tensor:
        c = values.shape[0]
        flat = values.reshape(c, -1).to(self.weight)
        out = self.weight.new_zeros((c, self.camera.height * self.camera.width))
        out.index_add_(1, self.pixel.long(), flat.index_select(1, self.voxel) * self.weight)
        return out.view(c, *self.camera.size)

    def splat(self, pixels: torch.Tensor) -> torch.Tensor:
        c = pixels.shape[0]
        flat = pixels.reshape(c, -1).to(self.weight)
        out = self.weight.new_zeros((c, int(np.prod(self.shape))))
        out.index_add_(1, self.voxel.long(), flat.index_select(1, self.pixel) * self.weight)
        return out.view(c, *self.shape)

    def _ones(self) -> torch.Tensor:
        return self.weight.new_ones((1, *self.camera.size))


@dataclass(eq=False)
class MarchingOperator(RenderingOperator):
    """:class:`RenderingOperator` as the volume's own :meth:`Volume.render` and :meth:`Volume.splat`:
    nothing kept but the camera, every entry of the composite (none left out), each use a march."""

    volume: Volume
    camera: Camera
    backend: str | None = None

    @property
    def shape(self) -> tuple[int, int, int]:  # type: ignore[override]
        return self.volume.shape

    def render(self, values: torch.Tensor) -> torch.Tensor:
        return self.volume.render(self.camera, values.to(self.volume.alpha), backend=self.backend)[0]

    def splat(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.volume.splat(self.camera, pixels, backend=self.backend)

    def _ones(self) -> torch.Tensor:
        return self.volume.alpha.new_ones((1, *self.camera.size))


#: bytes a :class:`SparseOperator` keeps per entry: int32 pixel and voxel, float32 weight
ENTRY_BYTES = 12
#: the share of the device's memory one view's :class:`SparseOperator` may take; a view whose entries would take more
#: gets a :class:`MarchingOperator`. A fitted grid's fog leaves ~750 entries a pixel above 1e-4 (DTU scan 24 at
#: 400×300: 90M entries a view) and ~920 at 800×600 (440M: 8 refinement views' operators, 8.8 GB each in int64,
#: ran an 80-GB GPU out of memory); at 1/16 of the device the refinement's 8 views keep at most half of it
OPERATOR_MEMORY_SHARE = 1 / 16


def device_memory(device: str | torch.device) -> int:
    """Bytes of memory on ``device``: a GPU's own, else the host's physical memory."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # no sysconf: assume 16 GiB
        return 16 << 30


def operator_fits(entries: float, device: str | torch.device, max_bytes: int | None) -> bool:
    """Whether a :class:`SparseOperator` of ``entries`` fits ``max_bytes`` (default: :data:`OPERATOR_MEMORY_SHARE`
    of ``device``'s memory)."""
    budget = OPERATOR_MEMORY_SHARE * device_memory(device) if max_bytes is None else max_bytes
    return entries * ENTRY_BYTES <= budget


# ---------------------------------------------------------------- kinds and files

_KINDS: dict[str, Callable[[dict[str, np.ndarray], str | os.PathLike, str | torch.device], Volume]] = {}
_FORMATS: dict[str, str] = {}  # a volume file's format tag -> its kind


def flat_indices(voxels: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """(N, 3) voxel indices (d, y, x) -> (N,) flat indices into a grid of ``shape`` (D, H', W'), row-major."""
    _, h, w = shape
    return (voxels[:, 0] * h + voxels[:, 1]) * w + voxels[:, 2]


def voxel_indices(flat: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """(N,) flat indices into a grid of ``shape`` (D, H', W') -> (N, 3) voxel indices (d, y, x)."""
    return torch.stack(torch.unravel_index(flat.long(), tuple(shape)), dim=1)


def combine_basis(image: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``image[:3] + Σ_n basis[n] · image[3+3n : 6+3n]``: composited colour coefficients -> RGB (an MPI's NeX-style
    ray basis, a grid's spherical harmonics); ``basis`` (terms, …) broadcasts against each (3, …) coefficient."""
    rgb = image[:3]
    for n in range(basis.shape[0]):
        rgb = rgb + basis[n] * image[3 + 3 * n : 6 + 3 * n]
    return rgb


def register(kind: str, file_format: str,
             from_arrays: Callable[[dict[str, np.ndarray], str | os.PathLike, str | torch.device], Volume]) -> None:
    """Make arrays tagged ``volume = kind`` loadable by :func:`volume_from_arrays`, and files of
    ``file_format`` by :func:`load_volume`."""
    _KINDS[kind] = from_arrays
    _FORMATS[file_format] = kind


def volume_kinds() -> list[str]:
    """The kinds of volume nvos knows (``mpi``, ``grid``)."""
    return sorted(_KINDS)


def load_volume(path: str | os.PathLike, device: str | torch.device = "cpu") -> Volume:
    """Read a volume file of any kind (what :meth:`Volume.save` writes); a wrong or corrupt file is a clear error."""
    path = Path(path)
    f = _read_npz(path, "volume", f"a volume .npz: {', '.join(sorted(_FORMATS))}")
    tag = str(f["format"]) if "format" in f else None
    if tag not in _FORMATS:
        raise ValueError(f"{path}: not a volume file (format tag {tag!r}; expected one of {sorted(_FORMATS)})")
    return _KINDS[_FORMATS[tag]](f, path, device)


def reference_camera(f: dict[str, np.ndarray], path: str | os.PathLike, kind: str, keys: list[str]) -> Camera:
    """The reference camera of a volume's arrays (``K``, ``R``, ``t``, ``image_size``), after checking that every one
    of ``keys`` is there; errors name the file."""
    missing = [k for k in keys if k not in f]
    if missing:
        raise ValueError(f"{path}: {kind} arrays {missing} are missing")
    try:
        h, w = (int(v) for v in f["image_size"])
        return Camera(f["K"], f["R"], f["t"], w, h)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a valid nvos {kind}: {e}") from None


def volume_from_arrays(f: dict[str, np.ndarray], path: str | os.PathLike, device: str | torch.device) -> Volume:
    """The volume stored in the arrays of an nvos file (arrays without a ``volume`` tag are an MPI: files
    written before the tag), naming the file in any error."""
    kind = str(f["volume"]) if "volume" in f else "mpi"
    if kind not in _KINDS:
        raise ValueError(f"{path}: unknown volume kind {kind!r}; known: {', '.join(sorted(_KINDS))}")
    return _KINDS[kind](f, path, device)


def _read_npz(path: Path, kind: str, expected: str) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` without pickle; a missing file names what was ``expected``, a corrupt one ``kind``."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (expected {expected})")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        # np.load raises ValueError for anything that would need pickle: refuse it as corrupt.
        raise ValueError(f"{path}: corrupt or unreadable {kind} file ({e})") from None


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """``np.savez_compressed``, atomically (never a half-written file at ``path``)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    return atomic_write(path, write)


def load_npz(path: str | os.PathLike, kind: str, keys: list[str]) -> dict[str, np.ndarray]:
    """Read an nvos ``.npz`` of the given kind without pickle; clear errors for wrong files."""
    path = Path(path)
    arrays = _read_npz(path, kind, f"an {kind} .npz")
    if "format" not in arrays or str(arrays["format"]) != kind:
        tag = arrays.get("format")
        raise ValueError(f"{path}: not an {kind} file (format tag {None if tag is None else str(tag)!r})")
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(f"{path}: {kind} file lacks arrays {missing}")
    return arrays
