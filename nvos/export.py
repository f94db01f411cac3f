"""Exports of a selection: per-view masks, the masked volume, a point cloud and a mesh.

Everything here takes a :class:`~nvos.select.Selection` (what ``Selection.save`` writes, what
``nvos demo`` and ``nvos serve`` produce) and writes plain files other tools read:

- **per-view masks**: one 8-bit PNG per camera, the rendered soft mask ``Σ T_d α_d m_d``
  (exactly :meth:`Selection.render`, quantised to 1/255). Cameras: the ones the selection file
  records (``Selection.cameras``, e.g. the capture's views), else the volume's reference camera
  followed by its :meth:`~nvos.volumes.Volume.camera_path` (documented novel views);
- **masked volume**: the same volume with ``α · m`` (object only) or ``α · (1 − m)`` (object removed),
  colours unchanged, as its own ``.npz`` (:meth:`~nvos.volumes.Volume.save`);
- **point cloud** ``.ply``: one point per selected voxel (voxel centre in world coordinates,
  base colour as 8-bit RGB, the voxel's alpha as an extra ``alpha`` property);
- **mesh** ``.ply`` / ``.obj``: marching cubes (scikit-image, an optional dependency: the
  ``web`` / ``dev`` extras) on the selected density ``α · m`` at ``level`` (default 0.5), in grid
  coordinates padded with one empty voxel on every side, then mapped to world coordinates by
  :meth:`~nvos.volumes.Volume.world_points` (an MPI: through its plane depths, depth interpolated
  linearly in disparity between planes). The padding closes the surface: the mesh is watertight (every edge shared
  by exactly two triangles; checked by the tests on synthetic scenes), faces are oriented
  outward (positive signed volume), vertices carry the colour of their nearest voxel.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .camera import Camera
from .io_utils import atomic_write, to_uint8
from .select import Selection
from .volumes import Volume

MESH_SUFFIXES = (".ply", ".obj")


# ---------------------------------------------------------------- cameras


def order_cameras(cameras: list[Camera], reference: Camera | None = None) -> list[int]:
    """Indices of ``cameras`` ordered into a loop: by angle of their centres around the mean
    centre, measured in ``reference``'s image plane (default: the first camera)."""
    if not cameras:
        return []
    ref = reference or cameras[0]
    centres = np.stack([ref.to_camera(c.center[None])[0] for c in cameras])
    rel = centres - centres.mean(0)
    angle = np.arctan2(rel[:, 1], rel[:, 0])
    return [int(i) for i in np.lexsort((np.hypot(rel[:, 0], rel[:, 1]), angle))]


def interpolate_cameras(path: list[Camera], t: float) -> Camera:
    """The camera at ``t`` ∈ [0, 1] along a closed path (t = 0 and t = 1 are ``path[0]``).

    Centres are interpolated linearly and rotations by spherical linear interpolation between
    consecutive cameras; intrinsics and size are those of the earlier camera of the segment.
    """
    from scipy.spatial.transform import Rotation, Slerp

    if not path:
        raise ValueError("camera path is empty")
    if not np.isfinite(t):
        raise ValueError(f"path position must be finite, got {t}")
    s = (float(t) % 1.0) * len(path)
    i = int(s) % len(path)
    f = s - int(s)
    a, b = path[i], path[(i + 1) % len(path)]
    if f < 1e-9 or a is b:
        return a
    rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a.R, b.R])))([f]).as_matrix()[0]
    centre = (1 - f) * a.center + f * b.center
    return Camera(a.K, rot, -rot @ centre, a.width, a.height)


def selection_cameras(selection: Selection, path_views: int = 12) -> tuple[list[Camera], list[str]]:
    """Cameras (and file stems) for per-view masks: the ones the selection records, else the
    volume's reference camera plus its :meth:`~nvos.volumes.Volume.camera_path` (named ``reference``, ``path00`` …)."""
    if selection.cameras:
        names = selection.camera_names or [f"view{i:03d}" for i in range(len(selection.cameras))]
        return list(selection.cameras), [_safe_stem(n, i) for i, n in enumerate(names)]
    path = selection.volume.camera_path(path_views)
    return [selection.volume.camera, *path], ["reference"] + [f"path{i:02d}" for i in range(len(path))]


