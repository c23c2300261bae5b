"""What no planner can beat on a pick: the time-optimal motions between the stops every pick makes.

`cycle_floor`: from the trajectory's start at rest to its cut configuration, the cut dwell, on to its
last sample, each motion time-optimal within the limits and blind to the stems.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from harvestd.control.limiter import JointLimits
from harvestd.control.time_parameterization import minimum_duration


def cycle_floor(q: ArrayLike, phase: Sequence[str], limits: JointLimits, cut_dwell_s: float) -> float:
    """The shortest trajectory through this one's stops (s): from its start at rest to its cut configuration,
    the dwell, on to its last sample, each motion time-optimal within `limits` and blind to the stems.
    NaN without a cut."""
    qs = np.asarray(q, dtype=float).reshape(-1, 6)
    cut = np.flatnonzero(np.asarray(phase) == "cut")
    if not cut.size:
        return math.nan
    at_cut = qs[cut[-1]]
    return minimum_duration(qs[0], at_cut, limits) + cut_dwell_s + minimum_duration(at_cut, qs[-1], limits)
