"""What the changes proposed in benchmarks/README.md would buy, measured on
prototypes in this one process (``python benchmarks/hotpath_alternatives.py``).

Nothing here is used by the bridge: each line times what the bridge does
today on one lockstep step's bytes against a sketch of the replacement that
keeps the same MAVLink frames on the wire (same bytes, same CRC check):

* the autopilot's receive: ``decode_frames`` + ``StateAssembler.feed`` (pymavlink
  message objects) against unpacking LOCAL_POSITION_NED and ATTITUDE with
  ``struct`` after a CRC-16/MCRF4XX check of each frame;
* the emulator's receive of HIL_ACTUATOR_CONTROLS, the same way;
* packing HIL_ACTUATOR_CONTROLS: ``encode_hil_actuator_controls`` against one
  precompiled ``struct`` and the CRC;
* a datagram sent and read back over loopback: pymavlink's ``mavudp`` write and
  recv (what ``MavLink.send`` and ``MavLink._read`` go through) against a
  connected socket's ``send`` and ``recv_into``;
* the navigation EKF: the whole step against its predict part alone (which
  depends only on the previous state and the command already sent, so it can
  run while the vessel computes).

Items 1, 2, 3, 5 and 4 of the README's plan are done (drivers/frames.py, the
link's own socket, FramePacker.pack_wire, NavEkf.predict_ahead): "today" is now
that code, so these lines say what is left between it and the sketches.

Each figure is the median of 5 batches, us per call; the two processes of a
lockstep step run colder than this loop (their caches are shared with the
spin and the peer), so the bridge pays more for each, in proportion.
"""

from __future__ import annotations

import math
import socket
import statistics
import struct
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _us(fn, n: int = 5000, repeats: int = 5) -> float:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        out.append((time.perf_counter_ns() - t0) / n / 1e3)
    return statistics.median(out)


def _frames():
    from drivers.mav import new_mav
    from drivers.mavlink_codec import HilCommand, VesselState, encode_hil_actuator_controls, encode_state

    mav = new_mav(1, 1)
    st = VesselState(20_000, 52.0, 4.0, 0.0, 100.0, 20.0, 0.1, 9.8, 0.05, 0.001, 0.1, 0.01, 3, 0.02)
    return encode_state(mav, st), encode_hil_actuator_controls(new_mav(245, 191), HilCommand(20_000, 0.3, -0.1))


class FrameUnpacker:
    """Sketch: one message type's v2 frames -> its fields (a tuple), with the
    CRC checked as pymavlink does, or None. No message object."""

    def __init__(self, cls) -> None:
        from drivers.mav import mavlink2

        self.msgid = cls.id
        self.struct = cls.unpacker
        self.size = cls.unpacker.size
        self.extra = bytes((cls.crc_extra,))
        self.crc = mavlink2.mcrf4xx

    def __call__(self, f: bytes):
        n = f[1]
        if f[0] != 0xFD or len(f) < 12 + n or (f[7] | f[8] << 8 | f[9] << 16) != self.msgid:
            return None
        if self.crc(f[1:10 + n] + self.extra, 0xFFFF) != (f[10 + n] | f[11 + n] << 8):
            return None
        payload = f[10:10 + n]
        if n < self.size:  # MAVLink 2 drops the payload's trailing zeros
            payload += bytes(self.size - n)
        return self.struct.unpack(payload[:self.size])


def receive() -> list[tuple[str, str, float, float]]:
    from drivers.mav import mavlink2, new_mav
    from drivers.mavlink_codec import StateAssembler, decode_frames, decode_hil_actuator_controls
    from drivers.mavlink_link import v2_frames

    state, command = _frames()
    datagram = b"".join(state)
    # what the autopilot decodes once it has its origin (GLOBAL_POSITION_INT no longer)
    wanted = frozenset((mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE))
    mav = new_mav(245, 191)
    asm = StateAssembler(source_system=1)

    def today_state():
        frames, _ = v2_frames(bytearray(datagram), wanted)
        msgs, _ = decode_frames(mav, frames)
        asm._last_ms = None  # the same bytes again: not a duplicate for the assembler
        for m in msgs:
            asm.feed(m)

    lpn = FrameUnpacker(mavlink2.MAVLink_local_position_ned_message)
    att = FrameUnpacker(mavlink2.MAVLink_attitude_message)
    frames_state, _ = v2_frames(datagram, None)

    def sketch_state():
        p = a = None
        for f in frames_state:
            mid = f[7] | f[8] << 8 | f[9] << 16
            if mid == 32:
                p = lpn(f)
            elif mid == 30:
                a = att(f)
        # the assembler's checks and the estimate, as today's _estimate does
        if p is not None and a is not None and p[0] == a[0]:
            psi = a[3]
            c, s = math.cos(psi), math.sin(psi)
            return (p[1], p[2], psi, c * p[4] + s * p[5], -s * p[4] + c * p[5], a[6])
        return None

    hil = FrameUnpacker(mavlink2.MAVLink_hil_actuator_controls_message)

    def today_command():
        msgs, _ = decode_frames(mav, [command])
        return decode_hil_actuator_controls(msgs[0])

    def sketch_command():
        v = hil(command)
        return None if v is None else (v[0], v[2], v[3], v[18])

    assert sketch_state() is not None and sketch_command() is not None
    return [
        ("autopilot_receive", "autopilot receive: v2_frames + decode_frames + StateAssembler.feed",
         _us(today_state), _us(sketch_state)),
        ("emulator_receive", "emulator receive: decode_frames + decode_hil_actuator_controls", _us(today_command),
         _us(sketch_command)),
    ]


