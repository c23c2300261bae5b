"""The simulated ARCS controller over raw sockets: framing, JSON-RPC errors, power states, geometry, I/O."""

from __future__ import annotations

import asyncio
import json
import math
import socket

import numpy as np
import pytest
from sim_arcs_client import RawClient, running, start_server, wait_for

from sim_drivers.arcs import SimArmParams

# docs/formats.md: modified DH, columns alpha(i-1), a(i-1), d(i), theta offset, for the aubo_i3.
D1, D2, A2, A3, D5, D6 = 0.157, 0.119, 0.266, 0.2565, 0.1025, 0.094
DOC_DH_I3 = [
    (0.0, 0.0, D1, math.pi),
    (-math.pi / 2, 0.0, D2, -math.pi / 2),
    (math.pi, A2, 0.0, 0.0),
    (math.pi, A3, 0.0, -math.pi / 2),
    (-math.pi / 2, 0.0, D5, 0.0),
    (math.pi / 2, 0.0, D6, 0.0),
]


def compact(message: object) -> bytes:
    return json.dumps(message, separators=(",", ":")).encode()


def request(request_id: object, method: str, *params: object) -> bytes:
    return compact({"jsonrpc": "2.0", "id": request_id, "method": method, "params": list(params)})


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


# ---- framing ----


@pytest.mark.parametrize("separator", [b"", b"\n", b"\r\n  \t"])
async def test_back_to_back_requests_in_one_write(client, separator):
    await client.send_raw(separator.join(request(i, "getRobotNames") for i in range(1, 6)) + separator)
    replies = [await client.recv() for _ in range(5)]
    assert [r["id"] for r in replies] == [1, 2, 3, 4, 5]
    assert all(r == {"jsonrpc": "2.0", "id": r["id"], "result": ["rob1"]} for r in replies)


async def test_byte_by_byte_writes(client):
    sock = client.writer.get_extra_info("socket")
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    data = request("by-byte", "rob1.RobotState.getRobotModeType") + request(7, "getRobotNames")
    for byte in data:
        await client.send_raw(bytes([byte]))
        await asyncio.sleep(0)
    assert await client.recv() == {"jsonrpc": "2.0", "id": "by-byte", "result": "PowerOff"}
    assert (await client.recv())["id"] == 7


@pytest.mark.parametrize("cut", [1, 10, 27, -2, -1])
async def test_request_split_across_writes(client, cut):
    data = request(3, "rob1.RobotState.getJointPositions")
    await client.send_raw(data[:cut])
    with pytest.raises(TimeoutError):
        await client.recv(timeout=0.05)  # half a request is not answered
    await client.send_raw(data[cut:])
    assert (await client.recv())["result"] == [0.0] * 6


async def test_several_clients_interleave_on_one_robot(server):
    clients = [await RawClient.connect(server.port) for _ in range(4)]
    for i in range(10):  # every request arrives in two pieces, interleaved with the other clients' pieces
        pieces = [request(f"c{k}-{i}", "rob1.RobotState.getRobotModeType") for k in range(4)]
        for k, data in enumerate(pieces):
            await clients[k].send_raw(data[:9])
        for k, data in enumerate(pieces):
            await clients[k].send_raw(data[9:])
    for k, c in enumerate(clients):
        replies = [await c.recv() for _ in range(10)]
        assert [r["id"] for r in replies] == [f"c{k}-{i}" for i in range(10)]
    assert await clients[0].call("rob1.RobotManage.poweron") == 0
    assert await clients[3].call("rob1.RobotState.getRobotModeType") in ("PowerOn", "Idle")  # one shared robot
    for c in clients:
        await c.close()


async def test_garbage_then_a_valid_request_on_the_same_connection(client):
    await client.send_raw(b"this is not json\n" + b"{not json either}" + request(9, "getRobotNames"))
    first, second, third = [await client.recv() for _ in range(3)]
    assert first["id"] is None and first["error"]["code"] == -32700
    assert second["id"] is None and second["error"]["code"] == -32700
    assert third == {"jsonrpc": "2.0", "id": 9, "result": ["rob1"]}


