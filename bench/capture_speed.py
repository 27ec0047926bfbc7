"""Live capture throughput and preview latency on two 1080p streams, against extract in the same run.

    python bench/capture_speed.py [DWELL]

Two MPEG-4 videos (1920 x 1080, 30 fps) are made from a rendered capture (rig seed 0, 30 board
instants) by ``dualcam_calib.sim.videos``, the test suite's writer: each pose held DWELL frames
(default 12), then 6 frames of fast motion. On both cores, with nothing else running:

* baseline: ``select_board_frames`` (what ``extract`` runs: read both videos, detect in every
  3rd pair, keep by the rules);
* ours: ``run_capture`` on the same videos, as fast as they go, with the page's server up and a
  client thread doing what the page does (``/status.json`` every 100 ms, each camera's preview
  JPEG when the status names a newer one);
* ours at the recordings' own pace (``--speed 1``): a camera's real rate, where the question is
  whether detection keeps up;
* ours as fast as it goes with the page's Calibrate pressed after 60 looks (a boards-only
  calibration of the capture so far, in its child process at ``nice`` 10, as the page runs it,
  and once at ``nice`` 0 for comparison): the capture's rate while the calibration runs.

Printed: pairs read and looked at per second, their ratio to the baseline, the page's updates
per second (new previews the client received), the status request time, and the preview
latency (a pair read -> its JPEG ready; and read -> the client holding it).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import cv2
import results
from common import rendered_capture

from dualcam_calib.calib.selection import BoardSelection, select_board_frames
from dualcam_calib.io.capture import load_rig
from dualcam_calib.io.video import open_source, probe_video
from dualcam_calib.pipeline.capture_session import CALIBRATION_NICE, CalibrationRunner
from dualcam_calib.pipeline.live import CaptureOptions, LiveStatus, run_capture
from dualcam_calib.report.live_page import PageBackend, PageServer
from dualcam_calib.sim.videos import write_board_videos


def baseline(narrow: Path, wide: Path, rig_yaml: Path) -> dict[str, float]:
    spec = load_rig(rig_yaml).target
    t = time.perf_counter()
    rep = select_board_frames(probe_video(narrow), probe_video(wide), spec, lambda *_: None,
                              sel=BoardSelection())
    dt = time.perf_counter() - t
    return {"read_per_s": rep.frames_read / dt, "looked_per_s": rep.frames_processed / dt, "s": dt,
            "views": sum(len(v) for v in rep.kept.values())}


class PageClient(threading.Thread):
    """Polls like the page: status every 100 ms, a preview per camera when a newer one exists."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url, self.stop = url, threading.Event()
        self.status_ms: list[float] = []
        self.received: list[tuple[float, int]] = []  # (time, seq) of each preview pair received
        self.seen = -1

    def _get(self, path: str) -> bytes:
        token = self.url.split("token=", 1)[1]
        sep = "&" if "?" in path else "?"
        url = self.url.split("?", 1)[0] + path + f"{sep}token={token}"
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.read()

    def run(self) -> None:
        while not self.stop.is_set():
            t = time.perf_counter()
            try:
                s = json.loads(self._get("status.json"))
            except OSError:
                break
            self.status_ms.append(1000 * (time.perf_counter() - t))
            if s["preview_seq"] > max(self.seen, 0):
                for cam in ("narrow", "wide"):
                    self._get(f"preview/{cam}.jpg?seq={s['preview_seq']}")
                self.seen = s["preview_seq"]
                self.received.append((time.perf_counter(), self.seen))
            self.stop.wait(0.1)


def ours(narrow: Path, wide: Path, rig_yaml: Path, work: Path, speed: float, nice: int | None = None
         ) -> dict[str, float]:
    """``nice``: press Calibrate after 60 looks, its child at this niceness."""
    out = work / f"capture-{speed:g}-{nice}"
    out.mkdir()
    (out / "rig.yaml").write_text(rig_yaml.read_text())
    rig = load_rig(out / "rig.yaml")
    opt = CaptureOptions(replay_speed=speed)
    status = LiveStatus(out, rig.target, opt.goals)
    backend = PageBackend(status.data, status.preview, {}, lambda _n: None)
    runner = CalibrationRunner(status, work / f"outputs-{speed:g}-{nice}", None, lambda _m: None,
                               nice if nice is not None else CALIBRATION_NICE)
    looks: list[tuple[float, bool]] = []  # (time, a calibration runs) of every look

    def update(st: LiveStatus) -> None:
        if nice is not None and st.frames_looked_at == 60:
            runner.start()
        looks.append((time.perf_counter(), runner.running))

    with PageServer(backend, 0, token="bench-" + "t" * 20) as server:
        client = PageClient(server.url)
        client.start()
        t = time.perf_counter()
        run_capture(open_source(narrow), open_source(wide), out, rig, opt, status, on_update=update)
        dt = time.perf_counter() - t
        client.stop.set()
        client.join()
    runner.wait()  # the calibration finishes (its verdict is reported), the capture is over
    d = status.data()
    rec = client.received
    span = rec[-1][0] - rec[0][0] if len(rec) >= 2 else float("nan")
    res = {"read_per_s": d["frames_read"] / dt, "looked_per_s": d["frames_looked_at"] / dt, "s": dt,
           "views": sum(d["views"].values()), "page_updates_per_s": (len(rec) - 1) / span,
           "status_ms": statistics.median(client.status_ms),
           "latency_ms": float(d["latency_ms"] or float("nan"))}
    during = [t for t, busy in looks if busy]
    if nice is not None and len(during) >= 2:
        # the loop's own rate while the child calibrated, and the page's previews meanwhile
        res["looked_per_s_calibrating"] = (len(during) - 1) / (during[-1] - during[0])
        got = [t for t, _ in rec if during[0] <= t <= during[-1]]
        res["page_updates_per_s_calibrating"] = ((len(got) - 1) / (during[-1] - during[0])
                                                 if len(got) > 1 else 0.0)
        res["calibration"] = d["calibration"].get("state")
    return res


