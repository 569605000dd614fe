// The LiveMap edge's live map page: a snapshot on connect, then deltas over /ws; redrawn on a canvas.
// window.livemap holds the page's state (tests read it): objects by id, version, epoch, connection.
"use strict";

const CLASS_COLOURS = {
  person: "#d32f2f", bicycle: "#7b1fa2", car: "#1976d2", motorcycle: "#0097a7", bus: "#f57c00",
  train: "#5d4037", truck: "#388e3c", "traffic light": "#fbc02d", "fire hydrant": "#c2185b", "stop sign": "#455a64",
};

const state = window.livemap = {
  objects: new Map(), version: 0, epoch: null, connected: false, awaitingSnapshot: true,
  vehicles: [], snapshots: 0, deltas: 0, gaps: 0,
};
const view = { cx: 0, cy: 0, scale: 4, fitted: false };  // scale: pixels per metre
const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
let socket = null;

function text(id, value) { document.getElementById(id).textContent = value; }
function sum(obj) { return Object.values(obj || {}).reduce((a, b) => a + b, 0); }

function connect() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  socket = new WebSocket(`${scheme}//${location.host}/ws`);
  socket.onopen = () => { state.connected = true; setConnection("up"); };
  socket.onclose = () => {
    state.connected = false; state.awaitingSnapshot = true; setConnection("down");
    setTimeout(connect, 1000);  // the edge restarted or the network blinked: reconnect, get a new snapshot
  };
  socket.onmessage = (event) => onMessage(JSON.parse(event.data));
}

function setConnection(how) {
  const el = document.getElementById("connection");
  el.className = how; el.textContent = how === "up" ? "live" : "reconnecting";
}

function onMessage(msg) {
  if (msg.type === "hello") {
    state.epoch = msg.epoch; text("epoch", msg.epoch);
    tiles.origin = msg.origin_wgs84; tiles.url = msg.tiles_url;
  } else if (msg.type === "snapshot") {
    state.objects = new Map(msg.objects.map((o) => [o.id, o]));
    state.version = msg.version; state.awaitingSnapshot = false; state.snapshots += 1;
    if (!view.fitted) fit();
  } else if (msg.type === "delta") {
    if (state.awaitingSnapshot || msg.version <= state.version) return;
    if (msg.version !== state.version + 1) {  // a gap: the map is asked for again, deltas wait for it
      state.gaps += 1; state.awaitingSnapshot = true;
      socket.send(JSON.stringify({ type: "snapshot" }));
      return;
    }
    for (const id of msg.removed) state.objects.delete(id);
    for (const o of msg.changed) state.objects.set(o.id, o);
    state.version = msg.version; state.deltas += 1;
    if (!view.fitted && state.objects.size) fit();
  } else if (msg.type === "status") {
    state.vehicles = msg.vehicles;
    text("queue-length", msg.queue_length); text("frames-received", msg.frames_received);
    text("frames-applied", msg.frames_applied); text("frames-dropped", sum(msg.frames_dropped));
    text("messages-rejected", sum(msg.messages_rejected));
    renderVehicles();
  }
  text("version", state.version); text("object-count", state.objects.size);
  canvas.dataset.objects = state.objects.size; canvas.dataset.version = state.version;
  renderClasses();
  draw();
}

function fit() {
  const xs = [], ys = [];
  for (const o of state.objects.values()) { xs.push(o.position_m[0]); ys.push(o.position_m[1]); }
  for (const v of state.vehicles) if (v.position_m) { xs.push(v.position_m[0]); ys.push(v.position_m[1]); }
  if (!xs.length) return;
  const minX = Math.min(...xs), maxX = Math.max(...xs), minY = Math.min(...ys), maxY = Math.max(...ys);
  view.cx = (minX + maxX) / 2; view.cy = (minY + maxY) / 2;
  view.scale = Math.min(canvas.width / Math.max(maxX - minX + 40, 40), canvas.height / Math.max(maxY - minY + 40, 40));
  view.fitted = true;
}

