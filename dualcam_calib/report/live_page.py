"""The live capture page: one self-contained HTML page and the localhost server behind it.

The page (no network, no CDN: inline CSS and script) polls ``/status.json`` five to ten times a
second and reloads a camera's preview (``/preview/<camera>.jpg``, a periodic JPEG) when the
status says a newer one exists, one request in flight per camera. It draws each camera's
coverage grid (the calibration's cells: a cell's shade grows with the corners seen there),
ROS-style bars, the shared-instant count and the one hint. Buttons POST ``/calibrate`` and
``/stop``; a finished calibration's report is served under ``/calibration/``.

The server is the standard library's threading HTTP server bound to 127.0.0.1; it knows nothing
of cameras: :class:`PageBackend` supplies the data.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from ..errors import OptionError

_TYPES = {".html": "text/html; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml",
          ".json": "application/json", ".yaml": "text/plain; charset=utf-8",
          ".txt": "text/plain; charset=utf-8", ".jpg": "image/jpeg"}


@dataclass(frozen=True)
class PageBackend:
    """What the page shows and does: the status, a camera's newest preview JPEG, the actions
    (name -> function returning a short JSON-able answer) and the calibration's files."""

    status: Callable[[], dict[str, Any]]
    preview: Callable[[str], bytes | None]
    actions: dict[str, Callable[[], dict[str, Any]]]
    calibration_file: Callable[[str], Path | None]


def _handler(backend: PageBackend) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "dualcam-calib"

        def log_message(self, *_args: Any) -> None:  # the terminal shows the capture, not requests
            pass

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, data: Any, code: int = 200) -> None:
            try:
                body = json.dumps(data, allow_nan=False).encode()
            except ValueError as exc:  # a non-finite number: the page says so, the terminal stays clean
                self._send(500, f"status not serialisable: {exc}".encode(), _TYPES[".txt"])
                return
            self._send(code, body, _TYPES[".json"])

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path in ("/", "/index.html"):
                    self._send(200, PAGE.encode(), _TYPES[".html"])
                elif path == "/status.json":
                    self._json(backend.status())
                elif path.startswith("/preview/") and path.endswith(".jpg"):
                    jpeg = backend.preview(path[len("/preview/"):-4])
                    if jpeg is None:
                        self._send(404, b"no preview yet", _TYPES[".txt"])
                    else:
                        self._send(200, jpeg, _TYPES[".jpg"])
                elif path.startswith("/calibration/"):
                    f = backend.calibration_file(path[len("/calibration/"):])
                    if f is None or not f.is_file():
                        self._send(404, b"no such file", _TYPES[".txt"])
                    else:
                        self._send(200, f.read_bytes(), _TYPES.get(f.suffix, "application/octet-stream"))
                else:
                    self._send(404, b"not found", _TYPES[".txt"])
            except (BrokenPipeError, ConnectionResetError):
                pass  # the page went away mid-answer

        def do_POST(self) -> None:
            name = self.path.split("?", 1)[0].strip("/")
            try:
                if name in backend.actions:
                    self._json(backend.actions[name]())
                else:
                    self._json({"error": f"no action {name!r}"}, 404)
            except (BrokenPipeError, ConnectionResetError):
                pass

    return Handler


class PageServer:
    """The page served on ``127.0.0.1:port`` from a daemon thread (port 0: any free one)."""

    def __init__(self, backend: PageBackend, port: int = 8765, host: str = "127.0.0.1") -> None:
        if not 0 <= port <= 65535:
            raise OptionError(f"a port is 0-65535, not {port}", "--port")
        try:
            self._httpd = ThreadingHTTPServer((host, port), _handler(backend))
        except OSError as exc:
            raise OptionError(f"cannot serve the page on {host}:{port} ({exc.strerror or exc}); "
                              "give another --port", "--port") from None
        self._httpd.daemon_threads = True
        self.url = f"http://{host}:{self._httpd.server_address[1]}/"
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="dualcam-page",
                                        kwargs={"poll_interval": 0.1}, daemon=True)

    def __enter__(self) -> PageServer:
        self._thread.start()
        return self

    def __exit__(self, *_exc: Any) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>dualcam-calib capture</title>
