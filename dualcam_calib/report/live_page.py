"""The live capture page: one self-contained HTML page and the server behind it.

The page (no network, no CDN: inline CSS and script) polls ``/status.json`` about ten times a
second and reloads a camera's preview (``/preview/<camera>.jpg``, a JPEG with the guidance drawn
on it) when the status says a newer one exists, one request in flight per camera. It is laid
out to be read from where the board is held, about 3 m from a 1080p screen: the hint in 52 px
type, every text at a contrast of at least 4.5:1 (WCAG 2.1 AA, checked on the rendered page by
the tests). Buttons POST ``/calibrate``, ``/undo`` and ``/stop``; a finished calibration's files
are served under ``/calibration/``.

Only the tab opened from the address printed on the terminal drives it (as Jupyter does): that
address carries a random token, and every request but the bare page needs it (state changes
only as POST with the token in a header, which no other site can send without this server's
consent, and this server never gives it); the Host header must name the address served, so a
page of another site whose name was rebound to this address (DNS rebinding) is refused too.

The server is the standard library's threading HTTP server; it knows nothing of cameras:
:class:`PageBackend` supplies the data.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from ..errors import OptionError

_TYPES = {".html": "text/html; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml",
          ".json": "application/json", ".yaml": "text/plain; charset=utf-8",
          ".txt": "text/plain; charset=utf-8", ".jpg": "image/jpeg"}
TOKEN_HEADER = "X-Dualcam-Token"

#: an action's answer: (HTTP status, JSON-able body)
Answer = tuple[int, dict[str, Any]]


@dataclass(frozen=True)
class PageBackend:
    """What the page shows and does: the status, a camera's newest preview JPEG, the actions
    (name -> function returning an :data:`Answer`) and the calibration's files."""

    status: Callable[[], dict[str, Any]]
    preview: Callable[[str], bytes | None]
    actions: dict[str, Callable[[], Answer]]
    calibration_file: Callable[[str], Path | None]


def _handler(backend: PageBackend, token: str, hosts: frozenset[str]) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "dualcam-calib"

        def log_message(self, *_args: Any) -> None:  # the terminal shows the capture, not requests
            pass

        def _send(self, code: int, body: bytes, ctype: str, page: bool = False) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("Referrer-Policy", "no-referrer")  # the token stays in this tab
            self.send_header("X-Content-Type-Options", "nosniff")
            if page:
                self.send_header("Content-Security-Policy", "default-src 'none'; img-src 'self'; "
                                 "connect-src 'self'; style-src 'unsafe-inline'; "
                                 "script-src 'unsafe-inline'; frame-ancestors 'none'")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, data: Any, code: int = 200) -> None:
            try:
                body = json.dumps(data, allow_nan=False).encode()
            except ValueError as exc:  # a non-finite number: the page says so, the terminal stays clean
                self._send(500, f"status not serialisable: {exc}".encode(), _TYPES[".txt"])
                return
            self._send(code, body, _TYPES[".json"])

        def _refused(self, code: int, why: str) -> None:
            self._send(code, why.encode(), _TYPES[".txt"])

        def _host_ok(self) -> bool:
            return (self.headers.get("Host") or "").lower() in hosts

        def _token_ok(self, query: dict[str, list[str]], header_only: bool = False) -> bool:
            given = self.headers.get(TOKEN_HEADER) or ("" if header_only else (query.get("token") or [""])[0])
            return hmac.compare_digest(given.encode(), token.encode())

        def do_GET(self) -> None:
            url = urlsplit(self.path)
            path, query = url.path, parse_qs(url.query)
            try:
                if not self._host_ok():
                    self._refused(403, "wrong Host: open the address printed on the terminal")
                elif path in ("/", "/index.html"):
                    if self._token_ok(query):
                        self._send(200, PAGE.replace("%TOKEN%", token).encode(), _TYPES[".html"], page=True)
                    else:
                        self._refused(403, "open the address printed on the terminal (with its token)")
                elif not self._token_ok(query):
                    self._refused(403, "no or wrong token")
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
                    self._send(404, b"not found (actions are POST requests)", _TYPES[".txt"])
            except (BrokenPipeError, ConnectionResetError):
                pass  # the page went away mid-answer

        def do_POST(self) -> None:
            name = urlsplit(self.path).path.strip("/")
            try:
                origin = self.headers.get("Origin")
                own = {f"http://{h}" for h in hosts}
                if not self._host_ok():
                    self._refused(403, "wrong Host: open the address printed on the terminal")
                elif origin is not None and origin.lower() not in own:
                    self._refused(403, "another site's request")
                elif not self._token_ok({}, header_only=True):
                    self._refused(403, "no or wrong token")
                elif name in backend.actions:
                    code, body = backend.actions[name]()
                    self._json(body, code)
                else:
                    self._json({"error": f"no action {name!r}"}, 404)
            except (BrokenPipeError, ConnectionResetError):
                pass

    return Handler