def _safe_stem(name: str, index: int) -> str:
    """A file stem from a recorded view name: no separators or odd characters, never empty."""
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)).strip("._")
    return stem or f"view{index:03d}"


# ---------------------------------------------------------------- masks and volumes


def mask_pngs(selection: Selection, cameras: list[Camera] | None = None, names: list[str] | None = None,
              *, backend: str | None = None) -> Iterator[tuple[str, bytes]]:
    """``(file name, PNG bytes)`` of the rendered soft mask per camera (default cameras:
    :func:`selection_cameras`)."""
    if cameras is None:
        cameras, default_names = selection_cameras(selection)
        names = names or default_names
    names = names or [f"view{i:03d}" for i in range(len(cameras))]
    if len(names) != len(cameras):
        raise ValueError(f"got {len(names)} names for {len(cameras)} cameras")
    for name, cam in zip(names, cameras, strict=True):
        mask = selection.render_mask(cam, backend=backend)
        ok, data = cv2.imencode(".png", to_uint8(mask))
        if not ok:
            raise OSError(f"could not encode the mask of {name} as PNG")
        yield f"{name}.png", data.tobytes()


def export_masks(selection: Selection, folder: str | os.PathLike, cameras: list[Camera] | None = None,
                 names: list[str] | None = None, *, backend: str | None = None) -> list[Path]:
    """Write one mask PNG per camera into ``folder`` (see :func:`mask_pngs`)."""
    folder = Path(folder)
    out = []
    for name, data in mask_pngs(selection, cameras, names, backend=backend):
        out.append(atomic_write(folder / name, lambda tmp, data=data: tmp.write_bytes(data)))
    return out


def masks_zip(selection: Selection, cameras: list[Camera] | None = None, names: list[str] | None = None,
              *, backend: str | None = None) -> bytes:
    """The per-view mask PNGs as one zip archive (bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:  # PNGs are compressed already
        for name, data in mask_pngs(selection, cameras, names, backend=backend):
            z.writestr(name, data)
    return buf.getvalue()


def masked_volume(selection: Selection, remove: bool = False) -> Volume:
    """The volume with only the selected object (``α · m``), or with it removed (``α · (1 − m)``)."""
    m = selection.labels.to(selection.volume.alpha.dtype)
    return selection.volume.with_alpha(selection.volume.alpha * ((1 - m) if remove else m))


def npz_bytes(volume: Volume) -> bytes:
    """A volume file's bytes (what :meth:`~nvos.volumes.Volume.save` writes), for downloads."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return volume.save(Path(tmp) / f"{volume.kind}.npz").read_bytes()


# ---------------------------------------------------------------- geometry


@dataclass
class PointCloud:
    """Points of a selection: (N, 3) float64 world positions, (N, 3) uint8 RGB, (N,) float32 alpha."""

    points: np.ndarray
    colors: np.ndarray
    alpha: np.ndarray


def point_cloud(selection: Selection, min_alpha: float | None = None) -> PointCloud:
    """One point per selected voxel with alpha ≥ ``min_alpha`` (default: the selection's own
    ``min_alpha`` setting, else 1e-3)."""
    if min_alpha is None:
        min_alpha = float(selection.info.get("config", {}).get("min_alpha", 1e-3))
    volume = selection.volume
    keep = selection.labels & (volume.alpha >= min_alpha)
    index = torch.nonzero(keep).cpu().numpy()
    d, y, x = index.T if len(index) else (np.zeros(0, int),) * 3
    colors = volume.color[:3].detach().cpu().numpy()[:, d, y, x].T
    alpha = volume.alpha.detach().cpu().numpy()[d, y, x].astype(np.float32)
    return PointCloud(volume.world_points(index), to_uint8(np.ascontiguousarray(colors)), alpha)


