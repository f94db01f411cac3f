"""`nvos serve`: a local web app to paint scribbles, select, look around and download.

The server is the standard library's :class:`~http.server.ThreadingHTTPServer`; the page is
static (``nvos/web/static``: HTML, CSS, one JavaScript file, no build step, nothing fetched
from the network). Everything the page does goes through the JSON API that
:data:`OPENAPI` documents (served at ``/openapi.json``), so scripts can drive it too:

1. ``POST /api/sessions`` → ``{"id": …}``: a private session (random 128-bit id).
2. ``POST /api/sessions/{id}/select`` with strokes on the reference view (``strokes``) and / or on
   any capture view or novel view along the camera path (``views``: ``{"view": NAME}`` or
   ``{"t": 0.3}`` with that view's ``strokes``) → a background selection job; poll
   ``GET /api/sessions/{id}/selection`` (stage, progress, error) or pass ``"wait": true``. A
   session keeps a :class:`~nvos.select.Selector`: strokes added since its last selection are a
   correction, which reuses that selection's work (lift surfaces, rendering operators, the cut's
   terms, the classifier as a warm start).
3. ``GET /api/sessions/{id}/mask.png`` (the mask in the reference view, or ``?view=NAME`` /
   ``?t=0.3`` in another), ``…/view.png?t=0.3`` (the cut-out from a camera at ``t`` ∈ [0, 1] along
   the capture's camera path), and downloads
   ``…/export/{masks.zip,object.npz,removed.npz,points.ply,mesh.ply,mesh.obj,selection.npz}``.
   ``GET /api/scene/view.png?view=NAME`` / ``?t=0.3``: the image a view's strokes are drawn on.

Safety: binds 127.0.0.1 unless told otherwise (and then refuses requests whose ``Host`` is
not a loopback name, against DNS rebinding); request bodies over :data:`MAX_BODY` bytes are
refused unread (413); strokes are validated (labels, radius, coordinates inside the image,
counts); no request string ever becomes a file path (static files are a fixed table,
downloads are generated in memory); sessions are keyed by unguessable ids and hold only their
own strokes and selection; a failing selection is reported as JSON and the server goes on.
Selections and renders run one at a time (the CPU / GPU is the bottleneck anyway).
"""

from __future__ import annotations

import json
import math
import re
import secrets
import sys
import threading
import time
import traceback
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np

from .. import export as ex
from ..camera import Camera
from ..config import option
from ..io_utils import to_uint8
from ..postprocess import PostprocessConfig, add_energy_options, energy_from_args
from ..scribbles import Scribbles, _draw
from ..select import SELECTION_FORMAT, SelectConfig, Selection, Selector, select
from ..volumes import Volume, load_volume

MAX_BODY = 1 << 20  #: largest request body accepted, bytes
MAX_STROKES = 512  #: strokes per selection request
MAX_POINTS = 1 << 16  #: points over all strokes of one request
MAX_RADIUS = 64  #: brush radius limit, pixels
MAX_SESSIONS = 16  #: live sessions; the least recently used idle one is dropped beyond this
SESSION_TTL = 3600.0  #: seconds an untouched session lives
LABELS = ("fg", "bg")
#: ``nvos serve``'s classifier step limit (SelectConfig's 400 costs ~4x the training time; on the
#: synthetic easy/default scene the test-view IoU was 0.905 at 100 steps vs 0.930 at 400)
INTERACTIVE_MAX_STEPS = 100
_SESSION_ID = re.compile(r"^[A-Za-z0-9_-]{22}$")  # secrets.token_urlsafe(16)
_LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")
EXPORTS = {  # download name -> (content type, description)
    "masks.zip": ("application/zip", "per-view mask PNGs (capture cameras, or reference + camera path)"),
    "object.npz": ("application/octet-stream", "the volume with only the selected object (its kind's .npz)"),
    "removed.npz": ("application/octet-stream", "the volume with the selected object removed (its kind's .npz)"),
    "points.ply": ("application/octet-stream", "coloured point cloud of the selected voxels (binary PLY)"),
    "mesh.ply": ("application/octet-stream", "marching-cubes mesh of the selection (binary PLY, world coords)"),
    "mesh.obj": ("text/plain; charset=utf-8", "marching-cubes mesh of the selection (Wavefront OBJ)"),
    "selection.npz": ("application/octet-stream", "the selection file (Selection.save; input of `nvos export`)"),
}
STATIC = {  # URL path -> (package file, content type): the only files the server ever reads
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}


@dataclass
class ServeConfig:
    """How ``nvos serve`` loads its scene and where it listens."""

    host: str = option("127.0.0.1", "address to bind; anything but loopback exposes the app to your network")
    port: int = option(8000, "TCP port (0: any free port, printed at start)")
    device: str = option("cpu", "torch device: cpu or cuda")
    size: str = option("default", "synthetic scenes: size tiny, small or default")
    mpi: str | None = option(None, "capture folders: the volume .npz (an MPI or a grid) fitted to it (default: "
                                          "FOLDER/mpi.npz)")
    path_views: int = option(12, "novel-view path length when the scene has no cameras of its own (volume files)")
    quiet: bool = option(False, "do not log requests")