def pack() -> list[tuple[str, str, float, float]]:
    from drivers.mav import mavlink2, new_mav
    from drivers.mavlink_codec import HilCommand, encode_hil_actuator_controls

    mav = new_mav(245, 191)
    cls = mavlink2.MAVLink_hil_actuator_controls_message
    body = struct.Struct("<BBBBBBBHB" + cls.unpacker.format[1:])
    extra = bytes((cls.crc_extra,))
    crc = mavlink2.mcrf4xx
    zeros = (0.0,) * 14
    mode = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
    seq = [0]

    def sketch(t=20_000, thrust=0.3, steer=-0.1):
        if not (-1.0 <= thrust <= 1.0 and -1.0 <= steer <= 1.0):
            raise ValueError("out of range")
        b = body.pack(0xFD, 81, 0, 0, seq[0], 245, 191, 93, 0, t, 0, thrust, steer, *zeros, mode)
        seq[0] = (seq[0] + 1) & 0xFF
        return b + crc(b[1:] + extra, 0xFFFF).to_bytes(2, "little")

    ref = encode_hil_actuator_controls(new_mav(245, 191), HilCommand(20_000, 0.3, -0.1))
    seq[0] = 0
    assert sketch() == ref, "the sketch must give pymavlink's bytes"
    return [("autopilot_pack", "autopilot pack: encode_hil_actuator_controls", _us(
        lambda: encode_hil_actuator_controls(mav, HilCommand(20_000, 0.3, -0.1))), _us(sketch))]


def transport() -> list[tuple[str, str, float, float]]:
    from drivers.mav import mavutil

    state, _ = _frames()
    datagram = b"".join(state)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    port = rx.getsockname()[1]
    rx.close()
    a = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    b = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}")
    try:
        b.write(datagram)
        time.sleep(0.01)
        a.recv()

        def today():
            b.write(datagram)
            while not a.recv():
                pass

        s1 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s1.bind(("127.0.0.1", 0))
        s2.bind(("127.0.0.1", 0))
        s2.connect(s1.getsockname())
        s1.setblocking(False)
        buf = bytearray(2048)
        view = memoryview(buf)
        send, recv_into = s2.send, s1.recv_into

        def sketch():
            send(datagram)
            while True:
                try:
                    n = recv_into(buf)
                    break
                except BlockingIOError:
                    pass
            return view[:n]

        out = [("transport", "a datagram sent and read (one process): mavudp write + recv", _us(today),
                _us(sketch))]
        s1.close()
        s2.close()
        return out
    finally:
        a.close()
        b.close()


def ekf() -> list[tuple[str, str, float, float]]:
    from autopilot.controller import Measured
    from autopilot.core import AutopilotCore
    from autopilot.navfilter import NavMeasurement
    from shipbase.config import load_scenario
    from shiphil.offline import run_offline

    sc = load_scenario(ROOT / "configs/scenarios/paper_line.toml")
    h = run_offline(sc.model_copy(update={"duration_s": 30.0}), "nftsmc", sensors="rtk-ins")
    zs = [NavMeasurement(*Measured(*(float(h[f"est_{k}"][i]) for k in ("x", "y", "psi", "u", "v", "r"))))
          for i in range(len(h["t"]))]
    f = AutopilotCore.from_scenario(sc, "nftsmc", sensors="rtk-ins").filter
    states = []
    est = f.initial(zs[0])
    for z in zs[1:]:
        states.append(est)
        est, _ = f.step(est, z, 2e5, 1e4)

    def per(fn):
        out = []
        for _ in range(5):
            t0 = time.perf_counter_ns()
            for st, z in zip(states, zs[1:]):
                fn(st, z)
            out.append((time.perf_counter_ns() - t0) / len(states) / 1e3)
        return statistics.median(out)

    def predict(st, z):
        x0 = st.xs
        c0, s0 = math.cos(x0[2]), math.sin(x0[2])
        f._predict_mean(x0, 2e5, 1e4, c0, s0)
        F = f._transition(x0, c0, s0)
        return F @ (st.P + f._Qh) @ F.T + f._Qh

    whole = per(lambda st, z: f.step(st, z, 2e5, 1e4))
    # what stays on the path is the step less its predict part
    return [("ekf_predict_off_path", "navigation EKF on the path: the whole step, vs the step less its predict "
             "part (run while the vessel computes)", whole, whole - per(predict))]


def main() -> list[tuple[str, str, float, float]]:
    """(key, what, today us, sketch us) per proposal, printed."""
    rows = receive() + pack() + transport() + ekf()
    for _, what, today, sketch in rows:
        print(f"{what}: today {today:.1f} us, sketch {sketch:.1f} us (saves {today - sketch:.1f} us)")
    return rows


if __name__ == "__main__":
    main()
