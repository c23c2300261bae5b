"""The result of a calibration as a configuration fragment: the camera's keys under `[camera]`, said in comments.

The file is a harvestd configuration of its own (`--config FILE` loads it, every other key at its default);
on a harvester its `[camera]` keys go into the configuration in use. It is written to a temporary file beside
the target, opened before the arm moves (an output that cannot be written is found then), and moved into
place once complete, so a failed calibration leaves the previous fragment as it was.
"""

from __future__ import annotations

import datetime
import os
import statistics
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from harvestd.calibration.hand_eye import HandEyeResult
from harvestd.calibration.setup import BOARD_KEY, CAMERA_KEY, to_xyz_quat
from harvestd.config import Config
from harvestd.errors import HarvestdError

READABLE = 0o644  # a configuration file, as an editor would save it (mkstemp makes it 0o600)
SETUPS = {
    "eye_to_hand": "the camera fixed on the cart, the ChArUco board in the gripper",
    "eye_in_hand": "the camera on the arm, the ChArUco board fixed in the cell",
}


def camera_keys(result: HandEyeResult, config: Config) -> dict[str, list[float]]:
    """The `[camera]` keys of the result, e.g. `base_from_camera_xyz` and `base_from_camera_quat_xyzw`."""
    key = CAMERA_KEY[result.mounts.setup]
    return _keys(key, *to_xyz_quat(result.mounts.camera, getattr(config.camera, f"{key}_quat_xyzw")))


def board_keys(result: HandEyeResult, config: Config) -> dict[str, list[float]]:
    """The board's mount as measured, in the `calibration.board_in_*` keys."""
    key = BOARD_KEY[result.mounts.setup]
    return _keys(key, *to_xyz_quat(result.mounts.board, getattr(config.calibration, f"{key}_quat_xyzw")))


def fragment_text(result: HandEyeResult, poses: int, config: Config) -> str:
    residuals = result.residuals
    mm, deg, px = ([getattr(r, k) for r in residuals] for k in ("translation_mm", "rotation_deg", "reprojection_px"))
    lines = [
        f"# harvestd calibrate, {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}: the camera's "
        f"extrinsics, {result.mounts.setup} ({SETUPS[result.mounts.setup]})",
        f"# from {len(residuals)} of {poses} poses; residuals: median {statistics.median(mm):.2f} mm, "
        f"{statistics.median(deg):.3f} deg, {statistics.median(px):.2f} px; largest {max(mm):.2f} mm, "
        f"{max(deg):.3f} deg, {max(px):.2f} px",
        "# the board as measured in its mount: "
        + ", ".join(f"calibration.{k} = {_list(v)}" for k, v in board_keys(result, config).items()),
        "# A configuration of its own (--config FILE); on a harvester, put these keys in its [camera] table.",
        "[camera]",
        *(f"{k} = {_list(v)}" for k, v in camera_keys(result, config).items()),
    ]
    return "\n".join(lines) + "\n"


class FragmentFile:
    """The output, held open as a temporary file beside it until `commit` moves it into place."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            handle, name = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
            os.fchmod(handle, READABLE)
        except OSError as exc:
            raise HarvestdError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        self._temporary = Path(name)
        self._file: IO[str] = os.fdopen(handle, "w", encoding="utf-8")

    def commit(self, text: str) -> None:
        try:
            with self._file:
                self._file.write(text)
            os.replace(self._temporary, self.path)
        except OSError as exc:
            self.discard()
            raise HarvestdError(f"{self.path}: cannot write: {exc.strerror or exc}") from None

    def discard(self) -> None:
        self._file.close()
        self._temporary.unlink(missing_ok=True)


def _keys(prefix: str, xyz: Sequence[float], quat: Sequence[float]) -> dict[str, list[float]]:
    return {f"{prefix}_xyz": [round(v, 6) for v in xyz], f"{prefix}_quat_xyzw": [round(v, 7) for v in quat]}


def _list(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(v) for v in values) + "]"
