"""`harvestd calibrate --sim`: the simulated controller over TCP (its own process), the simulated D415 through the
camera factory, the extrinsics recovered from the board the simulated arm holds.

The simulated camera and board are put off their configured poses (`sim.camera_*`, `sim.board_*`: centimetres
and degrees, as a camera is never mounted exactly where the configuration says), so a result near the truth
is measured, not the configuration handed back; the error is computed here from the printed extrinsics and
the truth set here, and must agree with the command's own. Views that cannot give an answer (no board, too
few poses with the board seen, degenerate rotations) and an output that cannot be written are one line on
standard error and exit 2, and leave no fragment.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from harvestd.cli import main
from harvestd.config import Config, load_config

QUICK = "[arm]\nhome_speed = 3.0\nhome_acceleration = 10.0\n"
CAMERA_XYZ, CAMERA_QUAT = [0.32, 0.13, 0.37], [0.171311, 0.727297, -0.646798, -0.152788]  # 35 mm, 3.4 deg off
OFF = f"""[sim]
camera_xyz = {CAMERA_XYZ}
camera_quat_xyzw = {CAMERA_QUAT}
board_xyz = [-0.095, -0.205, 0.27]
board_quat_xyzw = [0.019995, -0.009998, 0.0, 0.99975]
"""
ON_ARM_XYZ, ON_ARM_QUAT = [0.015, -0.085, 0.065], [0.019995, -0.009998, 0.0, 0.99975]
ON_ARM = f"""[calibration]
setup = "eye_in_hand"
poses = 12
[sim]
camera_xyz = {ON_ARM_XYZ}
camera_quat_xyzw = {ON_ARM_QUAT}
board_xyz = [0.25, 0.18, 0.005]
board_quat_xyzw = [0.99975, 0.019995, -0.009998, 0.0]
"""


def calibrate(tmp_path: Path, text: str, *args: str, arm: str = "") -> tuple[int, Path]:
    """`harvestd calibrate` in this process with `text` after the quick arm (and `arm` lines in its table)."""
    config, output = tmp_path / "config.toml", tmp_path / "camera-calibration.toml"
    config.write_text(QUICK + arm + text)
    return main(["calibrate", "--config", str(config), "-o", str(output), *args]), output


def error_against(report: dict, key: str, xyz: list[float], quat: list[float]) -> tuple[float, float]:
    found = report["camera"]
    mm = np.linalg.norm(np.subtract(found[f"{key}_xyz"], xyz)) * 1e3
    turn = Rotation.from_quat(quat).inv() * Rotation.from_quat(found[f"{key}_quat_xyzw"])
    return float(mm), math.degrees(turn.magnitude())


@pytest.mark.parametrize(
    ("text", "key", "xyz", "quat", "configured"),
    [
        (OFF, "base_from_camera", CAMERA_XYZ, CAMERA_QUAT, Config().camera.base_from_camera_xyz),
        (ON_ARM, "flange_from_camera", ON_ARM_XYZ, ON_ARM_QUAT, Config().camera.flange_from_camera_xyz),
    ],
    ids=["eye_to_hand", "eye_in_hand"],
)
def test_sim_recovers_the_simulated_extrinsics(tmp_path, capsys, text, key, xyz, quat, configured):
    status, output = calibrate(tmp_path, text, "--sim", "--json")
    out, err = capsys.readouterr()
    assert status == 0, err
    lines = out.splitlines()
    assert len(lines) == 1  # one JSON object, the progress on stderr
    report = json.loads(lines[0])
    mm, deg = error_against(report, key, xyz, quat)
    assert mm < 2.0 and deg < 0.2
    assert report["translation_error_mm"] == pytest.approx(mm, abs=1e-2)
    assert report["rotation_error_deg"] == pytest.approx(deg, abs=1e-3)
    assert np.linalg.norm(np.subtract(configured, xyz)) > 0.02  # the configuration alone was well off
    assert report["views"] >= 12 and len(report["residuals"]) == report["views"]
    assert all(r["reprojection_px"] < 1.0 for r in report["residuals"])
    assert re.search(r"^pose 1/\d+: \d+ corners, board 0\.\d+ m away$", err, re.M)
    fragment = load_config(output).camera  # the fragment is a configuration: it loads, with the result in it
    assert list(getattr(fragment, f"{key}_xyz")) == report["camera"][f"{key}_xyz"]
    assert list(getattr(fragment, f"{key}_quat_xyzw")) == report["camera"][f"{key}_quat_xyzw"]


def test_the_text_report_has_a_line_per_pose_and_the_result(tmp_path, capsys):
    status, output = calibrate(tmp_path, "[calibration]\nposes = 4\nmin_poses = 4\n", "--sim")
    out = capsys.readouterr().out
    assert status == 0
    table = out[out.index("  pose corners residual mm") :].splitlines()
    assert [int(line.split()[0]) for line in table[1:5]] == [1, 2, 3, 4]
    assert re.search(r"^eye_to_hand: base_from_camera_xyz = \[.*\], base_from_camera_quat_xyzw = \[.*\]$", out, re.M)
    assert f"written to {output}" in out
    assert "[camera]\nbase_from_camera_xyz = [" in output.read_text()


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.endswith("\n") and err.count("\n") == 1, err
    return err.rstrip("\n")


def test_no_board_in_the_cell_is_one_line_and_exit_2(tmp_path, capsys):
    # The simulated cell without the board that --sim mounts: the views never find it.
    text = '[camera]\ndriver = "sim"\n[calibration]\nposes = 5\nmin_poses = 3\n'
    status, output = calibrate(tmp_path, text, arm='driver = "sim"\n')
    assert status == 2
    line = one_error_line(capsys)
    assert line.startswith("board not seen in any of the 3 poses driven to: is it mounted as calibration.setup")
    assert line.endswith("(the last pose: board not seen (0 corners, 0 markers; calibration.min_corners = 8))")
    assert not output.exists() and list(tmp_path.iterdir()) == [tmp_path / "config.toml"]


def test_too_few_poses_with_the_board_seen_is_one_line_and_exit_2(tmp_path, capsys):
    # The camera turned off its configured pose: the views aimed at the image's edges lose corners.
    text = "[calibration]\nspread = 1.0\nposes = 8\nmin_poses = 6\nmin_corners = 24\n"
    text += f"[sim]\ncamera_xyz = [0.3, 0.15, 0.35]\ncamera_quat_xyzw = {CAMERA_QUAT}\n"
    status, output = calibrate(tmp_path, text, "--sim")
    assert status == 2
    line = one_error_line(capsys)
    assert re.fullmatch(
        r"too few poses: the board was seen in \d of the \d poses driven to, 6 needed \(calibration\.min_poses\)", line
    )
    assert not output.exists()


def test_degenerate_rotations_are_one_line_and_exit_2(tmp_path, capsys):
    # Every view square on to the camera at the image centre: the board only moves along the line of sight.
    status, output = calibrate(
        tmp_path, "[calibration]\ntilt_deg = 0.0\nspread = 0.0\nposes = 5\nmin_poses = 5\n", "--sim"
    )
    assert status == 2
    assert one_error_line(capsys).startswith("degenerate rotations: the poses turn the board 0.0 deg (RMS) about")
    assert not output.exists()


def test_an_output_that_cannot_be_written_is_one_line_before_the_arm_moves(tmp_path, capsys):
    target = tmp_path / "missing" / "camera.toml"
    assert main(["calibrate", "--sim", "-o", str(target)]) == 2
    out, err = capsys.readouterr()
    assert err == f"{target}: cannot write: No such file or directory\n"
    assert out == ""  # nothing started: no controller line
