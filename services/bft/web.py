"""The station's live web map: one offline page, its updates pushed with Server-Sent Events.

    GET /             the page (everything inline: no tiles, no CDN, no internet)
    GET /events       text/event-stream: ``snapshot`` (the whole team, tracks included) on
                      connect, then ``update`` (changed units, new track points) at most every
                      PUSH_PERIOD_S, and a keep-alive comment when nothing changes
    GET /units.json   the team table as JSON, for scripts

One broadcaster thread builds each update once (``TeamPicture.feed``) and
offers it to every browser's own bounded queue without waiting; each browser
is written by its own server thread. A browser that stops reading blocks only
its own thread (and is dropped after SEND_TIMEOUT_S); one that falls
QUEUE_MAX updates behind loses its backlog and gets a fresh snapshot instead.
Track points are numbered, so a snapshot and an update that overlap merge
without duplicates on the page.
"""

from __future__ import annotations

import json
import queue
import select
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from .team import LOST_S, STALE_S, TRACK_MAX_POINTS, TeamPicture

PUSH_PERIOD_S = 0.5      # coalesce: at most two pushes a second
KEEPALIVE_S = 15.0       # a comment line when idle, so proxies and browsers keep the stream open
QUEUE_MAX = 20           # updates a browser may lag (10 s) before it is resynchronized
SEND_TIMEOUT_S = 10.0    # a browser that takes no bytes for this long is dropped
RECONNECT_MS = 2000      # EventSource's retry after a lost stream
KEEPALIVE = b": keep-alive\n\n"


def sse(event: str, data: dict) -> bytes:
    """One Server-Sent Event; JSON has no raw newlines, so the data is one line."""
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


class Client:
    """One browser's stream: a bounded queue of encoded events, and whether it fell behind."""

    def __init__(self, maxsize: int = QUEUE_MAX):
        self._queue: queue.Queue[bytes] = queue.Queue(maxsize)
        self.behind = threading.Event()

    def offer(self, chunk: bytes) -> None:
        """Queue without waiting; a full queue marks the browser behind (its backlog is dropped)."""
        try:
            self._queue.put_nowait(chunk)
        except queue.Full:
            self.behind.set()

    def take(self, timeout: float) -> bytes | None:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def restart(self) -> None:
        """Forget the backlog before a fresh snapshot is sent."""
        self.behind.clear()
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                return


class Broadcaster:
    """Builds the team's updates and hands each one to every connected browser.

    ``tick()`` is one step (tested directly); ``start()`` runs it every
    PUSH_PERIOD_S in a daemon thread.
    """

    def __init__(self, team: TeamPicture):
        self.team = team
        self.stop = threading.Event()
        self._clients: set[Client] = set()
        self._lock = threading.Lock()
        self._version = 0
        self._track_sent: dict[str, int] = {}
        self._last_push = time.monotonic()

    def snapshot(self) -> bytes:
        picture = self.team.feed(time.time_ns())
        return sse("snapshot", {**picture, "stale_s": STALE_S, "lost_s": LOST_S, "track_max": TRACK_MAX_POINTS})

    def join(self) -> Client:
        """A new browser: it receives every update from now on (take its snapshot after joining)."""
        client = Client()
        with self._lock:
            self._clients.add(client)
        return client

    def leave(self, client: Client) -> None:
        with self._lock:
            self._clients.discard(client)

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def tick(self) -> None:
        """Push what changed since the last tick, or a keep-alive when nothing did for KEEPALIVE_S."""
        now = time.monotonic()
        if self.team.version != self._version:
            update = self.team.feed(time.time_ns(), self._version, self._track_sent)
            self._version = update.pop("version")
            for unit in update["units"]:
                self._track_sent[unit["unit"]] = unit["track_n"]
            chunk = sse("update", update)
        elif now - self._last_push >= KEEPALIVE_S:
            chunk = KEEPALIVE
        else:
            return
        self._last_push = now
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            client.offer(chunk)

    def start(self) -> None:
        def loop():
            while not self.stop.wait(PUSH_PERIOD_S):
                self.tick()

        threading.Thread(target=loop, name="bft-web-push", daemon=True).start()


