"""Commands that make or read captures: simulate, inspect, extract."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..errors import DualcamError, OutputExistsError
from .common import (
    _cache_dir,
    _err,
    _fail,
    _out,
    _progress,
    _warn,
    app,
    print_error,
    styled,
)

# the options extract and capture share (one text, one default)
RigOption = Annotated[Path | None, typer.Option(
    help="rig.yaml to write into OUT (default: OUT/rig.yaml must exist).")]
PairByOption = Annotated[str, typer.Option(help="Pair frames by 'index' or 'timestamp'.")]
OffsetFramesOption = Annotated[int, typer.Option(help="By index: wide frame i + N pairs narrow frame i.")]
OffsetMsOption = Annotated[float, typer.Option(help="By timestamp: wide time = narrow time + X.")]
StrideOption = Annotated[int, typer.Option(help="Boards: look at every n-th pair.")]
NoveltyOption = Annotated[float, typer.Option(help="Boards: how different a kept view must be "
                                                   "(L1 over x, y, size, skew, tilt).")]
MaxBlurOption = Annotated[float, typer.Option(help="Boards: widest edge accepted (px).")]
MaxMotionOption = Annotated[float, typer.Option(help="Boards: fastest corner motion accepted "
                                                     "(px per frame).")]


def _floats(text: str, option: str, counts: tuple[int, ...]) -> tuple[float, ...]:
    """``counts`` comma-separated finite numbers (empty: none)."""
    from ..errors import OptionError

    if not text.strip():
        return ()
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        want = " or ".join(str(n) for n in counts)
        raise OptionError(f"expected {want} comma-separated finite numbers, got {text!r}", option)
    return values


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the capture into (new or empty).")],
    seed: Annotated[int, typer.Option(help="Seed of the rig, the poses, the textures and the noise.")] = 0,
    n_boards: Annotated[int, typer.Option(help="Board instants (one image per camera each).")] = 30,
    n_scenes: Annotated[int, typer.Option(help="Synchronized scene pairs.")] = 3,
    scene_depth_m: Annotated[float, typer.Option(help="Depth of the scene plane (narrow frame).")] = 25.0,
    supersample: Annotated[int, typer.Option(help="Samples per pixel along each axis.")] = 3,
    noise_dn: Annotated[float, typer.Option(help="Sensor noise at mid-grey, 8-bit DN.")] = 1.5,
    blur_px: Annotated[float, typer.Option(help="Optical blur (Gaussian sigma, px).")] = 0.6,
    exposure_ratio: Annotated[float, typer.Option(help="Wide exposure relative to narrow.")] = 0.8,
    vignetting: Annotated[float, typer.Option(help="Light lost in the image corners (0..1).")] = 0.25,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality; 0 writes PNG.")] = 92,
    wide_model: Annotated[str, typer.Option(help="opencv-fisheye or opencv-rational.")] = "opencv-fisheye",
    strong_distortion: Annotated[bool, typer.Option(help="Stronger lens distortion.")] = False,
    narrow_distortion: Annotated[str, typer.Option(
        help="The narrow lens's coefficients, comma-separated in OpenCV's order: 4-5 radtan, "
             "8 rational, 12 + thin prism s1..s4, 14 + sensor tilt tauX,tauY (default: drawn).")
    ] = "",
    wide_tangential: Annotated[str, typer.Option(
        help="P1,P2: decentre the wide fisheye (tangential terms after Kannala-Brandt).")] = "",
    wide_thin_prism: Annotated[str, typer.Option(
        help="S1,S2,S3,S4: thin-prism terms of the wide fisheye.")] = "",
    board_sag_mm: Annotated[str, typer.Option(
        help="X,Y: the board sags (mm; two parabolas, zero at the edges, X + Y at the centre, "
             "positive away from the camera).")] = "",
    scene_facade: Annotated[bool, typer.Option(help="Repetitive window grid on the scene.")] = False,
    scene_pole: Annotated[bool, typer.Option(help="A pole off the scene plane, in front.")] = False,
    scene_lighting: Annotated[float, typer.Option(help="Lighting difference between the cameras "
                                                       "on the scene (0 off, 1 strong).")] = 0.0,
    rig_seed: Annotated[int | None, typer.Option(
        help="Seed of the rig alone (default: --seed): other captures of the same rig.")] = None,
    wide_rotation_deg: Annotated[tuple[float, float, float], typer.Option(
        help="Turn the wide camera about its centre by this rotation vector (deg, wide frame).")
    ] = (0.0, 0.0, 0.0),
    name: Annotated[str, typer.Option(help="Rig name written to rig.yaml.")] = "dualcam-sim",
    force: Annotated[bool, typer.Option("--force", help="Replace a non-empty OUT_DIR.")] = False,
) -> None:
    """Render a synthetic capture with ground truth (rig.yaml, boards/, scene/, ground_truth.yaml)."""
    from ..errors import OptionError
    from ..io.fileio import atomic_directory, lock_outputs
    from ..sim.render import MAX_BOARD_SAG_MM, SimOptions, write_capture

    try:
        sag = _floats(board_sag_mm, "--board-sag-mm", (2,)) or (0.0, 0.0)
        if max(abs(v) for v in sag) > MAX_BOARD_SAG_MM:
            raise OptionError(f"the sag must be at most {MAX_BOARD_SAG_MM:g} mm on each axis, "
                              f"got {board_sag_mm!r}", "--board-sag-mm")
        opt = SimOptions(seed=seed, n_boards=n_boards, n_scenes=n_scenes,
                         scene_depth_m=scene_depth_m, supersample=supersample, noise_dn=noise_dn,
                         blur_px=blur_px, exposure_ratio=exposure_ratio, vignetting=vignetting,
                         jpeg_quality=jpeg_quality, wide_model=wide_model,
                         strong_distortion=strong_distortion, scene_facade=scene_facade,
                         scene_pole=scene_pole, scene_lighting=scene_lighting, rig_seed=rig_seed,
                         wide_rotation_deg=tuple(wide_rotation_deg),
                         narrow_distortion=_floats(narrow_distortion, "--narrow-distortion",
                                                   (4, 5, 8, 12, 14)),
                         wide_tangential=_floats(wide_tangential, "--wide-tangential", (2,)) or (0.0, 0.0),
                         wide_thin_prism=_floats(wide_thin_prism, "--wide-thin-prism", (4,)) or (0.0,) * 4,
                         board_sag_mm=sag)
        total = 2 * (opt.n_boards + opt.n_scenes) + 2
        with lock_outputs([out_dir]) as locks, atomic_directory(out_dir, force=force, locks=locks) as tmp, \
                _progress() as bar:
            task = bar.add_task("rendering", total=total, item="rays")
            write_capture(tmp, opt, lambda rel: bar.update(task, advance=1, item=rel), name=name)
    except DualcamError as exc:
        _fail(exc)
    _out.print(f"wrote {out_dir} ({total - 2} images, rig.yaml, ground_truth.yaml)")


@app.command()
def inspect(
    capture: Annotated[Path, typer.Argument(help="Capture folder (see the layout in README.md).")],
) -> None:
    """Check a capture's layout and list what it holds."""
    from ..io.capture import describe, load_capture

    try:
        info = describe(load_capture(capture))
    except DualcamError as exc:
        _fail(exc)
    target = info["target"]
    _out.print(styled((info["name"], "bold"), f"  ({capture})"))
    _out.print("target: " + ", ".join(f"{k}={v}" for k, v in target.items()))
    table = Table("camera", "model", "image size", "board images")
    for cam, block in info["cameras"].items():
        size = block["image_size"]
        table.add_row(cam, block["model_hint"], f"{size[0]}x{size[1]}" if size else "-",
                      str(block["board_images"]))
    _out.print(table)
    _out.print(f"board pairs (same stem in both cameras): {info['board_pairs']}")
    _out.print(f"scene pairs: {info['scene_pairs']}")


