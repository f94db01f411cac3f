// nvos serve: the page. Plain JavaScript, no build step, talks only to this server's JSON API
// (see /openapi.json). Strokes are kept here per view (undo / clear / remove are local) and sent with
// Select; the painted view is any capture view or a novel view along the camera path.
"use strict";

const $ = (id) => document.getElementById(id);
const COLORS = { fg: "rgb(40, 90, 255)", bg: "rgb(255, 50, 40)" };
const MASK_RGBA = [40, 200, 255, 150];

const NOVEL_VIEWS = 8; // novel views offered along the camera path (t = k / NOVEL_VIEWS)

const state = {
  scene: null, session: null, strokes: [], current: null, label: "fg", radius: 2,
  view: null, // the painted view: {key, label, query, spec} (spec is what /select takes)
  views: {}, // key -> {view, strokes}: every view's strokes; state.strokes is the painted view's list
  version: 0, busy: false, clickTime: null, selectToOverlay: null, viewT: 0, viewPending: false, viewBusy: false,
  mask: null, // Uint8Array H*W of 0/1: the mask the overlay shows
};
window.nvos = state; // for scripts and tests

async function api(method, path, body) {
  const init = { method, headers: {} };
  if (body !== undefined) { init.headers["Content-Type"] = "application/json"; init.body = JSON.stringify(body); }
  const r = await fetch(path, init);
  if (!r.ok) {
    let message = `${r.status} ${r.statusText}`;
    try { message = (await r.json()).error.message; } catch (e) { /* not JSON */ }
    const err = new Error(message); err.status = r.status; throw err;
  }
  return r;
}

function showError(message) {
  const box = $("error");
  box.textContent = message || ""; box.hidden = !message;
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error(`could not load ${url}`));
    img.src = url;
  });
}

// ------------------------------------------------------------------ layout

function sizeCanvases() {
  const { width: w, height: h } = state.scene;
  const scale = Math.max(1, Math.min(960 / w, 640 / h));
  for (const id of ["image", "overlay", "strokes", "view"]) {
    const c = $(id);
    c.width = w; c.height = h;
    c.style.width = `${Math.round(w * scale)}px`; c.style.height = `${Math.round(h * scale)}px`;
  }
}

// ------------------------------------------------------------------ strokes

function toImage(e) {
  // Canvas pixel i covers [i, i+1); its centre is image coordinate i (pixel centres at integers).
  const c = $("strokes"), r = c.getBoundingClientRect();
  const x = (e.clientX - r.left) / r.width * c.width - 0.5;
  const y = (e.clientY - r.top) / r.height * c.height - 0.5;
  const clamp = (v, hi) => Math.round(Math.min(Math.max(v, 0), hi) * 100) / 100;
  return [clamp(x, c.width - 1), clamp(y, c.height - 1)];
}

function strokeViews() { return Object.values(state.views).filter((v) => v.strokes.length); }

function drawStrokeList() {
  const list = $("stroke-views");
  list.replaceChildren();
  for (const v of strokeViews()) {
    const li = document.createElement("li"), go = document.createElement("button"), rm = document.createElement("button");
    const fg = v.strokes.filter((s) => s.label === "fg").length, bg = v.strokes.length - fg;
    go.textContent = `${v.view.label}: ${fg} fg, ${bg} bg`; go.className = "link";
    go.onclick = () => showView(v.view);
    rm.textContent = "remove"; rm.dataset.view = v.view.key; rm.title = `Remove the strokes on ${v.view.label}`;
    rm.onclick = () => { v.strokes.length = 0; drawStrokes(); };
    li.dataset.view = v.view.key;
    if (v.view.key === state.view.key) li.classList.add("current");
    li.append(go, " ", rm); list.append(li);
  }
}

