"""The web app's JSON API: the happy path, and every bad request answered with a clear 4xx."""

import http.client
import json
import threading
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
import torch

from nvos.scribbles import dilate
from nvos.select import SelectConfig
from nvos.synthetic import make_scene
from nvos.volumes import MPI
from nvos.web.server import MAX_BODY, OPENAPI, App, ServedScene, load_served_scene, serve_in_thread

FAST = SelectConfig(max_steps=30, progress=False)


def request(server, method, path, body=None, raw=None, headers=None):
    """(status, parsed JSON or bytes) of one request; never raises for HTTP errors."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(server.url.rstrip("/") + path, data=data, method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=600) as r:
            status, ctype, payload = r.status, r.headers["Content-Type"], r.read()
    except urllib.error.HTTPError as e:
        status, ctype, payload = e.code, e.headers["Content-Type"], e.read()
    return status, json.loads(payload) if ctype == "application/json" and payload else payload


@pytest.fixture(scope="module")
def scene():
    return make_scene("easy", "tiny")


@pytest.fixture(scope="module")
def server(scene):
    app = App(load_served_scene("synthetic:easy", _tiny()), FAST)
    srv = serve_in_thread(app)
    yield srv
    srv.shutdown()
    srv.server_close()


def _tiny():
    from nvos.web.server import ServeConfig

    return ServeConfig(size="tiny")


def strokes_for(scene, fg_shift=0):
    """A fg stroke across the target's centre and a bg stroke along the top of the reference view."""
    mask = scene.object_mask(scene.reference)
    ys, xs = np.nonzero(mask)
    cy, cx = int(ys.mean()), int(xs.mean()) + fg_shift
    return [{"label": "fg", "radius": 1, "points": [[cx - 3, cy], [cx + 3, cy]]},
            {"label": "bg", "radius": 1, "points": [[1, 2], [20, 2], [46, 3], [46, 30]]}]


def new_session(server):
    status, body = request(server, "POST", "/api/sessions")
    assert status == 201
    return body["id"]


def test_openapi_documents_every_route(server):
    status, spec = request(server, "GET", "/openapi.json")
    assert status == 200 and spec == json.loads(json.dumps(OPENAPI))
    assert spec["openapi"].startswith("3.")
    for route in ("/api/scene", "/api/sessions", "/api/sessions/{id}/select", "/api/sessions/{id}/selection",
                  "/api/sessions/{id}/mask.png", "/api/sessions/{id}/view.png", "/api/sessions/{id}/export/{name}"):
        assert route in spec["paths"]


def test_select_round_trip_and_downloads(server, scene):
    sid = new_session(server)
    status, s = request(server, "POST", f"/api/sessions/{sid}/select", {"strokes": strokes_for(scene), "wait": True})
    assert status == 200 and s["state"] == "done" and s["version"] == 1 and s["selected_voxels"] > 0, s
    status, png = request(server, "GET", f"/api/sessions/{sid}/mask.png")
    mask = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert status == 200 and mask.shape == scene.size
    gt = scene.object_mask(scene.reference)
    assert (mask >= 128)[gt].mean() > 0.5 and (mask >= 128)[~gt].mean() < 0.1
    a = request(server, "GET", f"/api/sessions/{sid}/view.png?t=0")[1]
    b = request(server, "GET", f"/api/sessions/{sid}/view.png?t=0.5")[1]
    assert a != b
    for name in ("masks.zip", "object.npz", "removed.npz", "points.ply", "mesh.ply", "mesh.obj", "selection.npz"):
        status, data = request(server, "GET", f"/api/sessions/{sid}/export/{name}")
        assert status == 200 and len(data) > 100, name
    status, info = request(server, "GET", f"/api/sessions/{sid}")
    assert status == 200 and info["stroke_list"] == json.loads(json.dumps(strokes_for(scene)))