class ApiError(Exception):
    """An error the client caused (or must hear about): HTTP status and a message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


# ---------------------------------------------------------------- scenes


@dataclass
class ServedScene:
    """What the app shows: the volume, the reference image, the novel-view path, capture cameras.

    Attributes:
        name: shown on the page.
        volume: the volume selections are made in (an MPI or a grid).
        image: (H, W, 3) float32 reference view (the photo when there is one, else the volume's render).
        path: closed loop of cameras for the novel-view slider.
        cameras, camera_names: the capture's cameras (recorded with selections for per-view
            masks), or ``None`` for a bare volume file.
        photos: the capture's views as (camera, photo) for the selection's multi-view refinement,
            or ``None`` when only the volume is known.
    """

    name: str
    volume: Volume
    image: np.ndarray
    path: list[Camera]
    cameras: list[Camera] | None = None
    camera_names: list[str] | None = None
    photos: list[tuple[Camera, np.ndarray]] | None = None


def load_served_scene(spec: str, config: ServeConfig | None = None) -> ServedScene:
    """Open SCENE for serving: ``synthetic:PRESET`` / ``PRESET``, a volume (MPI or grid) or
    selection ``.npz``, or a capture folder (read by ``nvos.io.load_scene``, with its fitted volume)."""
    from ..synthetic import PRESETS, make_scene

    config = config or ServeConfig()
    name = spec[len("synthetic:"):] if spec.startswith("synthetic:") else spec
    path = Path(spec)
    if spec.startswith("synthetic:") or (name in PRESETS and not path.exists()):
        scene = make_scene(name, config.size, device=config.device)  # generated where it is served (Taichi: one device)
        ref = scene.reference
        order = ex.order_cameras(scene.cameras, scene.cameras[ref])
        return ServedScene(f"synthetic:{name} ({config.size})", scene.gt_volume, scene.images[ref],
                           [scene.cameras[i] for i in order], list(scene.cameras), list(scene.names),
                           scene.photos())
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            tag = str(z["format"]) if "format" in z.files else None
        cameras = names = None
        if tag == SELECTION_FORMAT:
            selection = Selection.load(path, config.device)
            volume, cameras, names = selection.volume, selection.cameras, selection.camera_names
        else:
            volume = load_volume(path, config.device)
        return _volume_scene(path.name, volume, cameras, names, config)
    if path.is_dir():
        try:
            from ..io import load_scene
        except ImportError:
            raise ValueError(f"{spec}: reading capture folders needs nvos.io.load_scene, not in this version") from None
        scene = load_scene(path)
        volume_path = Path(config.mpi) if config.mpi else path / "mpi.npz"
        if not volume_path.is_file():
            raise FileNotFoundError(f"{spec}: no fitted volume for this capture at {volume_path}; fit one "
                                    f"(nvos fit) and pass --mpi PATH")
        volume = load_volume(volume_path, config.device)
        served = _volume_scene(path.name, volume, list(scene.cameras), list(scene.names), config)
        match = [i for i, c in enumerate(scene.cameras) if volume.is_reference(c)]
        if match:
            served.image = scene.images[match[0]].astype(np.float32)
        served.photos = scene.photos()
        return served
    raise FileNotFoundError(f"{spec}: not a synthetic preset ({', '.join(PRESETS)}), an .npz file or a folder")


def _volume_scene(name: str, volume: Volume, cameras, names, config: ServeConfig) -> ServedScene:
    image, _ = volume.render(volume.camera)
    image = np.clip(image.cpu().numpy().transpose(1, 2, 0), 0, 1).astype(np.float32)
    if cameras:
        path = [cameras[i] for i in ex.order_cameras(cameras, volume.camera)]
    else:
        path = volume.camera_path(config.path_views)
    return ServedScene(name, volume, image, path, cameras, names)


# ---------------------------------------------------------------- strokes


def parse_strokes(data: Any, size: tuple[int, int]) -> list[dict]:
    """Validate the ``strokes`` of a request: a list of ``{label, radius, points}``.

    Raises:
        ApiError(400): wrong types or counts; (422) points outside the image.
    """
    h, w = size
    if not isinstance(data, list):
        raise ApiError(400, "'strokes' must be a list of {label, radius, points} objects")
    if len(data) > MAX_STROKES:
        raise ApiError(400, f"at most {MAX_STROKES} strokes per request, got {len(data)}")
    out, total = [], 0
    for i, s in enumerate(data):
        if not isinstance(s, dict):
            raise ApiError(400, f"stroke {i} must be an object, got {type(s).__name__}")
        extra = set(s) - {"label", "radius", "points"}
        if extra:
            raise ApiError(400, f"stroke {i} has unknown fields {sorted(extra)}")
        label = s.get("label")
        if label not in LABELS:
            raise ApiError(400, f"stroke {i}: label must be one of {list(LABELS)}, got {label!r}")
        radius = s.get("radius", 3)
        if isinstance(radius, bool) or not isinstance(radius, int) or not 0 <= radius <= MAX_RADIUS:
            raise ApiError(400, f"stroke {i}: radius must be an integer in [0, {MAX_RADIUS}], got {radius!r}")
        points = s.get("points")
        if not isinstance(points, list) or not points:
            raise ApiError(400, f"stroke {i}: points must be a non-empty list of [x, y] pairs")
        total += len(points)
        if total > MAX_POINTS:
            raise ApiError(400, f"at most {MAX_POINTS} points over all strokes")
        for p in points:
            if (not isinstance(p, list) or len(p) != 2
                    or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in p)
                    or not all(math.isfinite(c) for c in p)):
                raise ApiError(400, f"stroke {i}: every point must be [x, y] with finite numbers, got {p!r}")
            if not (0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1):
                raise ApiError(422, f"stroke {i}: point {p} is outside the {w}x{h} image "
                                    f"(x in [0, {w - 1}], y in [0, {h - 1}])")
        out.append(dict(label=label, radius=radius, points=[[float(x), float(y)] for x, y in points]))
    return out


def rasterize(strokes: list[dict], size: tuple[int, int], view: int = 0) -> Scribbles:
    """Scribble masks from strokes (polylines of width 2·radius + 1) on view index ``view``; a later stroke
    paints over an earlier one of the other label."""
    fg, bg = np.zeros(size, bool), np.zeros(size, bool)
    for s in strokes:
        canvas = np.zeros(size, np.uint8)
        _draw(canvas, np.rint(np.array(s["points"])).astype(np.int32), s["radius"])
        paint = canvas > 0
        mine, other = (fg, bg) if s["label"] == "fg" else (bg, fg)
        mine |= paint
        other &= ~paint
    return Scribbles(fg, bg, view)


# ---------------------------------------------------------------- sessions


@dataclass
class Session:
    """One client's strokes, selection and job state (only ever reached through its id)."""

    id: str
    strokes: list[dict] = field(default_factory=list)  # the reference view's strokes of the last request
    views: list[dict] = field(default_factory=list)  # every stroked view of the last request: {view | t, strokes}
    selector: Selector | None = None  # made on the first selection; keeps what corrections reuse
    selection: Selection | None = None
    state: str = "idle"  # idle | queued | running | done | error
    stage: str = ""
    done: int = 0
    total: int = 0
    error: str | None = None
    version: int = 0  # increments with every finished selection
    seconds: float | None = None
    mask_png: bytes = b""  # reference-view mask of the current selection
    touched: float = field(default_factory=time.monotonic)
    finished: threading.Event = field(default_factory=threading.Event)

    @property
    def busy(self) -> bool:
        return self.state in ("queued", "running")

    def status(self) -> dict[str, Any]:
        s = self.selection
        return dict(id=self.id, state=self.state, stage=self.stage, done=self.done, total=self.total,
                    error=self.error, version=self.version, seconds=self.seconds,
                    strokes=sum(len(v["strokes"]) for v in self.views),
                    warm_start=None if s is None else s.info.get("update", {}).get("warm_start"),
                    selected_voxels=None if s is None else int(s.info.get("selected_voxels", int(s.labels.sum()))),
                    timings=None if s is None else s.info.get("timings"))


