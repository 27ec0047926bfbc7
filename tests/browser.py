"""Open an HTML file in headless Chromium and report what its images did (test helper).

A copy of the page gets a script that, on ``load``, writes each ``<img>``'s state into the DOM;
Chromium's ``--dump-dom`` prints the DOM after the page has loaded, and we read it back. No
network: the reports are self-contained, and Chromium runs with its background services off.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import pytest

_PROBE = """<script>
window.addEventListener('load', function () {
  var out = [];
  document.querySelectorAll('img').forEach(function (im) {
    out.push({alt: im.alt, complete: im.complete, width: im.naturalWidth, height: im.naturalHeight});
  });
  var pre = document.createElement('pre');
  pre.id = 'dualcam-image-probe';
  pre.textContent = JSON.stringify({title: document.title, images: out});
  document.body.appendChild(pre);
});
</script>"""


def chromium() -> str:
    """The Chromium binary; skipped outside CI when absent, a failure in CI (it is installed)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI"):
        pytest.fail("chromium is not installed (.ci/run installs Debian's chromium package)")
    pytest.skip("chromium is not installed (apt-get install chromium)")


def images_in_browser(page: Path, timeout_s: float = 120.0) -> dict:
    """``{"title": ..., "images": [{"alt", "complete", "width", "height"}, ...]}`` as Chromium saw it."""
    text = page.read_text(encoding="utf-8")
    if "</body>" not in text:
        raise ValueError(f"{page}: no </body>")
    with tempfile.TemporaryDirectory(prefix="dualcam-chromium-") as tmp:
        probe = Path(tmp) / page.name
        probe.write_text(text.replace("</body>", _PROBE + "</body>", 1), encoding="utf-8")
        cmd = [*_headless(tmp), "--virtual-time-budget=10000", "--dump-dom", probe.as_uri()]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    m = re.search(r'<pre id="dualcam-image-probe">(.*?)</pre>', out.stdout, re.S)
    if m is None:
        raise AssertionError(f"Chromium did not run the probe (exit {out.returncode}): "
                             f"{out.stderr[-2000:]}")
    import html

    return json.loads(html.unescape(m.group(1)))


def _headless(tmp: str) -> list[str]:
    return [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-dev-shm-usage", f"--user-data-dir={Path(tmp) / 'profile'}"]


def screenshot(url: str, out: Path, size: tuple[int, int] = (1400, 1000), budget_ms: int = 1500,
               timeout_s: float = 120.0) -> Path:
    """A PNG of ``url`` (a live page: its scripts run ``budget_ms`` of virtual time first)."""
    with tempfile.TemporaryDirectory(prefix="dualcam-chromium-") as tmp:
        cmd = [*_headless(tmp), f"--window-size={size[0]},{size[1]}",
               f"--virtual-time-budget={budget_ms}", f"--screenshot={out}", url]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    if not out.is_file():
        raise AssertionError(f"Chromium wrote no screenshot (exit {res.returncode}): {res.stderr[-2000:]}")
    return out


def dom_of(url: str, budget_ms: int = 1500, timeout_s: float = 120.0) -> str:
    """The DOM of ``url`` after its scripts ran ``budget_ms`` of virtual time."""
    with tempfile.TemporaryDirectory(prefix="dualcam-chromium-") as tmp:
        cmd = [*_headless(tmp), f"--virtual-time-budget={budget_ms}", "--dump-dom", url]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    if "<body" not in res.stdout:
        raise AssertionError(f"Chromium printed no DOM (exit {res.returncode}): {res.stderr[-2000:]}")
    return res.stdout


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a server the test starts next)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def fetch(url: str, data: bytes | None = None, timeout_s: float = 10.0) -> bytes:
    """GET ``url`` (POST with ``data``); HTTP errors raise urllib's HTTPError."""
    import urllib.request

    with urllib.request.urlopen(urllib.request.Request(url, data=data), timeout=timeout_s) as r:
        return r.read()


class Running:
    """A command running in a real process, its output (stdout and stderr) read as it comes; the
    process imports this checkout's package (``conftest.checkout_env`` unless ``env`` is given)."""

    def __init__(self, args: list[str], **kwargs: object) -> None:
        import subprocess
        import sys
        import threading

        from conftest import checkout_env

        kwargs.setdefault("env", checkout_env())
        self.proc = subprocess.Popen([sys.executable, "-m", "dualcam_calib", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, **kwargs)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, pattern: str, timeout_s: float = 300.0) -> re.Match[str]:
        """The first match of ``pattern`` in the output (AssertionError after ``timeout_s`` or
        when the process ends without it)."""
        import time

        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            m = re.search(pattern, self.output)
            if m:
                return m
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} in the output (exit {self.proc.poll()}):\n"
                             f"{self.output[-3000:]}")

    def page(self, timeout_s: float = 300.0) -> str:
        """The capture page's address, with its token, as the terminal printed it."""
        return self.wait_for(r"capture page: (http://\S+)", timeout_s).group(1)

    def finish(self, timeout_s: float = 900.0) -> tuple[int, str]:
        self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=10)
        return self.proc.returncode, self.output

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.finish(60)


