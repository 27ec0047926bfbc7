"""The capture page's screenshots in README.md: docs/capture_{running,kept,ended,calibrated}.png.

    python bench/capture_screenshots.py [OUT_DIR]   (default docs/)

``capture`` replays two 1080p recordings of a rendered rig (rig seed 0, 30 poses held 1.5 s,
one held blurred, the board put away once; ``dualcam_calib.sim.videos``) as fast as they go
with the page open in headless Chromium (1920 x 1080, the screen the page is laid out for), and
the tour of tests/browser.py takes the four pictures: the capture running, a view just kept
(the preview's green frame), the recordings ended (the page stays up, previews greyed, what is
still needed), and the page's Calibrate finished on that capture of boards only (its verdict
badge).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from common import rendered_capture
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser import capture_tour

from dualcam_calib.sim.videos import write_board_videos


def main() -> None:
    dest = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "docs"
    cap = rendered_capture(0)
    with tempfile.TemporaryDirectory(prefix="dualcam-shots-") as tmp:
        work = Path(tmp)
        vid = write_board_videos(cap, work / "videos", dwell=45, transition=9, blurred=(6,), absent=(12,),
                                 seed=11)
        # as fast as it goes: views are kept often enough for a screenshot to catch the 1.5 s flash
        tour = capture_tour(vid.narrow, vid.wide, cap / "rig.yaml", work, speed=0.0)
        if tour["code"] != 0:
            raise SystemExit(f"capture exited {tour['code']}:\n{tour['output'][-3000:]}")
        dest.mkdir(parents=True, exist_ok=True)
        for name, png in tour["shots"].items():
            # 256 colours: the page's flat colours and grey previews lose nothing visible, and the
            # files a third of their size
            Image.open(png).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT,
                                                    dither=Image.Dither.NONE).save(
                dest / f"capture_{name}.png", optimize=True)
            print(f"wrote {dest / f'capture_{name}.png'}")
        cal = tour["states"]["calibrated"]["calibration"]
        print(f"calibration: {cal['state']}, verdict {cal.get('verdict')}")


if __name__ == "__main__":
    main()
