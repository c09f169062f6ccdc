// aerialmap operator page: plain JavaScript over the service's JSON API and PNG renderings.
// Nothing is fetched from outside the service. The token (if the service needs one) comes from the URL
// fragment (#token=...) or the form, and is kept for this browser tab only (sessionStorage).
"use strict";

(function () {
  const ROUTE_COLOR = "#ff2d95";
  const HIT_RADIUS = 9;
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");

  const state = {
    token: null, maps: [], map: null, layer: "cost", images: {}, legend: null,
    waypoints: [], route: null, session: null, obstacles: [], mode: "waypoints",
    drag: null, rect: null, seq: 0, plans: 0,
  };

  // ------------------------------------------------------------------------------------------ API
  class ApiError extends Error {
    constructor(status, body) {
      super(body && body.message ? body.message : "HTTP " + status);
      this.status = status; this.body = body;
    }
  }

  function headers(json) {
    const h = {};
    if (state.token) h.Authorization = "Bearer " + state.token;
    if (json) h["Content-Type"] = "application/json";
    return h;
  }

  async function api(method, path, body) {
    const r = await fetch(path, { method, headers: headers(body !== undefined),
                                  body: body === undefined ? undefined : JSON.stringify(body) });
    if (r.status === 204) return null;
    const data = await r.json().catch(() => null);
    if (!r.ok) {
      if (r.status === 401) askToken();
      throw new ApiError(r.status, data);
    }
    return data;
  }

  async function image(path) {
    const r = await fetch(path, { headers: headers(false) });
    if (!r.ok) {
      if (r.status === 401) askToken();
      throw new ApiError(r.status, await r.json().catch(() => null));
    }
    return createImageBitmap(await r.blob());
  }

  function message(text) { $("message").textContent = text || ""; }
  function fail(err) { message(err.body && err.body.field ? err.body.field + ": " + err.message : err.message); }

  function askToken() {
    $("token-form").hidden = false;
    message("this service needs a token");
  }

  // ------------------------------------------------------------------------------------- geometry
  function bounds() { return state.map.bounds; } // [xmin, ymin, xmax, ymax]

  function worldToCanvas(x, y) {
    const [x0, y0, x1, y1] = bounds();
    return [(x - x0) / (x1 - x0) * canvas.width, (y1 - y) / (y1 - y0) * canvas.height];
  }

  function canvasToWorld(px, py) {
    const [x0, y0, x1, y1] = bounds();
    return [x0 + px / canvas.width * (x1 - x0), y1 - py / canvas.height * (y1 - y0)];
  }

  function eventPoint(ev) {
    const r = canvas.getBoundingClientRect();
    return [(ev.clientX - r.left) * canvas.width / r.width, (ev.clientY - r.top) * canvas.height / r.height];
  }

  function hitWaypoint(px, py) {
    for (let i = state.waypoints.length - 1; i >= 0; i--) {
      const [wx, wy] = worldToCanvas(...state.waypoints[i]);
      if (Math.hypot(wx - px, wy - py) <= HIT_RADIUS) return i;
    }
    return -1;
  }

  // -------------------------------------------------------------------------------------- drawing
  function fitCanvas() {
    if (!state.map) return;
    const [rows, cols] = state.map.shape;
    const wrap = $("canvas-wrap").clientWidth || 800;
    const maxH = Math.max(300, window.innerHeight - 120);
    const scale = Math.min(wrap / cols, maxH / rows);
    canvas.width = Math.max(100, Math.round(cols * scale));
    canvas.height = Math.max(100, Math.round(rows * scale));
  }

  function draw() {
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    const img = state.images[state.layer];
    if (img) {
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
    }
    for (const o of state.obstacles.concat(state.rect ? [state.rect] : [])) {
      const [ax, ay] = worldToCanvas(o[0], o[1]);
      const [bx, by] = worldToCanvas(o[2], o[3]);
      ctx.fillStyle = "rgba(220, 20, 20, 0.35)";
      ctx.strokeStyle = "#c00";
      ctx.lineWidth = 2;
      ctx.fillRect(Math.min(ax, bx), Math.min(ay, by), Math.abs(bx - ax), Math.abs(by - ay));
      ctx.strokeRect(Math.min(ax, bx), Math.min(ay, by), Math.abs(bx - ax), Math.abs(by - ay));
    }
    if (state.route) {
      const pts = state.route.geometry.coordinates;
      ctx.strokeStyle = ROUTE_COLOR;
      ctx.lineWidth = 3;
      ctx.lineJoin = "round";
      ctx.beginPath();
      pts.forEach((p, i) => { const [cx, cy] = worldToCanvas(p[0], p[1]); i ? ctx.lineTo(cx, cy) : ctx.moveTo(cx, cy); });
      ctx.stroke();
    }
    state.waypoints.forEach((w, i) => {
      const [cx, cy] = worldToCanvas(w[0], w[1]);
      ctx.beginPath();
      ctx.arc(cx, cy, 7, 0, 2 * Math.PI);
      ctx.fillStyle = "#fff";
      ctx.fill();
      ctx.lineWidth = 2;
      ctx.strokeStyle = "#000";
      ctx.stroke();
      ctx.fillStyle = "#000";
      ctx.font = "bold 10px system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(String(i + 1), cx, cy + 0.5);
    });
  }

  function showRoute(status) {
    const p = state.route ? state.route.properties : null;
    $("route-cost").textContent = p ? p.cost.toFixed(1) : "-";
    $("route-length").textContent = p ? p.length_m.toFixed(1) + " m" : "-";
    $("route-planner").textContent = p ? p.planner : "-";
    $("route-waypoints").textContent = String(state.waypoints.length);
    $("route-status").textContent = status;
    document.body.dataset.plans = String(state.plans);
    draw();
  }

  function showLegend() {
    const el = $("legend");
    el.textContent = "";
    const lg = state.legend;
    if (!lg) return;
    if (state.layer === "classes") {
      for (const c of lg.classes) {
        const row = document.createElement("div");
        row.className = "legend-row";
        row.innerHTML = '<span class="swatch"></span>';
        row.firstChild.style.background = c.color;
        row.append(c.name);
        el.append(row);
      }
      const row = document.createElement("div");
      row.className = "legend-row";
      row.innerHTML = '<span class="swatch" style="background:transparent"></span>unknown';
      el.append(row);
    } else {
      const ramp = document.createElement("div");
      ramp.className = "ramp";
      ramp.style.background = "linear-gradient(to right, " + lg.cost.colors.join(", ") + ")";
      const labels = document.createElement("div");
      labels.className = "ramp-labels";
      labels.innerHTML = "<span></span><span></span>";
      labels.children[0].textContent = lg.cost.vmin.toFixed(0);
      labels.children[1].textContent = lg.cost.vmax.toFixed(0) + " / m";
      const imp = document.createElement("div");
      imp.className = "legend-row";
      imp.innerHTML = '<span class="swatch" style="background:#000"></span>impassable';
      const nd = document.createElement("div");
      nd.className = "legend-row";
      nd.innerHTML = '<span class="swatch" style="background:transparent"></span>no data';
      el.append(ramp, labels, imp, nd);
    }
  }

  // ------------------------------------------------------------------------------------- planning
  async function closeSession() {
    if (!state.session) return;
    const id = state.session.id;
    state.session = null;
    try { await api("DELETE", "/v1/sessions/" + encodeURIComponent(id)); } catch (e) { /* expired: fine */ }
  }

  function rectPolygon(o) {
    const [x0, y0, x1, y1] = [Math.min(o[0], o[2]), Math.min(o[1], o[3]), Math.max(o[0], o[2]), Math.max(o[1], o[3])];
    return { coordinates: [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]], cost: "impassable" };
  }

  async function replan() {
    const seq = ++state.seq;
    message("");
    if (state.waypoints.length < 2) {
      await closeSession();
      if (seq !== state.seq) return;
      state.route = null;
      state.plans += 1;
      showRoute(state.waypoints.length ? "Place a second waypoint." : "Click the map to place waypoints.");
      return;
    }
    try {
      let route, status;
      if (state.obstacles.length === 0) {
        await closeSession();
        route = await api("POST", "/v1/plan", { map: state.map.id, waypoints: state.waypoints });
        status = "planned through " + state.waypoints.length + " waypoints";
      } else {
        // obstacles: a D* Lite session from the first to the last waypoint, told about every obstacle
        await closeSession();
        const start = state.waypoints[0], goal = state.waypoints[state.waypoints.length - 1];
        const s = await api("POST", "/v1/sessions", { map: state.map.id, start, goal });
        state.session = { id: s.id };
        const obs = await api("POST", "/v1/sessions/" + s.id + "/observations",
                              { polygons: state.obstacles.map(rectPolygon) });
        route = obs.route;
        status = "replanned around " + state.obstacles.length + " obstacle(s) (D* Lite, first to last waypoint)";
      }
      if (seq !== state.seq) return; // a newer request superseded this one
      state.route = route;
      state.plans += 1;
      showRoute(status);
    } catch (err) {
      if (seq !== state.seq) return;
      state.route = null;
      state.plans += 1;
      showRoute("no route");
      fail(err);
    }
  }

  async function addObstacle(o) {
    state.obstacles.push(o);
    if (state.waypoints.length < 2) { draw(); return; }
    if (!state.session) return replan();
    const seq = ++state.seq;
    try {
      const obs = await api("POST", "/v1/sessions/" + state.session.id + "/observations",
                            { polygons: [rectPolygon(o)] });
      if (seq !== state.seq) return;
      state.route = obs.route;
      state.plans += 1;
      const p = obs.route.properties;
      showRoute("replanned incrementally (D* Lite expanded " + p.expanded_cells + " cells, " + obs.changed_cells +
                " cells changed)");
    } catch (err) {
      if (seq !== state.seq) return;
      if (err.status === 404) { state.session = null; return replan(); }
      state.route = null;
      state.plans += 1;
      showRoute("no route");
      fail(err);
    }
  }

  // ------------------------------------------------------------------------------------- loading
  async function loadLayer(layer) {
    const px = Math.min(2048, Math.round(Math.max(canvas.width, canvas.height) * (window.devicePixelRatio || 1)));
    const url = "/v1/maps/" + encodeURIComponent(state.map.id) + "/render.png?layer=" + layer + "&max_px=" + px;
    state.images[layer] = await image(url);
  }

  async function selectMap(id) {
    delete document.body.dataset.ready;
    await closeSession();
    state.map = state.maps.find((m) => m.id === id);
    state.images = {};
    state.waypoints = [];
    state.obstacles = [];
    state.route = null;
    $("layer-classes").disabled = !state.map.has_classes;
    if (!state.map.has_classes) { state.layer = "cost"; $("layer-cost").checked = true; }
    fitCanvas();
    const m = state.map;
    $("map-info").textContent = m.id + ": " + m.shape[1] + " x " + m.shape[0] + " cells of " + m.cell_size +
      " m, " + (m.crs || "no CRS") + (m.vehicle ? ", vehicle " + m.vehicle : "");
    try {
      const px = Math.min(2048, Math.round(Math.max(canvas.width, canvas.height) * (window.devicePixelRatio || 1)));
      const [legend] = await Promise.all([
        api("GET", "/v1/maps/" + encodeURIComponent(id) + "/legend?max_px=" + px), loadLayer(state.layer)]);
      state.legend = legend;
      showLegend();
      showRoute("Click the map to place waypoints; drag them to move, right-click to remove.");
      document.body.dataset.ready = "1";
    } catch (err) { fail(err); }
  }

  async function start() {
    const m = /(?:^|[#&])token=([^&]+)/.exec(location.hash);
    if (m) {
      sessionStorage.setItem("aerialmap-token", decodeURIComponent(m[1]));
      history.replaceState(null, "", location.pathname + location.search);
    }
    state.token = sessionStorage.getItem("aerialmap-token");
    try {
      state.maps = (await api("GET", "/v1/maps")).maps;
    } catch (err) { fail(err); return; }
    const sel = $("map-select");
    sel.textContent = "";
    for (const mp of state.maps) {
      const o = document.createElement("option");
      o.value = o.textContent = mp.id;
      sel.append(o);
    }
    if (!state.maps.length) { message("no cost maps in the served folder"); return; }
    const want = new URLSearchParams(location.search).get("map");
    await selectMap(state.maps.some((x) => x.id === want) ? want : state.maps[0].id);
    sel.value = state.map.id;
  }

  // ------------------------------------------------------------------------------------- events
  canvas.addEventListener("pointerdown", (ev) => {
    if (!state.map || ev.button !== 0) return;
    const [px, py] = eventPoint(ev);
    canvas.setPointerCapture(ev.pointerId);
    if (state.mode === "obstacle") {
      const [x, y] = canvasToWorld(px, py);
      state.rect = [x, y, x, y];
      return;
    }
    const hit = hitWaypoint(px, py);
    if (hit >= 0) { state.drag = { index: hit, moved: false }; return; }
    state.waypoints.push(canvasToWorld(px, py));
    replan();
  });

  canvas.addEventListener("pointermove", (ev) => {
    if (!state.map) return;
    const [px, py] = eventPoint(ev);
    if (state.rect) {
      const [x, y] = canvasToWorld(px, py);
      state.rect[2] = x; state.rect[3] = y;
      draw();
    } else if (state.drag) {
      state.waypoints[state.drag.index] = canvasToWorld(px, py);
      state.drag.moved = true;
      draw();
    }
  });

  canvas.addEventListener("pointerup", () => {
    if (state.rect) {
      const o = state.rect;
      state.rect = null;
      const [ax, ay] = worldToCanvas(o[0], o[1]);
      const [bx, by] = worldToCanvas(o[2], o[3]);
      if (Math.abs(bx - ax) >= 2 && Math.abs(by - ay) >= 2) addObstacle(o); else draw();
    } else if (state.drag) {
      const moved = state.drag.moved;
      state.drag = null;
      if (moved) replan();
    }
  });

  canvas.addEventListener("contextmenu", (ev) => {
    ev.preventDefault();
    if (!state.map) return;
    const hit = hitWaypoint(...eventPoint(ev));
    if (hit >= 0) { state.waypoints.splice(hit, 1); replan(); }
  });

  document.querySelectorAll('input[name="layer"]').forEach((el) => el.addEventListener("change", async () => {
    state.layer = el.value;
    try { if (!state.images[state.layer]) await loadLayer(state.layer); } catch (err) { fail(err); }
    showLegend();
    draw();
  }));

  document.querySelectorAll('input[name="mode"]').forEach((el) => el.addEventListener("change", () => {
    state.mode = el.value;
  }));

  $("map-select").addEventListener("change", (ev) => selectMap(ev.target.value));
  $("clear").addEventListener("click", () => { state.waypoints = []; state.obstacles = []; replan(); });
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    sessionStorage.setItem("aerialmap-token", $("token-input").value);
    $("token-form").hidden = true;
    start();
  });
  window.addEventListener("resize", () => { fitCanvas(); draw(); });
  window.addEventListener("pagehide", () => { if (state.session) closeSession(); });

  window.aerialmap = { state, worldToCanvas, canvasToWorld, replan };
  start();
})();