async def test_nan_and_infinite_numbers_are_refused(client):
    await client.send_raw(b'{"jsonrpc":"2.0","id":1,"method":"rob1.MotionControl.stopJoint","params":[NaN]}')
    assert (await client.recv())["error"]["code"] == -32700
    await client.send_raw(b'{"jsonrpc":"2.0","id":2,"method":"rob1.MotionControl.stopJoint","params":[1e400]}')
    assert (await client.recv())["error"]["code"] == -32602


async def test_an_oversized_message_closes_only_that_connection():
    server = await start_server(max_message_bytes=4096)
    try:
        bad, good = await RawClient.connect(server.port), await RawClient.connect(server.port)
        await bad.send_raw(b'{"jsonrpc":"2.0","id":1,"method":"getRobotNames","params":["' + b"x" * 10_000)
        assert await bad.closed_by_server()
        assert await good.call("getRobotNames") == ["rob1"]
        assert server.state().counters["oversized_messages"] == 1
        await good.close()
    finally:
        await server.stop()


# ---- JSON-RPC errors ----


async def test_unknown_method(client):
    reply = await client.request("rob1.RobotState.getNothing")
    assert reply["error"]["code"] == -32601 and "getNothing" in reply["error"]["message"]
    assert (await client.request("rob2.RobotState.getJointPositions"))["error"]["code"] == -32601


@pytest.mark.parametrize(
    "message",
    [
        {"id": 5, "method": "getRobotNames", "params": []},  # no "jsonrpc": "2.0"
        {"jsonrpc": "1.0", "id": 5, "method": "getRobotNames"},
        {"jsonrpc": "2.0", "id": 5, "method": 12},
        {"jsonrpc": "2.0", "id": 5},
    ],
)
async def test_invalid_request_objects(client, message):
    await client.send_raw(compact(message))
    reply = await client.recv()
    assert reply["error"]["code"] == -32600 and reply["id"] == 5


async def test_non_objects_are_invalid_requests(client):
    await client.send_raw(b'[1, "two"]')
    assert [r["error"]["code"] for r in await client.recv()] == [-32600, -32600]
    await client.send_raw(b"[]")
    assert (await client.recv())["error"]["code"] == -32600
    await client.send_raw(compact({"jsonrpc": "2.0", "id": {"no": "objects"}, "method": "getRobotNames"}))
    reply = await client.recv()
    assert reply["error"]["code"] == -32600 and reply["id"] is None


@pytest.mark.parametrize(
    ("method", "params"),
    [
        ("getRobotNames", [1]),
        ("rob1.MotionControl.servoJoint", [[0.0] * 6, 1, 1, 0.008, 0.05]),
        ("rob1.MotionControl.servoJoint", [[0.0] * 5, 1, 1, 0.008, 0.05, 150]),
        ("rob1.MotionControl.servoJoint", [[0.0] * 5 + ["x"], 1, 1, 0.008, 0.05, 150]),
        ("rob1.MotionControl.moveJoint", [[0.0] * 6, "fast", 1, 0, 0]),
        ("rob1.MotionControl.setServoModeSelect", [True]),
        ("rob1.MotionControl.setServoModeSelect", [1.5]),
        ("rob1.MotionControl.stopMove", [1, 0]),
        ("rob1.IoControl.setToolDigitalOutput", [0, 1]),
        ("rob1.RobotConfig.getKinematicsParam", ["yes"]),
        ("Sim.setReplyCorruption", ["nan"]),
    ],
)
async def test_wrong_parameters(client, method, params):
    await client.send_raw(compact({"jsonrpc": "2.0", "id": 1, "method": method, "params": params}))
    reply = await client.recv()
    assert reply["id"] == 1 and reply["error"]["code"] == -32602


