"""A capture session: the sources, the page, its actions and the calibration, in order and in threads.

:class:`CaptureSession` is what ``dualcam-calib capture`` does (the CLI parses and prints around it):

1. the rig and the sources are checked (recordings that cannot be paired are refused as
   ``extract`` refuses them), nothing written yet;
2. the sources are opened, then the page's port (a random token in its address: only the tab
   opened from the terminal drives it, :mod:`..report.live_page`); only then is ``OUT/rig.yaml``
   written;
3. :func:`.live.run_capture` runs in this thread; SIGTERM stops it as Ctrl-C does (capture.json
   and the summary written), the page's Stop too;
4. a source that ends or a camera that fails leaves the page up (``stay``), showing which
   camera, why, and what is still needed, until the page's Close, Ctrl-C or SIGTERM.

The page's Calibrate runs ``calibrate`` on the capture so far in a child process at a lower
priority than the capture (``nice``), one at a time (the check and the start are one step), and
its verdict comes back to the page; Undo moves the newest kept view aside.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import DualcamError, EstimationError
from ..io.capture import CAMERAS, load_capture, scan_images
from ..io.fileio import check_link, lock_new_folder, utc_stamp
from ..io.video import FrameSource, check_sources, source_pairs
from ..report.live_page import Answer, PageBackend, PageServer
from .live import (
    CaptureOptions,
    CaptureResult,
    LiveStatus,
    Stop,
    check_rig,
    run_capture,
    undo_last_view,
    write_rig,
)

#: the calibration child's niceness above the capture's: the capture loop keeps its pace
CALIBRATION_NICE = 10
#: ends that leave the page up by default (the person holding the board may not be at the keyboard)
UNATTENDED_ENDS = ("a source ended", "a source failed")


@dataclass(frozen=True)
class SessionOptions:
    """Where the page is served and what happens around the capture.

    ``stay``: None keeps the page up after a source ends or a camera fails, True after any
    end, False never; ``outputs``: where Calibrate writes (``<outputs>/<rig>/<UTC time>/``).
    """

    port: int = 8765
    host: str = "127.0.0.1"
    outputs: Path = Path("outputs")
    cache_dir: Path | None = None
    stay: bool | None = None
    nice: int = CALIBRATION_NICE


@dataclass(frozen=True)
class SessionResult:
    """The capture's result and the address the page was served at."""

    capture: CaptureResult
    url: str


def scene_pair_count(out: Path) -> int:
    """Scene pairs already in the capture (stems in both scene folders; 0 without scene/)."""
    folders = [out / "scene" / c for c in CAMERAS]
    if not all(f.is_dir() for f in folders):
        return 0
    narrow, wide = (scan_images(f) for f in folders)
    return len(narrow.keys() & wide.keys())


