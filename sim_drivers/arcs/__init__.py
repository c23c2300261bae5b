"""A simulated AUBO ARCS controller: a real TCP server speaking the JSON-RPC of `docs/interfaces.md`.

It models the controller rather than recording calls: power and safety state machines with timed
transitions, a 5 ms motion cycle that integrates planned moves (synchronized trapezoids) and planned
servo (tracking the latest target within speed and acceleration limits), joint limits that raise a
protective stop, an emergency stop that powers the arm off, and tool outputs. The `Sim.*` methods
inject faults (closed connections, delayed, dropped and hostile replies, a frozen controller,
protective and emergency stops) and expose the ground truth (servo log, state) to tests.

Modules: `robot` (the controller model and its return codes), `motion` (integration steps),
`arm_model` (flange pose, DH parameters), `servo_log`, `protocol` (JSON-RPC envelopes and parameter
checks), `methods` (the method table), `faults` (reply faults), `server` (asyncio TCP server),
`thread` (the server in a thread of its own).
"""

from sim_drivers.arcs.robot import RobotMode, RobotSnapshot, SafetyMode, SimArmParams
from sim_drivers.arcs.server import SimArcsServer
from sim_drivers.arcs.thread import SimArcsThread

__all__ = ["RobotMode", "RobotSnapshot", "SafetyMode", "SimArcsServer", "SimArcsThread", "SimArmParams"]