async def test_params_must_be_positional(client):
    await client.send_raw(
        compact({"jsonrpc": "2.0", "id": 1, "method": "rob1.MotionControl.stopJoint", "params": {"acc": 1}})
    )
    assert (await client.recv())["error"]["code"] == -32602


async def test_omitted_params_mean_none(client):
    await client.send_raw(b'{"jsonrpc":"2.0","id":1,"method":"getRobotNames"}')
    assert (await client.recv())["result"] == ["rob1"]


async def test_batches_and_notifications(client):
    batch = [
        {"jsonrpc": "2.0", "id": 1, "method": "getRobotNames", "params": []},
        {"jsonrpc": "2.0", "method": "rob1.RobotManage.poweron", "params": []},  # a notification: no reply
        {"jsonrpc": "2.0", "id": 2, "method": "nope", "params": []},
    ]
    await client.send_raw(compact(batch))
    replies = await client.recv()
    assert [r["id"] for r in replies] == [1, 2]
    assert replies[0]["result"] == ["rob1"] and replies[1]["error"]["code"] == -32601
    assert await client.call("rob1.RobotState.getRobotModeType") in ("PowerOn", "Idle")  # the notification acted


# ---- power-up state machine ----


async def test_power_up_and_down_go_through_every_mode():
    server = await start_server(arm=SimArmParams(poweron_s=0.4, brake_release_s=0.4, poweroff_s=0.4))
    client = await RawClient.connect(server.port)

    async def mode() -> str:
        return await client.call("rob1.RobotState.getRobotModeType")

    async def mode_is(expected: str) -> bool:
        return await mode() == expected

    try:
        assert await mode() == "PowerOff"
        assert await client.call("rob1.RobotState.getSafetyModeType") == "Normal"
        assert await client.call("rob1.RobotManage.startup") == -1  # no power yet
        assert await client.call("rob1.RobotManage.poweron") == 0
        assert await mode() == "PowerOn"
        assert await client.call("rob1.RobotManage.startup") == -1  # still powering up
        await wait_for(lambda: mode_is("Idle"))
        assert await client.call("rob1.MotionControl.moveJoint", [0.1] * 6, 1.0, 1.0, 0.0, 0.0) == -1
        assert await client.call("rob1.RobotManage.startup") == 0
        assert await mode() == "BrakeReleasing"
        await wait_for(lambda: mode_is("Running"))
        assert await client.call("rob1.RobotManage.poweron") == 0  # already on: nothing changes
        assert await mode() == "Running"
        assert await client.call("rob1.RobotManage.poweroff") == 0
        assert await mode() == "PowerOffing"
        await wait_for(lambda: mode_is("PowerOff"))
    finally:
        await client.close()
        await server.stop()


async def test_motion_needs_running(client):
    assert await client.call("rob1.MotionControl.moveJoint", [0.1] * 6, 1.0, 1.0, 0.0, 0.0) == -1
    assert await client.call("rob1.MotionControl.setServoModeSelect", 1) == -1
    await running(client)
    assert await client.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await client.call("rob1.MotionControl.getServoModeSelect") == 1


# ---- geometry and configuration ----


def doc_flange(q: np.ndarray) -> np.ndarray:
    """Plain numpy product of the documented DH chain: RotX(alpha) TransX(a) RotZ(q + offset) TransZ(d)."""
    T = np.eye(4)
    for (alpha, a, d, offset), qi in zip(DOC_DH_I3, q, strict=True):
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(qi + offset), math.sin(qi + offset)
        rot_x = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
        trans_x = np.array([[1, 0, 0, a], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        rot_z = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        trans_z = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, d], [0, 0, 0, 1]])
        T = T @ rot_x @ trans_x @ rot_z @ trans_z
    return T


def zyx_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return Rz @ Ry @ Rx


