"""The `Sim.*` fault injection and inspection methods of the simulated controller, over raw sockets."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from sim_arcs_client import RawClient, running, start_server, steady

from harvestd.drivers.json_stream import JsonParseError
from sim_drivers.arcs.faults import HUGE_BYTES


@pytest.fixture
async def server():
    server = await start_server()
    yield server
    await server.stop()


@pytest.fixture
async def client(server):
    client = await RawClient.connect(server.port)
    yield client
    await client.close()


def batch_of(method: str, params: list, ids: range) -> bytes:
    return b"".join(
        json.dumps({"jsonrpc": "2.0", "id": i, "method": method, "params": params}, separators=(",", ":")).encode()
        for i in ids
    )


async def test_close_connections_answers_then_closes_every_client(server, client):
    other = await RawClient.connect(server.port)
    assert await client.call("Sim.closeConnections") == 0
    assert await client.closed_by_server()
    assert await other.closed_by_server()
    fresh = await RawClient.connect(server.port)  # the controller itself stays up
    assert await fresh.call("getRobotNames") == ["rob1"]
    assert server.state().counters["connections_open"] == 1
    await fresh.close()


async def test_reply_delay_holds_replies_but_not_their_effect(server, client):
    assert await client.call("Sim.setReplyDelay", -1.0) == -5
    assert await client.call("Sim.setReplyDelay", 0.4) == 0  # its own reply is not delayed
    await client.send("rob1.RobotManage.poweron")
    with pytest.raises(TimeoutError):
        await client.recv(timeout=0.15)
    assert server.state().mode in ("PowerOn", "Idle")  # the request has acted already
    assert (await client.recv())["result"] == 0
    assert await client.call("Sim.setReplyDelay", 0.0) == 0
    assert server.faults.delay_s == 0.0
    assert await client.call("getRobotNames") == ["rob1"]


async def test_stall_freezes_reading_and_answering_but_not_motion(server, client):
    await running(client)
    assert await client.call("rob1.MotionControl.moveJoint", [1.0, 0, 0, 0, 0, 0], 8.0, 1.0, 0.0, 0.0) == 0
    other = await RawClient.connect(server.port)
    assert await client.call("Sim.stall", 0.6) == 0
    ids = [await other.send("getRobotNames") for _ in range(3)]
    await client.send("rob1.RobotState.getJointPositions")
    with pytest.raises(TimeoutError):
        await other.recv(timeout=0.2)
    q_during = server.state().q[0]
    cycles_during = server.state().counters["cycles"]
    await asyncio.sleep(0.1)
    assert server.state().q[0] > q_during  # the arm moves on while the controller does not answer
    assert server.state().counters["cycles"] > cycles_during
    replies = [await other.recv() for _ in ids]
    assert [r["id"] for r in replies] == ids  # the queued requests are answered in order
    assert len((await client.recv())["result"]) == 6
    assert await other.call("getRobotNames") == ["rob1"]
    assert await client.call("Sim.stall", -1.0) == -5
    await other.close()


async def drop_experiment(seed: int) -> tuple[set[int], int]:
    calls = []
    server = await start_server(on_tool_output=lambda index, value, q: calls.append(index))
    client = await RawClient.connect(server.port)
    try:
        await running(client)
        assert await client.call("Sim.setDropFraction", 0.5, seed) == 0
        await client.send_raw(batch_of("rob1.IoControl.setToolDigitalOutput", [0, True], range(1, 41)))
        await client.send("Sim.setDropFraction", 0.0, 0, request_id=41)
        await client.send("getRobotNames", request_id="sentinel")
        received = set()
        while (reply := await client.recv())["id"] != "sentinel":
            received.add(reply["id"])
        return received, len(calls)
    finally:
        await client.close()
        await server.stop()


async def test_drop_fraction_loses_replies_not_requests(client):
    assert await client.call("Sim.setDropFraction", 1.5, 0) == -5
    received, calls = await drop_experiment(seed=7)
    assert calls == 40  # every request took effect
    answered = received - {41}
    assert 5 < len(answered) < 35
    assert (await drop_experiment(seed=7))[0] == received  # seeded: the same replies go missing
    assert (await drop_experiment(seed=8))[0] != received


async def next_after_corruption(client: RawClient, kind: str) -> list:
    assert await client.call("Sim.setReplyCorruption", kind, 2) == 0  # its own reply is clean
    hostile = []
    for _ in range(2):
        request_id = await client.send("rob1.RobotState.getJointPositions")
        hostile.append((request_id, await client.recv()))
    assert await client.call("rob1.RobotState.getJointPositions") == [0.0] * 6  # then normal again
    return hostile


async def test_corruption_wrong_id(client):
    for request_id, reply in await next_after_corruption(client, "wrong_id"):
        assert reply["id"] != request_id and reply["result"] == [0.0] * 6


async def test_corruption_wrong_type(client):
    for request_id, reply in await next_after_corruption(client, "wrong_type"):
        assert reply["id"] == request_id and not isinstance(reply["result"], list)


async def test_corruption_huge(client):
    for request_id, reply in await next_after_corruption(client, "huge"):
        assert reply["id"] == request_id and len(reply["result"]) >= HUGE_BYTES


async def test_corruption_nan(client):
    for _, reply in await next_after_corruption(client, "nan"):
        assert isinstance(reply, JsonParseError) and b"NaN" in reply.raw


async def test_corruption_garbage(client):
    for _, reply in await next_after_corruption(client, "garbage"):
        assert isinstance(reply, JsonParseError)


async def test_corruption_arguments(client):
    assert await client.call("Sim.setReplyCorruption", "bitflip", 1) == -5
    assert await client.call("Sim.setReplyCorruption", "nan", -1) == -5
    assert await client.call("Sim.setReplyCorruption", "nan", 0) == 0
    assert await client.call("getRobotNames") == ["rob1"]


async def test_servo_log_pages_through_every_accepted_target(client):
    await running(client)
    assert await client.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    targets = [[0.0005 * k, 0, 0, 0, 0, 0] for k in range(1, 1201)]
    requests = b"".join(
        json.dumps(
            {
                "jsonrpc": "2.0",
                "id": k,
                "method": "rob1.MotionControl.servoJoint",
                "params": [q, 0, 0, 0.008, 0.05, 150],
            }
        ).encode()
        for k, q in enumerate(targets)
    )
    await client.send_raw(requests)
    assert [(await client.recv())["result"] for _ in targets] == [0] * len(targets)
    first = await client.call("Sim.getServoLog", 0)
    second = await client.call("Sim.getServoLog", first["next"])
    assert (first["next"], len(first["entries"])) == (1000, 1000)
    assert (second["next"], len(second["entries"])) == (1200, 200)
    assert await client.call("Sim.getServoLog", 1200) == {"next": 1200, "entries": []}
    entries = np.asarray(first["entries"] + second["entries"])
    assert np.array_equal(entries[:, 1:], targets)
    assert np.all(np.diff(entries[:, 0]) >= 0)
    assert await client.call("Sim.getServoLog", -1) == -5


async def test_get_state_reports_the_model_and_counters(client):
    state = await client.call("Sim.getState")
    assert state["mode"] == "PowerOff" and state["safety"] == "Normal"
    assert state["q"] == [0.0] * 6 and state["qd"] == [0.0] * 6
    assert state["servo_mode"] == 0 and state["tool_outputs"] == [False] * 4
    counters = state["counters"]
    assert counters["requests"] == 1 and counters["connections_open"] == 1


async def test_set_joint_positions_only_at_rest(client):
    assert await client.call("Sim.setJointPositions", [0, 0, 3.1, 0, 0, 0]) == -5
    assert await client.call("Sim.setJointPositions", [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]) == 0
    assert await client.call("rob1.RobotState.getJointPositions") == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    await running(client)
    assert await client.call("rob1.MotionControl.moveJoint", [1.0] * 6, 8.0, 2.0, 0.0, 0.0) == 0
    assert await client.call("Sim.setJointPositions", [0.0] * 6) == -1
    await steady(client)
    assert await client.call("Sim.setJointPositions", [0.0] * 6) == 0
    assert await client.call("rob1.RobotState.getSafetyModeType") == "Normal"


async def test_reset_restores_a_fresh_controller(server, client):
    await running(client)
    assert await client.call("rob1.IoControl.setToolDigitalOutput", 0, True) == 0
    assert await client.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await client.call("rob1.MotionControl.servoJoint", [0.01] * 6, 0, 0, 0.008, 0.05, 150) == 0
    assert await client.call("Sim.setDropFraction", 0.5, 1) == 0
    await client.send("Sim.reset", request_id="reset")
    await client.send("getRobotNames", request_id="after")
    while (await client.recv())["id"] != "after":  # the reset's own reply may be dropped
        pass
    state = await client.call("Sim.getState")
    assert (state["mode"], state["servo_mode"], state["tool_outputs"]) == ("PowerOff", 0, [False] * 4)
    assert state["servo_log_next"] == 0
    assert server.faults.drop_fraction == 0.0


async def test_the_cycle_runs_on_while_clients_misbehave():
    server = await start_server(max_pending_replies=4)
    try:
        flooder, non_reader, worker = [await RawClient.connect(server.port) for _ in range(3)]
        await running(worker)
        assert await worker.call("rob1.MotionControl.moveJoint", [0.8] * 6, 8.0, 2.0, 0.0, 0.0) == 0
        await flooder.send_raw(b"junk that is not json at all\n" * 40_000)
        await flooder.send("getRobotNames", request_id="still-served")
        while (reply := await flooder.recv())["id"] != "still-served":
            assert reply["error"]["code"] == -32700
        assert await worker.call("Sim.setReplyCorruption", "huge", 40) == 0
        for _ in range(40):  # 4 MB replies that it never reads: the socket fills, then replies pile up
            await non_reader.send("getRobotNames")
            await asyncio.sleep(0.01)
            if server.state().counters.get("clients_not_reading"):
                break
        assert server.state().counters.get("clients_not_reading") == 1
        assert await non_reader.closed_by_server()
        cleared = await worker.request("Sim.setReplyCorruption", "huge", 0)  # answered under the old setting
        assert len(cleared["result"]) >= HUGE_BYTES
        await steady(worker)
        assert np.allclose(await worker.call("rob1.RobotState.getJointPositions"), 0.8)
        await flooder.close()
        await worker.close()
    finally:
        await server.stop()