@dataclass
class Mesh:
    """A triangle mesh: (V, 3) float64 world vertices, (F, 3) int64 faces, (V, 3) uint8 colours."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray


def mesh(selection: Selection, level: float = 0.5) -> Mesh:
    """Marching cubes on the selected density ``α · m`` (see the module docstring).

    Raises:
        ValueError: the density never reaches ``level`` (empty selection).
        ImportError: scikit-image is not installed (``pip install 'nvos[web]'``).
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as e:  # optional dependency
        raise ImportError("mesh export needs scikit-image: pip install 'nvos[web]' (or scikit-image)") from e
    volume = selection.volume
    density = (volume.alpha * selection.labels.to(volume.alpha.dtype)).detach().cpu().numpy().astype(np.float32)
    if not (density >= level).any():
        raise ValueError(f"the selected density never reaches level {level}: nothing to mesh "
                         f"({int(selection.labels.sum())} voxels selected)")
    padded = np.pad(density, 1)  # empty border: the surface closes
    verts, faces, _, _ = marching_cubes(padded, level=level, allow_degenerate=False)
    verts = verts - 1.0
    world = volume.world_points(verts)
    faces = faces.astype(np.int64)
    # Orient faces outward: the grid-to-world map may flip handedness.
    a, b, c = (world[faces[:, k]] for k in range(3))
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        faces = faces[:, ::-1].copy()
    near = np.rint(verts).astype(int)
    for k, n in enumerate(volume.shape):
        near[:, k] = near[:, k].clip(0, n - 1)
    colors = volume.color[:3].detach().cpu().numpy()[:, near[:, 0], near[:, 1], near[:, 2]].T
    return Mesh(world, faces, to_uint8(np.ascontiguousarray(colors)))


# ---------------------------------------------------------------- files


def ply_bytes(points: np.ndarray, colors: np.ndarray, faces: np.ndarray | None = None,
              alpha: np.ndarray | None = None) -> bytes:
    """A binary little-endian PLY: vertices (float x, y, z; uchar red, green, blue; optional
    float alpha) and optional triangles (``vertex_indices``)."""
    n = len(points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if alpha is not None:
        fields.append(("alpha", "<f4"))
    vert = np.empty(n, dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vert[name] = colors[:, k]
    if alpha is not None:
        vert["alpha"] = alpha
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by nvos", f"element vertex {n}"]
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    body = vert.tobytes()
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"] = 3
        face["i"] = faces
        body += face.tobytes()
    return ("\n".join([*header, "end_header"]) + "\n").encode("ascii") + body


def read_ply(path_or_bytes: str | os.PathLike | bytes) -> dict[str, np.ndarray]:
    """Read a binary little-endian PLY as :func:`ply_bytes` writes it.

    Returns:
        ``{"vertex": structured array, "faces": (F, 3) int64}`` (no ``faces`` without a face element).
    """
    data = path_or_bytes if isinstance(path_or_bytes, bytes) else Path(path_or_bytes).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError("not a PLY file (no 'ply' magic or no end_header)")
    lines = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError("only binary little-endian PLY files are supported")
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "uint": "<u4"}
    elements: list[tuple[str, int, list]] = []
    for line in lines:
        parts = line.split()
        if parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            elements[-1][2].append(parts[1:])
    out: dict[str, np.ndarray] = {}
    offset = end + len(b"end_header\n")
    for name, count, props in elements:
        if name == "face":
            if props != [["list", "uchar", "int", "vertex_indices"]]:
                raise ValueError(f"unsupported face properties {props}")
            face = np.frombuffer(data, dtype=[("n", "u1"), ("i", "<i4", (3,))], count=count, offset=offset)
            if count and (face["n"] != 3).any():
                raise ValueError("only triangle faces are supported")
            out["faces"] = face["i"].astype(np.int64)
            offset += face.nbytes
        else:
            dtype = np.dtype([(p[1], types[p[0]]) for p in props])
            arr = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            out[name] = arr
            offset += arr.nbytes
    return out


def obj_text(m: Mesh) -> str:
    """Wavefront OBJ of a mesh: ``v x y z r g b`` (vertex colours in [0, 1]) and 1-based ``f`` lines."""
    rgb = m.colors / 255.0
    lines = ["# written by nvos: marching cubes of a selection, world coordinates"]
    lines += [f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {c[0]:.4f} {c[1]:.4f} {c[2]:.4f}" for p, c in zip(m.vertices, rgb,
                                                                                                       strict=True)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces]
    return "\n".join(lines) + "\n"