def with_token(url: str, path: str) -> str:
    """``path`` on the server of ``url`` (the page's address), with its token."""
    from urllib.parse import parse_qs, urlsplit

    u = urlsplit(url)
    token = parse_qs(u.query)["token"][0]
    sep = "&" if "?" in path else "?"
    return f"{u.scheme}://{u.netloc}/{path.lstrip('/')}{sep}token={token}"


def post(url: str, action: str, token: bool = True, headers: dict[str, str] | None = None,
         timeout_s: float = 10.0) -> tuple[int, bytes]:
    """POST ``/action`` to the page's server (with its token in the header unless ``token`` is
    false); (status, body), HTTP errors included."""
    import urllib.error
    import urllib.request
    from urllib.parse import parse_qs, urlsplit

    u = urlsplit(url)
    h = dict(headers or {})
    if token:
        h["X-Dualcam-Token"] = parse_qs(u.query)["token"][0]
    req = urllib.request.Request(f"{u.scheme}://{u.netloc}/{action}", data=b"", headers=h, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def _flash_in_preview(jpeg: bytes) -> bool:
    """Whether a preview JPEG shows the "kept" frame (a green border along its top)."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(int)
    top = img[1:6, 150:-10]  # inside the frame's 8 px line, clear of the "KEPT" label
    green = (abs(top[..., 0] - 60) < 40) & (abs(top[..., 1] - 210) < 40) & (abs(top[..., 2] - 60) < 40)
    return bool(green.mean() > 0.8)


def frozen_page(status: dict, previews: dict[str, bytes], png: Path, size: tuple[int, int]) -> Path:
    """A screenshot of the capture page serving ``status`` and ``previews`` as they were (the
    page's own code on the data of one moment)."""
    from dualcam_calib.report.live_page import PageBackend, PageServer

    backend = PageBackend(lambda: status, lambda cam: previews.get(cam), {}, lambda _n: None)
    with PageServer(backend, 0, token="frozen-" + "x" * 20) as server:
        return screenshot(server.url, png, size)


def capture_tour(narrow: Path, wide: Path, rig: Path, work: Path, speed: float = 1.0,
                 size: tuple[int, int] = (1920, 1080), extra: Sequence[str] = ()) -> dict:
    """``capture`` on two recordings with the page in headless Chromium, through its states:
    screenshots (PNG paths) of the capture running, just after a view was kept (the preview's
    green frame caught), once the recordings ended (the page stays up) and after the page's
    Calibrate finished; the statuses at those moments, the page's DOM at the end, the terminal
    output and exit code."""
    import json as _json
    import time

    out, shots = work / "capture", {}
    run = Running(["capture", "--narrow", str(narrow), "--wide", str(wide), "--out", str(out), "--rig",
                   str(rig), "--port", str(free_port()), "--speed", f"{speed:g}", "--no-cache",
                   "--outputs", str(work / "outputs"), *extra])
    states: dict = {}

    def status() -> dict:
        return _json.loads(fetch(with_token(url, "status.json")))

    try:
        url = run.page()
        while status()["frames_looked_at"] < 30:
            time.sleep(0.2)
        shots["running"] = screenshot(url, work / "running.png", size)
        states["running"] = status()
        # the flash lasts 1.5 s, less than Chromium takes to start on a busy machine: the page is
        # photographed with the status and previews of the moment one showed it, served as they were
        for _ in range(600):
            snap = status()
            previews = {c: fetch(with_token(url, f"preview/{c}.jpg")) for c in ("narrow", "wide")}
            if any(_flash_in_preview(j) for j in previews.values()):
                shots["kept"], states["kept"] = frozen_page(snap, previews, work / "kept.png", size), snap
                break
            if not snap["running"]:
                break
            time.sleep(0.1)
        while status()["running"]:
            time.sleep(0.5)
        time.sleep(1.0)
        shots["ended"] = screenshot(url, work / "ended.png", size)
        states["ended"] = status()
        states["calibrate_answer"] = post(url, "calibrate")
        while status()["calibration"]["state"] in ("idle", "running"):
            time.sleep(1.0)
        time.sleep(0.5)
        shots["calibrated"] = screenshot(url, work / "calibrated.png", size)
        states["calibrated"] = status()
        dom = dom_of(url)
        post(url, "stop")
        code, output = run.finish()
    finally:
        run.kill()
    return {"shots": shots, "states": states, "dom": dom, "code": code, "output": output, "capture": out,
            "url": url}
