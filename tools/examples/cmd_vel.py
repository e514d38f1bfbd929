"""Drive a running Keel controller from Python: publish velocity commands on `keel/cmd_vel`
and read the robot state from the `keel/robot_state` blackboard, through the iceoryx2 Python
package (PyPI `iceoryx2`, the same version as Keel's Rust crate: 0.10).

The structures below mirror the `#[repr(C)]` types of `ipc-types/src/lib.rs` field for field,
and carry the same iceoryx2 type names (`keel::VelocityCommand`, ...): iceoryx2 refuses to
connect ports whose type name, size or alignment differ, so a structure that lost or gained a
field is an error at open time, not garbage (a change hidden in padding is not caught: keep the
fields in step with the Rust types).

    python3 -m venv venv && venv/bin/pip install iceoryx2==0.10.0
    keel sim --duration 60 --instance demo                  # another terminal
    venv/bin/python tools/examples/cmd_vel.py --instance demo --vx 0.3 --seconds 5

It waits for the controller's first state, walks at the given velocity for the given wall
time (re-sending the command at 10 Hz, as the controller stops the robot when commands stop
arriving), sends a stop, and prints one JSON object: what it sent and what the state said.
"""

import argparse
import ctypes
import json
import os
import sys
import time

import iceoryx2 as iox2

GAIT_NAME_LEN = 16
MAX_PLANNED_STEPS = 4


class Header(ctypes.Structure):
    _fields_ = [("seq", ctypes.c_uint64), ("stamp_ns", ctypes.c_uint64)]

    @staticmethod
    def type_name() -> str:
        return "keel::Header"


class VelocityCommand(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("vx_m_s", ctypes.c_double),
        ("vy_m_s", ctypes.c_double),
        ("yaw_rate_rad_s", ctypes.c_double),
        ("gait", ctypes.c_uint8 * GAIT_NAME_LEN),
        ("source_id", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "keel::VelocityCommand"


class FootState(ctypes.Structure):
    _fields_ = [
        ("ankle_m", ctypes.c_double * 2),
        ("yaw_rad", ctypes.c_double),
        ("in_contact", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "keel::FootState"


class RobotState(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("time_s", ctypes.c_double),
        ("com_m", ctypes.c_double * 3),
        ("com_vel_m_s", ctypes.c_double * 2),
        ("zmp_m", ctypes.c_double * 2),
        ("capture_point_m", ctypes.c_double * 2),
        ("zmp_margin_m", ctypes.c_double),
        ("heading_rad", ctypes.c_double),
        ("yaw_rate_rad_s", ctypes.c_double),
        ("feet", FootState * 2),
        ("next_footsteps", (ctypes.c_double * 3) * MAX_PLANNED_STEPS),
        ("command", ctypes.c_double * 3),
        ("gait", ctypes.c_uint8 * GAIT_NAME_LEN),
        ("command_age_s", ctypes.c_double),
        ("commands_clamped", ctypes.c_uint64),
        ("steps_taken", ctypes.c_uint64),
        ("mode", ctypes.c_uint32),
        ("phase", ctypes.c_uint32),
        ("footstep_count", ctypes.c_uint32),
        ("walking", ctypes.c_uint32),
        ("command_clamped", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "keel::RobotState"


def connect(instance: str):
    """The node of a Keel instance: iceoryx2's default config with the instance's file prefix
    (`keel_<instance>_`, as `ipc_types::services::iceoryx_config` makes it)."""
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(f"keel_{instance}_")
    return iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)


def state_dict(s: RobotState) -> dict:
    gait = bytes(s.gait).split(b"\0")[0].decode(errors="replace")
    return {
        "seq": s.header.seq,
        "time_s": s.time_s,
        "com_m": list(s.com_m),
        "heading_rad": s.heading_rad,
        "walking": bool(s.walking),
        "gait": gait,
        "steps_taken": s.steps_taken,
        "command": list(s.command),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--instance", default="keel")
    p.add_argument("--vx", type=float, default=0.3, help="forward velocity, m/s")
    p.add_argument("--vy", type=float, default=0.0, help="sideways velocity, m/s")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="yaw rate, rad/s")
    p.add_argument("--seconds", type=float, default=3.0, help="how long to walk (wall time)")
    p.add_argument("--wait", type=float, default=20.0, help="how long to wait for the state")
    a = p.parse_args()

    node = connect(a.instance)
    deadline = time.monotonic() + a.wait

    def opened(what: str, open_it):
        # The controller creates the services when it starts: until then, try again.
        while True:
            try:
                return open_it()
            except Exception as e:  # iceoryx2's open errors, e.g. DoesNotExist
                if time.monotonic() > deadline:
                    print(f"cannot open {what}: {e!r}: is the controller running?", file=sys.stderr)
                    sys.exit(1)
                time.sleep(0.05)

    commands = opened(
        "keel/cmd_vel",
        lambda: node.service_builder(iox2.ServiceName.new("keel/cmd_vel"))
        .publish_subscribe(VelocityCommand)
        .open(),
    )
    publisher = commands.publisher_builder().create()
    board = opened(
        "keel/robot_state",
        lambda: node.service_builder(iox2.ServiceName.new("keel/robot_state"))
        .blackboard_opener(ctypes.c_uint32)
        .open(),
    )
    entry = board.reader_builder().create().entry(ctypes.c_uint32(0), RobotState)

    def state() -> RobotState:
        return entry.get().decode_as(RobotState)

    while state().header.seq == 0:
        if time.monotonic() > deadline:
            print("no robot state: is the controller running?", file=sys.stderr)
            return 1
        time.sleep(0.05)
    first = state_dict(state())

    seq = 0

    def send(vx: float, vy: float, yaw: float) -> None:
        nonlocal seq
        seq += 1
        c = VelocityCommand()
        c.header.seq = seq
        c.header.stamp_ns = time.monotonic_ns()
        c.vx_m_s, c.vy_m_s, c.yaw_rate_rad_s = vx, vy, yaw
        c.source_id = os.getpid()
        publisher.send_copy(c)

    saw_walking = False
    end = time.monotonic() + a.seconds
    while time.monotonic() < end:
        send(a.vx, a.vy, a.yaw_rate)
        saw_walking |= bool(state().walking)
        time.sleep(0.1)
    # The stop, sent a few times (a single sample could be missed by a subscriber that was
    # being recreated; the newest wins anyway).
    for _ in range(5):
        send(0.0, 0.0, 0.0)
        time.sleep(0.1)
    last = state_dict(state())
    print(
        json.dumps(
            {
                "commands_sent": seq,
                "saw_walking": saw_walking,
                "first_state": first,
                "last_state": last,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