def tables_of(base: dict, fast: dict, paced: dict, calib: dict[tuple[float, int], dict]) -> list[dict]:
    """The record's tables: the three runs against the baseline, and the capture while the
    page's Calibrate runs (``calib``: (speed, child's nice) -> the run) against it alone."""
    rows = [[name, r["read_per_s"], r["looked_per_s"], r["looked_per_s"] / base["looked_per_s"], r["views"],
             r.get("page_updates_per_s"), r.get("status_ms"), r.get("latency_ms")]
            for name, r in (("extract (select_board_frames)", base), ("capture, as fast as it goes", fast),
                            ("capture, at the videos' 30 fps", paced))]
    columns = [("run", ""), ("pairs read/s", ".1f"), ("looked at/s", ".1f"), ("ratio", ".2f"), ("views", ""),
               ("page upd/s", ".1f"), ("status ms", ".1f"), ("latency ms", ".1f")]
    calib_rows = []
    for (sp, n), r in calib.items():
        alone = fast if sp == 0 else paced
        started = "looked_per_s_calibrating" in r
        calib_rows.append([
            "as fast as it goes" if sp == 0 else "at the videos' 30 fps", n,
            r["looked_per_s_calibrating"] if started else None, alone["looked_per_s"],
            r["looked_per_s_calibrating"] / alone["looked_per_s"] if started else None,
            r["page_updates_per_s_calibrating"] if started else None, alone["page_updates_per_s"],
            r.get("calibration", "did not start")])
    calib_columns = [("capture", ""), ("child nice", ""), ("looks/s calibrating", ".1f"),
                     ("looks/s alone", ".1f"), ("ratio", ".2f"), ("page upd/s calibrating", ".1f"),
                     ("page upd/s alone", ".1f"), ("calibration", "")]
    return [results.table("", columns, rows),
            results.table("The page's Calibrate pressed after 60 looks: the capture while it runs, against "
                          "the same run without it", calib_columns, calib_rows)]


def main() -> None:
    dwell = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    load = os.getloadavg()[0]
    cap = rendered_capture(0)
    with tempfile.TemporaryDirectory(prefix="dualcam-capture-bench-") as tmp:
        work = Path(tmp)
        vid = write_board_videos(cap, work / "videos", dwell=dwell, transition=6, seed=0)
        n_frames = len(vid.pose_of_frame)
        h, w = cv2.imread(str(next((cap / "boards" / "narrow").iterdir()))).shape[:2]
        header = f"two {w}x{h} videos, {n_frames} frames each, 30 fps; {cv2.getNumberOfCPUs()} cores"
        print(header)
        base = baseline(vid.narrow, vid.wide, cap / "rig.yaml")
        fast = ours(vid.narrow, vid.wide, cap / "rig.yaml", work, 0.0)
        paced = ours(vid.narrow, vid.wide, cap / "rig.yaml", work, 1.0)
        calib = {(sp, n): ours(vid.narrow, vid.wide, cap / "rig.yaml", work, sp, nice=n)
                 for sp, n in ((0.0, CALIBRATION_NICE), (0.0, 0), (1.0, CALIBRATION_NICE))}
    tables = tables_of(base, fast, paced, calib)
    results.show(tables)
    results.write("capture_speed", "Live capture", results.about(__doc__), tables, [header],
                  data={"extract": base, "capture_fast": fast, "capture_paced": paced,
                        "calibrating": {f"speed_{sp:g}_nice_{n}": r for (sp, n), r in calib.items()}},
                  load_before=load)


if __name__ == "__main__":
    main()
