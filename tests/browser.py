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