class App:
    """The web app without the HTTP layer: ``handle(method, path, query, body)`` → response."""

    def __init__(self, scene: ServedScene, select_config: SelectConfig | None = None,
                 postprocess_config: PostprocessConfig | None = None):
        self.scene = scene
        self.select_config = replace(select_config or SelectConfig(), progress=False)
        self.postprocess_config = postprocess_config or PostprocessConfig()
        self.sessions: OrderedDict[str, Session] = OrderedDict()
        self._sessions_lock = threading.Lock()
        self._compute = threading.Lock()  # one selection / render at a time
        self._reference_png = _png(scene.image)

    @property
    def size(self) -> tuple[int, int]:
        return self.scene.volume.camera.size

    def warm_up(self) -> threading.Thread:
        """Compile the kernels a selection uses (Taichi compiles per signature, not per size) with a
        throw-away selection on a tiny synthetic scene of the served volume's kind (``easy``: an MPI,
        ``orbit``: a grid), on a worker thread holding the compute lock, so the first user's Select is as
        fast as later ones."""
        def run() -> None:
            from ..scribbles import generate_scribbles
            from ..synthetic import make_scene

            with self._compute:
                try:
                    # generated on the served volume's device: an orbit's photos are rendered with the kernels,
                    # and Taichi runs on one device a process
                    tiny = make_scene("orbit" if self.scene.volume.kind == "grid" else "easy", "tiny",
                                      device=self.scene.volume.device)
                    volume = tiny.gt_volume
                    scribbles = generate_scribbles(tiny.object_mask(tiny.reference), view=tiny.reference)
                    selection = select(volume, scribbles, volume.camera, replace(self.select_config, max_steps=5),
                                       postprocess_config=self.postprocess_config)
                    selection.render(volume.camera_path(1)[0], backend=self.select_config.backend)
                except Exception:  # noqa: BLE001 - warming up is an optimisation only
                    traceback.print_exc(file=sys.stderr)

        thread = threading.Thread(target=run, daemon=True, name="nvos-warm-up")
        thread.start()
        return thread

    # -- sessions

    def new_session(self) -> Session:
        with self._sessions_lock:
            now = time.monotonic()
            for sid in [k for k, s in self.sessions.items() if now - s.touched > SESSION_TTL and not s.busy]:
                del self.sessions[sid]
            while len(self.sessions) >= MAX_SESSIONS:
                idle = next((k for k, s in self.sessions.items() if not s.busy), None)
                if idle is None:
                    raise ApiError(503, f"all {MAX_SESSIONS} sessions are busy selecting; try again shortly")
                del self.sessions[idle]  # least recently used idle session
            session = Session(secrets.token_urlsafe(16))
            self.sessions[session.id] = session
            return session

    def session(self, sid: str) -> Session:
        with self._sessions_lock:
            s = self.sessions.get(sid) if _SESSION_ID.match(sid) else None
            if s is None:
                raise ApiError(404, "unknown session id (expired or never created): POST /api/sessions for a new one")
            s.touched = time.monotonic()
            self.sessions.move_to_end(sid)
            return s

    # -- views

    @property
    def view_names(self) -> list[str]:
        """The capture views strokes may be drawn on, by name (a bare volume file: its reference view only)."""
        return list(self.scene.camera_names) if self.scene.cameras and self.scene.camera_names else ["reference"]

    @property
    def reference_name(self) -> str:
        cameras = self.scene.cameras or []
        match = [i for i, c in enumerate(cameras) if self.scene.volume.is_reference(c)]
        return self.view_names[match[0]] if match and self.scene.camera_names else "reference"

    def camera(self, view: dict) -> Camera:
        """The camera of a view given as ``{"view": NAME}`` (a capture view) or ``{"t": T}`` (a novel view at
        ``T`` ∈ [0, 1] along the camera path); ``{}``: the reference view."""
        if "t" in view:
            t = view["t"]
            if isinstance(t, bool) or not isinstance(t, int | float) or not (math.isfinite(t) and 0 <= t <= 1):
                raise ApiError(400, f"t must be a number in [0, 1], got {t!r}")
            return ex.interpolate_cameras(self.scene.path, float(t))
        name = view.get("view", self.reference_name)
        if name == self.reference_name:
            return self.scene.volume.camera
        if not isinstance(name, str) or name not in self.view_names:
            raise ApiError(422, f"unknown view {str(name)[:40]!r}; views: {', '.join(self.view_names[:8])}"
                                f"{' …' if len(self.view_names) > 8 else ''}")
        return self.scene.cameras[self.view_names.index(name)]

    def view_image(self, view: dict) -> bytes:
        """PNG of the image a view's strokes are drawn on: its photo, else the volume rendered into it."""
        camera = self.camera(view)
        for c, photo in self.scene.photos or []:
            if c.same_as(camera):
                return _png(photo)
        if camera.same_as(self.scene.volume.camera):
            return self._reference_png
        with self._compute:
            image, _ = self.scene.volume.render(camera, backend=self.select_config.backend)
        return _png(np.clip(image.cpu().numpy().transpose(1, 2, 0), 0, 1))

    def parse_views(self, req: dict) -> list[dict]:
        """The stroked views of a select request: ``strokes`` (the reference view) and ``views`` entries
        (``{"view": NAME, "strokes": [...]}`` or ``{"t": T, "strokes": [...]}``), validated, with their cameras."""
        views = []
        if "strokes" in req:
            views.append({"view": self.reference_name, "strokes": req["strokes"]})
        entries = req.get("views", [])
        if not isinstance(entries, list):
            raise ApiError(400, "'views' must be a list of {view or t, strokes} objects")
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict) or "strokes" not in entry or not ({"view", "t"} & set(entry)):
                raise ApiError(400, f"views[{i}] must be an object with 'strokes' and 'view' (a name) or 't'")
            extra = set(entry) - {"view", "t", "strokes"}
            if extra:
                raise ApiError(400, f"views[{i}] has unknown fields {sorted(extra)}")
            if {"view", "t"} <= set(entry):
                raise ApiError(400, f"views[{i}]: give 'view' or 't', not both")
            views.append(dict(entry))
        if not views:
            raise ApiError(400, "give 'strokes' (on the reference view) or 'views' (strokes per view)")
        total = 0
        for v in views:
            v["camera"] = self.camera(v)
            v["strokes"] = parse_strokes(v["strokes"], v["camera"].size)
            total += len(v["strokes"])
        if total > MAX_STROKES:
            raise ApiError(400, f"at most {MAX_STROKES} strokes per request, got {total}")
        if sum(len(s["points"]) for v in views for s in v["strokes"]) > MAX_POINTS:
            raise ApiError(400, f"at most {MAX_POINTS} points over all strokes")
        return views

    # -- selection

    def start_selection(self, session: Session, views: list[dict]) -> None:
        strokes: list[tuple[Camera, Scribbles]] = []  # one entry per camera: a view named twice is united
        for v in views:
            if not v["strokes"]:
                continue
            index = next((i for i, c in enumerate(self.scene.cameras or []) if c.same_as(v["camera"])), -1)
            new = rasterize(v["strokes"], v["camera"].size, index)  # view index: -1 off the capture's views
            i = next((i for i, (c, _) in enumerate(strokes) if c.same_as(v["camera"])), None)
            if i is None:
                strokes.append((v["camera"], new))
            else:
                old = strokes[i][1]
                strokes[i] = (v["camera"], Scribbles(old.positive | new.positive & ~new.negative,
                                                     old.negative & ~new.positive | new.negative, index))
        if not any(s.positive.any() for _, s in strokes):
            raise ApiError(422, "draw at least one foreground (fg) stroke before selecting")
        if not any(s.negative.any() for _, s in strokes):
            raise ApiError(422, "draw at least one background (bg) stroke before selecting")
        with self._sessions_lock:
            if session.busy:
                raise ApiError(409, "a selection is already running for this client session; wait for it to finish")
            session.views = [{k: v[k] for k in ("view", "t", "strokes") if k in v} for v in views]
            session.strokes = next((v["strokes"] for v in views if v.get("view") == self.reference_name), [])
            session.state, session.stage, session.done, session.total = "queued", "queued", 0, 0
            session.error = None
            session.finished.clear()
        threading.Thread(target=self._run_selection, args=(session, strokes), daemon=True,
                         name=f"select-{session.id[:6]}").start()

    def _run_selection(self, session: Session, strokes: list[tuple[Camera, Scribbles]]) -> None:
        t0 = time.perf_counter()
        try:
            with self._compute:
                session.state, session.stage = "running", "lift"

                def on_stage(name: str, done: int, total: int) -> None:
                    session.stage, session.done, session.total = name, done, total

                if session.selector is None:
                    session.selector = Selector(self.scene.volume, self.select_config, photos=self.scene.photos,
                                                postprocess_config=self.postprocess_config)
                selection = session.selector.select(strokes, on_stage=on_stage)
                selection.cameras, selection.camera_names = self.scene.cameras, self.scene.camera_names
                # Render the reference mask now, inside the job: the overlay then costs nothing.
                mask = selection.render_mask(self.scene.volume.camera, backend=self.select_config.backend)
            session.selection, session.mask_png = selection, _png(mask)
            session.seconds = time.perf_counter() - t0
            session.version += 1
            session.state, session.stage = "done", "done"
        except Exception as e:  # noqa: BLE001 - any failure is reported to the page, the server goes on
            session.state, session.stage = "error", "error"
            session.error = str(e) if isinstance(e, ValueError) else f"selection failed: {type(e).__name__}: {e}"
            if not isinstance(e, ValueError):
                traceback.print_exc(file=sys.stderr)
        finally:
            session.finished.set()

    def _selection(self, session: Session) -> Selection:
        if session.selection is None:
            raise ApiError(409, "no selection yet for this client session: POST /api/sessions/{id}/select first")
        return session.selection

    def render_mask(self, session: Session, view: dict) -> bytes:
        """PNG of the selection's mask in a view (``{}``: the reference view, rendered with the selection)."""
        selection = self._selection(session)
        if not view:
            return session.mask_png
        camera = self.camera(view)
        with self._compute:
            mask = selection.render_mask(camera, backend=self.select_config.backend)
        return _png(mask)

    def render_view(self, session: Session, t: float) -> bytes:
        selection = self._selection(session)
        camera = ex.interpolate_cameras(self.scene.path, t)
        with self._compute:
            _, cutout = selection.render(camera, backend=self.select_config.backend)
        return _png(cutout)

    def export(self, session: Session, name: str) -> bytes:
        selection = self._selection(session)
        with self._compute:
            if name == "masks.zip":
                return ex.masks_zip(selection, backend=self.select_config.backend)
            if name in ("object.npz", "removed.npz"):
                return ex.npz_bytes(ex.masked_volume(selection, remove=name == "removed.npz"))
            if name == "points.ply":
                return ex.point_cloud_bytes(selection)
            if name in ("mesh.ply", "mesh.obj"):
                try:
                    return ex.mesh_bytes(ex.mesh(selection), Path(name).suffix)
                except (ValueError, ImportError) as e:
                    raise ApiError(409 if isinstance(e, ValueError) else 501, str(e)) from None
            if name == "selection.npz":
                import tempfile

                with tempfile.TemporaryDirectory() as tmp:
                    return selection.save(Path(tmp) / "selection.npz").read_bytes()
        raise ApiError(404, f"unknown export {name!r}; one of {sorted(EXPORTS)}")

    # -- routing

    def handle(self, method: str, path: str, query: dict[str, list[str]], body: bytes | None) -> tuple:
        """Route one request. Returns ``(status, content type, body bytes, extra headers)``."""
        if path in STATIC and method == "GET":
            name, ctype = STATIC[path]
            return 200, ctype, resources.files("nvos.web").joinpath("static", name).read_bytes(), {}
        if path == "/openapi.json" and method == "GET":
            return _json(200, OPENAPI)
        if path == "/api/scene" and method == "GET":
            h, w = self.size
            return _json(200, dict(name=self.scene.name, width=w, height=h, path_views=len(self.scene.path),
                                   views=self.view_names, reference_view=self.reference_name,
                                   labels=list(LABELS), max_radius=MAX_RADIUS,
                                   volume=dict(kind=self.scene.volume.kind, shape=list(self.scene.volume.shape)),
                                   config=asdict(self.select_config)))
        if path == "/api/scene/reference.png" and method == "GET":
            return 200, "image/png", self._reference_png, {}
        if path == "/api/scene/view.png" and method == "GET":
            return 200, "image/png", self.view_image(_query_view(query)), {}
        if path == "/api/sessions" and method == "POST":
            return _json(201, self.new_session().status())
        parts = path.split("/")
        if len(parts) < 4 or parts[:3] != ["", "api", "sessions"]:
            raise ApiError(404, f"no such endpoint: {method} {path[:80]}")
        session, rest = self.session(parts[3]), "/".join(parts[4:])
        if rest == "" and method == "GET":
            return _json(200, {**session.status(), "stroke_list": session.strokes, "views": session.views})
        if rest == "" and method == "DELETE":
            with self._sessions_lock:
                self.sessions.pop(session.id, None)
            return 204, "application/json", b"", {}
        if rest == "select" and method == "POST":
            req = _json_body(body)
            extra = set(req) - {"strokes", "views", "wait"}
            if extra:
                raise ApiError(400, f"unknown fields {sorted(extra)}; expected 'strokes' and / or 'views', "
                                    f"and optional 'wait'")
            wait = req.get("wait", False)
            if not isinstance(wait, bool):
                raise ApiError(400, "'wait' must be true or false")
            self.start_selection(session, self.parse_views(req))
            if not wait:
                return _json(202, session.status())
            session.finished.wait()
            return _json(200 if session.state == "done" else 422, session.status())
        if rest == "selection" and method == "GET":
            return _json(200, session.status())
        if rest == "mask.png" and method == "GET":
            return 200, "image/png", self.render_mask(session, _query_view(query)), {}
        if rest == "view.png" and method == "GET":
            return 200, "image/png", self.render_view(session, _query_t(query)), {}
        if rest.startswith("export/") and method == "GET":
            name = rest[len("export/"):]
            if name not in EXPORTS:
                raise ApiError(404, f"unknown export {name[:40]!r}; one of {sorted(EXPORTS)}")
            data = self.export(session, name)
            return 200, EXPORTS[name][0], data, {"Content-Disposition": f'attachment; filename="nvos-{name}"'}
        raise ApiError(405 if rest in ("", "select", "selection", "mask.png", "view.png") else 404,
                       f"no such endpoint: {method} {path[:80]}")


