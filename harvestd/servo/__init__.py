"""The 125 Hz servo stream: its own process, a real-time thread, and a pure core that decides each tick.

Import from the modules (`messages`, `trajectory`, `core`, `loop`, `process`, ...): the worker imports the
stream check alone, without the loop or the process. `docs/servo.md` says how the parts fit.
"""