class CalibrationRunner:
    """``calibrate`` on the capture so far, in a child process at a lower priority, one at a
    time; its progress and verdict land in ``status.calibration``."""

    def __init__(self, status: LiveStatus, outputs: Path, cache_dir: Path | None,
                 say: Callable[[str], None], nice: int = CALIBRATION_NICE) -> None:
        self.status, self.outputs, self.cache_dir, self.say, self.nice = status, outputs, cache_dir, say, nice
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    @property
    def running(self) -> bool:
        """A calibration runs (its process, or the reading of its last words)."""
        alive = self._proc is not None and self._proc.poll() is None
        return alive or (self._reader is not None and self._reader.is_alive())

    def start(self) -> Answer:
        """Start one, unless one runs or the capture cannot be calibrated yet (409)."""
        with self._lock:  # the check and the start are one step: one calibration at a time
            if self.running:
                return 409, {"started": False, "why": "a calibration is running"}
            needs = self.status.data()["calibrate_needs"]
            if not needs["ready"]:
                return 409, {"started": False, "why": "Calibrate " + needs["text"]}
            with self.status.lock:
                self.status.calibration = {"state": "running", "message": "starting", "verdict": None,
                                           "report": None, "folder": None}
            root = str(Path(__file__).resolve().parents[2])
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(
                [root, *filter(None, [os.environ.get("PYTHONPATH")])]))
            code = ("import sys; from dualcam_calib.pipeline.capture_session import calibration_child; "
                    "sys.exit(calibration_child(sys.argv[1:]))")
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, str(self.status.capture), str(self.outputs),
                 "" if self.cache_dir is None else str(self.cache_dir), str(self.nice)],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                env=env)
            self._reader = threading.Thread(target=self._read, args=(self._proc,),
                                            name="dualcam-calibrate", daemon=True)
            self._reader.start()
            return 200, {"started": True}

    def _read(self, proc: subprocess.Popen[str]) -> None:
        tail: deque[str] = deque(maxlen=5)
        final = False
        for line in proc.stdout or ():
            try:
                msg = json.loads(line)
            except ValueError:
                tail.append(line.strip())  # a library's own print: kept for a failure's message
                continue
            if not isinstance(msg, dict):
                continue
            with self.status.lock:
                self.status.calibration = {**self.status.calibration, **msg}
            if msg.get("state") in ("done", "failed"):
                final = True
                self.say(f"calibrate: verdict {msg['verdict'].upper()} (report: {msg['folder']}/report.html)"
                         if msg["state"] == "done" else f"calibrate failed: {msg.get('message', '')}")
        proc.wait()
        if not final:
            why = " / ".join(t for t in tail if t) or f"exit status {proc.returncode}"
            with self.status.lock:
                self.status.calibration = {**self.status.calibration, "state": "failed",
                                           "message": f"the calibration process ended: {why}"}
            self.say(f"calibrate failed: the calibration process ended ({why})")

    def wait(self, terminate: bool = False) -> None:
        """Until the calibration ends (``terminate``: ask it to stop first)."""
        proc = self._proc
        if proc is not None and terminate and proc.poll() is None:
            proc.terminate()
        if proc is not None:
            proc.wait()
        if self._reader is not None:
            self._reader.join()


def calibration_child(argv: list[str]) -> int:
    """The calibration process: ``CAPTURE OUTPUTS CACHE NICE``; its progress as JSON lines on
    stdout. SIGTERM stops it as Ctrl-C would: nothing half-written is left."""
    capture, outputs, nice = Path(argv[0]), Path(argv[1]), int(argv[3])
    cache = Path(argv[2]) if argv[2] else None
    with contextlib.suppress(OSError):
        os.nice(nice)  # below the capture loop, which must keep looking at the board

    def terminated(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminated)

    def emit(**kw: Any) -> None:
        print(json.dumps(kw), flush=True)

    # the calibration's modules (matplotlib, the solvers) load in the child alone, not in the
    # capture that starts it
    from .calibrate import mapping_problem, run_calibration, write_run

    try:
        cap = load_capture(capture, require_scene=(capture / "scene").exists())
        if problem := mapping_problem(cap):
            raise EstimationError(problem, capture / "scene")
        created, stamp = utc_stamp()
        folder, locks = lock_new_folder(outputs / cap.rig.name, stamp)
        with locks:
            check_link(folder.parent / "latest")  # before the work: latest must be ours to replace
            emit(message="loading the capture", folder=str(folder))
            run = run_calibration(cap, cache, created, lambda stage, msg, _f: emit(message=f"{stage}: {msg}"))
            emit(message="writing the report")
            written = write_run(run, folder, locks, latest=True, cache_dir=cache)
        emit(state="done", verdict=written.verdict, folder=str(folder), report="/calibration/report.html",
             message=f"verdict {written.verdict.upper()}, written to {folder}")
        return 0
    except DualcamError as exc:
        emit(state="failed", message=str(exc))
        return 2
    except KeyboardInterrupt:
        emit(state="failed", message="stopped before it finished (the capture was closed)")
        return 130


