"""CAN benchmarks (part of `make bench`): codec costs, the host-local bus, and
whole runs with the commands over CAN (DBC and DroneCAN) against the same
scenario over MAVLink."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import can

from benchjson import record

ROOT = Path(__file__).resolve().parent.parent


def _us(fn, n=3000, repeats=5) -> float:
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        best.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(best)


def codecs() -> None:
    from drivers import dronecan_codec as dc
    from drivers.can_codec import CommandCodec, Mode
    from drivers.can_local import LocalCanBus

    c = CommandCodec()
    fid, data = c.encode_command(1e5, 0.1, Mode.ACTIVE, 20, 1)
    msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
    enc, dec = _us(lambda i: c.encode_command(1e5, 0.1, Mode.ACTIVE, i, i)), _us(lambda i: c.decode_message(msg))
    print(f"DBC AP_COMMAND encode: {enc:.1f} us, decode: {dec:.1f} us")
    record("can.dbc_command_encode", enc, "us", "DBC AP_COMMAND encode (cantools)")
    record("can.dbc_command_decode", dec, "us", "DBC AP_COMMAND decode (cantools)")
    d = dc.DroneCanCodec(10)
    rc = d.encode_raw_command(0.3)[0]
    rx = dc.DroneCanCodec(20)
    enc, dec = _us(lambda i: d.encode_raw_command(0.3), n=1000), _us(lambda i: rx.feed(rc, 0.0), n=1000)
    print(f"DroneCAN RawCommand encode: {enc:.1f} us, decode: {dec:.1f} us")
    record("can.dronecan_raw_command_encode", enc, "us", "DroneCAN RawCommand encode")
    record("can.dronecan_raw_command_decode", dec, "us", "DroneCAN RawCommand decode")
    a, b = LocalCanBus("bench-a"), LocalCanBus("bench-a")
    try:
        def one_way(i):
            a.send(msg, timeout=1.0)
            b.recv(1.0)
        us = _us(one_way)
        print(f"local CAN bus, one frame sent and received: {us:.1f} us")
        record("can.local_bus_one_frame", us, "us", "local CAN bus, one frame sent and received")
    finally:
        a.shutdown()
        b.shutdown()


def runs() -> None:
    from shiphil.bridge import run_bridge, summarise
    from shipbase.config import load_scenario

    for name, link in (("can_line", "mavlink"), ("can_line", "can"), ("can_line_dronecan", "can")):
        path = ROOT / f"configs/scenarios/{name}.toml"
        sc = load_scenario(path)
        summ = summarise(run_bridge(str(path), sc, "lockstep", "nftsmc", sensors="none", link=link), sc,
                         "nftsmc", "lockstep")
        tm = summ["timing"]
        prof = sc.can.profile if link == "can" else "MAVLink hil"
        print(f"lockstep {name} 150 s, commands over {link} ({prof}): {tm['realtime_factor']:.1f}x real time; "
              f"state-to-command p50 {tm['sensor_to_command_ms']['p50']:.3f} ms; converged at "
              f"{summ['metrics']['convergence_time_s']} s")
        key = "mavlink" if link == "mavlink" else sc.can.profile
        record(f"can.lockstep_{key}.realtime_factor", tm["realtime_factor"], "x",
               f"lockstep {name} 150 s, commands over {link} ({prof}): real time factor", readme=True,
               state_to_command_p50_ms=tm["sensor_to_command_ms"]["p50"],
               convergence_time_s=summ["metrics"]["convergence_time_s"])
    for name in ("can_line", "can_line_dronecan"):
        path = ROOT / f"configs/scenarios/{name}.toml"
        sc = load_scenario(path)
        summ = summarise(run_bridge(str(path), sc, "realtime", "nftsmc", duration_s=60.0), sc, "nftsmc", "realtime")
        tm = summ["timing"]
        lat, s2c = tm["lateness_ms"], tm["sensor_to_command_ms"]
        s2c_text = f"p50 {s2c['p50']:.3f} p99 {s2c['p99']:.3f} ms"
        if sc.can.profile == "dronecan":
            s2c_text += " (to the latest state: DroneCAN commands carry no stamp)"
        print(f"realtime {name} 60 s over CAN ({sc.can.profile}): lateness p99 {lat['p99']:.3f} max {lat['max']:.3f} ms, "
              f"compute p99 {tm['compute_us']['p99']:.0f} us, overruns {tm['overruns']}; state-to-command {s2c_text}")
        what = f"realtime {name} 60 s over CAN ({sc.can.profile})"
        key = sc.can.profile
        record(f"can.realtime_{key}.lateness_p99", lat["p99"], "ms", f"{what}: lateness p99", readme=True,
               max=lat["max"], overruns=tm["overruns"], compute_p99_us=tm["compute_us"]["p99"])
        record(f"can.realtime_{key}.state_to_command_p99", s2c["p99"], "ms", f"{what}: state-to-command p99",
               readme=True, p50=s2c["p50"])


if __name__ == "__main__":
    codecs()
    runs()
