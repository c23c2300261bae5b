"""Errors a user can cause. The CLI prints their message in one line and exits 2."""


class HarvestdError(Exception):
    """A problem with the user's input or set-up, reported without a traceback."""


class ConfigError(HarvestdError):
    """The configuration file is unreadable or a key is wrong."""


class SceneError(HarvestdError):
    """A scene file is unreadable or malformed."""


class ControllerError(HarvestdError):
    """The arm controller is unreachable at start-up (after bounded retries) or refuses to power up and home."""


class CalibrationError(HarvestdError):
    """A calibration that cannot give a trustworthy answer: the board not seen, too few poses, degenerate
    rotations, poses that disagree, or no poses to drive the arm through."""