def test_strokes_on_several_views_and_a_correction(server, scene):
    sid = new_session(server)
    ref, other = scene.names[scene.reference], scene.names[0]
    status, info = request(server, "GET", "/api/scene")
    assert info["views"] == scene.names and info["reference_view"] == ref
    status, png = request(server, "GET", f"/api/scene/view.png?view={other}")
    photo = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert status == 200 and np.abs(photo / 255.0 - scene.images[0]).max() < 0.01  # that view's photo
    assert request(server, "GET", "/api/scene/view.png?t=0.25")[0] == 200  # a novel view: the volume rendered
    first = {"views": [{"view": ref, "strokes": strokes_for(scene)}], "wait": True}
    status, s = request(server, "POST", f"/api/sessions/{sid}/select", first)
    assert status == 200 and s["warm_start"] is False, s
    ys, xs = np.nonzero(scene.object_mask(0))
    cx = int(xs.mean())
    fg = [{"label": "fg", "radius": 1, "points": [[cx, int(ys.min()) + 2], [cx, int(ys.max()) - 2]]}]
    bg = [{"label": "bg", "radius": 1, "points": [[1, 1], [5, 1]]}]
    more = {"views": [*first["views"], {"view": other, "strokes": fg}, {"t": 0.53, "strokes": bg}], "wait": True}
    status, s = request(server, "POST", f"/api/sessions/{sid}/select", more)
    assert status == 200 and s["state"] == "done" and s["warm_start"] is True and s["strokes"] == 4, s
    status, png = request(server, "GET", f"/api/sessions/{sid}/mask.png?view={other}")
    mask = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert status == 200 and mask.shape == scene.size and (mask >= 128)[scene.object_mask(0)].mean() > 0.5
    assert request(server, "GET", f"/api/sessions/{sid}/mask.png?t=0.53")[0] == 200
    status, info = request(server, "GET", f"/api/sessions/{sid}")
    assert [v.get("view", v.get("t")) for v in info["views"]] == [ref, other, 0.53]
    status, data = request(server, "GET", f"/api/sessions/{sid}/export/selection.npz")
    import io

    with np.load(io.BytesIO(data)) as z:
        assert list(z["stroke_view"]) == [scene.reference, 0, -1]  # a novel view (between cameras) has no capture index
    for body, code, message in (
            ({"views": [{"view": "nope", "strokes": fg}]}, 422, "unknown view 'nope'"),
            ({"views": [{"view": other, "t": 0.5, "strokes": fg}]}, 400, "not both"),
            ({"views": [{"t": 2, "strokes": fg}]}, 400, "t must be a number in [0, 1]"),
            ({"views": [{"view": other}]}, 400, "must be an object with 'strokes'"),
            ({"views": [{"view": other, "strokes": fg, "x": 1}]}, 400, "unknown fields ['x']"),
            ({"views": [{"view": other, "strokes": fg}]}, 422, "at least one background"),
            ({}, 400, "give 'strokes'")):
        status, err = request(server, "POST", f"/api/sessions/{sid}/select", body)
        assert status == code and message in err["error"]["message"], (body, err)
    assert request(server, "GET", f"/api/sessions/{sid}/mask.png?view=nope")[0] == 422


@pytest.mark.parametrize("raw, message", [
    (b"{not json", "not valid JSON"),
    (b"[1, 2]", "must be a JSON object"),
    (b"\xff\xfe", "not valid JSON"),
    (b"", "must be a JSON object"),
    (json.dumps({"strokes": "nope"}).encode(), "'strokes' must be a list"),
    (json.dumps({"strokes": [], "extra": 1}).encode(), "unknown fields"),
    (json.dumps({"strokes": [{"label": "maybe", "points": [[1, 1]]}]}).encode(), "label must be one of"),
    (json.dumps({"strokes": [{"label": "fg", "points": [[1, "a"]]}]}).encode(), "finite numbers"),
    (json.dumps({"strokes": [{"label": "fg", "points": []}]}).encode(), "non-empty list"),
    (json.dumps({"strokes": [{"label": "fg", "radius": 1000, "points": [[1, 1]]}]}).encode(), "radius"),
    (json.dumps({"strokes": [], "wait": "yes"}).encode(), "'wait' must be"),
])
def test_bad_requests_are_400(server, raw, message):
    sid = new_session(server)
    status, body = request(server, "POST", f"/api/sessions/{sid}/select", raw=raw)
    assert status == 400 and message in body["error"]["message"], body


def test_nan_and_out_of_image_points_are_rejected(server, scene):
    sid = new_session(server)
    h, w = scene.size
    for point, status_want in (([w, 1], 422), ([-0.5, 1], 422), ([1, h - 0.9], 422)):
        bad = [{"label": "fg", "points": [[1, 1], point]}, {"label": "bg", "points": [[2, 2]]}]
        status, body = request(server, "POST", f"/api/sessions/{sid}/select", {"strokes": bad})
        assert status == status_want and "outside the" in body["error"]["message"]
    status, body = request(server, "POST", f"/api/sessions/{sid}/select",
                           raw=b'{"strokes": [{"label": "fg", "points": [[NaN, 1]]}]}')
    assert status == 400 and "finite" in body["error"]["message"]


def test_missing_labels_are_422(server):
    sid = new_session(server)
    only_fg = [{"label": "fg", "points": [[5, 5]]}]
    status, body = request(server, "POST", f"/api/sessions/{sid}/select", {"strokes": only_fg})
    assert status == 422 and "background" in body["error"]["message"]
    painted_over = [{"label": "fg", "radius": 1, "points": [[5, 5]]}, {"label": "bg", "radius": 3, "points": [[5, 5]]}]
    status, body = request(server, "POST", f"/api/sessions/{sid}/select", {"strokes": painted_over})
    assert status == 422 and "foreground" in body["error"]["message"]