class _Handler(BaseHTTPRequestHandler):
    server: "WebMap"

    def do_GET(self):
        path = self.path.split("?", 1)[0]
        if path == "/events":
            self._events()
        elif path == "/units.json":
            self._send(json.dumps(self.server.team.rows(time.time_ns())).encode(), "application/json")
        elif path in ("/", "/index.html"):
            self._send(PAGE.encode(), "text/html; charset=utf-8")
        else:
            self.send_error(404)

    def _send(self, body: bytes, kind: str) -> None:
        self.send_response(200)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _events(self) -> None:
        broadcaster = self.server.broadcaster
        self.connection.settimeout(SEND_TIMEOUT_S)
        client = broadcaster.join()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(f"retry: {RECONNECT_MS}\n\n".encode() + broadcaster.snapshot())
            self.wfile.flush()
            while not broadcaster.stop.is_set():
                if client.behind.is_set():
                    client.restart()
                    chunk = broadcaster.snapshot()
                else:
                    chunk = client.take(timeout=1.0)
                if chunk is not None:
                    self.wfile.write(chunk)
                    self.wfile.flush()
                elif self._browser_left():
                    return
        except OSError:  # the browser went away, or took nothing for SEND_TIMEOUT_S
            pass
        finally:
            broadcaster.leave(client)
            self.close_connection = True

    def _browser_left(self) -> bool:
        """A browser sends nothing after its request: a readable socket is one it closed (EOF)."""
        readable, _, _ = select.select([self.connection], [], [], 0)
        return bool(readable) and self.connection.recv(1, socket.MSG_PEEK) == b""

    def log_message(self, *args):
        pass


