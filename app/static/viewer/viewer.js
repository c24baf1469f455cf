/* atdn map viewer: the map list, a bird's-eye view of one map with its pose graph, keyframes,
   relocalization with its distance charts, and export; all through the /v1 API, every call
   with the user's key. No framework and nothing fetched from elsewhere (the page's CSP says so).

   Poses are 12 floats, the 3x4 row-major T_world_camera of KITTI: the camera's centre is
   (p[3], p[7], p[11]) and its y axis points down, so the ground plane is x-z. The map draws x
   to the right and z (forward at the first frame) up. */

"use strict";

(() => {
  const KEY_STORE = "atdn.key";
  const EXPORT_FORMATS = [
    ["bundle", "bundle (zip)"],
    ["kitti", "KITTI"],
    ["tum", "TUM"],
    ["json", "JSON"],
    ["colmap", "COLMAP"],
  ];
  // sessions; red and orange are the edges' (viewer.css)
  const SESSION_COLOURS = ["#1f77b4", "#2ca02c", "#9467bd", "#17becf", "#8c564b", "#e377c2", "#bcbd22", "#393b79"];
  const SVG_NS = "http://www.w3.org/2000/svg";
  const QUERY_SIZE_PX = 11;
  const EDGE_BULGE_PX = 12;

  const $ = (selector) => document.querySelector(selector);
  const svg = $("#map");
  const world = $("#world");

  const state = {
    key: sessionStorage.getItem(KEY_STORE),
    map: null, // MapOut
    graph: null, // GraphOut
    sessions: new Map(), // id -> {id, info, frames, aligned, colour}
    nodes: new Map(), // keyframe id -> GraphNode
    edgesById: new Map(), // edge id -> GraphEdgeOut
    order: new Map(), // keyframe id -> its index in the map (by id)
    view: { s: 1, tx: 0, ty: 0 },
    selected: null,
    reloc: null,
    imageUrl: null,
  };

  // ------------------------------------------------------------------ the API, with the key

  class ApiError extends Error {
    constructor(status, detail, code) {
      super(formatDetail(detail));
      this.status = status;
      this.code = code;
    }
  }

  function formatDetail(detail) {
    if (Array.isArray(detail)) {
      return detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
    }
    return String(detail);
  }

  async function errorBody(response) {
    const text = await response.text();
    try {
      const body = JSON.parse(text);
      if (body && body.detail !== undefined) return body;
    } catch (_) {
      // not JSON: a proxy's page, say; show what came back
    }
    return { detail: text.slice(0, 300) || response.statusText, code: "" };
  }

  /** fetch() with the key; a 401 asks for a key and tries again, any other error throws. */
  async function api(path, options = {}) {
    for (;;) {
      const headers = new Headers(options.headers || {});
      if (state.key) headers.set("Authorization", `Bearer ${state.key}`);
      const response = await fetch(path, { ...options, headers });
      if (response.ok) return response;
      const body = await errorBody(response);
      if (response.status !== 401) throw new ApiError(response.status, body.detail, body.code);
      await askKey(formatDetail(body.detail));
    }
  }

  async function getJson(path, options) {
    return (await api(path, options)).json();
  }

  // ------------------------------------------------------------------ the key prompt

  let keyPrompt = null; // one prompt for every request that got a 401 meanwhile
  let keyAnswered = null;

  function askKey(message) {
    setKey(null);
    $("#key-error").textContent = message;
    if (!keyPrompt) {
      keyPrompt = new Promise((resolve) => {
        keyAnswered = resolve;
      });
      $("#key-dialog").showModal();
      $("#key-input").focus();
    }
    return keyPrompt;
  }

  function setKey(key) {
    state.key = key;
    if (key) sessionStorage.setItem(KEY_STORE, key);
    else sessionStorage.removeItem(KEY_STORE);
    $("#key-state").textContent = key ? `key ${key.slice(0, 13)}…` : "";
    $("#forget-key").hidden = !key;
  }

  $("#key-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const key = $("#key-input").value.trim();
    if (!key) return;
    setKey(key);
    $("#key-input").value = "";
    $("#key-dialog").close();
    const answered = keyAnswered;
    keyPrompt = null;
    answered();
  });
  // the service needs a key to go on: Escape does not close the prompt
  $("#key-dialog").addEventListener("cancel", (event) => event.preventDefault());
  $("#forget-key").addEventListener("click", () => {
    setKey(null);
    location.reload();
  });

  // ------------------------------------------------------------------ errors are shown

  function showError(error) {
    console.error(error);
    const status = error instanceof ApiError ? `${error.status} ` : "";
    $("#error-text").textContent = `${status}${error.message || error}`;
    $("#error").hidden = false;
  }

  function clearError() {
    $("#error").hidden = true;
  }

  $("#error-close").addEventListener("click", clearError);
  window.addEventListener("unhandledrejection", (event) => showError(event.reason));

  /** Run an async handler; whatever it throws is shown. */
  function run(task) {
    return (...args) => task(...args).catch(showError);
  }

  // ------------------------------------------------------------------ small helpers

  function el(tag, attrs = {}, text = null) {
    const node = tag.startsWith("svg:") ? document.createElementNS(SVG_NS, tag.slice(4)) : document.createElement(tag);
    for (const [name, value] of Object.entries(attrs)) node.setAttribute(name, value);
    if (text !== null) node.textContent = text;
    return node;
  }

  function svgEl(tag, attrs = {}, text = null) {
    return el(`svg:${tag}`, attrs, text);
  }

  const fmt = (v, digits = 2) => Number(v).toFixed(digits);
  const ground = (pose) => [pose[3], -pose[11]]; // SVG coordinates of the camera centre, in metres

  function niceStep(span, count) {
    const raw = span / count;
    const magnitude = 10 ** Math.floor(Math.log10(raw));
    return [1, 2, 5, 10].map((m) => m * magnitude).find((step) => step >= raw);
  }

  function ticks(lo, hi, count = 5) {
    const step = niceStep(hi - lo || 1, count);
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
    return out;
  }

  function sessionLabel(sessionId) {
    const session = state.sessions.get(sessionId);
    if (!session) return `session ${sessionId}`;
    return `session ${sessionId} · ${session.info.vehicle_id}`;
  }

  function swatch(colour) {
    const dot = el("span", { class: "swatch" });
    dot.style.background = colour;
    return dot;
  }

  function colourOf(sessionId) {
    const session = state.sessions.get(sessionId);
    return session ? session.colour : "#667085";
  }

  // ------------------------------------------------------------------ the map list

  const loadMaps = run(async () => {
    const body = await getJson("/v1/maps?limit=1000");
    setKey(state.key); // shows the key that worked
    const rows = body.data.map((m) => {
      const row = el("tr", { "data-map-id": m.id, title: m.description || m.name });
      for (const value of [m.name, m.session_count, m.frame_count, m.keyframe_count, m.loop_edges]) {
        row.append(el("td", {}, String(value)));
      }
      row.addEventListener("click", () => openMap(m.id));
      return row;
    });
    $("#maps tbody").replaceChildren(...rows);
    let note = body.count === 0 ? "No maps yet: create one with the API or `atdn`." : "";
    if (body.count > body.data.length) note = `The first ${body.data.length} of ${body.count} maps.`;
    $("#maps-note").textContent = note;
    markCurrentMap();
    const wanted = Number(new URLSearchParams(location.hash.slice(1)).get("map"));
    if (!state.map && wanted && body.data.some((m) => m.id === wanted)) openMap(wanted);
  });

  function markCurrentMap() {
    for (const row of $("#maps tbody").children) {
      row.classList.toggle("current", state.map !== null && Number(row.dataset.mapId) === state.map.id);
    }
  }

  $("#reload-maps").addEventListener("click", loadMaps);

  // ------------------------------------------------------------------ one map

  const openMap = run(async (mapId) => {
    const [map, graph] = await Promise.all([getJson(`/v1/maps/${mapId}`), getJson(`/v1/maps/${mapId}/graph`)]);
    const sessionIds = [...new Set(graph.nodes.map((n) => n.session_id))].sort((a, b) => a - b);
    const sessions = await Promise.all(
      sessionIds.map(async (id, i) => {
        const [info, trajectory] = await Promise.all([
          getJson(`/v1/sessions/${id}`),
          getJson(`/v1/sessions/${id}/trajectory`),
        ]);
        const colour = SESSION_COLOURS[i % SESSION_COLOURS.length];
        return { id, info, frames: trajectory.frames, aligned: trajectory.aligned, colour };
      }),
    );
    clearError();
    state.map = map;
    state.graph = graph;
    state.sessions = new Map(sessions.map((s) => [s.id, s]));
    state.nodes = new Map(graph.nodes.map((n) => [n.id, n]));
    state.edgesById = new Map(graph.edges.map((e) => [e.id, e]));
    state.order = new Map([...state.nodes.keys()].sort((a, b) => a - b).map((id, i) => [id, i]));
    state.selected = null;
    state.reloc = null;
    history.replaceState(null, "", `#map=${mapId}`);
    $("#map-title").textContent =
      `${map.name} · ${map.session_count} sessions · ${map.frame_count} frames · ${map.keyframe_count} keyframes` +
      ` · ${map.loop_edges} loop edges · ${map.components} component${map.components === 1 ? "" : "s"}` +
      ` · revision ${map.revision}`;
    markCurrentMap();
    $("#export-panel").hidden = false;
    $("#reloc-panel").hidden = false;
    $("#keyframe-panel").hidden = true;
    $("#charts-panel").hidden = true;
    $("#reloc-answer").replaceChildren();
    $("#export-note").textContent = "";
    $("#empty").hidden = graph.nodes.length > 0;
    $("#empty").textContent = "This map has no keyframes yet.";
    drawMap();
    fitView();
  });

  function drawMap() {
    const trajectories = [];
    for (const session of state.sessions.values()) {
      const points = session.frames.map((f) => ground(f.pose).join(",")).join(" ");
      const line = svgEl("polyline", { class: "trajectory", points, stroke: session.colour });
      line.dataset.sessionId = session.id;
      trajectories.push(line);
    }
    $("#trajectories").replaceChildren(...trajectories);

    const edges = [];
    for (const edge of state.graph.edges) {
      if (edge.kind === "odometry" || !state.nodes.has(edge.source) || !state.nodes.has(edge.target)) continue;
      const path = svgEl("path", { class: `edge ${edge.kind} ${edge.status}` });
      path.dataset.edgeId = edge.id;
      path.append(svgEl("title", {}, `${edge.kind} edge (${edge.status}): keyframe ${edge.source} – ${edge.target}`));
      edges.push(path);
    }
    $("#edges").replaceChildren(...edges);

    const keyframes = [];
    for (const node of state.nodes.values()) {
      const [cx, cy] = ground(node.pose);
      const dot = svgEl("circle", { class: "keyframe", cx, cy, fill: colourOf(node.session_id) });
      dot.dataset.keyframeId = node.id;
      dot.append(svgEl("title", {}, `keyframe ${node.id} · ${sessionLabel(node.session_id)} · frame ${node.frame_index}`));
      keyframes.push(dot);
    }
    $("#keyframes").replaceChildren(...keyframes);
    drawReloc();
    drawLegend();
  }

  /** Loop and inter-session edges as arcs that bulge at least EDGE_BULGE_PX to one side: the two
      keyframes of such an edge are often at one spot (the same place, seen twice), where a straight
      line would not show. */
  function drawEdges() {
    const lift = EDGE_BULGE_PX / state.view.s;
    for (const path of $("#edges").children) {
      const edge = state.edgesById.get(Number(path.dataset.edgeId));
      const a = state.nodes.get(edge.source);
      const [ax, ay] = ground(a.pose);
      const [bx, by] = ground(state.nodes.get(edge.target).pose);
      const length = Math.hypot(bx - ax, by - ay);
      // along the edge, or along the camera's heading where the two coincide
      let [tx, ty] = length * state.view.s > 1 ? [(bx - ax) / length, (by - ay) / length] : [a.pose[2], -a.pose[10]];
      const norm = Math.hypot(tx, ty) || 1;
      [tx, ty] = [tx / norm, ty / norm];
      const h = Math.max(lift, 0.25 * length) * (4 / 3); // a cubic's peak is 3/4 of its control offset
      const [nx, ny] = [-ty * h, tx * h];
      const c1 = [ax + nx - (tx * h) / 2, ay + ny - (ty * h) / 2];
      const c2 = [bx + nx + (tx * h) / 2, by + ny + (ty * h) / 2];
      path.setAttribute("d", `M ${ax} ${ay} C ${c1.join(" ")} ${c2.join(" ")} ${bx} ${by}`);
    }
  }

  function legendLine(cls, attrs = {}) {
    const icon = svgEl("svg", { viewBox: "0 0 26 12" });
    icon.append(svgEl("line", { class: cls, x1: 1, y1: 6, x2: 25, y2: 6, ...attrs }));
    return icon;
  }

  function legendEntry(icon, text) {
    const row = el("div");
    row.append(icon, document.createTextNode(text));
    return row;
  }

  function drawLegend() {
    const legend = $("#legend");
    const rows = [el("div", { class: "group" }, "sessions (trajectory, keyframes)")];
    for (const session of state.sessions.values()) {
      const count = state.graph.nodes.filter((n) => n.session_id === session.id).length;
      const frame = session.aligned ? "" : " · own frame";
      rows.push(legendEntry(legendLine("trajectory", { stroke: session.colour, "stroke-width": 3 }),
        `${sessionLabel(session.id)} · ${count} kf${frame}`));
    }
    const counts = { loop: 0, inter_session: 0, other: 0 };
    for (const edge of state.graph.edges) {
      if (edge.kind === "odometry") continue;
      if (edge.status === "accepted") counts[edge.kind] += 1;
      else counts.other += 1;
    }
    rows.push(el("div", { class: "group" }, "pose-graph edges"));
    rows.push(legendEntry(legendLine("edge loop"), `loop (${counts.loop})`));
    rows.push(legendEntry(legendLine("edge inter_session"), `inter-session (${counts.inter_session})`));
    if (counts.other) rows.push(legendEntry(legendLine("edge pending"), `pending or outlier (${counts.other})`));
    if (state.reloc) {
      const icon = svgEl("svg", { viewBox: "0 0 26 12" });
      const marker = svgEl("g", { class: `query${state.reloc.answer.is_outlier ? " outlier" : ""}` });
      marker.append(svgEl("polygon", { points: "20,6 8,0.5 11,6 8,11.5" }));
      icon.append(marker);
      rows.push(el("div", { class: "group" }, "relocalization"));
      rows.push(legendEntry(icon, state.reloc.answer.is_outlier ? "the answer (an outlier)" : "the answer and its heading"));
      rows.push(legendEntry(legendLine("cand-link best"), "its best keyframe"));
      const ring = svgEl("svg", { viewBox: "0 0 26 12" });
      ring.append(svgEl("circle", { class: "candidate", cx: 13, cy: 6, r: 4.5 }));
      rows.push(legendEntry(ring, `the top ${state.reloc.answer.candidates.length} candidates`));
    }
    legend.replaceChildren(...rows);
    legend.hidden = false;
  }

  // ------------------------------------------------------------------ pan and zoom

  function applyView() {
    const { s, tx, ty } = state.view;
    world.setAttribute("transform", `translate(${tx} ${ty}) scale(${s})`);
    world.style.setProperty("--zoom", s); // markers keep their size on screen (viewer.css)
    drawEdges();
    drawReloc();
    drawScale();
  }

  function fitView() {
    const points = [];
    for (const session of state.sessions.values()) for (const f of session.frames) points.push(ground(f.pose));
    for (const node of state.nodes.values()) points.push(ground(node.pose));
    if (state.reloc) points.push(ground(state.reloc.answer.pose));
    const { width, height } = svg.getBoundingClientRect();
    if (!points.length || !width || !height) return;
    const xs = points.map((p) => p[0]);
    const ys = points.map((p) => p[1]);
    const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    const span = Math.max(x1 - x0, y1 - y0, 1e-6);
    const s = Math.min((0.85 * width) / Math.max(x1 - x0, span * 0.05), (0.85 * height) / Math.max(y1 - y0, span * 0.05));
    state.view = { s, tx: width / 2 - (s * (x0 + x1)) / 2, ty: height / 2 - (s * (y0 + y1)) / 2 };
    applyView();
  }

  function zoomAt(px, py, factor) {
    const { s, tx, ty } = state.view;
    state.view = { s: s * factor, tx: px - (px - tx) * factor, ty: py - (py - ty) * factor };
    applyView();
  }

  function drawScale() {
    const metres = niceStep(120 / state.view.s, 1);
    $("#scale-bar").style.width = `${metres * state.view.s}px`;
    $("#scale-label").textContent = metres >= 1 ? `${metres} m` : `${Math.round(metres * 100)} cm`;
    $("#scale").hidden = !state.map;
  }

  let drag = null;
  svg.addEventListener("pointerdown", (event) => {
    if (event.button !== 0) return;
    const { tx, ty } = state.view;
    drag = { x: event.clientX, y: event.clientY, tx, ty, moved: false, target: event.target };
  });
  svg.addEventListener("pointermove", (event) => {
    if (!drag) return;
    const dx = event.clientX - drag.x;
    const dy = event.clientY - drag.y;
    if (!drag.moved && Math.hypot(dx, dy) < 4) return;
    if (!drag.moved) svg.setPointerCapture(event.pointerId);
    drag.moved = true;
    svg.classList.add("panning");
    state.view = { ...state.view, tx: drag.tx + dx, ty: drag.ty + dy };
    applyView();
  });
  svg.addEventListener("pointerup", () => {
    // a press that did not move is a click; keyframes are chosen here, not on "click", which
    // pointer capture would send to the SVG
    if (drag && !drag.moved && drag.target.classList.contains("keyframe")) {
      selectKeyframe(Number(drag.target.dataset.keyframeId));
    }
    drag = null;
    svg.classList.remove("panning");
  });
  svg.addEventListener("pointercancel", () => {
    drag = null;
    svg.classList.remove("panning");
  });
  svg.addEventListener(
    "wheel",
    (event) => {
      event.preventDefault();
      const rect = svg.getBoundingClientRect();
      zoomAt(event.clientX - rect.left, event.clientY - rect.top, Math.exp(-event.deltaY * 0.0015));
    },
    { passive: false },
  );
  svg.addEventListener("dblclick", fitView);
  $("#fit").addEventListener("click", fitView);
  window.addEventListener("resize", () => state.map && fitView());

  // ------------------------------------------------------------------ one keyframe

  const selectKeyframe = run(async (keyframeId) => {
    const node = state.nodes.get(keyframeId);
    if (!node) throw new Error(`keyframe ${keyframeId} is not on this map`);
    state.selected = keyframeId;
    const neighbours = state.graph.edges
      .filter((e) => e.source === keyframeId || e.target === keyframeId)
      .map((e) => ({ edge: e, other: e.source === keyframeId ? e.target : e.source }));
    const near = new Set(neighbours.map((n) => n.other));
    for (const dot of $("#keyframes").children) {
      const id = Number(dot.dataset.keyframeId);
      dot.classList.toggle("selected", id === keyframeId);
      dot.classList.toggle("neighbour", near.has(id));
      if (id === keyframeId) dot.parentNode.append(dot); // on top
    }

    const session = state.sessions.get(node.session_id);
    const p = node.pose;
    $("#kf-id").textContent = String(keyframeId);
    const facts = [
      ["session", `${sessionLabel(node.session_id)}${session && !session.aligned ? " (own frame)" : ""}`],
      ["frame", String(node.frame_index)],
      ["position", `x ${fmt(p[3])} · y ${fmt(p[7])} · z ${fmt(p[11])} m`],
    ];
    $("#kf-facts").replaceChildren(...facts.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
    $("#kf-facts dd").prepend(swatch(colourOf(node.session_id)));
    const rows = [0, 1, 2].map((r) => {
      const row = el("tr");
      for (let c = 0; c < 4; c += 1) row.append(el("td", {}, fmt(p[4 * r + c], 4)));
      return row;
    });
    $("#kf-pose").replaceChildren(el("caption", {}, "pose: T_world_camera, 3x4"), ...rows);

    const items = neighbours
      .sort((a, b) => a.other - b.other)
      .map(({ edge, other }) => {
        const item = el("li");
        const link = el("button", { type: "button", class: "link", "data-keyframe-id": other }, `keyframe ${other}`);
        link.addEventListener("click", () => selectKeyframe(other));
        const otherNode = state.nodes.get(other);
        item.append(swatch(colourOf(otherNode ? otherNode.session_id : null)), link);
        const what = edge.kind === "inter_session" ? "inter-session" : edge.kind;
        item.append(document.createTextNode(` · ${what}${edge.status === "accepted" ? "" : ` (${edge.status})`}`));
        return item;
      });
    if (!items.length) items.push(el("li", { class: "note" }, "no edges touch this keyframe"));
    $("#kf-neighbours").replaceChildren(...items);
    $("#keyframe-panel").hidden = false;

    const image = await (await api(`/v1/keyframes/${keyframeId}/image`)).blob();
    if (state.selected !== keyframeId) return; // another was chosen meanwhile
    if (state.imageUrl) URL.revokeObjectURL(state.imageUrl);
    state.imageUrl = URL.createObjectURL(image);
    $("#kf-image").src = state.imageUrl;
  });

  // ------------------------------------------------------------------ relocalization

  const relocalize = run(async (file) => {
    if (!state.map) throw new Error("open a map first, then drop the image on it");
    if (!file) return;
    const mapId = state.map.id;
    const k = Number($("#reloc-k").value) || 20;
    const form = new FormData();
    form.append("image", file, file.name || "query");
    form.append("k", String(k));
    form.append("method", $("#reloc-method").value);
    $("#reloc-answer").replaceChildren(el("p", { class: "note" }, `relocalizing ${file.name || "the image"}…`));
    const started = performance.now();
    let answer;
    try {
      answer = await getJson(`/v1/maps/${mapId}/relocalize`, { method: "POST", body: form });
    } catch (error) {
      $("#reloc-answer").replaceChildren(el("p", { class: "note" }, `${file.name || "the image"}: not relocalized`));
      throw error;
    }
    if (!state.map || state.map.id !== mapId) return;
    clearError();
    if (state.reloc) URL.revokeObjectURL(state.reloc.queryUrl);
    state.reloc = { answer, name: file.name || "query", ms: performance.now() - started, queryUrl: URL.createObjectURL(file) };
    drawAnswer();
    drawReloc();
    drawLegend();
    drawCharts();
  });

  function drawAnswer() {
    const { answer, name, ms, queryUrl } = state.reloc;
    const box = $("#reloc-answer");
    const badge = el("span", { class: `badge ${answer.is_outlier ? "outlier" : "match"}` }, answer.is_outlier ? "outlier" : "match");
    const title = el("p", { id: "reloc-result" });
    title.append(badge, document.createTextNode(" "));
    if (answer.keyframe_id !== null) {
      const link = el("button", { type: "button", class: "link", "data-keyframe-id": answer.keyframe_id }, `keyframe ${answer.keyframe_id}`);
      link.addEventListener("click", () => selectKeyframe(answer.keyframe_id));
      title.append(link);
    } else {
      title.append(document.createTextNode("no keyframe"));
    }
    const p = answer.pose;
    const facts = [
      ["query", name],
      ["distance", fmt(answer.distance, 4)],
      ["confidence", fmt(answer.confidence, 3)],
      ["session", answer.session_id === null ? "–" : `${sessionLabel(answer.session_id)}${answer.aligned ? "" : " (own frame)"}`],
      ["method", `${answer.method}${answer.refined ? ", refined by VO" : ""}`],
      ["position", `x ${fmt(p[3])} · y ${fmt(p[7])} · z ${fmt(p[11])} m`],
      ["took", `${Math.round(ms)} ms`],
    ];
    const dl = el("dl");
    dl.replaceChildren(...facts.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
    box.replaceChildren(title, el("img", { src: queryUrl, alt: "the query image" }), dl);
  }

  function drawReloc() {
    const layer = $("#reloc");
    if (!state.reloc || !state.graph) {
      layer.replaceChildren();
      return;
    }
    const { answer } = state.reloc;
    const [qx, qy] = ground(answer.pose);
    const out = [];
    const rings = [];
    answer.candidates.forEach((c, rank) => {
      const node = state.nodes.get(c.keyframe_id);
      if (!node) return;
      const [x, y] = ground(node.pose);
      const best = c.keyframe_id === answer.keyframe_id || (answer.keyframe_id === null && rank === 0);
      out.push(svgEl("line", { class: `cand-link${best ? " best" : ""}`, x1: qx, y1: qy, x2: x, y2: y }));
      const ring = svgEl("circle", { class: `candidate${best ? " best" : ""}`, cx: x, cy: y });
      ring.dataset.keyframeId = c.keyframe_id;
      rings.push(ring);
    });
    // the camera looks along its z axis: the pose's third column, on the ground (x, z)
    const heading = (Math.atan2(-answer.pose[10], answer.pose[2]) * 180) / Math.PI;
    const marker = svgEl("g", {
      class: `query${answer.is_outlier ? " outlier" : ""}`,
      transform: `translate(${qx} ${qy}) scale(${1 / state.view.s}) rotate(${heading})`,
    });
    const q = QUERY_SIZE_PX;
    marker.append(svgEl("polygon", { points: `${q},0 ${-0.7 * q},${-0.75 * q} ${-0.3 * q},0 ${-0.7 * q},${0.75 * q}` }));
    marker.append(svgEl("title", {}, `the relocalized pose of ${state.reloc.name}`));
    layer.replaceChildren(...out, ...rings, marker);
  }

  // the charts: what RelocResponse has, the k nearest keyframes and their distances

  const CHART = { width: 340, height: 170, left: 44, right: 10, top: 22, bottom: 30 };

  /** Axes, grid and labels on ``chart``; returns the scales. ``counts``: integer y ticks. */
  function axes(chart, xDomain, yDomain, xLabel, yLabel, { xInteger = false, counts = false } = {}) {
    const { width, height, left, right, top, bottom } = CHART;
    const x = (v) => left + ((v - xDomain[0]) / (xDomain[1] - xDomain[0] || 1)) * (width - left - right);
    const y = (v) => height - bottom - ((v - yDomain[0]) / (yDomain[1] - yDomain[0] || 1)) * (height - top - bottom);
    const parts = [];
    for (const v of ticks(yDomain[0], yDomain[1], 4)) {
      if (counts && !Number.isInteger(v)) continue;
      parts.push(svgEl("line", { class: "grid", x1: left, x2: width - right, y1: y(v), y2: y(v) }));
      parts.push(svgEl("text", { class: "tick", x: left - 4, y: y(v) + 3, "text-anchor": "end" }, String(v)));
    }
    for (const v of ticks(xDomain[0], xDomain[1], 5)) {
      if (xInteger && !Number.isInteger(v)) continue;
      parts.push(svgEl("text", { class: "tick", x: x(v), y: height - bottom + 12, "text-anchor": "middle" }, String(v)));
    }
    parts.push(svgEl("line", { class: "axis", x1: left, x2: width - right, y1: height - bottom, y2: height - bottom }));
    parts.push(svgEl("line", { class: "axis", x1: left, x2: left, y1: top, y2: height - bottom }));
    parts.push(svgEl("text", { class: "label", x: (left + width - right) / 2, y: height - 4, "text-anchor": "middle" }, xLabel));
    parts.push(svgEl("text", { class: "label", transform: `translate(10 ${(top + height - bottom) / 2}) rotate(-90)`, "text-anchor": "middle" }, yLabel));
    chart.replaceChildren(...parts);
    return { x, y };
  }

  function chartNote(chart, text) {
    chart.append(svgEl("text", { class: "chart-note", x: CHART.left + 2, y: 12 }, text));
  }

  function drawCharts() {
    const { answer } = state.reloc;
    const total = state.nodes.size;
    const shown = answer.candidates.filter((c) => state.order.has(c.keyframe_id));
    const distances = shown.map((c) => c.distance);
    const note =
      shown.length < total
        ? `top-k only: the ${shown.length} nearest of ${total} keyframes`
        : `all ${total} keyframes`;
    if (!shown.length) {
      for (const chart of [$("#chart-index"), $("#chart-hist")]) {
        chart.replaceChildren();
        chartNote(chart, "no candidates came back");
      }
      $("#charts-panel").hidden = false;
      return;
    }
    const lo = Math.min(...distances);
    const hi = Math.max(...distances);

    // (a) Fig. 5: distance against keyframe index; the dip is the match
    const index = $("#chart-index");
    const { x, y } = axes(index, [0, Math.max(total - 1, 1)], [0, hi * 1.1 || 1], "keyframe index (map order)", "distance", { xInteger: true });
    for (const c of shown) {
      const best = c.keyframe_id === answer.keyframe_id;
      const node = state.nodes.get(c.keyframe_id);
      const cx = x(state.order.get(c.keyframe_id));
      index.append(svgEl("line", { class: "stem", x1: cx, x2: cx, y1: y(0), y2: y(c.distance), stroke: colourOf(node.session_id) }));
      const point = svgEl("circle", { class: `point${best ? " best" : ""}`, cx, cy: y(c.distance), r: best ? 4.5 : 3, fill: colourOf(node.session_id) });
      point.dataset.keyframeId = c.keyframe_id;
      point.append(svgEl("title", {}, `keyframe ${c.keyframe_id}: ${fmt(c.distance, 4)}`));
      index.append(point);
      if (best) {
        const label = `best: keyframe ${c.keyframe_id}, ${fmt(c.distance, 3)}`;
        index.append(svgEl("text", { class: "label", x: CHART.width - CHART.right, y: CHART.top + 2, "text-anchor": "end" }, label));
      }
    }
    chartNote(index, note);

    // (b) Fig. 6: the histogram of those distances
    const hist = $("#chart-hist");
    const bins = Math.min(20, Math.max(5, Math.ceil(Math.sqrt(distances.length)) + 2));
    const width = (hi - lo) / bins || 1;
    const counts = new Array(bins).fill(0);
    for (const d of distances) counts[Math.min(bins - 1, Math.floor((d - lo) / width))] += 1;
    const top = Math.max(...counts, 1);
    const h = axes(hist, [lo, lo + bins * width], [0, top], "distance", "keyframes", { counts: true });
    const bestBin = Math.min(bins - 1, Math.floor((answer.distance - lo) / width));
    counts.forEach((count, i) => {
      if (!count) return;
      const x0 = h.x(lo + i * width);
      const bar = svgEl("rect", {
        class: `bar${i === bestBin ? " best" : ""}`,
        x: x0,
        width: h.x(lo + (i + 1) * width) - x0,
        y: h.y(count),
        height: h.y(0) - h.y(count),
      });
      bar.dataset.count = count;
      bar.append(svgEl("title", {}, `${count} keyframes at ${fmt(lo + i * width, 3)}–${fmt(lo + (i + 1) * width, 3)}`));
      hist.append(bar);
    });
    chartNote(hist, note);
    $("#charts-panel").hidden = false;
  }

  function dropTarget(zone) {
    zone.addEventListener("dragover", (event) => {
      event.preventDefault();
      zone.classList.add("dragging");
    });
    zone.addEventListener("dragleave", () => zone.classList.remove("dragging"));
    zone.addEventListener("drop", (event) => {
      event.preventDefault();
      event.stopPropagation();
      zone.classList.remove("dragging");
      relocalize(event.dataTransfer.files[0]);
    });
  }

  dropTarget($("#drop"));
  dropTarget($("#view"));
  // a file dropped elsewhere on the page would replace it
  window.addEventListener("dragover", (event) => event.preventDefault());
  window.addEventListener("drop", (event) => event.preventDefault());
  $("#reloc-file").addEventListener("change", (event) => {
    relocalize(event.target.files[0]);
    event.target.value = ""; // the same file again is a new query
  });

  // ------------------------------------------------------------------ export

  function filenameOf(response, fallback) {
    const match = /filename="?([^";]+)"?/.exec(response.headers.get("Content-Disposition") || "");
    return match ? match[1] : fallback;
  }

  const download = run(async (format) => {
    const mapId = state.map.id;
    $("#export-note").textContent = `exporting ${format}…`;
    let response;
    try {
      response = await api(`/v1/maps/${mapId}/export?format=${format}`);
    } catch (error) {
      $("#export-note").textContent = `${format}: failed`;
      throw error;
    }
    // a bare link would not carry the key: fetch, then hand the browser the blob
    const blob = await response.blob();
    const name = filenameOf(response, `map_${mapId}.${format}`);
    const url = URL.createObjectURL(blob);
    const link = el("a", { href: url, download: name });
    document.body.append(link);
    link.click();
    link.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60_000);
    $("#export-note").textContent = `saved ${name} (${(blob.size / 1024).toFixed(1)} kB)`;
  });

  $("#exports").replaceChildren(
    ...EXPORT_FORMATS.map(([format, label]) => {
      const button = el("button", { type: "button", "data-format": format }, label);
      button.addEventListener("click", () => download(format));
      return button;
    }),
  );

  setKey(state.key);
  loadMaps();
})();
