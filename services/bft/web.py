"""A small offline web map for the station: no tiles, no internet, one page and a JSON feed."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>d2s2 blue-force tracking</title>
<style>body{font-family:sans-serif;margin:1em}svg{border:1px solid #999;background:#f7f7f2}
table{border-collapse:collapse}td,th{padding:2px 8px;border-bottom:1px solid #ddd}.STALE{color:#c00}</style></head>
<body><h2>d2s2 team</h2><svg id="map" width="640" height="480"></svg><table id="t"></table>
<script>
const R=6378137, track={};
async function tick(){
  const rows=await (await fetch('units.json')).json();
  const fix=rows.filter(r=>r.lat_deg!==null);
  const t=document.getElementById('t');
  t.innerHTML='<tr><th>unit</th><th>status</th><th>lat</th><th>lon</th><th>±m (1σ)</th><th>source</th><th>age s</th></tr>'+
    rows.map(r=>`<tr class="${r.status}"><td>${r.unit}</td><td>${r.status}</td><td>${r.lat_deg?.toFixed(6)??'-'}</td>`+
    `<td>${r.lon_deg?.toFixed(6)??'-'}</td><td>${r.sigma_h_m?.toFixed(1)??'-'}</td><td>${r.source}</td><td>${r.age_s?.toFixed(1)??'-'}</td></tr>`).join('');
  if(!fix.length) return;
  const lat0=fix[0].lat_deg, lon0=fix[0].lon_deg, k=Math.PI/180;
  for(const r of fix){(track[r.unit]=track[r.unit]||[]).push([(r.lon_deg-lon0)*k*R*Math.cos(lat0*k),(r.lat_deg-lat0)*k*R]);}
  const pts=Object.values(track).flat(); const span=Math.max(50,...pts.map(p=>Math.max(Math.abs(p[0]),Math.abs(p[1]))))*1.2;
  const X=e=>320+e/span*300, Y=n=>240-n/span*220; let s='';
  for(const [u,tr] of Object.entries(track)) s+=`<polyline fill="none" stroke="#36c" points="${tr.map(p=>X(p[0])+','+Y(p[1])).join(' ')}"/>`;
  for(const r of fix){const [e,n]=track[r.unit].at(-1); const rad=Math.max(2,(r.sigma_h_m||0)/span*300);
    s+=`<circle cx="${X(e)}" cy="${Y(n)}" r="${rad}" fill="none" stroke="${r.source=='gps'?'#090':'#e80'}"/>`+
       `<circle cx="${X(e)}" cy="${Y(n)}" r="3"/><text x="${X(e)+6}" y="${Y(n)-6}">${r.unit}</text>`;}
  s+=`<text x="10" y="470">grid: ±${span.toFixed(0)} m around ${lat0.toFixed(5)}, ${lon0.toFixed(5)}</text>`;
  document.getElementById('map').innerHTML=s;
}
setInterval(tick,1000); tick();
</script></body></html>
"""


def serve(host: str, port: int, rows: Callable[[], list[dict]]) -> ThreadingHTTPServer:
    """Start the web map in a daemon thread; ``rows()`` gives the current team table."""

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):
            if self.path.startswith("/units.json"):
                body, kind = json.dumps(rows()).encode(), "application/json"
            elif self.path in ("/", "/index.html"):
                body, kind = PAGE.encode(), "text/html; charset=utf-8"
            else:
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer((host, port), Handler)
    threading.Thread(target=server.serve_forever, name="bft-web", daemon=True).start()
    return server