def mesh_bytes(m: Mesh, suffix: str) -> bytes:
    """The mesh as ``.ply`` or ``.obj`` file bytes."""
    if suffix == ".ply":
        return ply_bytes(m.vertices, m.colors, m.faces)
    if suffix == ".obj":
        return obj_text(m).encode("ascii")
    raise ValueError(f"mesh files must end in one of {MESH_SUFFIXES}, got {suffix!r}")


def point_cloud_bytes(selection: Selection) -> bytes:
    pc = point_cloud(selection)
    return ply_bytes(pc.points, pc.colors, alpha=pc.alpha)


def export_selection(selection: Selection, *, ply: str | os.PathLike | None = None,
                     mesh_path: str | os.PathLike | None = None, masks: str | os.PathLike | None = None,
                     masked_mpi_path: str | os.PathLike | None = None, remove: bool = False,
                     level: float = 0.5, backend: str | None = None) -> dict[str, list[str]]:
    """Write the exports asked for; returns ``{kind: [paths]}``."""
    if mesh_path is not None and Path(mesh_path).suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"--mesh must end in one of {MESH_SUFFIXES}, got {mesh_path}")
    out: dict[str, list[str]] = {}
    if ply is not None:
        data = point_cloud_bytes(selection)
        out["ply"] = [str(atomic_write(ply, lambda tmp: tmp.write_bytes(data)))]
    if mesh_path is not None:
        data = mesh_bytes(mesh(selection, level), Path(mesh_path).suffix.lower())
        out["mesh"] = [str(atomic_write(mesh_path, lambda tmp: tmp.write_bytes(data)))]
    if masks is not None:
        out["masks"] = [str(p) for p in export_masks(selection, masks, backend=backend)]
    if masked_mpi_path is not None:
        out["masked_mpi"] = [str(masked_volume(selection, remove).save(masked_mpi_path))]
    return out


# ---------------------------------------------------------------- CLI


def register(subparsers) -> None:
    """Add ``nvos export`` to the CLI."""
    p = subparsers.add_parser(
        "export", help="write a selection's masks, masked volume, point cloud and mesh",
        description="Export a selection file (what Selection.save, nvos demo and nvos serve write): per-view mask "
                    "PNGs (the cameras the file records, else the reference camera plus a circle of novel views), "
                    "the masked MPI (object only, or removed with --remove), a coloured point cloud .ply and a "
                    "marching-cubes mesh (.ply or .obj, world coordinates).")
    p.add_argument("selection", help="selection .npz file")
    p.add_argument("--ply", metavar="PATH", help="write the selected voxels as a coloured point cloud (.ply)")
    p.add_argument("--mesh", metavar="PATH", help="write a mesh of the selected density (.ply or .obj)")
    p.add_argument("--masks", metavar="DIR", help="write one mask PNG per view into DIR")
    p.add_argument("--masked-mpi", metavar="PATH", help="write the MPI with only the object (.npz)")
    p.add_argument("--remove", action="store_true", help="--masked-mpi keeps everything but the object instead")
    p.add_argument("--level", type=float, default=0.5, help="mesh iso-level of alpha*mask (default: 0.5)")
    p.add_argument("--device", default="cpu", help="torch device: cpu or cuda (default: cpu)")

    def run(args) -> int:
        if not any((args.ply, args.mesh, args.masks, args.masked_mpi)):
            raise ValueError("nothing to export: give at least one of --ply, --mesh, --masks, --masked-mpi")
        selection = Selection.load(args.selection, args.device)
        written = export_selection(selection, ply=args.ply, mesh_path=args.mesh, masks=args.masks,
                                   masked_mpi_path=args.masked_mpi, remove=args.remove, level=args.level)
        for kind, paths in written.items():
            where = paths[0] if len(paths) == 1 else f"{len(paths)} files in {Path(paths[0]).parent}"
            print(f"{kind}: {where}")
        return 0

    p.set_defaults(run=run)
