// The fleet web view: frames pushed by the server (server-sent events, /events) drawn on a
// canvas map (Web Mercator) with a metric grid, or XYZ tiles when the server was given a
// tile URL. Written for this project; it loads nothing but this page's own files.
"use strict";
(() => {
  const COLOURS = {
    wait: "#2e9e44", prepare: "#14a3b8", deliver: "#e8890c", return: "#2f6fdc",
    lost: "#d62828", flying: "#e8890c",
  };
  const TRACK_MAX = 4000;
  const EARTH_M = 40075016.686;
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");

  // window.fleetView: the page's state, for the browser console and the tests
  const view = {
    config: null, last: null, frames: 0, bytes: 0, tracks: {}, ended: false,
    center: null, zoom: 13, auto: true, tiles: new Map(),
  };
  window.fleetView = view;

  // -- projection: Web Mercator, world units in [0, 1] -----------------------------------
  const wx = (lon) => (lon + 180) / 360;
  const wy = (lat) => {
    const s = Math.sin((lat * Math.PI) / 180);
    return 0.5 - Math.log((1 + s) / (1 - s)) / (4 * Math.PI);
  };
  const scale = () => 256 * 2 ** view.zoom; // px per world unit
  function project(lat, lon) {
    const s = scale();
    return [
      (wx(lon) - view.center[0]) * s + canvas.clientWidth / 2,
      (wy(lat) - view.center[1]) * s + canvas.clientHeight / 2,
    ];
  }
  view.project = project;
  view.colours = COLOURS;
  const metresPerPx = (lat) => (EARTH_M * Math.cos((lat * Math.PI) / 180)) / scale();

  function points() {
    const f = view.last || {};
    const pts = [];
    for (const p of f.fcs || []) pts.push(p);
    for (const u of f.uavs || []) if (u.lat != null) pts.push([u.lat, u.lon]);
    for (const c of f.customers || []) pts.push([c.lat, c.lon]);
    for (const t of Object.values(view.tracks)) for (const p of t) pts.push(p);
    return pts;
  }

  function fit() {
    const pts = points();
    if (!pts.length) return false;
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const [lat, lon] of pts) {
      const x = wx(lon), y = wy(lat);
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
    const lat = pts[0][0];
    const minSpan = 2000 / (EARTH_M * Math.cos((lat * Math.PI) / 180)); // at least 2 km
    const span = Math.max(x1 - x0, y1 - y0, minSpan) * 1.15;
    view.center = [(x0 + x1) / 2, (y0 + y1) / 2];
    const px = Math.min(canvas.clientWidth, canvas.clientHeight) || 600;
    view.zoom = Math.log2(px / (256 * span));
    return true;
  }

  // -- drawing -----------------------------------------------------------------------------
  let pending = false;
  function requestDraw() {
    if (!pending) {
      pending = true;
      requestAnimationFrame(() => { pending = false; draw(); });
    }
  }

  function drawTiles(w, h) {
    const tpl = view.config && view.config.tiles;
    if (!tpl) return false;
    const z = Math.max(0, Math.min(19, Math.round(view.zoom)));
    const n = 2 ** z;
    const size = scale() / n;
    const left = view.center[0] - w / 2 / scale(), top = view.center[1] - h / 2 / scale();
    for (let tx = Math.floor(left * n); tx <= Math.floor((left + w / scale()) * n); tx++) {
      for (let ty = Math.floor(top * n); ty <= Math.floor((top + h / scale()) * n); ty++) {
        if (ty < 0 || ty >= n) continue;
        const x = ((tx % n) + n) % n;
        const key = `${z}/${x}/${ty}`;
        let img = view.tiles.get(key);
        if (!img) {
          img = new Image();
          img.onload = requestDraw;
          img.src = tpl.replace("{z}", z).replace("{x}", x).replace("{y}", ty);
          view.tiles.set(key, img);
          if (view.tiles.size > 500) view.tiles.delete(view.tiles.keys().next().value);
        }
        if (img.complete && img.naturalWidth) {
          const px = (tx / n - view.center[0]) * scale() + w / 2;
          const py = (ty / n - view.center[1]) * scale() + h / 2;
          ctx.drawImage(img, px, py, size + 0.5, size + 0.5);
        }
      }
    }
    return true;
  }

  function niceStep(mPerPx, minPx) {
    for (const s of [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000]) {
      if (s / mPerPx >= minPx) return s;
    }
    return 100000;
  }

  function drawGrid(w, h, origin) {
    const m = metresPerPx(origin[0]);
    const step = niceStep(m, 70);
    const [ox, oy] = project(origin[0], origin[1]);
    ctx.lineWidth = 1;
    ctx.font = "10px system-ui, sans-serif";
    ctx.fillStyle = "#999";
    const label = (k) => (step * Math.abs(k) >= 1000 ? `${(step * k) / 1000} km` : `${step * k} m`);
    for (let k = Math.ceil(-ox / (step / m)); k * (step / m) + ox <= w; k++) {
      const x = ox + (k * step) / m;
      ctx.strokeStyle = k === 0 ? "#c8c8c0" : "#e2e2dc";
      ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, h); ctx.stroke();
      if (k) ctx.fillText(label(k), x + 2, 12);
    }
    for (let k = Math.ceil(-oy / (step / m)); k * (step / m) + oy <= h; k++) {
      const y = oy + (k * step) / m;
      ctx.strokeStyle = k === 0 ? "#c8c8c0" : "#e2e2dc";
      ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(w, y); ctx.stroke();
      if (k) ctx.fillText(label(-k), w - 40, y - 2);
    }
  }

  function drawScaleBar(h, lat) {
    const m = metresPerPx(lat);
    const step = niceStep(m, 80);
    const len = step / m;
    ctx.fillStyle = "rgba(255,255,255,0.85)";
    ctx.fillRect(8, h - 28, len + 16, 22);
    ctx.strokeStyle = "#222"; ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(16, h - 14); ctx.lineTo(16, h - 10); ctx.lineTo(16 + len, h - 10);
    ctx.lineTo(16 + len, h - 14); ctx.stroke();
    ctx.fillStyle = "#222"; ctx.font = "10px system-ui, sans-serif";
    ctx.fillText(step >= 1000 ? `${step / 1000} km` : `${step} m`, 18, h - 15);
  }

  const hue = (id) => (id * 137.508) % 360;
  // A UAV is its id with one FC, "fc:id" with several (ids repeat from FC to FC); an
  // order likewise. Track keys from the server are the same strings.
  const ukey = (u) => (u.fc == null ? String(u.id) : `${u.fc}:${u.id}`);
  const okey = (fc, id) => (fc == null ? String(id) : `${fc}:${id}`);
  const label = (u) => (u.fc == null ? String(u.id) : `${u.fc}:${u.id}`);
  const trackHue = (key) => {
    const [a, b] = key.split(":").map(Number);
    return hue(b == null || Number.isNaN(b) ? a : a * 7 + b * 29);
  };
  view.ukey = ukey;

  view.draw = () => draw();
  function draw() {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = "#f4f4f0";
    ctx.fillRect(0, 0, w, h);
    const f = view.last;
    if (!f || (!view.center && !fit())) return;
    const fcs = f.fcs || [];
    const origin = fcs[0] || points()[0];
    if (!drawTiles(w, h)) drawGrid(w, h, origin);
    const uavs = new Map((f.uavs || []).map((u) => [ukey(u), u]));
    // flight paths
    ctx.lineWidth = 1.6;
    for (const [id, pts] of Object.entries(view.tracks)) {
      const u = uavs.get(id);
      const all = u && u.lat != null ? pts.concat([[u.lat, u.lon]]) : pts;
      if (all.length < 2) continue;
      ctx.strokeStyle = `hsla(${trackHue(id)}, 70%, 40%, 0.55)`;
      ctx.beginPath();
      all.forEach(([lat, lon], i) => {
        const [x, y] = project(lat, lon);
        if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y);
      });
      ctx.stroke();
    }
    // customers, with a dashed line from the UAV flying to them
    for (const c of f.customers || []) {
      const [x, y] = project(c.lat, c.lon);
      const u = c.uav != null ? uavs.get(okey(c.fc, c.uav)) : null;
      if (u && u.lat != null && u.state === "deliver") {
        const [ux, uy] = project(u.lat, u.lon);
        ctx.setLineDash([4, 4]); ctx.strokeStyle = "rgba(0,0,0,0.35)"; ctx.lineWidth = 1;
        ctx.beginPath(); ctx.moveTo(ux, uy); ctx.lineTo(x, y); ctx.stroke();
        ctx.setLineDash([]);
      }
      ctx.fillStyle = u ? COLOURS[u.state] || "#888" : "#fff";
      ctx.strokeStyle = "#555"; ctx.lineWidth = 1.5;
      ctx.fillRect(x - 3.5, y - 3.5, 7, 7); ctx.strokeRect(x - 3.5, y - 3.5, 7, 7);
    }
    // fulfilment centres (several: each named, with its queue and UAVs in the air)
    const stats = f.fc_stats || null;
    const fcPoints = stats
      ? stats.filter((s) => s.lat != null).map((s) => [s.lat, s.lon, s])
      : fcs.map(([lat, lon]) => [lat, lon, null]);
    for (const [lat, lon, s] of fcPoints) {
      const [x, y] = project(lat, lon);
      ctx.fillStyle = "#263238";
      ctx.beginPath(); ctx.moveTo(x, y - 12); ctx.lineTo(x + 11, y + 7); ctx.lineTo(x - 11, y + 7);
      ctx.closePath(); ctx.fill();
      ctx.fillStyle = "#fff"; ctx.font = "bold 8px system-ui, sans-serif";
      ctx.textAlign = "center"; ctx.fillText(s ? String(s.fc) : "FC", x, y + 5); ctx.textAlign = "left";
      if (s) {
        const c = s.counters || {};
        const txt = `FC ${s.fc}: queue ${c.queued ?? "–"}, in air ${c.in_air ?? "–"}, ` +
          `delivered ${c.delivered ?? "–"}`;
        ctx.font = "bold 10px system-ui, sans-serif";
        const wd = ctx.measureText(txt).width;
        ctx.fillStyle = "rgba(255,255,255,0.85)"; ctx.fillRect(x + 13, y - 22, wd + 6, 14);
        ctx.fillStyle = "#263238"; ctx.fillText(txt, x + 16, y - 11);
      }
    }
    // UAVs (those at their FC fan out around it so that each stays visible)
    const atHome = [...uavs.values()].filter((u) => u.lat != null && !u.armed && (u.alt || 0) < 1);
    const fan = new Map(), parked = new Map();
    for (const u of atHome) {
      const g = String(u.fc);
      parked.set(g, (parked.get(g) || 0) + 1);
      fan.set(ukey(u), parked.get(g) - 1);
    }
    for (const u of uavs.values()) {
      if (u.lat == null) continue;
      let [x, y] = project(u.lat, u.lon);
      const n = parked.get(String(u.fc)) || 0;
      if (fan.has(ukey(u)) && n > 1) {
        const a = (2 * Math.PI * fan.get(ukey(u))) / n;
        const r = 18 + 2 * n;
        x += r * Math.cos(a); y += r * Math.sin(a);
      }
      ctx.fillStyle = COLOURS[u.state] || "#888";
      ctx.strokeStyle = u.link === false ? "#d62828" : "#fff"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.arc(x, y, 8, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      const text = label(u);
      ctx.fillStyle = "#fff"; ctx.textAlign = "center";
      ctx.font = `bold ${u.fc != null && text.length > 2 ? 7 : 9}px system-ui, sans-serif`;
      ctx.fillText(text, x, y + 3); ctx.textAlign = "left";
      if (u.soc != null) {
        ctx.fillStyle = "#ccc"; ctx.fillRect(x - 9, y + 10, 18, 3);
        ctx.fillStyle = u.soc > 60 ? "#2e9e44" : u.soc > 30 ? "#e0b000" : "#d62828";
        ctx.fillRect(x - 9, y + 10, (18 * Math.max(0, Math.min(100, u.soc))) / 100, 3);
      }
    }
    drawScaleBar(h, origin[0]);
  }

  // -- the side panel --------------------------------------------------------------------
  const hms = (s) => {
    const m = Math.floor(Math.max(0, s) / 60);
    return `${Math.floor(m / 60)}:${String(m % 60).padStart(2, "0")}`;
  };

  const dur = (s) => {
    s = Math.round(Math.max(0, s));
    if (s < 60) return `${s} s`;
    if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, "0")} s`;
    return `${Math.floor(s / 3600)} h ${String(Math.floor(s / 60) % 60).padStart(2, "0")} min`;
  };

  function panel(f) {
    const c = f.counters || {};
    for (const k of ["orders", "delivered", "aborted", "lost", "pending", "in_air", "queued",
                     "withdrawn", "rejected"]) {
      $(`c-${k}`).textContent = c[k] == null ? "–" : c[k];
    }
    fcPanel(f);
    const body = $("uavs").tBodies[0];
    for (const u of f.uavs || []) {
      const key = ukey(u);
      let tr = body.querySelector(`tr[data-uav="${key}"]`);
      if (!tr) {
        tr = document.createElement("tr");
        tr.dataset.uav = key;
        tr.innerHTML = "<td></td><td></td><td class=num><span class=bar><i></i></span>" +
          "<span></span></td><td class=num></td><td></td>";
        body.appendChild(tr);
      }
      const td = tr.cells;
      const name = u.fc == null ? u.id : `FC ${u.fc} · ${u.id}`;
      td[0].textContent = u.sysid != null && u.sysid !== u.id + 1 ? `${name} (sys ${u.sysid})` : name;
      td[1].textContent = u.state;
      td[1].className = "";
      const bar = td[2].querySelector("i");
      bar.style.width = `${u.soc == null ? 0 : Math.max(0, Math.min(100, u.soc))}%`;
      bar.className = u.soc > 60 ? "soc-hi" : u.soc > 30 ? "soc-mid" : "soc-lo";
      td[2].querySelector("span:last-child").textContent = u.soc == null ? "–" : `${u.soc.toFixed(1)} %`;
      td[3].textContent = u.order == null ? "" : `#${u.order}`;
      td[4].textContent = (u.mode || "") + (u.armed ? " armed" : "");
      tr.className = u.link === false ? "nolink" : "";
      tr.title = u.reason || "";
    }
    const q = f.queue || [];
    const info = new Map((f.customers || []).map((x) => [okey(x.fc, x.id), x]));
    $("queue-n").textContent = c.queued != null ? `(${c.queued})` : "";
    $("queue").innerHTML = "";
    for (const entry of q) {
      const li = document.createElement("li");
      // several FCs: [fc, order id]
      const [fc, id] = Array.isArray(entry) ? entry : [null, entry];
      const x = info.get(okey(fc, id));
      const name = fc == null ? `#${id}` : `FC ${fc} #${id}`;
      li.textContent = x ? `${name}  ${(x.distance_m / 1000).toFixed(2)} km  ${x.mass_kg.toFixed(2)} kg` : name;
      $("queue").appendChild(li);
    }
    const st = $("status");
    if (f.error) { st.textContent = `error: ${f.error}`; st.className = "error"; }
    else if (f.starting) { st.textContent = "starting the vehicles…"; st.className = ""; }
    else if (f.finished) { st.textContent = `${f.kind === "replay" ? "replay" : "run"} finished`; st.className = "finished"; }
    else { st.textContent = f.kind === "replay" ? "replaying" : "running"; st.className = ""; }
    if (f.t_s != null) {
      let txt = `sim ${hms(f.t_s)}`;
      if (f.horizon_s) txt += ` / ${(f.horizon_s / 3600).toFixed(f.horizon_s < 36000 ? 2 : 0)} h`;
      if (f.eta_s != null && !f.finished) txt += ` · ETA ${dur(f.eta_s)}`;
      $("clock").textContent = txt;
    }
  }

  // several FCs: one row per FC and one for all of them
  const FC_KEYS = ["orders", "delivered", "aborted", "lost", "pending", "in_air", "queued"];
  function fcPanel(f) {
    const stats = f.fc_stats;
    $("fc-section").hidden = !stats;
    if (!stats) return;
    const body = $("fcs").tBodies[0];
    const rows = stats.map((s) => [String(s.fc), `FC ${s.fc}`, s.uavs, s.counters || {}, s.states || {}]);
    const all = f.counters || {};
    rows.push(["all", "all", stats.reduce((n, s) => n + (s.uavs || 0), 0), all, null]);
    for (const [key, name, n, c, states] of rows) {
      let tr = body.querySelector(`tr[data-fc="${key}"]`);
      if (!tr) {
        tr = document.createElement("tr");
        tr.dataset.fc = key;
        tr.innerHTML = "<td></td>" + "<td class=num></td>".repeat(FC_KEYS.length + 1);
        body.appendChild(tr);
      }
      if (key === "all") body.appendChild(tr); // last
      const td = tr.cells;
      td[0].textContent = name;
      td[1].textContent = n;
      FC_KEYS.forEach((k, i) => { td[i + 2].textContent = c[k] == null ? "–" : c[k]; });
      tr.title = states
        ? Object.entries(states).filter(([, v]) => v).map(([k, v]) => `${v} ${k}`).join(", ")
        : "";
    }
  }

  function onFrame(f) {
    for (const [id, pts] of Object.entries(f.track_add || {})) {
      const t = view.tracks[id] || (view.tracks[id] = []);
      t.push(...pts);
      if (t.length > TRACK_MAX) t.splice(0, t.length - TRACK_MAX);
    }
    view.last = f;
    view.frames += 1;
    if (view.auto) fit(); // follows the fleet until the map is panned or zoomed
    panel(f);
    requestDraw();
  }

  // -- the stream --------------------------------------------------------------------------
  const es = new EventSource("/events");
  es.addEventListener("init", (e) => {
    const d = JSON.parse(e.data);
    view.config = d.config;
    view.tracks = d.tracks || {};
    $("title").textContent = d.config.title || "fleet";
    document.title = d.config.title || "fleet";
    if (d.config.tiles) {
      try { $("attrib").textContent = `map tiles: ${new URL(d.config.tiles.replace(/[{}]/g, "")).host}`; }
      catch (err) { $("attrib").textContent = "map tiles"; }
    }
    onFrame(d.frame);
  });
  es.addEventListener("frame", (e) => {
    view.bytes += e.data.length;
    onFrame(JSON.parse(e.data));
  });
  es.addEventListener("end", () => {
    view.ended = true;
    es.close();
    if (view.last) panel({ ...view.last, finished: true });
  });
  es.onerror = () => {
    if (!view.ended) { $("status").textContent = "disconnected (retrying)"; $("status").className = "error"; }
  };

  // -- pan and zoom ----------------------------------------------------------------------
  let drag = null;
  canvas.addEventListener("mousedown", (e) => {
    drag = [e.clientX, e.clientY];
    view.auto = false;
    canvas.style.cursor = "grabbing";
  });
  window.addEventListener("mouseup", () => { drag = null; canvas.style.cursor = "grab"; });
  window.addEventListener("mousemove", (e) => {
    if (!drag || !view.center) return;
    view.center[0] -= (e.clientX - drag[0]) / scale();
    view.center[1] -= (e.clientY - drag[1]) / scale();
    drag = [e.clientX, e.clientY];
    requestDraw();
  });
  canvas.addEventListener("wheel", (e) => {
    if (!view.center) return;
    e.preventDefault();
    view.auto = false;
    const r = canvas.getBoundingClientRect();
    const mx = e.clientX - r.left - canvas.clientWidth / 2, my = e.clientY - r.top - canvas.clientHeight / 2;
    const before = [view.center[0] + mx / scale(), view.center[1] + my / scale()];
    view.zoom = Math.max(2, Math.min(21, view.zoom - e.deltaY * 0.002));
    view.center = [before[0] - mx / scale(), before[1] - my / scale()];
    requestDraw();
  }, { passive: false });
  const refit = () => { view.auto = true; fit(); requestDraw(); };
  canvas.addEventListener("dblclick", refit);
  $("fit").addEventListener("click", refit);
  window.addEventListener("resize", requestDraw);
})();