def test_oversized_body_is_413_unread(server):
    sid = new_session(server)
    host, port = server.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=60)
    conn.putrequest("POST", f"/api/sessions/{sid}/select")
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Content-Length", str(MAX_BODY + 1))
    conn.endheaders()  # no body sent: the server answers from the header alone, without reading
    r = conn.getresponse()
    assert r.status == 413 and "exceeds" in json.loads(r.read())["error"]["message"]
    conn.close()
    # chunked bodies (no length to check up front) are refused too
    conn = http.client.HTTPConnection(host, port, timeout=60)
    conn.putrequest("POST", f"/api/sessions/{sid}/select")
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()  # refused from the headers: no chunk is sent (or read)
    assert conn.getresponse().status == 411
    conn.close()
    assert request(server, "GET", "/api/scene")[0] == 200  # still serving


def test_unknown_sessions_and_routes_are_404(server):
    for path in ("/api/sessions/AAAAAAAAAAAAAAAAAAAAAA/selection", "/api/sessions/../../etc/passwd",
                 "/api/sessions/%2e%2e/mask.png", "/static/../server.py", "/api/nope"):
        status, body = request(server, "GET", path)
        assert status == 404 and "error" in body, path
    sid = new_session(server)
    assert request(server, "GET", f"/api/sessions/{sid}/export/../../x")[0] == 404
    assert request(server, "GET", f"/api/sessions/{sid}/export/secrets.txt")[0] == 404
    assert request(server, "GET", f"/api/sessions/{sid}/mask.png")[0] == 409  # nothing selected yet
    assert request(server, "GET", f"/api/sessions/{sid}/view.png?t=2")[0] == 400
    assert request(server, "DELETE", f"/api/sessions/{sid}")[0] == 204
    assert request(server, "GET", f"/api/sessions/{sid}")[0] == 404


def test_foreign_host_header_is_refused(server):
    status, body = request(server, "GET", "/api/scene", headers={"Host": "evil.example:80"})
    assert status == 421 and "loopback" in body["error"]["message"]