async def test_tcp_pose_is_the_flange_of_the_documented_dh_chain(client):
    pose = await client.call("rob1.RobotState.getTcpPose")
    assert np.allclose(pose[:3], [0.0, -(D2 + D6), D1 + A2 + A3 + D5], atol=1e-4)  # the flange at q = 0
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(-3.0, 3.0, 6)
        assert await client.call("Sim.setJointPositions", q.tolist()) == 0
        pose = await client.call("rob1.RobotState.getTcpPose")
        expected = doc_flange(q)
        assert np.linalg.norm(np.asarray(pose[:3]) - expected[:3, 3]) < 1e-4
        assert np.allclose(zyx_matrix(*pose[3:]), expected[:3, :3], atol=1e-6)


async def test_kinematics_param_nominal_and_calibrated(server, client):
    nominal = await client.call("rob1.RobotConfig.getKinematicsParam", False)
    assert set(nominal) == {"a", "alpha", "d", "theta", "beta"}
    assert np.allclose(nominal["alpha"], [row[0] for row in DOC_DH_I3])
    assert np.allclose(nominal["a"], [row[1] for row in DOC_DH_I3])
    assert np.allclose(nominal["d"], [row[2] for row in DOC_DH_I3])
    assert np.allclose(nominal["theta"], [row[3] for row in DOC_DH_I3])
    assert nominal["beta"] == [0.0] * 6
    real = await client.call("rob1.RobotConfig.getKinematicsParam", True)
    for key in ("a", "d"):
        offset = np.abs(np.subtract(real[key], nominal[key]))
        assert np.all(offset < 1e-3) and np.any(offset > 1e-6)
    for key in ("alpha", "theta", "beta"):
        offset = np.abs(np.subtract(real[key], nominal[key]))
        assert np.all(offset < 2e-3) and np.any(offset > 1e-7)
    assert await client.call("rob1.RobotConfig.getKinematicsParam", True) == real  # fixed per arm
    other = await start_server(arm=SimArmParams(calibration_seed=server.robot.params.calibration_seed + 1))
    try:
        other_client = await RawClient.connect(other.port)
        assert await other_client.call("rob1.RobotConfig.getKinematicsParam", True) != real
        await other_client.close()
    finally:
        await other.stop()


async def test_joint_limits_are_the_i3_defaults(client):
    assert await client.call("rob1.RobotConfig.getJointMaxSpeeds") == [2.596, 2.596, 2.596, 3.110, 3.110, 3.110]
    assert await client.call("rob1.RobotConfig.getJointMaxAccelerations") == [8.0] * 6


# ---- tool I/O ----


async def test_tool_outputs_reach_the_callback_with_the_arm_position():
    calls = []
    server = await start_server(on_tool_output=lambda index, value, q: calls.append((index, value, q.tolist())))
    client = await RawClient.connect(server.port)
    try:
        assert await client.call("rob1.IoControl.setToolDigitalOutput", 1, True) == -1  # no power
        await running(client)
        assert await client.call("Sim.setJointPositions", [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]) == 0
        assert await client.call("rob1.IoControl.setToolDigitalOutput", 1, True) == 0
        assert await client.call("rob1.IoControl.getToolDigitalOutput", 1) is True
        assert await client.call("rob1.IoControl.getToolDigitalOutput", 0) is False
        assert await client.call("rob1.IoControl.setToolDigitalOutput", 1, False) == 0
        assert await client.call("rob1.IoControl.setToolDigitalOutput", 9, True) == -5
        assert await client.call("rob1.IoControl.getToolDigitalOutput", -1) == -5
        assert calls == [(1, True, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), (1, False, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6])]
    finally:
        await client.close()
        await server.stop()


async def test_a_failing_callback_is_an_internal_error_not_a_dead_server():
    def broken(index: int, value: bool, q: np.ndarray) -> None:
        raise RuntimeError("greenhouse bug")

    server = await start_server(on_tool_output=broken)
    client = await RawClient.connect(server.port)
    try:
        await running(client)
        reply = await client.request("rob1.IoControl.setToolDigitalOutput", 0, True)
        assert reply["error"]["code"] == -32603 and "greenhouse bug" in reply["error"]["message"]
        assert await client.call("getRobotNames") == ["rob1"]
    finally:
        await client.close()
        await server.stop()
