"""The capture page: only the tab opened from the terminal drives it, and it can be read from 3 m.

Security: the page's server on 127.0.0.1 with a backend that counts what its actions did;
requests another site could make (cross-origin POSTs without the token, a foreign Host header as
DNS rebinding sends, GETs of the state-changing routes) are refused and change nothing; 20
Calibrate POSTs at once start one calibration (the real runner, its child process and all).
Readability: the page in headless Chromium at 1920 x 1080, its text's contrast computed from the
rendered page's own styles (WCAG 2.1: >= 4.5:1 everywhere), the hint's size.
"""

from __future__ import annotations

import html
import json
import re
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser import _headless, chromium, fetch, post, with_token

from dualcam_calib.calib.analysis import COVERAGE_GRID
from dualcam_calib.calib.selection import PARAM_NAMES
from dualcam_calib.io.capture import CAMERAS
from dualcam_calib.pipeline.capture_session import CalibrationRunner
from dualcam_calib.pipeline.live import CaptureGoals, LiveStatus
from dualcam_calib.report import live_page
from dualcam_calib.report.live_page import PageBackend, PageServer
from dualcam_calib.sim.render import DEFAULT_TARGET

TOKEN = "t0ken-" + "x" * 26


class Counted:
    """A backend whose actions count their calls."""

    def __init__(self, status: dict[str, Any] | None = None) -> None:
        self.calls = {"calibrate": 0, "stop": 0, "undo": 0}
        self._status = status or {"ok": True}

    def action(self, name: str):
        def run() -> tuple[int, dict]:
            self.calls[name] += 1
            return 200, {"done": name}
        return run

    def backend(self) -> PageBackend:
        return PageBackend(lambda: self._status, lambda cam: b"\xff\xd8jpeg" if cam == "narrow" else None,
                           {n: self.action(n) for n in self.calls}, lambda _n: None)


def _request(url: str, method: str = "GET", headers: dict[str, str] | None = None, data: bytes | None = None
             ) -> int:
    req = urllib.request.Request(url, data=data if method == "POST" else None, headers=headers or {},
                                 method=method)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        return exc.code


def test_other_sites_cannot_drive_or_read_the_page() -> None:
    counted = Counted()
    with PageServer(counted.backend(), 0, token=TOKEN) as server:
        base, url, port = server.base, server.url, server.port
        assert url == f"{base}?token={TOKEN}"
        # this tab: reads, and acts by POST with the token in its header
        assert b"dualcam-calib capture" in fetch(url)
        assert json.loads(fetch(with_token(url, "status.json"))) == {"ok": True}
        assert post(url, "undo")[0] == 200 and counted.calls["undo"] == 1
        counted.calls["undo"] = 0
        refused = []
        # cross-origin POSTs without the token: what fetch(..., {mode: 'no-cors'}) or a form sends
        for action in counted.calls:
            refused.append(post(url, action, token=False, headers={"Origin": "http://evil.example"}))
            refused.append(post(url, action, token=False))
            refused.append(post(url, action, token=False, headers={
                "Content-Type": "application/x-www-form-urlencoded", "Origin": "null"}))
            # the token in the query or body of a POST is not enough: only this page's header
            refused.append((_request(with_token(url, action), "POST", data=f"token={TOKEN}".encode()), b""))
            # a token stolen by another origin does not help it either
            refused.append(post(url, action, headers={"Origin": "http://evil.example"}))
            refused.append(post(url, action, token=False, headers={"X-Dualcam-Token": "guess" * 6}))
        # a foreign Host header (DNS rebinding: evil.example resolved to 127.0.0.1): nothing served
        hosts = ("evil.example", f"evil.example:{port}", f"127.0.0.1:{port + 1}", f"localhost.evil:{port}")
        paths = ("", f"?token={TOKEN}", f"status.json?token={TOKEN}", f"preview/narrow.jpg?token={TOKEN}",
                 f"calibration/calib.yaml?token={TOKEN}")
        for host in hosts:
            for path in paths:
                refused.append((_request(base + path, headers={"Host": host}), b""))
            refused.append((_request(base + "stop", "POST", {"Host": host, "X-Dualcam-Token": TOKEN}, b""),
                            b""))
        # the state-changing routes are not GETs, with or without the token
        for action in counted.calls:
            refused.append((_request(base + action), b""))
            refused.append((_request(with_token(url, action)), b""))
        # and nothing is served without the token
        for path in ("", "status.json", "preview/narrow.jpg", "calibration/report.html"):
            refused.append((_request(base + path), b""))
        codes = [c for c, _ in refused]
        assert set(codes) <= {403, 404, 409}, codes
        assert counted.calls == {"calibrate": 0, "stop": 0, "undo": 0}  # nothing started or stopped
        # the loopback's other names are the address served too
        loopback = f"http://localhost:{port}/?token={TOKEN}"
        assert _request(loopback, headers={"Host": f"localhost:{port}"}) == 200
    print(f"{len(codes)} foreign or malformed requests refused: {sorted(set(codes))}")