function drawStrokes() {
  const c = $("strokes"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  for (const s of [...state.strokes, state.current].filter(Boolean)) {
    g.strokeStyle = g.fillStyle = COLORS[s.label];
    g.lineWidth = 2 * s.radius + 1; g.lineCap = g.lineJoin = "round";
    g.beginPath();
    s.points.forEach(([x, y], i) => (i ? g.lineTo(x + 0.5, y + 0.5) : g.moveTo(x + 0.5, y + 0.5)));
    if (s.points.length === 1) { g.arc(s.points[0][0] + 0.5, s.points[0][1] + 0.5, s.radius + 0.5, 0, 7); g.fill(); }
    else g.stroke();
  }
  const all = strokeViews().flatMap((v) => v.strokes);
  $("status").textContent = `${all.filter((s) => s.label === "fg").length} foreground, ` +
    `${all.filter((s) => s.label === "bg").length} background strokes on ${strokeViews().length} view(s)` +
    (state.selectToOverlay !== null ? ` · Select → overlay ${state.selectToOverlay.toFixed(2)} s` : "");
  drawStrokeList();
}

// ------------------------------------------------------------------ views

function viewOptions() {
  const out = state.scene.views.map((name) => ({
    key: `view:${name}`, label: name === state.scene.reference_view ? `${name} (reference)` : name,
    query: `view=${encodeURIComponent(name)}`, spec: { view: name } }));
  for (let k = 0; k < NOVEL_VIEWS; k++) {
    const t = k / NOVEL_VIEWS;
    out.push({ key: `t:${t}`, label: `novel view, path ${t.toFixed(3)}`, query: `t=${t}`, spec: { t } });
  }
  return out;
}

async function showView(view) {
  state.view = view;
  if (!state.views[view.key]) state.views[view.key] = { view, strokes: [] };
  state.strokes = state.views[view.key].strokes;
  $("paint-view").value = view.key;
  const img = await loadImage(`/api/scene/view.png?${view.query}`);
  if (state.view !== view) return; // another view was chosen meanwhile
  $("image").getContext("2d").drawImage(img, 0, 0);
  $("image").dataset.view = view.key;
  drawStrokes();
  if (state.version) await showMask(state.version); else $("overlay").getContext("2d").clearRect(0, 0, 1e4, 1e4);
}

function setLabel(label) {
  state.label = label;
  $("tool-fg").classList.toggle("active", label === "fg");
  $("tool-bg").classList.toggle("active", label === "bg");
}

function setRadius(r) {
  state.radius = Math.max(0, Math.min(+$("brush").max, r));
  $("brush").value = state.radius; $("brush-value").textContent = state.radius;
}

function bindPainting() {
  const c = $("strokes");
  c.addEventListener("pointerdown", (e) => {
    if (e.button !== 0 && e.pointerType === "mouse") return;
    c.setPointerCapture(e.pointerId);
    state.current = { label: state.label, radius: state.radius, points: [toImage(e)] };
    drawStrokes();
  });
  c.addEventListener("pointermove", (e) => {
    if (!state.current) return;
    const p = toImage(e), q = state.current.points[state.current.points.length - 1];
    if (Math.hypot(p[0] - q[0], p[1] - q[1]) >= 0.5) { state.current.points.push(p); drawStrokes(); }
  });
  const end = () => {
    if (!state.current) return;
    state.views[state.view.key].strokes.push(state.current); state.current = null; drawStrokes();
    if ($("auto").checked) runSelect();
  };
  c.addEventListener("pointerup", end);
  c.addEventListener("pointercancel", end);
}

// ------------------------------------------------------------------ selection

function setProgress(text, fraction) {
  $("progress").hidden = text === null;
  $("progress-text").textContent = text || "";
  if (fraction === null) $("progress-bar").removeAttribute("value"); else $("progress-bar").value = fraction;
}

async function runSelect() {
  if (state.busy) return;
  showError(null);
  const all = strokeViews().flatMap((v) => v.strokes);
  if (!all.some((s) => s.label === "fg") || !all.some((s) => s.label === "bg")) {
    showError("Draw at least one foreground (blue) and one background (red) stroke first."); return;
  }
  state.busy = true; $("select").disabled = true; state.clickTime = performance.now();
  setProgress("starting…", null);
  try {
    const views = strokeViews().map((v) => ({ ...v.view.spec, strokes: v.strokes }));
    await api("POST", `/api/sessions/${state.session}/select`, { views });
    let status;
    for (;;) {
      status = await (await api("GET", `/api/sessions/${state.session}/selection`)).json();
      if (status.state === "done" || status.state === "error") break;
      setProgress(status.state === "queued" ? "waiting for another selection…" : `${status.stage}…`,
                  status.total ? status.done / status.total : null);
      await new Promise((r) => setTimeout(r, 100));
    }
    if (status.state === "error") throw new Error(status.error);
    await showMask(status.version);
    state.selectToOverlay = (performance.now() - state.clickTime) / 1000;
    $("overlay").dataset.selectSeconds = state.selectToOverlay.toFixed(3);
    $("overlay").dataset.serverSeconds = (status.seconds || 0).toFixed(3);
    drawStrokes();
    $("path").disabled = false; $("downloads").classList.remove("disabled");
    requestView();
  } catch (e) {
    showError(`Selection failed: ${e.message}`);
  } finally {
    setProgress(null, 0); state.busy = false; $("select").disabled = false;
  }
}

async function showMask(version) {
  const view = state.view;
  const img = await loadImage(`/api/sessions/${state.session}/mask.png?${view.query}&v=${version}`);
  if (state.view !== view) return; // the painted view changed meanwhile: its own mask follows
  const { width: w, height: h } = state.scene;
  const tmp = document.createElement("canvas"); tmp.width = w; tmp.height = h;
  const tg = tmp.getContext("2d"); tg.drawImage(img, 0, 0);
  const src = tg.getImageData(0, 0, w, h).data;
  const g = $("overlay").getContext("2d"), out = g.createImageData(w, h);
  state.mask = new Uint8Array(w * h);
  for (let i = 0; i < w * h; i++) {
    if (src[4 * i] >= 128) { // the mask PNG is grey: selected where >= 128
      state.mask[i] = 1;
      out.data.set(MASK_RGBA, 4 * i);
    }
  }
  g.putImageData(out, 0, 0);
  state.version = version;
  $("overlay").dataset.view = view.key;
  $("overlay").dataset.version = version;
  $("overlay").style.visibility = $("show-overlay").checked ? "visible" : "hidden";
}

// ------------------------------------------------------------------ novel view

async function requestView() {
  state.viewT = +$("path").value / +$("path").max;
  if (state.viewBusy) { state.viewPending = true; return; }
  state.viewBusy = true;
  try {
    do {
      state.viewPending = false;
      const t = state.viewT;
      const img = await loadImage(`/api/sessions/${state.session}/view.png?t=${t}&v=${state.version}`);
      $("view").getContext("2d").drawImage(img, 0, 0);
      $("view").dataset.t = t; $("view").dataset.version = state.version;
    } while (state.viewPending);
  } catch (e) {
    showError(`Novel view failed: ${e.message}`);
  } finally { state.viewBusy = false; }
}

// ------------------------------------------------------------------ start

function bindControls() {
  $("tool-fg").onclick = () => setLabel("fg");
  $("tool-bg").onclick = () => setLabel("bg");
  $("brush").oninput = () => setRadius(+$("brush").value);
  $("undo").onclick = () => { state.strokes.pop(); drawStrokes(); };
  $("clear").onclick = () => { for (const v of Object.values(state.views)) v.strokes.length = 0; drawStrokes(); };
  $("paint-view").onchange = () => showView(viewOptions().find((v) => v.key === $("paint-view").value));
  $("select").onclick = runSelect;
  $("show-overlay").onchange = () => { $("overlay").style.visibility = $("show-overlay").checked ? "visible" : "hidden"; };
  $("path").oninput = requestView;
  for (const a of document.querySelectorAll("#downloads a")) {
    a.onclick = () => { a.href = `/api/sessions/${state.session}/export/${a.dataset.export}`; };
    a.setAttribute("download", `nvos-${a.dataset.export}`);
  }
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "SELECT") return; // the view picker's own keys
    if (e.target.tagName === "INPUT" && e.target.type !== "range" && e.target.type !== "checkbox") return;
    const k = e.key.toLowerCase();
    if ((e.ctrlKey || e.metaKey) && k === "z") { e.preventDefault(); $("undo").click(); return; }
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    if (e.target.id === "path" && (k === "arrowleft" || k === "arrowright")) return; // the slider's own keys
    const actions = {
      f: () => setLabel("fg"), b: () => setLabel("bg"), x: () => setLabel(state.label === "fg" ? "bg" : "fg"),
      "[": () => setRadius(state.radius - 1), "]": () => setRadius(state.radius + 1),
      u: () => $("undo").click(), c: () => $("clear").click(), enter: runSelect,
      o: () => { $("show-overlay").checked = !$("show-overlay").checked; $("show-overlay").onchange(); },
      arrowleft: () => { if (!$("path").disabled) { $("path").value = +$("path").value - 25; requestView(); } },
      arrowright: () => { if (!$("path").disabled) { $("path").value = +$("path").value + 25; requestView(); } },
    };
    if (actions[k]) { e.preventDefault(); actions[k](); }
  });
}

async function start() {
  bindControls(); bindPainting(); setRadius(+$("brush").value);
  try {
    state.scene = await (await api("GET", "/api/scene")).json();
    $("scene-name").textContent = `${state.scene.name} · ${state.scene.width}×${state.scene.height}`;
    sizeCanvases();
    const options = viewOptions();
    for (const v of options) {
      const o = document.createElement("option"); o.value = v.key; o.textContent = v.label; $("paint-view").append(o);
    }
    state.session = (await (await api("POST", "/api/sessions")).json()).id;
    await showView(options.find((v) => v.spec.view === state.scene.reference_view) || options[0]);
    document.body.dataset.ready = "1";
    drawStrokes();
  } catch (e) {
    showError(`Could not start: ${e.message}`);
  }
}

start();