class CaptureSession:
    """A capture session (see the module docstring), opened: the rig and the sources checked,
    the sources open, the page's port bound (nothing written yet). :meth:`run` runs it; a
    session never run is closed as a context manager (``with open_session(...) as s``)."""

    def __init__(self, narrow: FrameSource, wide: FrameSource, out: Path, rig: Path | None,
                 opt: CaptureOptions, sopt: SessionOptions, say: Callable[[str], None]) -> None:
        self.narrow, self.wide, self.out, self.opt, self.sopt, self.say = narrow, wide, out, opt, sopt, say
        self.cfg = check_rig(out, rig)
        check_sources(narrow, wide, opt.pairing)  # before anything is opened or written
        self.status = status = LiveStatus(out, self.cfg.target, opt.goals, opt.timing, opt.mirror,
                                          scene_pair_count(out))
        self.stop, self.leave, self.terminate = Stop(), threading.Event(), threading.Event()
        self.runner = CalibrationRunner(status, sopt.outputs, sopt.cache_dir, say, sopt.nice)
        backend = PageBackend(status.data, status.preview, {"calibrate": self.runner.start,
                                                            "stop": self._stop_or_close, "undo": self._undo},
                              self._calibration_file)
        self.pairs = source_pairs(narrow, wide, opt.pairing)  # devices open here, and start grabbing
        try:
            self.server = PageServer(backend, sopt.port, sopt.host, secrets.token_urlsafe(24))
        except BaseException:
            self.pairs[1]()
            raise
        self._ran = False

    def __enter__(self) -> CaptureSession:
        return self

    def __exit__(self, *_exc: Any) -> None:
        if not self._ran:  # never run: what was opened is closed
            self.pairs[1]()
            self.server.close()

    @property
    def url(self) -> str:
        return self.server.url

    def _stop_or_close(self) -> Answer:
        if self.status.running:
            self.stop.set("stopped from the page")
            return 200, {"stopping": True}
        self.leave.set()
        return 200, {"closing": True}

    def _undo(self) -> Answer:
        if self.runner.running:
            return 409, {"why": "a calibration is reading the capture: undo once it is done"}
        try:
            return 200, undo_last_view(self.status)
        except DualcamError as exc:
            return 409, {"why": exc.detail}

    def _calibration_file(self, name: str) -> Path | None:
        from .calibrate import OUTPUT_FILES  # not at the top: the capture never loads the solvers

        folder = self.status.calibration.get("folder")
        return Path(folder) / name if folder and name in OUTPUT_FILES else None

    def _on_sigterm(self, _sig: int, _frame: Any) -> None:
        self.terminate.set()
        self.stop.set("terminated (SIGTERM)")
        self.leave.set()

    def run(self, on_update: Callable[[LiveStatus], None] | None = None,
            on_served: Callable[[str], None] | None = None) -> SessionResult:
        """Serve the page, write rig.yaml, capture, and stay (``SessionOptions.stay``);
        ``on_served(url)`` once the page is up, ``on_update`` after every look."""
        self._ran = True
        status, runner, say = self.status, self.runner, self.say
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, self._on_sigterm)
        try:
            with self.server:
                write_rig(self.out, self.cfg)
                if on_served is not None:
                    on_served(self.server.url)
                result = run_capture(self.narrow, self.wide, self.out, self.cfg, self.opt, status, self.stop,
                                     self.sopt.cache_dir, on_update, self.pairs)
                stay = self.sopt.stay
                stays = stay if stay is not None else result.stop_reason in UNATTENDED_ENDS
                if stays and not self.terminate.is_set() and not result.stop_reason.startswith("interrupted"):
                    say(f"capture ended ({status.ended}); the page stays up at {self.server.url} (its "
                        "Close, Ctrl-C or SIGTERM to leave)")
                    with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C here closes the page
                        while not self.leave.wait(0.2):
                            pass
                if runner.running and not self.terminate.is_set():
                    say("waiting for the calibration started from the page ...")
                runner.wait(terminate=self.terminate.is_set())
        except KeyboardInterrupt:
            runner.wait(terminate=True)
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        return SessionResult(result, self.server.url)