def test_host_other_than_loopback_needs_an_address_not_a_wildcard() -> None:
    from dualcam_calib.errors import OptionError

    with pytest.raises(OptionError, match=r"not 0\.0\.0\.0"):
        PageServer(Counted().backend(), 0, host="0.0.0.0", token=TOKEN)
    with pytest.raises(OptionError, match="token"):
        PageServer(Counted().backend(), 0, token="short")


def test_twenty_calibrate_posts_at_once_start_one_calibration(tmp_path: Path) -> None:
    """The real runner: 20 POSTs race; one child process starts, the others are told one runs."""
    capture = tmp_path / "capture"
    capture.mkdir()  # no rig.yaml: the child fails quickly, after the race is over
    status = LiveStatus(capture, DEFAULT_TARGET, CaptureGoals(), scene_pairs=0)
    for c in CAMERAS:
        status.cams[c].views = 5
        status.stems[c] = {f"s{k}" for k in range(5)}
    said: list[str] = []
    runner = CalibrationRunner(status, tmp_path / "outputs", None, said.append)
    stops = []
    backend = PageBackend(status.data, status.preview,
                          {"calibrate": runner.start, "stop": lambda: (stops.append(1), (200, {}))[1]},
                          lambda _n: None)
    with PageServer(backend, 0, token=TOKEN) as server:
        barrier = threading.Barrier(20)

        def one(_k: int) -> tuple[int, bytes]:
            barrier.wait()
            return post(server.url, "calibrate")

        with ThreadPoolExecutor(20) as pool:
            answers = list(pool.map(one, range(20)))
        runner.wait()
    codes = sorted(c for c, _ in answers)
    assert codes == [200] + [409] * 19, codes
    assert all(json.loads(b)["why"] == "a calibration is running" for c, b in answers if c == 409)
    assert status.calibration["state"] == "failed" and "rig.yaml" in status.calibration["message"]
    assert len(said) == 1 and not stops
    assert not (tmp_path / "outputs").exists()


# ------------------------------------------------------------------ readable from 3 m
_PROBE = """<script>
function lum(c) {
  var m = c.match(/rgba?\\(([^)]+)\\)/); if (!m) return null;
  var v = m[1].split(',').map(parseFloat);
  return {r: v[0], g: v[1], b: v[2], a: v.length > 3 ? v[3] : 1};
}
function lin(x) { x /= 255; return x <= 0.04045 ? x / 12.92 : Math.pow((x + 0.055) / 1.055, 2.4); }
function L(c) { return 0.2126 * lin(c.r) + 0.7152 * lin(c.g) + 0.0722 * lin(c.b); }
function over(top, under) {  // alpha compositing of top over an opaque colour
  return {r: top.r * top.a + under.r * (1 - top.a), g: top.g * top.a + under.g * (1 - top.a),
          b: top.b * top.a + under.b * (1 - top.a), a: 1};
}
function background(el) {
  var chain = [];
  for (var e = el; e; e = e.parentElement) chain.push(lum(getComputedStyle(e).backgroundColor));
  var c = {r: 255, g: 255, b: 255, a: 1};  // the canvas
  for (var k = chain.length - 1; k >= 0; k--) if (chain[k] && chain[k].a > 0) c = over(chain[k], c);
  return c;
}
function probe() {
  var out = [];
  document.querySelectorAll('body *').forEach(function (el) {
    var own = Array.prototype.some.call(el.childNodes, function (n) {
      return n.nodeType === 3 && n.textContent.trim(); });
    var st = getComputedStyle(el);
    if (!own || st.display === 'none' || st.visibility === 'hidden' || !el.getClientRects().length) return;
    if (el.tagName === 'SCRIPT' || el.tagName === 'STYLE' || el.id === 'dualcam-probe') return;
    var fg = over(lum(st.color), background(el)), bg = background(el);
    var a = L(fg), b = L(bg), ratio = (Math.max(a, b) + 0.05) / (Math.min(a, b) + 0.05);
    out.push({id: el.id, tag: el.tagName, cls: el.className, text: el.textContent.trim().slice(0, 60),
              ratio: ratio, px: parseFloat(st.fontSize)});
  });
  var pre = document.createElement('pre');
  pre.id = 'dualcam-probe';
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
}
setTimeout(probe, 1500);
</script>"""