class WebMap(ThreadingHTTPServer):
    """The HTTP server with its broadcaster; ``shutdown()`` ends both."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], team: TeamPicture):
        super().__init__(address, _Handler)
        self.team = team
        self.broadcaster = Broadcaster(team)

    def shutdown(self) -> None:
        self.broadcaster.stop.set()
        super().shutdown()
        self.server_close()


def serve(host: str, port: int, team: TeamPicture) -> WebMap:
    """Bind (an OSError when the address is taken or unknown), then serve in daemon threads."""
    server = WebMap((host, port), team)
    server.broadcaster.start()
    threading.Thread(target=server.serve_forever, name="bft-web", daemon=True).start()
    return server


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>d2s2 team</title>
<style>
  :root { --gps: #15803d; --dr: #d97706; --other: #2563eb; --grey: #9ca3af; --alarm: #dc2626; --pre: #f59e0b; }
  body { font-family: system-ui, sans-serif; margin: 0; color: #111827; background: #fff; }
  header { display: flex; gap: 1em; align-items: baseline; padding: .4em 1em; background: #1f2937; color: #fff; }
  header h1 { font-size: 1.2em; margin: 0; }
  #conn { font-size: .9em; } #conn.live { color: #86efac; } #conn.down { color: #fca5a5; font-weight: bold; }
  #alarm-banner { display: none; }
  #alarm-banner.on { display: block; }
  .banner-line { padding: .5em 1em; font-size: 1.25em; font-weight: bold; color: #fff; }
  .banner-line.alert-alarm, .banner-line.alert-manual { background: var(--alarm); animation: blink 1s steps(2) infinite; }
  .banner-line.alert-pre_alarm { background: var(--pre); color: #111827; }
  @keyframes blink { 50% { background: #7f1d1d; } }
  main { display: flex; flex-wrap: wrap; gap: 1em; padding: 1em; }
  #map-pane { flex: 1 1 560px; max-width: 900px; }
  #map { width: 100%; height: auto; border: 1px solid #9ca3af; background: #f8fafc; }
  .grid line { stroke: #e5e7eb; } .grid line.axis { stroke: #9ca3af; }
  .grid text, .scale text, .origin { font-size: 11px; fill: #6b7280; }
  .scale line { stroke: #111827; stroke-width: 2; } .scale text { fill: #111827; }
  g.unit { --c: var(--other); }
  g.unit.mode-gps { --c: var(--gps); } g.unit.mode-dead_reckoning { --c: var(--dr); }
  g.unit.state-stale, g.unit.state-lost { --c: var(--grey); opacity: .7; }
  g.unit.state-lost .track, g.unit.state-lost .sigma { stroke-dasharray: 6 4; }
  g.unit.alert-pre_alarm { --c: var(--pre); opacity: 1; }
  g.unit.alert-alarm, g.unit.alert-manual { --c: var(--alarm); opacity: 1; }
  g.unit .track { fill: none; stroke: var(--c); stroke-width: 2; stroke-opacity: .8; }
  g.unit .sigma { fill: var(--c); fill-opacity: .12; stroke: var(--c); }
  g.unit .dot { fill: var(--c); stroke: #fff; stroke-width: 1.5; }
  g.unit .label { font-size: 13px; fill: #111827; paint-order: stroke; stroke: #fff; stroke-width: 3px; }
  g.unit.alert-alarm .label, g.unit.alert-manual .label { fill: var(--alarm); font-weight: bold; }
  .pulse { fill: none; stroke: var(--alarm); stroke-width: 3; transform-box: fill-box; transform-origin: center;
           animation: pulse 1.2s ease-out infinite; }
  @keyframes pulse { from { transform: scale(.4); opacity: 1; } to { transform: scale(1.6); opacity: 0; } }
  .legend { font-size: .85em; color: #374151; margin: .3em 0; }
  .legend span { display: inline-block; width: .8em; height: .8em; margin: 0 .3em 0 1em; vertical-align: middle; }
  table { border-collapse: collapse; font-size: .95em; align-self: flex-start; }
  th, td { padding: 3px 8px; border-bottom: 1px solid #e5e7eb; text-align: right; }
  th:nth-child(-n+4), td:nth-child(-n+4) { text-align: left; }
  tr.state-stale, tr.state-lost { color: #6b7280; }
  tr.state-lost td.state { font-weight: bold; }
  tr.alert-alarm, tr.alert-manual { background: #fee2e2; } tr.alert-pre_alarm { background: #fef3c7; }
  td.alert { font-weight: bold; color: var(--alarm); } tr.alert-pre_alarm td.alert { color: #b45309; }
</style></head>
<body>
<header><h1>d2s2 team</h1><span id="conn">connecting…</span><span id="count"></span></header>
<div id="alarm-banner"></div>
<main>
  <div id="map-pane">
    <svg id="map" viewBox="0 0 900 600" role="img" aria-label="team map, local metric grid"></svg>
    <div class="legend">mode<span style="background:var(--gps)"></span>GPS<span style="background:var(--dr)"></span>dead reckoning
      <span style="background:var(--other)"></span>other<span style="background:var(--grey)"></span>stale / lost (dashed)
      <span style="background:var(--alarm)"></span>alarm · circles: 1σ horizontal</div>
  </div>
  <table id="team"><thead><tr><th>ALERT</th><th>unit</th><th>state</th><th>mode</th><th>±m (1σ)</th><th>age</th>
    <th>speed</th><th>heading</th><th>walked</th></tr></thead><tbody></tbody></table>
</main>
<script>
"use strict";
// The page keeps the team it was sent (snapshot, then updates) and ages it on its own clock:
// when the stream stops, units grow stale here too.
const EARTH_A_M = 6378137;            // WGS-84 semi-major axis: scale of the local grid
const DEG = Math.PI / 180;
const W = 900, H = 600, PAD = 40;     // map viewBox and margin, px
const ALERT_WORDS = {alarm: "ALARM", manual: "MANUAL", pre_alarm: "PRE-ALARM"};
const MODE_WORDS = {gps: "GPS", dead_reckoning: "dead reckoning", stationary: "stationary", initializing: "initializing"};

const team = {units: new Map(), order: [], origin: null, staleS: 5, lostS: 60, trackMax: 1800};

function esc(text) {
  return String(text).replace(/[&<>"']/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
}
function position(p) {                                     // [lat, lon] when both are there, else null
  return p && p.lat_deg !== null && p.lat_deg !== undefined && p.lon_deg !== null && p.lon_deg !== undefined
    ? [p.lat_deg, p.lon_deg] : null;
}
function safely(draw, item, fallback = "") {               // one bad row must not blank the page
  try { return draw(item); } catch (err) { console.error("cannot draw", item, err); return fallback; }
}
function fmt(value, digits, unit = "") { return value === null || value === undefined ? "-" : value.toFixed(digits) + unit; }

// ---- the team as sent ----
function merge(entry, heardAt) {
  const unit = team.units.get(entry.unit) || {track: [], trackN: 0};
  const skip = unit.trackN - entry.track_from;             // points of this entry the page already has
  if (skip < 0) unit.track = [];                           // a gap: keep only what came now
  unit.track.push(...entry.track.slice(Math.max(skip, 0)));
  if (unit.track.length > team.trackMax) unit.track.splice(0, unit.track.length - team.trackMax);
  unit.trackN = Math.max(unit.trackN, entry.track_n);
  const {track, track_from, track_n, ...row} = entry;
  unit.row = row;
  unit.heardAt = heardAt;
  team.units.set(entry.unit, unit);
}
function apply(msg, isSnapshot) {
  const now = performance.now();
  if (isSnapshot) {
    team.units.clear();
    team.staleS = msg.stale_s; team.lostS = msg.lost_s; team.trackMax = msg.track_max;
  }
  team.origin = msg.origin;
  team.order = msg.order;
  for (const entry of msg.units) merge(entry, now);
  render();
}

// ---- ageing on the page's clock ----
function elapsedS(unit) { return (performance.now() - unit.heardAt) / 1000; }
function ageS(unit) { return unit.row.age_s === null ? null : unit.row.age_s + elapsedS(unit); }
function stateOf(unit) {
  const age = ageS(unit);
  if (age === null) return "no_fix";
  return age > team.lostS ? "lost" : age > team.staleS ? "stale" : "ok";
}
function alertOf(unit) { return unit.row.alert ? unit.row.alert.kind : ""; }

// ---- local metric grid: east/north metres from the first position the station heard ----
function project(lat, lon) {
  const [lat0, lon0] = team.origin;
  return [(lon - lon0) * DEG * EARTH_A_M * Math.cos(lat0 * DEG), (lat - lat0) * DEG * EARTH_A_M];
}
function niceStep(span) {
  const raw = span / 8, p = Math.pow(10, Math.floor(Math.log10(raw)));
  return [1, 2, 5, 10].map(k => k * p).find(s => s >= raw);
}
function fitView(points) {
  let [e0, e1, n0, n1] = [Infinity, -Infinity, Infinity, -Infinity];
  for (const [e, n] of points) { e0 = Math.min(e0, e); e1 = Math.max(e1, e); n0 = Math.min(n0, n); n1 = Math.max(n1, n); }
  const span = Math.max(40, e1 - e0, (n1 - n0) * (W - 2 * PAD) / (H - 2 * PAD));
  const scale = (W - 2 * PAD) / (span * 1.1);              // px per metre, equal on both axes
  const ec = (e0 + e1) / 2, nc = (n0 + n1) / 2;
  return {scale, x: e => W / 2 + (e - ec) * scale, y: n => H / 2 - (n - nc) * scale,
          e: x => ec + (x - W / 2) / scale, n: y => nc - (y - H / 2) / scale};
}
function gridSvg(view) {
  const step = niceStep((W - 2 * PAD) / view.scale);
  const lines = [];
  for (let e = Math.ceil(view.e(0) / step) * step; e <= view.e(W); e += step) {
    const x = view.x(e).toFixed(1), axis = Math.abs(e) < step / 2 ? ' class="axis"' : "";
    lines.push(`<line${axis} x1="${x}" y1="0" x2="${x}" y2="${H}"/><text x="${x}" y="${H - 4}" text-anchor="middle">${Math.round(e)} m E</text>`);
  }
  for (let n = Math.ceil(view.n(H) / step) * step; n <= view.n(0); n += step) {
    const y = view.y(n).toFixed(1), axis = Math.abs(n) < step / 2 ? ' class="axis"' : "";
    lines.push(`<line${axis} x1="0" y1="${y}" x2="${W}" y2="${y}"/><text x="4" y="${(+y - 3).toFixed(1)}">${Math.round(n)} m N</text>`);
  }
  const bar = step * view.scale;
  return `<g class="grid">${lines.join("")}</g>` +
    `<g class="scale"><line x1="${W - 20 - bar}" y1="${H - 24}" x2="${W - 20}" y2="${H - 24}"/>` +
    `<text x="${W - 20 - bar / 2}" y="${H - 30}" text-anchor="middle">${step} m</text></g>` +
    `<text class="origin" x="${W - 8}" y="14" text-anchor="end">grid origin ${team.origin[0].toFixed(6)}, ` +
    `${team.origin[1].toFixed(6)} (first position heard) · north up</text>`;
}
function unitSvg(unit, view) {
  const r = unit.row, state = stateOf(unit), alert = alertOf(unit);
  const path = unit.track.map(([lat, lon]) => project(lat, lon));
  const where = position(r) || position(r.alert);
  if (where === null) return "";
  const here = project(...where);
  path.push(here);
  const [x, y] = [view.x(here[0]), view.y(here[1])];
  const sigmaPx = Math.max(3, (r.sigma_h_m || 0) * view.scale);
  const words = [r.unit, MODE_WORDS[r.mode] || r.mode || "-", fmt(ageS(unit), 1, " s")];
  if (state === "stale" || state === "lost") words.push(state);
  if (alert) words.unshift(ALERT_WORDS[alert]);
  const pulse = alert === "alarm" || alert === "manual"
    ? `<circle class="pulse" cx="${x.toFixed(1)}" cy="${y.toFixed(1)}" r="${Math.max(24, sigmaPx).toFixed(1)}"/>` : "";
  return `<g class="unit mode-${esc(r.mode)} state-${state} alert-${alert}" data-unit="${esc(r.unit)}" ` +
    `data-state="${state}" data-alert="${alert}" data-mode="${esc(r.mode)}" data-points="${path.length}" ` +
    `data-e="${here[0].toFixed(2)}" data-n="${here[1].toFixed(2)}">` +
    `<polyline class="track" points="${path.map(([e, n]) => view.x(e).toFixed(1) + "," + view.y(n).toFixed(1)).join(" ")}"/>` +
    `<circle class="sigma" cx="${x.toFixed(1)}" cy="${y.toFixed(1)}" r="${sigmaPx.toFixed(1)}"/>` + pulse +
    `<circle class="dot" cx="${x.toFixed(1)}" cy="${y.toFixed(1)}" r="5"/>` +
    `<text class="label" x="${(x + 8).toFixed(1)}" y="${(y - 8).toFixed(1)}">${esc(words.join(" · "))}</text></g>`;
}
function drawOrder(unit) {                                  // later is on top: alarms loudest
  const alert = alertOf(unit), state = stateOf(unit);
  return alert === "alarm" || alert === "manual" ? 3 : alert ? 2 : state === "ok" ? 1 : 0;
}
function renderMap() {
  const svg = document.getElementById("map");
  if (team.origin === null) { svg.innerHTML = `<text x="${W / 2}" y="${H / 2}" text-anchor="middle">waiting for the first position</text>`; return; }
  const units = [...team.units.values()];
  const points = [[0, 0]];
  for (const u of units) {
    for (const [lat, lon] of u.track) points.push(project(lat, lon));
    const where = position(u.row);
    if (where !== null) points.push(project(...where));
  }
  const view = fitView(points);
  units.sort((a, b) => drawOrder(a) - drawOrder(b));
  svg.innerHTML = gridSvg(view) + units.map(u => safely(v => unitSvg(v, view), u)).join("");
}

// ---- the table and the banner ----
function renderTable() {
  const rows = team.order.filter(id => team.units.has(id)).map(id => safely(id => {
    const unit = team.units.get(id), r = unit.row, state = stateOf(unit), alert = alertOf(unit);
    const alertText = alert ? `${ALERT_WORDS[alert]} ${fmt(r.alert.age_s + elapsedS(unit), 0, " s")}` : "";
    const heading = r.yaw_deg === null ? "-" : ((r.yaw_deg % 360 + 360) % 360).toFixed(0) + "°";
    return `<tr class="state-${state} alert-${alert}" data-unit="${esc(id)}" data-state="${state}" data-alert="${alert}">` +
      `<td class="alert">${alertText}</td><td class="unit">${esc(id)}</td><td class="state">${state.replace("_", " ")}</td>` +
      `<td class="mode">${esc(MODE_WORDS[r.mode] || r.mode || "-")}</td><td>${fmt(r.sigma_h_m, 1)}</td>` +
      `<td class="age">${fmt(ageS(unit), 1, " s")}</td><td>${fmt(r.speed_mps, 1, " m/s")}</td><td>${heading}</td>` +
      `<td>${fmt(r.dist_m, 0, " m")}</td></tr>`;
  }, id));
  document.querySelector("#team tbody").innerHTML = rows.join("");
  document.getElementById("count").textContent = `${team.units.size} unit${team.units.size === 1 ? "" : "s"}`;
}
function renderBanner() {
  const lines = [];
  for (const id of team.order) {                           // the server's order: alarms first
    const unit = team.units.get(id);
    if (!unit || !unit.row.alert) continue;
    const a = unit.row.alert, r = unit.row;
    // the alert's own position when it has both coordinates, else the unit's last fix
    const [pos, whose] = position(a) ? [position(a), ""] : [position(r), " (last fix)"];
    let where = "position unknown";
    if (pos !== null) {
      const [lat, lon] = pos;
      where = `at ${lat.toFixed(6)}, ${lon.toFixed(6)}${whose}`;
      if (team.origin) { const [e, n] = project(lat, lon); where += ` — grid ${e.toFixed(0)} m E, ${n.toFixed(0)} m N`; }
    }
    lines.push(`<div class="banner-line alert-${esc(a.kind)}" data-unit="${esc(id)}" data-alert="${esc(a.kind)}">` +
      `${ALERT_WORDS[a.kind] || esc(a.kind)} ${esc(id)}: ${esc(a.reason)} — ${where} — raised ${fmt(a.age_s + elapsedS(unit), 0, " s")} ago</div>`);
  }
  const banner = document.getElementById("alarm-banner");
  banner.innerHTML = lines.join("");
  banner.classList.toggle("on", lines.length > 0);
}
function render() {                                       // each part on its own: one that throws leaves the others drawn
  for (const part of [renderBanner, renderTable, renderMap]) safely(part, undefined);
}

// ---- the stream ----
function connect() {
  const conn = document.getElementById("conn");
  const events = new EventSource("events");
  events.addEventListener("snapshot", e => apply(JSON.parse(e.data), true));
  events.addEventListener("update", e => apply(JSON.parse(e.data), false));
  events.onopen = () => { conn.textContent = "live"; conn.className = "live"; };
  events.onerror = () => { conn.textContent = "station stream lost, reconnecting — ages keep counting"; conn.className = "down"; };
}
connect();
setInterval(render, 500);   // ages and stale/lost on the page's clock; no request is made
</script></body></html>
"""