function toScreen(x, y) {  // world x right, world y up
  return [canvas.width / 2 + (x - view.cx) * view.scale, canvas.height / 2 - (y - view.cy) * view.scale];
}

// Optional background tiles (web.tiles_url with web.origin_wgs84): slippy-map tiles in Web Mercator, placed
// by a local equirectangular approximation around the origin (metres per degree at its latitude), which is
// well within a pixel over a city-sized map.
const tiles = { origin: null, url: null, cache: new Map(), requested: 0 };
const EARTH_M = 6378137;
state.tiles = tiles;

function toLocal(lat, lon) {
  const [lat0, lon0] = tiles.origin, k = Math.PI / 180 * EARTH_M;
  return [(lon - lon0) * k * Math.cos(lat0 * Math.PI / 180), (lat - lat0) * k];
}

function toLatLon(x, y) {
  const [lat0, lon0] = tiles.origin, k = Math.PI / 180 * EARTH_M;
  return [lat0 + y / k, lon0 + x / (k * Math.cos(lat0 * Math.PI / 180))];
}

function tileLatLon(z, x, y) {  // the north-west corner of tile (x, y) at zoom z
  const n = 2 ** z, lon = x / n * 360 - 180;
  const lat = Math.atan(Math.sinh(Math.PI * (1 - 2 * y / n))) * 180 / Math.PI;
  return [lat, lon];
}

function drawTiles() {
  if (!tiles.origin || !tiles.url) return;
  const metresPerPixel = 1 / view.scale, lat0 = tiles.origin[0];
  const z = Math.max(0, Math.min(19, Math.round(Math.log2(156543.03 * Math.cos(lat0 * Math.PI / 180) / metresPerPixel))));
  const n = 2 ** z;
  const [north, west] = toLatLon(view.cx - canvas.width / 2 / view.scale, view.cy + canvas.height / 2 / view.scale);
  const [south, east] = toLatLon(view.cx + canvas.width / 2 / view.scale, view.cy - canvas.height / 2 / view.scale);
  const tx = (lon) => Math.floor((lon + 180) / 360 * n);
  const ty = (lat) => Math.floor((1 - Math.asinh(Math.tan(lat * Math.PI / 180)) / Math.PI) / 2 * n);
  for (let x = tx(west); x <= tx(east); x++) {
    for (let y = ty(north); y <= ty(south); y++) {
      if (x < 0 || y < 0 || x >= n || y >= n) continue;
      const key = `${z}/${x}/${y}`;
      let img = tiles.cache.get(key);
      if (!img) {
        img = new Image();
        img.onload = () => draw();
        img.src = tiles.url.replace("{z}", z).replace("{x}", x).replace("{y}", y);
        tiles.cache.set(key, img); tiles.requested += 1;
      }
      if (!img.complete || !img.naturalWidth) continue;
      const [sx0, sy0] = toScreen(...toLocal(...tileLatLon(z, x, y)));
      const [sx1, sy1] = toScreen(...toLocal(...tileLatLon(z, x + 1, y + 1)));
      ctx.drawImage(img, sx0, sy0, sx1 - sx0, sy1 - sy0);
    }
  }
}

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  drawTiles();
  drawGrid();
  for (const v of state.vehicles) drawVehicle(v);
  ctx.font = "11px system-ui, sans-serif";
  for (const o of state.objects.values()) {
    const [sx, sy] = toScreen(o.position_m[0], o.position_m[1]);
    ctx.fillStyle = CLASS_COLOURS[o.class] || "#000";
    ctx.beginPath(); ctx.arc(sx, sy, 4, 0, 2 * Math.PI); ctx.fill();
    if (o.velocity_mps) {  // where it goes in one second
      const [ex, ey] = toScreen(o.position_m[0] + o.velocity_mps[0], o.position_m[1] + o.velocity_mps[1]);
      ctx.strokeStyle = ctx.fillStyle; ctx.beginPath(); ctx.moveTo(sx, sy); ctx.lineTo(ex, ey); ctx.stroke();
    }
    ctx.fillStyle = "#333";
    ctx.fillText(`${o.id} (${o.vehicles.length})`, sx + 6, sy - 4);
  }
}