def _status_in(state: str) -> dict[str, Any]:
    """A status as the page gets it: a running capture, an ended one, or one calibrated."""
    status = LiveStatus(Path("/capture"), DEFAULT_TARGET, CaptureGoals(), scene_pairs=0)
    for c in CAMERAS:
        status.cams[c].views = 12
        status.cams[c].size = (1920, 1080)
        status.stems[c] = {f"s{k}" for k in range(8)}
    status.preview_seq = 3
    data = status.data()
    g = np.ones(COVERAGE_GRID, int)
    g[:2, :2] = 0
    for c in CAMERAS:
        data["cameras"][c]["coverage"] = {"grid": g.tolist(), "corners_covered": False, "cells_covered": 0.8}
        data["cameras"][c]["bars"] = dict.fromkeys(PARAM_NAMES, 0.6)
        data["cameras"][c]["look"] = {"corners": 117, "total": 117, "state": "still"}
    data["hint"] = {"key": "wide_corner", "kind": "progress", "camera": "wide", "subject": {},
                    "text": "wide camera: bring the board closer, into the top-left corner"}
    if state != "running":
        data.update(running=False, phase="ended",
                    end={"reason": "a source failed", "camera": "wide",
                         "error": "/dev/video2: the camera stopped delivering frames",
                         "sources": {"narrow": "/dev/video0", "wide": "/dev/video2"}})
    if state == "calibrated":
        data["calibration"] = {"state": "done", "verdict": "warn", "report": "/calibration/report.html",
                               "folder": "/o", "message": "verdict WARN: outputs/dualcam-sim/x/report.html"}
    return data


@pytest.mark.slow  # drives headless Chromium, once per state
@pytest.mark.parametrize("state", ["running", "ended", "calibrated"])
def test_the_page_is_readable_from_three_metres(state: str, monkeypatch: pytest.MonkeyPatch,
                                                tmp_path: Path) -> None:
    """Every text of the rendered page, hint, footer and links included, at >= 4.5:1 against
    what is behind it (computed from the page's own styles); the hint in >= 48 px type."""
    chromium()
    import subprocess

    monkeypatch.setattr(live_page, "PAGE", live_page.PAGE.replace("</body>", _PROBE + "</body>", 1))
    counted = Counted(_status_in(state))
    with PageServer(counted.backend(), 0, token=TOKEN) as server:
        cmd = [*_headless(str(tmp_path)), "--window-size=1920,1080", "--virtual-time-budget=4000",
               "--dump-dom", server.url]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    m = re.search(r'<pre id="dualcam-probe">(.*?)</pre>', out.stdout, re.S)
    assert m, out.stderr[-2000:]
    texts = json.loads(html.unescape(m.group(1)))
    by_id = {t["id"]: t for t in texts if t["id"]}
    low = [t for t in texts if t["ratio"] < 4.5]
    worst = min(texts, key=lambda t: t["ratio"])
    print(f"{state}: {len(texts)} texts, lowest contrast {worst['ratio']:.2f}:1 "
          f"({worst['id'] or worst['tag']}: {worst['text']!r}); hint {by_id['hint']['px']:.0f} px at "
          f"{by_id['hint']['ratio']:.1f}:1; footer {by_id['rate']['ratio']:.1f}:1")
    assert not low, low
    assert by_id["hint"]["px"] >= 48
    assert {"hint", "rate", "sub", "needs"} <= set(by_id)
    if state == "calibrated":
        assert by_id["report"]["tag"] == "A" and by_id["badge"]["text"] == "WARN"
        assert by_id["badge"]["px"] >= 48 and by_id["report"]["ratio"] >= 4.5
    if state != "running":
        assert "wide camera failed: /dev/video2" in by_id["endline"]["text"]
        assert by_id["hint"]["text"].startswith("still needed: ")
    assert counted.calls == {"calibrate": 0, "stop": 0, "undo": 0}
    time.sleep(0)  # the server thread is gone with the block
