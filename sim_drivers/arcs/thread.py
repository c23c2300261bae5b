"""The simulated controller in its own thread and event loop.

The daemon hosts the simulator in-process with `--sim`; a thread of its own keeps the controller's
cycle and replies independent of how busy the daemon's event loop is, as a real controller would be.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from sim_drivers.arcs.robot import RobotSnapshot
from sim_drivers.arcs.server import SimArcsServer

T = TypeVar("T")
START_TIMEOUT_S = 10.0


class SimArcsThread:
    """`SimArcsServer(*args, **kwargs)` running in a daemon thread; `start()` returns `(host, port)`.

    `on_tool_output` is called in the simulator's thread; `state()` and `servo_log()` read the model on
    that thread's loop, so they are safe to call from any other.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._server = SimArcsServer(*args, **kwargs)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None

    def start(self) -> tuple[str, int]:
        if self._thread is not None:
            raise RuntimeError("the simulated controller is already running")
        started: Future[int] = Future()
        self._thread = threading.Thread(target=self._run, args=(started,), name="sim-arcs", daemon=True)
        self._thread.start()
        try:
            port = started.result(timeout=START_TIMEOUT_S)
        except BaseException:
            self.stop()
            raise
        return self._server.host, port

    def stop(self) -> None:
        if self._thread is None:
            return
        if self._loop is not None and self._stopped is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join()
        self._thread = self._loop = self._stopped = None

    def state(self) -> RobotSnapshot:
        return self._call(self._server.state)

    def servo_log(self, start: int = 0) -> tuple[int, NDArray[np.float64]]:
        return self._call(lambda: self._server.servo_log(start))

    def _call(self, function: Callable[[], T]) -> T:
        """Run `function` on the server's loop (the model is not shared across threads)."""
        if self._loop is None:
            raise RuntimeError("the simulated controller is not running")

        async def call() -> T:
            return function()

        return asyncio.run_coroutine_threadsafe(call(), self._loop).result(timeout=START_TIMEOUT_S)

    def _run(self, started: Future[int]) -> None:
        asyncio.run(self._main(started))

    async def _main(self, started: Future[int]) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        try:
            port = await self._server.start()
        except OSError as exc:
            started.set_exception(exc)
            return
        started.set_result(port)
        try:
            await self._stopped.wait()
        finally:
            await self._server.stop()