def test_concurrent_clients_keep_their_own_sessions(server, scene):
    ids = [new_session(server) for _ in range(3)]
    results = {}

    def client(k, sid):
        strokes = strokes_for(scene, fg_shift=k - 1)
        results[sid] = (strokes, request(server, "POST", f"/api/sessions/{sid}/select",
                                         {"strokes": strokes, "wait": True}))

    threads = [threading.Thread(target=client, args=(k, sid)) for k, sid in enumerate(ids)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    for sid in ids:
        strokes, (status, s) = results[sid]
        assert status == 200 and s["id"] == sid and s["state"] == "done" and s["version"] == 1
        assert request(server, "GET", f"/api/sessions/{sid}")[1]["stroke_list"] == json.loads(json.dumps(strokes))
    # a second select while one runs in the same session is refused
    sid = ids[0]
    assert request(server, "POST", f"/api/sessions/{sid}/select", {"strokes": strokes_for(scene)})[0] == 202
    status, body = request(server, "POST", f"/api/sessions/{sid}/select", {"strokes": strokes_for(scene)})
    assert status in (409, 202), body  # 202 only if the first finished in between
    while request(server, "GET", f"/api/sessions/{sid}/selection")[1]["state"] in ("queued", "running"):
        pass


def test_failing_selection_is_reported_and_the_server_goes_on(scene):
    # An MPI that is empty in its top-left quarter: strokes there hit empty space and the selection fails.
    mpi = scene.gt_volume
    alpha = mpi.alpha.clone()
    alpha[:, : alpha.shape[1] // 2, : alpha.shape[2] // 2] = 0
    holey = MPI(alpha, mpi.color, mpi.depths, mpi.camera, mpi.offset)
    image = np.zeros((*scene.size, 3), np.float32)
    srv = serve_in_thread(App(ServedScene("holey", holey, image, [mpi.camera]), FAST))
    try:
        sid = new_session(srv)
        strokes = [{"label": "fg", "points": [[2, 2], [8, 4]]}, {"label": "bg", "points": [[40, 30]]}]
        status, s = request(srv, "POST", f"/api/sessions/{sid}/select", {"strokes": strokes, "wait": True})
        assert status == 422 and s["state"] == "error" and "empty space" in s["error"]
        assert request(srv, "GET", f"/api/sessions/{sid}/selection")[1]["state"] == "error"
        assert request(srv, "GET", "/api/scene")[0] == 200
    finally:
        srv.shutdown()
        srv.server_close()


def test_serve_cli_loads_mpi_and_selection_files(scene, tmp_path):
    from nvos.select import Selection
    from nvos.web.server import ServeConfig

    scene.gt_volume.save(tmp_path / "mpi.npz")
    served = load_served_scene(str(tmp_path / "mpi.npz"), ServeConfig(path_views=7))
    assert served.cameras is None and len(served.path) == 7 and served.image.shape == (*scene.size, 3)
    labels = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    selection = Selection(scene.gt_volume, labels.float(), labels, {}, list(scene.cameras), list(scene.names))
    selection.save(tmp_path / "s.npz")
    served = load_served_scene(str(tmp_path / "s.npz"))
    assert len(served.cameras) == len(scene.cameras) and len(served.path) == len(scene.cameras)
    with pytest.raises(FileNotFoundError, match="not a synthetic preset"):
        load_served_scene(str(tmp_path / "missing"))


def test_serve_cli_loads_a_grid_file(tmp_path):
    """A bare grid file is served as a grid (the kind its file names), its scene info says so."""
    from nvos.volumes import Grid

    orbit = make_scene("orbit", "tiny")
    orbit.gt_volume.save(tmp_path / "grid.npz")
    served = load_served_scene(str(tmp_path / "grid.npz"))
    assert isinstance(served.volume, Grid) and served.image.shape == (*orbit.size, 3)
    srv = serve_in_thread(App(served, FAST))
    try:
        status, info = request(srv, "GET", "/api/scene")
        assert status == 200 and info["volume"] == {"kind": "grid", "shape": list(orbit.gt_volume.shape)}
    finally:
        srv.shutdown()
        srv.server_close()


def test_synthetic_scenes_are_made_on_the_served_device(tmp_path, monkeypatch):
    """A synthetic scene, and the warm-up's tiny one, are generated on the served device: an orbit's photos are
    rendered with the kernels, and a CPU rendering first would leave Taichi unable to serve on CUDA."""
    import nvos.synthetic
    from nvos.web.server import ServeConfig

    orbit = make_scene("orbit", "tiny")
    orbit.gt_volume.save(tmp_path / "grid.npz")
    app = App(load_served_scene(str(tmp_path / "grid.npz")), FAST)
    asked = []

    def recording(*args, **kwargs):
        asked.append(kwargs.get("device"))
        raise RuntimeError("recorded")  # the warm-up reports it and goes on; the scene load stops here

    monkeypatch.setattr(nvos.synthetic, "make_scene", recording)
    app.warm_up().join()
    with pytest.raises(RuntimeError, match="recorded"):
        load_served_scene("synthetic:orbit", ServeConfig(size="tiny", device="cuda"))
    assert asked == [app.scene.volume.device, "cuda"]


def test_serve_help_runs():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "nvos.cli", "serve", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for flag in ("--host", "--port", "--device", "--max-steps"):
        assert flag in out


def test_select_and_export_in_a_grid():
    """The page's API on a dense grid (the orbit preset): select from strokes, the mask, a novel view, the exports."""
    orbit = make_scene("orbit", "tiny")
    srv = serve_in_thread(App(load_served_scene("synthetic:orbit", _tiny()), FAST))
    try:
        sid = new_session(srv)
        mask = orbit.object_mask(orbit.reference)
        ys, xs = np.nonzero(mask)
        cy, cx = int(ys.mean()), int(xs.mean())
        _, opacity = orbit.gt_volume.render(orbit.cameras[orbit.reference])
        table = (opacity.numpy() > 0.9) & ~dilate(mask, 3)  # the table and the other objects, not the target
        ty, tx = np.nonzero(table)
        far = np.argsort(-np.hypot(ty - cy, tx - cx))[:3]  # three pixels of it far from the target
        strokes = [{"label": "fg", "radius": 1, "points": [[cx - 2, cy], [cx + 2, cy]]},
                   *({"label": "bg", "radius": 1, "points": [[int(tx[i]), int(ty[i])]]} for i in far)]
        status, s = request(srv, "POST", f"/api/sessions/{sid}/select", {"strokes": strokes, "wait": True})
        assert status == 200 and s["state"] == "done" and s["selected_voxels"] > 0, s
        status, png = request(srv, "GET", f"/api/sessions/{sid}/mask.png")
        got = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED) >= 128
        assert status == 200 and got.shape == orbit.size and got[mask].mean() > 0.5
        assert request(srv, "GET", f"/api/sessions/{sid}/view.png?t=0.5")[0] == 200
        for name in ("object.npz", "points.ply", "selection.npz"):
            status, data = request(srv, "GET", f"/api/sessions/{sid}/export/{name}")
            assert status == 200 and len(data) > 100, name
    finally:
        srv.shutdown()
        srv.server_close()
