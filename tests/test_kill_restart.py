"""`kill -9` in the middle of a harvest, then a restart with the same configuration (what systemd does).

`harvestd run --sim --record X.mcap` runs in a subprocess on fixed ports (the simulated controller's and
zenoh's, as a service's configuration fixes them) until its first truss has ended and the next one is on
its way; then SIGKILL, which nothing in the daemon can catch. The recording must read back up to its last
complete chunk (no footer, no summary: it was never closed), reaching to within a chunk's age of the kill,
with the first truss's line in it. The restart with the same configuration must come up clean (the ports
free again, homed, harvesting, exit 0) and must not overwrite the killed run's recording, the only record
of it. systemd restarts a unit killed by a signal (`Restart=on-failure`, checked in test_systemd).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from harvestd.config import RecordConfig

SEED = 8
RUN_TIMEOUT_S = 240.0  # upper bounds on this loaded machine, never timing assertions
CHUNK_AGE_S = RecordConfig().max_chunk_age_s
ORPHAN_WAIT_S = 10.0  # the worker process must not outlive a killed daemon (it would hold the camera)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def harvestd(config: Path, recording: Path, *more: str) -> subprocess.Popen[str]:
    command = [sys.executable, "-m", "harvestd", "run", "--sim", "--seed", str(SEED), "--record", str(recording)]
    return subprocess.Popen(
        [*command, "--config", str(config), *more], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def read_until(process: subprocess.Popen[str], done: str, lines: list[str]) -> None:
    assert process.stdout is not None
    deadline = time.monotonic() + RUN_TIMEOUT_S
    for line in process.stdout:
        lines.append(line.rstrip("\n"))
        if line.startswith(done):
            return
        assert time.monotonic() < deadline, f"no {done!r} within {RUN_TIMEOUT_S} s: {lines}"
    raise AssertionError(
        f"the daemon ended before {done!r}: {lines}\n{process.stderr.read() if process.stderr else ''}"
    )


def children(pid: int) -> list[int]:
    return [int(c) for task in Path(f"/proc/{pid}/task").iterdir() for c in (task / "children").read_text().split()]


def wait_gone(pids: list[int], timeout: float) -> list[int]:
    """The processes of `pids` still alive after `timeout`, killed then (a test must not leave them behind)."""
    deadline = time.monotonic() + timeout
    alive = pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [pid for pid in alive if Path(f"/proc/{pid}").exists() and _state(pid) != "Z"]
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    return alive


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return "Z"


def recovered(path: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Every message of the complete chunks of an unclosed recording: topic -> [(log time ns, message)]."""
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with path.open("rb") as stream:
        try:
            for _, channel, message in NonSeekingReader(stream).iter_messages(log_time_order=False):
                messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        except McapError:
            pass  # the tail after the last complete chunk
    return messages


@pytest.fixture(scope="module")
def killed_and_restarted(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("kill_restart")
    config = tmp / "config.toml"
    config.write_text(
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[sim]\nport = {free_port()}\n'
        "[servo]\nreply_timeout_s = 0.25\nmax_missed_replies = 4\n"  # the VM's stalls (as in test_run_sim)
        "[record]\nchunk_size = 268435456\n"  # chunks too large to fill: only their age closes them
    )
    recording = tmp / "harvest.mcap"
    first, lines = harvestd(config, recording), []
    try:
        read_until(first, "truss 1:", lines)
        time.sleep(CHUNK_AGE_S + 1.0)  # the next truss's cycle under way; the chunk with the line closed by age
        workers = children(first.pid)
        killed_at = time.time_ns()
        os.kill(first.pid, signal.SIGKILL)
        assert first.wait(30) == -signal.SIGKILL
        orphans = wait_gone(workers, ORPHAN_WAIT_S)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    killed_files = set(tmp.glob("*.mcap"))

    second, restart_lines = harvestd(config, recording, "--bunches", "1"), []
    try:
        read_until(second, "summary:", restart_lines)
        returncode = second.wait(60)
        stderr = second.stderr.read() if second.stderr else ""
    finally:
        if second.poll() is None:
            second.kill()
            second.wait()
    return {
        "tmp": tmp,
        "lines": lines,
        "killed_at_ns": killed_at,
        "killed_files": killed_files,
        "workers": workers,
        "orphans": orphans,
        "recording": recording,
        "restart_lines": restart_lines,
        "returncode": returncode,
        "stderr": stderr,
    }


def test_the_killed_recording_reads_back_up_to_its_last_chunk(killed_and_restarted):
    kept = set(killed_and_restarted["tmp"].glob("harvest.*.mcap"))
    assert len(kept) == 1, "the killed run's recording was not kept beside the new one"
    path = kept.pop()
    with path.open("rb") as stream, pytest.raises(McapError):
        make_reader(stream).get_summary()  # never closed: no summary
    messages = recovered(path)
    states = messages["/joint_states"]
    assert len(states) > 125 * 5
    times = [t for t, _ in states]
    assert times == sorted(times)
    lag_s = (killed_and_restarted["killed_at_ns"] - times[-1]) / 1e9
    assert 0 <= lag_s <= CHUNK_AGE_S + 2.0, f"the recording ends {lag_s:.1f} s before the kill"
    events = [m["message"] for _, m in messages["/events"]]
    assert any(event.startswith("truss 1: ") for event in events), events


def test_the_worker_process_does_not_outlive_the_killed_daemon(killed_and_restarted):
    assert killed_and_restarted["workers"], "no worker process seen"
    assert killed_and_restarted["orphans"] == []


def test_the_restart_comes_up_clean_and_harvests(killed_and_restarted):
    lines = killed_and_restarted["restart_lines"]
    assert killed_and_restarted["returncode"] == 0, killed_and_restarted["stderr"]
    assert any(line.startswith("ready: ") for line in lines), lines
    assert any(line.startswith("truss 1:") for line in lines), lines
    assert "Traceback" not in killed_and_restarted["stderr"]
    with killed_and_restarted["recording"].open("rb") as stream:
        assert make_reader(stream).get_summary() is not None  # the new run's recording, closed