def served_hosts(host: str, port: int) -> frozenset[str]:
    """The Host headers a request to this server may carry: the address served, and on the
    loopback also ``localhost`` and ``127.0.0.1``."""
    names = {host}
    try:
        if ipaddress.ip_address(host).is_loopback:
            names |= {"127.0.0.1", "localhost"}
    except ValueError:
        pass
    return frozenset(f"{n}:{port}".lower() for n in names)


class PageServer:
    """The page served on ``host:port`` from a daemon thread (port 0: any free one).

    ``host`` is the loopback unless given (a tablet beside the board: the machine's address on
    that network; never a wildcard, whose Host header could not be checked). ``token``: the
    secret every request needs (the ``url`` attribute carries it).
    """

    def __init__(self, backend: PageBackend, port: int = 8765, host: str = "127.0.0.1",
                 token: str = "") -> None:
        if not 0 <= port <= 65535:
            raise OptionError(f"a port is 0-65535, not {port}", "--port")
        if len(token) < 16:
            raise OptionError("the page needs a token of at least 16 characters", "--host")
        try:
            if ipaddress.ip_address(host).is_unspecified:
                raise OptionError(f"give the address the tablet connects to, not {host}: the page "
                                  "checks that requests name it", "--host")
        except ValueError:
            pass  # a name: served as given
        try:
            self._httpd = ThreadingHTTPServer((host, port), BaseHTTPRequestHandler)
        except OSError as exc:
            raise OptionError(f"cannot serve the page on {host}:{port} ({exc.strerror or exc}); "
                              "give another --port", "--port") from None
        self.port = self._httpd.server_address[1]  # port 0: the one the kernel chose
        self._httpd.RequestHandlerClass = _handler(backend, token, served_hosts(host, self.port))
        self._httpd.daemon_threads = True
        self.base = f"http://{host}:{self.port}/"
        self.url = f"{self.base}?token={token}"
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="dualcam-page",
                                        kwargs={"poll_interval": 0.1}, daemon=True)

    def __enter__(self) -> PageServer:
        self._thread.start()
        return self

    def __exit__(self, *_exc: Any) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def close(self) -> None:
        """Release the port of a server never started."""
        self._httpd.server_close()


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>dualcam-calib capture</title>
<style>
*{box-sizing:border-box}
body{font-family:system-ui,sans-serif;margin:0;background:#0f1215;color:#f0f0f0;font-size:24px}
header{padding:10px 20px 6px;background:#0f1215;display:flex;gap:20px;align-items:flex-start}
#hint{font-size:52px;line-height:1.12;font-weight:700;color:#ffd166;min-height:2.24em}
#hint.ended{color:#ffffff}
#sub{font-size:26px;color:#e8e8e8;margin-top:4px}
#endline{display:none;font-size:26px;font-weight:700;background:#b3261e;color:#ffffff;padding:4px 12px;
  border-radius:6px;margin-top:6px}
.controls{display:flex;flex-direction:column;gap:8px;align-items:stretch;flex:0 0 340px}
button{font-size:26px;font-weight:600;padding:8px 14px;border-radius:8px;border:0;background:#0b57d0;
  color:#ffffff;cursor:pointer}
button#undo{background:#4a4f55}
button#stop{background:#b3261e}
button:disabled,button#undo:disabled,button#stop:disabled{background:#2b3036;color:#c8c8c8;cursor:default}
#needs{font-size:20px;color:#e0e0e0}
main{display:flex;gap:16px;padding:2px 20px 4px}
section{flex:1 1 0;min-width:0;background:#1b2026;border-radius:8px;padding:10px 12px}
h2{margin:0 0 6px;font-size:32px;display:flex;gap:16px;align-items:baseline;flex-wrap:wrap}
h2 .state{font-size:26px;font-weight:500;color:#e8e8e8}
.pv{position:relative}
img.preview{width:100%;max-height:46vh;aspect-ratio:16/9;object-fit:contain;background:#000000;display:block}
.pv.dead img.preview{filter:grayscale(1) brightness(.45)}
.pv .gone{display:none;position:absolute;left:12px;top:12px;background:#000000;color:#ffffff;
  font-size:28px;font-weight:700;padding:6px 12px;border-radius:6px}
.pv.dead .gone{display:block}
.row{display:flex;gap:16px;margin-top:6px;align-items:flex-start}
.grid{display:grid;gap:1px;flex:0 0 200px}
.cell{aspect-ratio:1;background:#3a3f45}
.bars{flex:1}
.bar{display:flex;align-items:center;gap:8px;margin:0;font-size:18px;color:#e8e8e8}
.bar span{width:64px}
.bar div{flex:1;height:14px;background:#3a3f45;border-radius:3px;overflow:hidden}
.bar i{display:block;height:100%;background:#06d6a0}
#calibration{margin-top:6px;display:flex;gap:16px;align-items:center;flex-wrap:wrap;font-size:24px}
#badge{display:none;font-size:48px;line-height:1.1;font-weight:800;padding:2px 24px;border-radius:10px}
#badge.pass{display:inline-block;background:#1e7d32;color:#ffffff}
#badge.warn{display:inline-block;background:#f5c518;color:#000000}
#badge.fail{display:inline-block;background:#b3261e;color:#ffffff}
a{color:#8ab4f8;font-weight:600}
#calib-text{color:#f0f0f0}
footer{padding:2px 20px 10px;font-size:22px;color:#d8d8d8}
</style></head>
<body>
<header>
<div style="flex:1 1 auto;min-width:0">
<div id="hint">connecting...</div>
<div id="sub"></div>
<div id="endline"></div>
<div id="calibration"><span id="badge"></span>
<a id="report" href="#" target="_blank" style="display:none">open the report</a>
<span id="calib-text">calibration: not run</span></div>
</div>
<div class="controls">
<button id="calibrate" onclick="act('calibrate')">Calibrate</button>
<div id="needs"></div>
<button id="undo" onclick="act('undo')">Undo last view</button>
<button id="stop" onclick="act('stop')">Stop</button>
</div>
</header>
<main>
<section id="cam-narrow"><h2>narrow <span class="state" id="state-narrow"></span></h2>
<div class="pv" id="pv-narrow"><img class="preview" id="preview-narrow" alt="narrow preview">
<div class="gone" id="gone-narrow"></div></div>
<div class="row"><div class="grid" id="grid-narrow"></div><div class="bars" id="bars-narrow"></div></div>
</section>
<section id="cam-wide"><h2>wide <span class="state" id="state-wide"></span></h2>
<div class="pv" id="pv-wide"><img class="preview" id="preview-wide" alt="wide preview">
<div class="gone" id="gone-wide"></div></div>
<div class="row"><div class="grid" id="grid-wide"></div><div class="bars" id="bars-wide"></div></div>
</section>
</main>
<footer id="rate"></footer>
<script>
var TOKEN = '%TOKEN%';
var NAMES = ['x', 'y', 'size', 'skew', 'tilt_x', 'tilt_y'];
var shownSeq = {narrow: -1, wide: -1}, busy = {narrow: false, wide: false}, updates = 0, last = null;
function el(id) { return document.getElementById(id); }
function act(name) {
  fetch('/' + name, {method: 'POST', headers: {'X-Dualcam-Token': TOKEN}})
    .then(function (r) { return r.json(); })
    .then(function (a) { if (a.why) el('calib-text').textContent = a.why; }).catch(function () {})
    .then(poll);
}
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
    var cc = last && last.mirror ? cols - 1 - c : c;
    g.children[r * cols + cc].style.background = v ? 'rgba(6,214,160,' + a.toFixed(2) + ')' : '#3a3f45';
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
  next.src = '/preview/' + cam + '.jpg?seq=' + seq + '&token=' + TOKEN;
}
function lookText(c) {
  var l = c.look;
  if (!l) return c.views + ' views';
  var what = l.corners ? 'sees ' + l.corners + ' of ' + l.total + ' corners, ' + l.state : 'sees no board';
  return c.views + ' views \\u00b7 ' + what;
}
function endText(e) {
  var names = e.camera === 'both' ? 'narrow and wide' : e.camera;
  if (e.reason === 'a source ended') {
    return 'the recordings ended (' + e.sources.narrow + ', ' + e.sources.wide + ')';
  }
  if (e.reason === 'a source failed') {
    return (names ? names + ' camera failed: ' : 'a camera failed: ') + e.error;
  }
  return 'capture ended: ' + e.reason;
}
function show(s) {
  last = s;
  updates += 1;
  document.body.dataset.updates = updates;
  document.body.dataset.status = JSON.stringify({views: s.views, shared: s.shared_instants,
    hint: s.hint.key, seq: s.preview_seq, phase: s.phase, calibration: s.calibration.state});
  var h = el('hint');
  h.className = s.running ? '' : 'ended';
  h.textContent = s.phase === 'resuming' ? 'resuming: reading the views already in the capture'
    : s.running ? s.hint.text : (s.still_needed.length ? 'still needed: ' + s.hint.text
                                 : 'capture complete: press Calibrate');
  el('sub').textContent = 'narrow ' + s.views.narrow + ' of ' + s.goals.views + ' views \\u00b7 wide ' +
    s.views.wide + ' of ' + s.goals.views + ' \\u00b7 ' + s.shared_instants + ' of ' + s.goals.shared +
    ' shared instants' + (s.undone ? ' \\u00b7 ' + s.undone + ' undone' : '');
  var end = el('endline');
  end.style.display = s.running ? 'none' : 'block';
  if (!s.running && s.end.reason) end.textContent = endText(s.end);
  ['narrow', 'wide'].forEach(function (cam) {
    var c = s.cameras[cam], dead = !s.running && (s.end.camera === cam || s.end.camera === 'both');
    el('state-' + cam).textContent = lookText(c);
    el('pv-' + cam).className = 'pv' + (dead ? ' dead' : '');
    el('gone-' + cam).textContent = dead ? (s.end.reason === 'a source failed' ? 'failed: ' + s.end.error
                                            : 'recording ended') : '';
    grid(cam, c.coverage); bars(cam, c.bars); preview(cam, s.preview_seq);
  });
  el('rate').textContent = s.frames_read + ' pairs read, ' + s.frames_looked_at + ' looked at, ' +
    s.pairs_per_s.toFixed(1) + ' per s' +
    (s.latency_ms !== null ? ', preview ' + s.latency_ms + ' ms behind' : '') +
    (s.realtime_x !== null ? ', replay at ' + s.realtime_x.toFixed(2) + 'x its own time' : '');
  var k = s.calibration, need = s.calibrate_needs;
  el('needs').textContent = k.state === 'running' ? 'calibrating...' : need.text;
  var t = k.state === 'idle' ? 'calibration: not run' : k.state === 'running' ? 'calibrating: ' + k.message
    : k.state === 'done' ? 'calibrated, ' + k.message : 'calibration failed: ' + k.message;
  el('calib-text').textContent = t;
  var badge = el('badge');
  badge.className = k.state === 'done' ? k.verdict : '';
  badge.textContent = k.state === 'done' ? k.verdict.toUpperCase() : '';
  var a = el('report');
  a.style.display = k.report ? 'inline' : 'none';
  if (k.report) a.href = k.report + '?token=' + TOKEN;
  el('calibrate').disabled = k.state === 'running' || !need.ready;
  el('undo').disabled = !s.running || k.state === 'running' || s.phase !== 'capturing';
  el('stop').textContent = s.running ? 'Stop' : 'Close';
}
function poll() {
  return fetch('/status.json', {cache: 'no-store', headers: {'X-Dualcam-Token': TOKEN}})
    .then(function (r) { return r.json(); }).then(show)
    .catch(function () {
      el('hint').textContent = last && !last.running
        ? 'the capture has ended: this page is no longer served'
        : 'the capture is not reachable (page offline)';
      ['calibrate', 'undo', 'stop'].forEach(function (b) { el(b).disabled = true; });
    });
}
(function loop() { poll().then(function () { setTimeout(loop, 100); }); })();
</script>
</body></html>
"""
