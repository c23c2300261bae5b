"""Fixtures shared across the test files."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from sim_controller import PoweredController

from harvestd.config import Config


@pytest.fixture
def controller() -> Iterator[PoweredController]:
    """The simulated controller in a thread, powered up and running, the arm at the configured home."""
    c = PoweredController(np.radians(Config().arm.home_deg))
    yield c
    c.close()