@app.command()
def extract(
    narrow_video: Annotated[Path, typer.Argument(help="The narrow camera's recording.")],
    wide_video: Annotated[Path, typer.Argument(help="The wide camera's recording.")],
    out: Annotated[Path, typer.Option(help="Capture folder to write into (see the layout).")],
    kind: Annotated[str, typer.Option(help="boards (target views) or scene (pairs for SIFT).")
                    ] = "boards",
    rig: RigOption = None,
    pair_by: PairByOption = "index",
    offset_frames: OffsetFramesOption = 0,
    offset_ms: OffsetMsOption = 0.0,
    stride: StrideOption = 3,
    max_views: Annotated[int, typer.Option(help="Boards: at most this many views per camera.")] = 100,
    novelty: NoveltyOption = 0.2,
    max_blur_px: MaxBlurOption = 4.0,
    max_motion_px: MaxMotionOption = 2.0,
    max_scenes: Annotated[int, typer.Option(help="Scene: at most this many pairs.")] = 10,
    force: Annotated[bool, typer.Option("--force", help="Replace OUT's boards/ (or scene/) and "
                                                        "rig.yaml.")] = False,
) -> None:
    """Extract synchronised, selected frame pairs from two videos into a capture folder."""
    import json

    import cv2

    from ..calib.selection import BoardSelection, SceneSelection, select_board_frames, select_scene_frames
    from ..errors import CaptureError
    from ..io.capture import CAMERAS, RIG_FILE, folder_image_size, load_rig, rig_to_text
    from ..io.fileio import atomic_directory, atomic_write_bytes, atomic_write_files, lock_outputs
    from ..io.video import Pairing, check_streams, probe_video

    try:
        if kind not in ("boards", "scene"):
            raise CaptureError(f"--kind must be 'boards' or 'scene', not {kind!r}")
        pairing = Pairing(pair_by, offset_frames, offset_ms)
        board_sel = BoardSelection(stride=stride, max_blur_px=max_blur_px,
                                   max_motion_px=max_motion_px, novelty=novelty,
                                   max_views=max_views)
        scene_sel = SceneSelection(max_pairs=max_scenes)
        with lock_outputs([out / kind, out / f"extract_{kind}.json", out / RIG_FILE]) as locks:
            infos = probe_video(narrow_video), probe_video(wide_video)
            check_streams(*infos, pairing)  # before anything is written
            other = "scene" if kind == "boards" else "boards"
            for cam, info in zip(CAMERAS, infos, strict=True):  # one size per camera (the layout)
                held = folder_image_size(out / other / cam)
                if held is not None and held[0] != (info.width, info.height):
                    (w, h), example = held
                    raise CaptureError(f"frames are {info.width}x{info.height}, but {other}/{cam} of "
                                       f"{out} holds {w}x{h} images (e.g. {example.name}): all images "
                                       "of one camera must have one size", info.path)
            rig_path = rig if rig is not None else out / RIG_FILE
            if not rig_path.is_file():
                raise CaptureError("no rig.yaml: give --rig (the rig's name and target)", rig_path)
            rig_cfg = load_rig(rig_path)
            rig_text = rig_to_text(rig_cfg)
            existing = out / RIG_FILE
            if rig is not None and existing.is_file() and not force and \
                    load_rig(existing) != rig_cfg:
                raise OutputExistsError("a different rig.yaml is already there (use --force to "
                                        "replace it)", existing)
            with atomic_directory(out / kind, force=force, locks=locks) as tmp, _progress() as bar:
                task = bar.add_task(f"extract {kind}", total=infos[0].frames, item="")
                written = {"narrow": 0, "wide": 0}

                def write(cam: str, frame: int, image: object) -> None:
                    ok, buf = cv2.imencode(".png", image)
                    if not ok:
                        raise CaptureError(f"could not encode frame {frame}", narrow_video)
                    (tmp / cam).mkdir(exist_ok=True)
                    atomic_write_bytes(tmp / cam / f"{frame:06d}.png", buf.tobytes())
                    written[cam] += 1
                    bar.update(task, item=f"{written['narrow']} narrow, {written['wide']} wide kept")

                def seen(n: int) -> None:
                    bar.update(task, completed=n)

                if kind == "boards":
                    rep = select_board_frames(*infos, rig_cfg.target, write, pairing, board_sel, seen)
                else:
                    rep = select_scene_frames(*infos, write, pairing, scene_sel, seen)
                for cam in ("narrow", "wide"):
                    (tmp / cam).mkdir(exist_ok=True)
                if not any(rep.kept.values()):
                    raise CaptureError(f"no frame passed the {kind} selection "
                                       f"({json.dumps(rep.reasons)})", narrow_video)
            files = {out / f"extract_{kind}.json": json.dumps(rep.data(), indent=1)}
            if rig is not None or not existing.is_file():
                files[existing] = rig_text
            atomic_write_files(files, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    table = Table("camera", "views kept", "dropped (reason: frames)", "coverage")
    for cam in ("narrow", "wide"):
        dropped = ", ".join(f"{k}: {v}" for k, v in sorted(rep.reasons[cam].items())
                            if not k.startswith("kept"))
        cov = rep.coverage[cam]
        cov_text = (f"{cov['cells_covered']:.0%} of cells, corners "
                    f"{'covered' if cov['corners_covered'] else 'NOT covered'}"
                    if "cells_covered" in cov else f"{cov['slots_filled']} of {cov['slots']} slots")
        table.add_row(cam, str(len(rep.kept[cam])), dropped or "-", cov_text)
    _out.print(table)
    _out.print(f"read {rep.frames_read} frame pairs, looked at {rep.frames_processed}; "
               f"wrote {out / kind}")


@app.command()
def capture(
    narrow: Annotated[str, typer.Option(help="Narrow camera: device index or /dev/videoN, a video "
                                             "file, or a folder of images replayed in order.")],
    wide: Annotated[str, typer.Option(help="Wide camera: as --narrow.")],
    out: Annotated[Path, typer.Option(help="Capture folder to keep views in (resumed when it "
                                           "holds some).")],
    rig: RigOption = None,
    port: Annotated[int, typer.Option(help="Port of the page (0: any free one).")] = 8765,
    host: Annotated[str, typer.Option(help="Address to serve the page on (default the loopback; a "
                                           "tablet's network: this machine's address on it). The "
                                           "page's address carries a token either way.")
                    ] = "127.0.0.1",
    pair_by: PairByOption = "index",
    offset_frames: OffsetFramesOption = 0,
    offset_ms: OffsetMsOption = 0.0,
    fps: Annotated[float, typer.Option(help="Frame rate of image folders (frames per second).")
                   ] = 30.0,
    speed: Annotated[float, typer.Option(help="Replay recordings and folders at this multiple of "
                                              "their frame rate (0: as fast as they go).")] = 1.0,
    stride: StrideOption = 3,
    novelty: NoveltyOption = 0.2,
    max_blur_px: MaxBlurOption = 4.0,
    max_motion_px: MaxMotionOption = 2.0,
    max_seconds: Annotated[float | None, typer.Option(help="Stop after this many seconds.")] = None,
    max_views: Annotated[int | None, typer.Option(
        help="Stop once both cameras hold this many views (and keep no more).")] = None,
    mirror: Annotated[bool, typer.Option("--mirror", help="Mirror the previews, and say left and "
                                                          "right as the person holding the board, "
                                                          "facing the cameras, sees them.")] = False,
    outputs: Annotated[Path, typer.Option(help="Where the page's Calibrate writes "
                                               "(<outputs>/<rig>/<UTC time>/).")] = Path("outputs"),
    cache: Annotated[Path | None, typer.Option(help="Detection cache folder.")] = None,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Do not read or write the cache.")] = False,
    stay: Annotated[bool | None, typer.Option(
        "--stay/--no-stay", help="Keep the page up after the capture ends (default: only when a "
                                 "recording ends or a camera fails), until the page's Close, "
                                 "Ctrl-C or SIGTERM.")] = None,
) -> None:
    """Capture board views live, with a page saying what the rig still needs.

    Frames are kept by extract's rules and written into OUT/boards/ as they are kept; Ctrl-C,
    SIGTERM, --max-seconds, --max-views, the page's Stop or the end of a recording stop the run
    and leave a valid capture. The page's Calibrate runs calibrate on the capture so far.
    """
    from ..calib.selection import BoardSelection
    from ..io.video import Pairing, open_source
    from ..pipeline.capture_session import CaptureSession, SessionOptions
    from ..pipeline.hints import empty_corners
    from ..pipeline.live import CaptureOptions, LiveStatus

    def say(line: str) -> None:
        _err.print(line, soft_wrap=True)

    try:
        sel = BoardSelection(stride=stride, max_blur_px=max_blur_px, max_motion_px=max_motion_px,
                             novelty=novelty, **({"max_views": max_views} if max_views else {}))
        opt = CaptureOptions(pairing=Pairing(pair_by, offset_frames, offset_ms), selection=sel,
                             max_seconds=max_seconds, max_views=max_views, replay_speed=speed,
                             mirror=mirror)
        sopt = SessionOptions(port=port, host=host, outputs=outputs,
                              cache_dir=_cache_dir(cache, no_cache), stay=stay)
        src_n, src_w = open_source(narrow, fps), open_source(wide, fps)
        with CaptureSession(src_n, src_w, out, rig, opt, sopt, say) as session, _progress() as bar:
            task = bar.add_task("capture", total=None, item="")
            last_hint, warned = [""], []

            def served(url: str) -> None:
                bar.console.print(f"capture page: {url}  (Ctrl-C stops and keeps what was kept)",
                                  soft_wrap=True)

            def update(st: LiveStatus) -> None:
                d = st.data()
                cams = ", ".join(f"{c} {d['views'][c]} ({4 - len(empty_corners(cd['coverage']['grid']))}"
                                 "/4 corners)" for c, cd in d["cameras"].items())
                bar.update(task, completed=d["frames_read"], item=f"{cams}, {d['shared_instants']} shared")
                if d["hint"]["text"] != last_hint[0] and d["running"]:
                    last_hint[0] = d["hint"]["text"]
                    bar.console.print(f"hint: {last_hint[0]}")
                slow = d["realtime_x"]
                if speed > 0 and slow is not None and slow < 0.9 * speed and d["elapsed_s"] > 5 \
                        and not warned:
                    warned.append(1)  # once: a machine too slow for the recording's own rate
                    _warn(f"the replay runs at {slow:.2f}x the recording's time (asked: {speed:g}x): this "
                          "machine looks at fewer pairs than a live camera would give")

            done = session.run(update, served)
    except DualcamError as exc:
        _fail(exc)
    except KeyboardInterrupt:  # before the capture began, or while waiting for a calibration
        _err.print("interrupted: the views kept so far stay in the capture")
        raise typer.Exit(130) from None
    result = done.capture
    rep = result.report
    table = Table("camera", "views", "of which resumed", "corners covered")
    for cam in ("narrow", "wide"):
        table.add_row(cam, str(rep["views"][cam]), str(rep["resumed_views"][cam]),
                      "yes" if rep["coverage"][cam]["corners_covered"] else "NO")
    _out.print(table)
    _out.print(f"{result.stop_reason}; {rep['shared_instants']} shared instants; wrote {out}")
    if rep["still_needed"]:
        _out.print("still needed: " + "; ".join(rep["still_needed"]), soft_wrap=True)
    if result.error:
        print_error(result.error)
        raise typer.Exit(2)
    if result.stop_reason.startswith("interrupted"):
        raise typer.Exit(130)
    if result.stop_reason.startswith("terminated"):
        raise typer.Exit(143)