<style>
body{font-family:system-ui,sans-serif;margin:0;background:#14171a;color:#e8e8e8}
header{padding:10px 16px;background:#1f2429;display:flex;gap:16px;align-items:center;flex-wrap:wrap}
#hint{font-size:1.5em;font-weight:600;color:#ffd166;flex:1 1 600px}
button{font-size:1em;padding:6px 14px;border-radius:4px;border:0;background:#3a86ff;color:#fff;cursor:pointer}
button#stop{background:#6c757d}
main{display:flex;gap:16px;padding:12px 16px;flex-wrap:wrap}
section{flex:1 1 560px;background:#1f2429;border-radius:6px;padding:10px}
h2{margin:0 0 6px;font-size:1.1em}
img.preview{width:100%;aspect-ratio:16/9;background:#000;display:block}
.row{display:flex;gap:12px;margin-top:8px}
.grid{display:grid;gap:1px;flex:0 0 46%;align-self:start}
.cell{aspect-ratio:1;background:#333}
.bars{flex:1}
.bar{display:flex;align-items:center;gap:6px;margin:3px 0;font-size:.9em}
.bar span{width:46px}
.bar div{flex:1;height:12px;background:#333;border-radius:3px;overflow:hidden}
.bar i{display:block;height:100%;background:#06d6a0}
.small{font-size:.85em;color:#aaa}
footer{padding:4px 16px 12px;font-size:.9em;color:#bbb}
</style></head>
<body>
<header><div id="hint">connecting...</div>
<div><b id="shared">0</b> shared instants</div>
<button id="calibrate" onclick="act('calibrate')">Calibrate</button>
<button id="stop" onclick="act('stop')">Stop</button></header>
<main>
<section id="cam-narrow"><h2>narrow <span class="small" id="views-narrow"></span></h2>
<img class="preview" id="preview-narrow" alt="narrow preview">
<div class="row"><div class="grid" id="grid-narrow"></div><div class="bars" id="bars-narrow"></div></div>
<div class="small" id="last-narrow"></div></section>
<section id="cam-wide"><h2>wide <span class="small" id="views-wide"></span></h2>
<img class="preview" id="preview-wide" alt="wide preview">
<div class="row"><div class="grid" id="grid-wide"></div><div class="bars" id="bars-wide"></div></div>
<div class="small" id="last-wide"></div></section>
</main>
<footer><span id="rate"></span> &middot; <span id="calib">calibration: not run</span></footer>
<script>
var NAMES = ['x', 'y', 'size', 'skew', 'tilt_x', 'tilt_y'];
var shownSeq = {narrow: -1, wide: -1}, busy = {narrow: false, wide: false}, updates = 0;
function el(id) { return document.getElementById(id); }
function act(name) { fetch('/' + name, {method: 'POST'}).then(poll); }
function grid(cam, cov) {
  var g = el('grid-' + cam), rows = cov.grid.length, cols = cov.grid[0].length, top = 1;
  cov.grid.forEach(function (r) { r.forEach(function (v) { top = Math.max(top, v); }); });
  if (g.children.length !== rows * cols) {
    g.innerHTML = '';
    g.style.gridTemplateColumns = 'repeat(' + cols + ', 1fr)';
    for (var k = 0; k < rows * cols; k++) g.appendChild(document.createElement('div')).className = 'cell';
  }
  for (var r = 0; r < rows; r++) for (var c = 0; c < cols; c++) {
    var v = cov.grid[r][c], a = v ? 0.25 + 0.75 * Math.sqrt(v / top) : 0;
    g.children[r * cols + c].style.background = v ? 'rgba(6,214,160,' + a.toFixed(2) + ')' : '#333';
  }
}
function bars(cam, b) {
  var d = el('bars-' + cam);
  if (!d.children.length) NAMES.forEach(function (n) {
    d.insertAdjacentHTML('beforeend', '<div class="bar"><span>' + n + '</span><div><i></i></div></div>');
  });
  NAMES.forEach(function (n, k) {
    d.children[k].querySelector('i').style.width = (100 * b[n]).toFixed(0) + '%';
  });
}
function preview(cam, seq) {
  if (seq === shownSeq[cam] || busy[cam] || seq <= 0) return;
  busy[cam] = true;
  var im = el('preview-' + cam), next = new Image();
  next.onload = function () { im.src = next.src; shownSeq[cam] = seq; busy[cam] = false; };
  next.onerror = function () { busy[cam] = false; };
  next.src = '/preview/' + cam + '.jpg?seq=' + seq;
}
function show(s) {
  updates += 1;
  document.body.dataset.updates = updates;
  document.body.dataset.status = JSON.stringify({views: s.views, shared: s.shared_instants,
                                                 hint: s.hint.key, seq: s.preview_seq});
  el('hint').textContent = s.phase === 'resuming' ? 'resuming: reading the views already in the capture'
    : s.running ? s.hint.text : 'capture ended: ' + s.ended;
  el('shared').textContent = s.shared_instants;
  ['narrow', 'wide'].forEach(function (cam) {
    var c = s.cameras[cam];
    el('views-' + cam).textContent = c.views + ' views' + (c.distance_m ? ', board seen whole at ' +
      c.distance_m[0].toFixed(1) + '-' + c.distance_m[1].toFixed(1) + ' m' : '');
    el('last-' + cam).textContent = 'now ' + c.corners_seen + ' corners; last verdict: ' + (c.last || '-');
    grid(cam, c.coverage); bars(cam, c.bars); preview(cam, s.preview_seq);
  });
  el('rate').textContent = s.frames_read + ' pairs read, ' + s.frames_looked_at + ' looked at, ' +
    s.pairs_per_s.toFixed(1) + ' per s' +
    (s.latency_ms !== null ? ', preview ' + s.latency_ms + ' ms behind' : '');
  var k = s.calibration, t = 'calibration: ' + (k.state === 'idle' ? 'not run' : k.state);
  if (k.message) t += ' - ' + k.message;
  el('calib').innerHTML = '';
  el('calib').appendChild(document.createTextNode(t + ' '));
  if (k.report) { var a = document.createElement('a'); a.href = k.report; a.textContent = 'report';
                  a.target = '_blank'; el('calib').appendChild(a); }
  el('calibrate').disabled = k.state === 'running';
}
function poll() {
  return fetch('/status.json', {cache: 'no-store'}).then(function (r) { return r.json(); }).then(show)
    .catch(function () { el('hint').textContent = 'the capture is not running (page offline)'; });
}
(function loop() { poll().then(function () { setTimeout(loop, 100); }); })();
</script>
</body></html>
"""