function drawGrid() {
  const step = view.scale > 8 ? 10 : view.scale > 2 ? 50 : 250;  // metres between lines
  ctx.strokeStyle = "#eee"; ctx.lineWidth = 1;
  const x0 = view.cx - canvas.width / 2 / view.scale, x1 = view.cx + canvas.width / 2 / view.scale;
  const y0 = view.cy - canvas.height / 2 / view.scale, y1 = view.cy + canvas.height / 2 / view.scale;
  for (let x = Math.floor(x0 / step) * step; x <= x1; x += step) {
    const [sx] = toScreen(x, 0); ctx.beginPath(); ctx.moveTo(sx, 0); ctx.lineTo(sx, canvas.height); ctx.stroke();
  }
  for (let y = Math.floor(y0 / step) * step; y <= y1; y += step) {
    const [, sy] = toScreen(0, y); ctx.beginPath(); ctx.moveTo(0, sy); ctx.lineTo(canvas.width, sy); ctx.stroke();
  }
}

function drawVehicle(v) {
  if (!v.position_m) return;
  const [sx, sy] = toScreen(v.position_m[0], v.position_m[1]);
  if (v.radius_m) {
    ctx.strokeStyle = v.alive ? "#90a4ae" : "#ddd"; ctx.setLineDash(v.x === 1 ? [] : [6, 4]);
    ctx.beginPath(); ctx.arc(sx, sy, v.radius_m * view.scale, 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
  }
  const h = v.heading_rad || 0;
  ctx.save(); ctx.translate(sx, sy); ctx.rotate(-h);
  ctx.fillStyle = v.alive ? "#263238" : "#aaa";
  ctx.beginPath(); ctx.moveTo(10, 0); ctx.lineTo(-6, 6); ctx.lineTo(-6, -6); ctx.closePath(); ctx.fill();
  ctx.restore();
  ctx.fillStyle = "#263238"; ctx.font = "bold 12px system-ui, sans-serif";
  ctx.fillText(`${v.id}${v.y !== null && v.y !== undefined ? ` y=${v.y}` : ""}`, sx + 10, sy + 14);
}

function renderVehicles() {
  const body = document.querySelector("#vehicles tbody");
  body.replaceChildren(...state.vehicles.map((v) => {
    const tr = document.createElement("tr");
    tr.dataset.vehicle = v.id;
    const latency = v.latency_ms === null || v.latency_ms === undefined ? "-" : `${v.latency_ms.toFixed(0)} ms`;
    for (const cell of [v.id, v.x ?? "-", v.y ?? "-", latency, v.applied]) {
      const td = document.createElement("td"); td.textContent = cell; tr.appendChild(td);
    }
    return tr;
  }));
}

function renderClasses() {
  const counts = {};
  for (const o of state.objects.values()) counts[o.class] = (counts[o.class] || 0) + 1;
  const body = document.querySelector("#classes tbody");
  body.replaceChildren(...Object.entries(counts).sort().map(([name, n]) => {
    const tr = document.createElement("tr");
    const th = document.createElement("th"); th.textContent = name; th.style.color = CLASS_COLOURS[name] || "#000";
    const td = document.createElement("td"); td.textContent = n; td.dataset.class = name;
    tr.append(th, td); return tr;
  }));
}

let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
window.addEventListener("mouseup", () => { drag = null; });
canvas.addEventListener("mousemove", (e) => {
  if (!drag) return;
  view.cx -= (e.clientX - drag[0]) / view.scale; view.cy += (e.clientY - drag[1]) / view.scale;
  drag = [e.clientX, e.clientY]; view.fitted = true; draw();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault(); view.scale *= e.deltaY < 0 ? 1.2 : 1 / 1.2; view.fitted = true; draw();
}, { passive: false });

connect();