def _query_view(query: dict[str, list[str]]) -> dict:
    """``?view=NAME`` or ``?t=T`` as a view (``{}`` when neither: the reference view)."""
    if "view" in query:
        return {"view": query["view"][-1]}
    return {"t": _query_t(query)} if "t" in query else {}


def _query_t(query: dict[str, list[str]]) -> float:
    raw = query.get("t", ["0"])[-1]
    try:
        t = float(raw)
    except ValueError:
        raise ApiError(400, f"t must be a number in [0, 1], got {raw[:20]!r}") from None
    if not (math.isfinite(t) and 0 <= t <= 1):
        raise ApiError(400, f"t must be a number in [0, 1], got {raw[:20]!r}")
    return t


def _json_body(body: bytes | None) -> dict:
    if not body:
        raise ApiError(400, "request body must be a JSON object")
    try:
        data = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ApiError(400, f"request body is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise ApiError(400, f"request body must be a JSON object, got {type(data).__name__}")
    return data


def _json(status: int, data: Any) -> tuple:
    return status, "application/json", json.dumps(data, default=str).encode(), {}


def _png(image: np.ndarray) -> bytes:
    image = to_uint8(np.asarray(image))
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


# ---------------------------------------------------------------- HTTP layer


class Handler(BaseHTTPRequestHandler):
    """HTTP/1.1 front of an :class:`App` (set as ``server.app``)."""

    protocol_version = "HTTP/1.1"
    server_version = "nvos"
    timeout = 30  # seconds a slow client may stall a read: no thread hangs forever

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        self._dispatch("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._dispatch("POST")

    def do_DELETE(self) -> None:  # noqa: N802
        self._dispatch("DELETE")

    def do_PUT(self) -> None:  # noqa: N802
        self._dispatch("PUT")

    def _dispatch(self, method: str) -> None:
        try:
            self._check_host()
            body = self._read_body() if method in ("POST", "PUT") else None
            url = urlsplit(self.path)
            status, ctype, data, headers = self.server.app.handle(method, url.path, parse_qs(url.query), body)
        except ApiError as e:
            status, ctype, data, headers = _json(e.status, {"error": {"status": e.status, "message": e.message}})
        except Exception as e:  # noqa: BLE001 - a bug answers 500, the server keeps serving
            traceback.print_exc(file=sys.stderr)
            status, ctype, data, headers = _json(500, {"error": {"status": 500, "message": f"{type(e).__name__}: {e}"}})
        try:
            self._send(method, status, ctype, data, headers)
        except (BrokenPipeError, ConnectionResetError):  # the client went away (e.g. a superseded image)
            self.close_connection = True

    def _send(self, method: str, status: int, ctype: str, data: bytes, headers: dict) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy",
                         "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; object-src 'none'")
        for k, v in headers.items():
            self.send_header(k, v)
        self.end_headers()
        if method != "HEAD":
            self.wfile.write(data)

    def _check_host(self) -> None:
        if not self.server.loopback_only:
            return
        host = (self.headers.get("Host") or "").strip()
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
        if name not in _LOOPBACK_HOSTS:
            raise ApiError(421, f"this server answers loopback hosts only, got Host {host[:60]!r}")

    def _read_body(self) -> bytes:
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise ApiError(411, "send a Content-Length (chunked bodies are not accepted)")
        raw = self.headers.get("Content-Length")
        try:
            n = int(raw) if raw is not None else 0
        except ValueError:
            self.close_connection = True
            raise ApiError(400, f"bad Content-Length {raw[:20]!r}") from None
        if n < 0:
            self.close_connection = True
            raise ApiError(400, "bad Content-Length")
        if n > MAX_BODY:
            self.close_connection = True  # the body stays unread: drop the connection after answering
            raise ApiError(413, f"request body of {n} bytes exceeds the {MAX_BODY}-byte limit")
        try:
            body = self.rfile.read(n)
        except TimeoutError:
            body = b""
        if len(body) != n:
            self.close_connection = True
            raise ApiError(408, f"request body ended after {len(body)} of {n} bytes")
        return body

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - http.server's signature
        if not self.server.quiet:
            sys.stderr.write(f"nvos serve: {self.address_string()} {format % args}\n")


class Server(ThreadingHTTPServer):
    """A threading HTTP server carrying the :class:`App`."""

    daemon_threads = True

    def __init__(self, app: App, host: str = "127.0.0.1", port: int = 8000, quiet: bool = False):
        super().__init__((host, port), Handler)
        self.app = app
        self.quiet = quiet
        self.loopback_only = host in ("127.0.0.1", "localhost", "::1")

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"


def serve_in_thread(app: App, host: str = "127.0.0.1", port: int = 0, quiet: bool = True) -> Server:
    """Start a server on a background thread (tests, notebooks); stop with ``server.shutdown()``."""
    server = Server(app, host, port, quiet)
    threading.Thread(target=server.serve_forever, daemon=True, name="nvos-serve").start()
    return server


# ---------------------------------------------------------------- OpenAPI

_ERROR = {"$ref": "#/components/schemas/Error"}
_STATUS = {"$ref": "#/components/schemas/Status"}


def _resp(description: str, schema: dict | None = None, ctype: str = "application/json") -> dict:
    r: dict[str, Any] = {"description": description}
    if schema is not None:
        r["content"] = {ctype: {"schema": schema}}
    return r


_ERRORS = {str(c): _resp(d, _ERROR) for c, d in (
    (400, "malformed request (bad JSON, wrong types)"), (404, "unknown session or endpoint"),
    (409, "no selection yet / a selection is running"), (413, "body too large"),
    (422, "strokes outside the image, missing fg/bg strokes, or the selection failed"))}
_SID = [{"name": "id", "in": "path", "required": True, "schema": {"type": "string", "pattern": _SESSION_ID.pattern}}]
_VIEW_QUERY = [{"name": "view", "in": "query", "required": False, "schema": {"type": "string"},
                "description": "a capture view's name"},
               {"name": "t", "in": "query", "required": False, "schema": {"type": "number", "minimum": 0, "maximum": 1},
                "description": "a novel view at this position along the camera path"}]

OPENAPI: dict[str, Any] = {
    "openapi": "3.1.0",
    "info": {"title": "nvos serve", "version": "1",
             "description": "Scribble-based object selection in a volume (an MPI or a grid). Create a session, POST "
                            "strokes drawn on the reference view to /select, poll /selection, then fetch the mask, "
                            "novel views and exports. Pixel "
                            "coordinates: x = column, y = row, pixel centres at integers."},
    "paths": {
        "/api/scene": {"get": {"summary": "The scene: name, reference view size, path length, limits",
                               "responses": {"200": _resp("scene", {"type": "object"})}}},
        "/api/scene/reference.png": {"get": {"summary": "The reference view the strokes are drawn on",
                                             "responses": {"200": _resp("PNG", {"type": "string",
                                                                                "format": "binary"}, "image/png")}}},
        "/api/scene/view.png": {"get": {"summary": "The image of a capture view (?view=NAME: its photo) or of a "
                                                   "novel view along the camera path (?t=T: the volume rendered)",
                                        "parameters": [*_VIEW_QUERY],
                                        "responses": {"200": _resp("PNG", {"type": "string", "format": "binary"},
                                                                   "image/png"), "400": _ERRORS["400"],
                                                      "422": _ERRORS["422"]}}},
        "/api/sessions": {"post": {"summary": "Create a private session (random id)",
                                   "responses": {"201": _resp("new session", _STATUS), "503": _resp("full", _ERROR)}}},
        "/api/sessions/{id}": {
            "parameters": _SID,
            "get": {"summary": "Session status and its last strokes", "responses": {"200": _resp("status", _STATUS),
                                                                                   "404": _ERRORS["404"]}},
            "delete": {"summary": "Drop the session", "responses": {"204": _resp("deleted"), "404": _ERRORS["404"]}}},
        "/api/sessions/{id}/select": {
            "parameters": _SID,
            "post": {"summary": "Start a selection from strokes on the reference view",
                     "requestBody": {"required": True, "content": {"application/json": {
                         "schema": {"$ref": "#/components/schemas/SelectRequest"}}}},
                     "responses": {"202": _resp("started (poll /selection)", _STATUS),
                                   "200": _resp("finished (wait=true)", _STATUS), **_ERRORS}}},
        "/api/sessions/{id}/selection": {
            "parameters": _SID,
            "get": {"summary": "Selection job state: queued, running (stage, done/total), done or error",
                    "responses": {"200": _resp("status", _STATUS), "404": _ERRORS["404"]}}},
        "/api/sessions/{id}/mask.png": {
            "parameters": [*_SID, *_VIEW_QUERY],
            "get": {"summary": "Soft mask of the selection (8-bit; selected where >= 128) in the reference view, "
                               "or in ?view=NAME / ?t=T",
                    "responses": {"200": _resp("PNG", {"type": "string", "format": "binary"}, "image/png"),
                                  "404": _ERRORS["404"], "409": _ERRORS["409"]}}},
        "/api/sessions/{id}/view.png": {
            "parameters": [*_SID, {"name": "t", "in": "query", "required": False,
                                   "schema": {"type": "number", "minimum": 0, "maximum": 1, "default": 0},
                                   "description": "position along the closed camera path"}],
            "get": {"summary": "Cut-out of the selection (on black) from a camera along the capture's path",
                    "responses": {"200": _resp("PNG", {"type": "string", "format": "binary"}, "image/png"),
                                  "400": _ERRORS["400"], "404": _ERRORS["404"], "409": _ERRORS["409"]}}},
        "/api/sessions/{id}/export/{name}": {
            "parameters": [*_SID, {"name": "name", "in": "path", "required": True,
                                   "schema": {"type": "string", "enum": sorted(EXPORTS)},
                                   "description": "; ".join(f"{k}: {v[1]}" for k, v in EXPORTS.items())}],
            "get": {"summary": "Download an export of the current selection",
                    "responses": {"200": _resp("file", {"type": "string", "format": "binary"},
                                               "application/octet-stream"),
                                  "404": _ERRORS["404"], "409": _ERRORS["409"]}}},
        "/openapi.json": {"get": {"summary": "This document", "responses": {"200": _resp("OpenAPI 3.1")}}},
    },
    "components": {"schemas": {
        "Error": {"type": "object", "required": ["error"], "properties": {"error": {
            "type": "object", "properties": {"status": {"type": "integer"}, "message": {"type": "string"}}}}},
        "Stroke": {"type": "object", "required": ["label", "points"], "additionalProperties": False, "properties": {
            "label": {"type": "string", "enum": list(LABELS), "description": "fg = object, bg = not the object"},
            "radius": {"type": "integer", "minimum": 0, "maximum": MAX_RADIUS, "default": 3,
                       "description": "brush radius in pixels (stroke width 2 radius + 1)"},
            "points": {"type": "array", "minItems": 1, "items": {
                "type": "array", "minItems": 2, "maxItems": 2, "items": {"type": "number"}},
                "description": "[x, y] pixel positions inside the reference view, in drawing order"}}},
        "SelectRequest": {"type": "object", "additionalProperties": False, "properties": {
            "strokes": {"type": "array", "maxItems": MAX_STROKES, "items": {"$ref": "#/components/schemas/Stroke"},
                        "description": "strokes on the reference view; later strokes paint over earlier ones"},
            "views": {"type": "array", "items": {"$ref": "#/components/schemas/ViewStrokes"},
                      "description": f"strokes per view (any capture view, or a novel view along the path); "
                                     f"at most {MAX_STROKES} strokes and {MAX_POINTS} points over all views. Strokes "
                                     f"that only add to the last request's are a correction: it reuses that "
                                     f"selection's work"},
            "wait": {"type": "boolean", "default": False, "description": "answer when the selection is done"}}},
        "ViewStrokes": {"type": "object", "required": ["strokes"], "additionalProperties": False, "properties": {
            "view": {"type": "string", "description": "a capture view's name (GET /api/scene: views)"},
            "t": {"type": "number", "minimum": 0, "maximum": 1, "description": "a novel view along the path"},
            "strokes": {"type": "array", "items": {"$ref": "#/components/schemas/Stroke"}}}},
        "Status": {"type": "object", "properties": {
            "id": {"type": "string"}, "state": {"type": "string", "enum": ["idle", "queued", "running", "done",
                                                                          "error"]},
            "stage": {"type": "string"}, "done": {"type": "integer"}, "total": {"type": "integer"},
            "error": {"type": ["string", "null"]}, "version": {"type": "integer"},
            "seconds": {"type": ["number", "null"]}, "strokes": {"type": "integer"},
            "selected_voxels": {"type": ["integer", "null"]}, "timings": {"type": ["object", "null"]}}},
    }},
}


# ---------------------------------------------------------------- CLI


def register(subparsers) -> None:
    """Add ``nvos serve`` to the CLI."""
    from ..config import add_options, from_args

    p = subparsers.add_parser(
        "serve", help="a local web app: paint scribbles, select, look around, download exports",
        description="Serve a web page on which you paint foreground (blue) and background (red) strokes on the "
                    "reference view, press Select, see the mask and the cut-out from novel viewpoints, and download "
                    "masks, masked volumes, a point cloud and a mesh. SCENE: a synthetic preset (synthetic:easy or "
                    "easy), a volume (MPI or grid) or selection .npz, or a capture folder with its fitted volume. "
                    "The JSON API is described at /openapi.json.")
    p.add_argument("scene", metavar="SCENE", help="synthetic:PRESET, PRESET, FILE.npz or a capture folder")
    add_options(p, ServeConfig)
    add_options(p, SelectConfig, skip=("max_steps",))
    p.add_argument("--max-steps", type=int, default=INTERACTIVE_MAX_STEPS, dest="max_steps",
                   help="classifier: most Adam steps (a 10%% held-out split picks the number); fewer than "
                        f"`nvos demo` for interactive speed (default: {INTERACTIVE_MAX_STEPS})")
    add_energy_options(p)
    p.set_defaults(progress=False)

    def run(args) -> int:
        config = from_args(ServeConfig, args)
        print(f"nvos serve: loading {args.scene} …", file=sys.stderr)
        app = App(load_served_scene(args.scene, config), from_args(SelectConfig, args), energy_from_args(args))
        server = Server(app, config.host, config.port, config.quiet)
        app.warm_up()
        if not server.loopback_only:
            print(f"nvos serve: warning: listening on {config.host}: anyone who can reach it can use the app",
                  file=sys.stderr)
        print(f"nvos serve: {app.scene.name} at {server.url}  (Ctrl-C stops)", flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()
        return 0

    p.set_defaults(run=run)
