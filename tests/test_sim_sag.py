"""The renderer's sagging board (issue 26): images drawn on the curved surface, truth that says so."""

from __future__ import annotations

import numpy as np
import pytest
from test_simulate import _detect

from dualcam_calib.errors import DualcamError, SchemaError
from dualcam_calib.sim.render import (
    DEFAULT_TARGET,
    BoardSag,
    SimOptions,
    _render_plane,
    _sample_plane,
    board_poses,
    board_texture,
    load_ground_truth,
    make_rig,
    ray_grid,
    render_capture,
    true_board_points,
    truth_board_sag_mm,
)

SEED = 7
SAG_MM = (1.5, 0.8)  # the strong case: 2.3 mm at the centre
# a quarter of the pixels of the real rig: the test renders in seconds
RIG = make_rig(SEED, width=960, height=540)


def _capture(**changes: object) -> dict:
    opt = SimOptions(seed=SEED, n_boards=6, n_scenes=0, supersample=1, **changes)  # type: ignore[arg-type]
    return dict(render_capture(opt, rig=RIG))


@pytest.fixture(scope="module")
def sagging() -> dict:
    return _capture(board_sag_mm=SAG_MM)


@pytest.fixture(scope="module")
def flat() -> dict:
    return _capture()


def _errors(capture: dict, camera: str, board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per detected corner: distance to the projection of ``board`` (N, 3), and the distance
    between that projection and the flat board's (what the sag moves)."""
    rig, truth = load_ground_truth(capture["ground_truth.yaml"])
    plane = DEFAULT_TARGET.corner_points_m()
    err, moved = [], []
    for stem, entry in truth["boards"].items():
        corners, ids = _detect(capture[f"boards/{camera}/{stem}.jpg"])
        if ids.size < 6:
            continue
        pose = entry[f"{camera}_from_board"]
        R, t = np.array(pose["R"]), np.array(pose["t_m"])
        cam = rig.camera(camera)
        px = cam.project(board[ids] @ R.T + t)
        err.append(np.linalg.norm(corners - px, axis=1))
        moved.append(np.linalg.norm(px - cam.project(plane[ids] @ R.T + t), axis=1))
    assert len(err) >= 3, f"{camera}: only {len(err)} boards detected"
    return np.concatenate(err), np.concatenate(moved)


@pytest.mark.parametrize("camera", ["narrow", "wide"])
def test_corners_sit_on_the_curved_board(sagging: dict, flat: dict, camera: str) -> None:
    """Detected corners agree with the curved board's projections as well as a flat render's
    agree with the plane's, and not with the plane: the images really are drawn on the surface."""
    _, truth = load_ground_truth(sagging["ground_truth.yaml"])
    assert truth_board_sag_mm(truth) == SAG_MM
    curved = true_board_points(DEFAULT_TARGET, truth_board_sag_mm(truth))
    err, moved = _errors(sagging, camera, curved)
    flat_err, _ = _errors(flat, camera, true_board_points(DEFAULT_TARGET))
    err_vs_plane, _ = _errors(sagging, camera, DEFAULT_TARGET.corner_points_m())
    assert np.median(err) < 1.3 * np.median(flat_err) + 0.01, (np.median(err), np.median(flat_err))
    assert np.percentile(err, 90) < 1.3 * np.percentile(flat_err, 90) + 0.02
    # the sag moves the projections by a measurable amount, and the images follow it
    assert np.median(moved) > 0.3, np.median(moved)
    assert np.median(err_vs_plane) > 0.5 * np.median(moved) > 3 * np.median(err)


def test_true_points_are_the_two_parabolas() -> None:
    W, H = DEFAULT_TARGET.size_m
    pts = true_board_points(DEFAULT_TARGET, SAG_MM)
    np.testing.assert_array_equal(pts[:, :2], DEFAULT_TARGET.corner_points_m()[:, :2])
    u, v = 2 * pts[:, 0] / W - 1, 2 * pts[:, 1] / H - 1
    np.testing.assert_allclose(pts[:, 2], 1.5e-3 * (1 - u**2) + 0.8e-3 * (1 - v**2), rtol=0, atol=1e-18)
    sag = BoardSag((W, H), SAG_MM)
    # each parabola vanishes on its own two edges (the surface at the corners), the sum at the
    # centre; flat beyond the board
    z = sag.points(np.array([[0.0, H / 2], [W, H / 2], [W / 2, 0.0], [W / 2, H], [0.0, 0.0], [W, H],
                             [-0.05, -0.05], [W + 0.1, H + 0.2], [-0.3, H / 2]]))[:, 2]
    np.testing.assert_allclose(z, [0.8e-3, 0.8e-3, 1.5e-3, 1.5e-3, 0, 0, 0, 0, 0.8e-3], rtol=0, atol=1e-18)
    assert sag.height_m(np.array(W / 2), np.array(H / 2)) == pytest.approx(2.3e-3, abs=1e-15)
    assert true_board_points(DEFAULT_TARGET).tolist() == DEFAULT_TARGET.corner_points_m().tolist()


@pytest.mark.parametrize("sag_mm", [SAG_MM, (1.5, -0.8), (-20.0, 30.0)])
def test_ray_surface_intersection_converges(sag_mm: tuple[float, float]) -> None:
    """Every ray of both cameras through a grid of their images meets the surface to < 1e-12 m,
    from the board's centre over its clamped edges to the flat margin beyond."""
    sag = BoardSag(DEFAULT_TARGET.size_m, sag_mm)
    W, H = DEFAULT_TARGET.size_m
    checked = 0
    for _aim, pose_n in board_poses(RIG, DEFAULT_TARGET, 6, np.random.default_rng(SEED)):
        for camera in ("narrow", "wide"):
            cam = RIG.camera(camera)
            R, t = pose_n if camera == "narrow" else RIG.wide_from_narrow(pose_n)
            gx, gy = np.meshgrid(np.linspace(0, cam.width - 1, 97), np.linspace(0, cam.height - 1, 55))
            d = cam.unproject(np.stack([gx.ravel(), gy.ravel()], 1)) @ R  # board frame
            o = -R.T @ t
            lam = -o[2] / d[:, 2]
            p0 = o + lam[:, None] * d
            # the board and 10 cm around it
            on = (lam > 0) & np.all(np.abs(p0[:, :2] - [W / 2, H / 2]) < [W / 2 + 0.1, H / 2 + 0.1], axis=1)
            mu = sag.ray_offset(p0[on, 0], p0[on, 1], d[on, 0], d[on, 1], d[on, 2])
            P = p0[on] + mu[:, None] * d[on]
            residual = np.abs(P[:, 2] - sag.height_m(P[:, 0], P[:, 1]))
            assert residual.max() < 1e-12, (camera, residual.max())
            # the renderer's float32 version lands on the same point to a nanometre-ish
            f = np.float32
            mu32 = sag.ray_offset(*(a.astype(f) for a in (p0[on, 0], p0[on, 1], d[on, 0], d[on, 1],
                                                          d[on, 2])))
            assert mu32.dtype == f and np.abs(mu32 - mu).max() < 1e-7
            checked += int(on.sum())
            assert np.abs(mu).max() > 0.5 * (abs(sag_mm[0]) + abs(sag_mm[1])) * 1e-3 / 2
    assert checked > 10_000


def test_a_flat_board_renders_the_images_of_before(flat: dict) -> None:
    """(0, 0) explicitly is the default, and the surface path with no sag gives the plane's
    images bit for bit (the default never takes it)."""
    assert SimOptions(board_sag_mm=(0.0, 0.0)) == SimOptions()
    explicit = _capture(board_sag_mm=(0.0, 0.0))
    assert explicit.keys() == flat.keys()
    for rel in flat:
        if rel.endswith(".jpg"):
            assert np.array_equal(explicit[rel], flat[rel]), rel
    grid = ray_grid(RIG.wide, 1)
    tex = board_texture(DEFAULT_TARGET)
    R, t = RIG.wide_from_narrow(board_poses(RIG, DEFAULT_TARGET, 1, np.random.default_rng(1))[0][1])
    bg = np.full((2, 2), 0.4, np.float32)
    plane = _render_plane(grid, (R.T, -R.T @ t), tex.sample, bg, tex.extent_m)
    zero = _render_plane(grid, (R.T, -R.T @ t), tex.sample, bg, tex.extent_m,
                         BoardSag(DEFAULT_TARGET.size_m, (0.0, 0.0)))
    assert np.array_equal(plane, zero)
    bent = _render_plane(grid, (R.T, -R.T @ t), tex.sample, bg, tex.extent_m,
                         BoardSag(DEFAULT_TARGET.size_m, SAG_MM))
    assert np.abs(bent - plane).max() > 0.1  # and a sag changes them
    # the depth along the ray grows by the offset onto a sag away from the camera
    _, lam_plane = _sample_plane(grid, (R.T, -R.T @ t), tex.sample, tex.extent_m, with_depth=True)
    _, lam_bent = _sample_plane(grid, (R.T, -R.T @ t), tex.sample, tex.extent_m, with_depth=True,
                                sag=BoardSag(DEFAULT_TARGET.size_m, SAG_MM))
    hit = np.isfinite(lam_plane)
    assert np.all(lam_bent[hit] >= lam_plane[hit]) and (lam_bent[hit] - lam_plane[hit]).max() > 2e-3


def test_ground_truth_holds_the_sag_and_old_files_read_flat(sagging: dict, flat: dict) -> None:
    truth = sagging["ground_truth.yaml"]
    assert truth["board_sag_mm"] == list(SAG_MM) and truth["options"]["board_sag_mm"] == list(SAG_MM)
    assert flat["ground_truth.yaml"]["board_sag_mm"] == [0.0, 0.0]
    old = {k: v for k, v in flat["ground_truth.yaml"].items() if k != "board_sag_mm"}
    load_ground_truth(old)
    assert truth_board_sag_mm(old) == (0.0, 0.0)
    for bad in ([1.0], [1.0, float("nan")], "1,2", [True, 0.0]):
        with pytest.raises(SchemaError, match="board_sag_mm"):
            truth_board_sag_mm({**old, "board_sag_mm": bad})


@pytest.mark.parametrize("value", [(1.0,), (1.0, 2.0, 3.0), (float("nan"), 0.0), (0.0, float("inf")),
                                   (51.0, 0.0), (0.0, -60.0), [1.0, 2.0], (True, 0.0)])
def test_bad_sags_are_refused(value: object) -> None:
    with pytest.raises(DualcamError, match="board_sag_mm"):
        SimOptions(board_sag_mm=value)  # type: ignore[arg-type]


def test_simulate_command_takes_the_sag(tmp_path) -> None:
    """``simulate --board-sag-mm X,Y`` reaches the options and the ground truth (no images: the
    rendering is the tests' above)."""
    import yaml
    from typer.testing import CliRunner

    from dualcam_calib.cli import app

    out = tmp_path / "cap"
    result = CliRunner().invoke(app, ["simulate", str(out), "--n-boards", "0", "--n-scenes", "0",
                                      "--board-sag-mm=-1.5,0.8"])
    assert result.exit_code == 0, result.output
    truth = yaml.safe_load((out / "ground_truth.yaml").read_text())
    assert truth["board_sag_mm"] == [-1.5, 0.8] and truth_board_sag_mm(truth) == (-1.5, 0.8)
