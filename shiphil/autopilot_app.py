"""The autopilot process's entry point (the ``autopilot`` command).

    autopilot --config FILE --connect URL [--mode lockstep|realtime] [--link mavlink|can]
              [--set-mode MANUAL] [--arm]

Everything the loop (autopilot/process.py) should not know: arguments, the
scenario's overrides, opening the MAVLink link and the CAN bus, the recorder,
exit codes and the last neutral command. Waits for the vessel's HEARTBEAT and
a valid fix (with a timeout); takes the local origin from config or from the
first fix; failsafe and recovery are the supervisor's (autopilot/supervisor.py).
The exchanges with the vessel (stream rates, SYSID_MYGCS, and with
``--set-mode`` / ``--arm`` its mode and arming, off by default: a human arms a
boat) are the state source's (autopilot/ports.py).
"""

from __future__ import annotations

if __name__ == "__main__":  # python -m shiphil.autopilot_app (shiphil run): stop signals handled before the imports
    import sys

    from shiphil import stopping

    sys.exit(stopping.run_module("autopilot", "shiphil.autopilot_app"))

from shiphil import stopping  # noqa: E402 (stdlib only: before numpy, for the console script)

if stopping.entry_script("autopilot"):  # the console script: stop signals taken before the imports
    stopping.stop_before_run("autopilot")
    stopping.single_threaded_blas()

import argparse
import sys

from autopilot.process import Autopilot
from drivers.link import LinkError, write_port_file
from drivers.mavlink_codec import rover_mode_number
from drivers.mavlink_link import MavLink
from drivers.signing import open_signing
from shipbase.config import apply_cli_overrides, command_limits, load_scenario, parse_endpoint
from shipbase.errors import EXIT_USAGE, ShiphilError, UsageError
from shipbase.rows import AUTOPILOT_ROW
from shiphil import can_setup, mission_file, recording
from shiphil.history import HistoryOutput

#: what a run imports on first use, imported before stop signals are taken (shiphil.stopping.preload):
#: the scenario's trajectory and sensor profile, the impairment spec, the recorder's pipe (shiphil
#: run's fd) and the version list the recording starts with (importlib.metadata parses with email).
#: The CAN link's modules only for a CAN run (:func:`run_imports`: 50-100 ms a process).
RUN_IMPORTS = ("shipbase.trajectory", "shipbase.sensor_profiles", "shipbase.impair_spec",
               "multiprocessing.connection", "email.parser")


def run_imports(argv) -> tuple[str, ...]:
    """:data:`RUN_IMPORTS`, and the CAN modules when this run's link is CAN (``--link``, or the
    scenario's ``hil.command_link``)."""
    can = can_setup.run_imports(argv)
    return RUN_IMPORTS + can + ("autopilot.can_output",) if can else RUN_IMPORTS


#: Rover modes that drive from MANUAL_CONTROL (what --set-mode offers)
PILOT_MODES = ("MANUAL", "ACRO", "STEERING")


def open_can_output(sc, config_path: str, args):
    """The CAN command port of the scenario's [can] section (ConfigError or
    CanPortError, one line, on anything wrong)."""
    # python-can and cantools load only when CAN is used (a MAVLink-only start is 0.1 s quicker)
    from autopilot.can_output import DbcCommandOutput, DroneCanCommandOutput
    from drivers.can_link import CanPort

    codec = can_setup.check_can(sc, config_path)  # the DBC codec, None for DroneCAN
    cfg = sc.can
    port = CanPort.open(cfg, interface=args.can_interface, channel=args.can_channel, log_path=args.can_log)
    thrust_lim, rudder_lim = command_limits(sc)  # CAN needs the rudder (can_setup checks)
    if cfg.profile == "dronecan":
        return DroneCanCommandOutput(cfg, port, thrust_lim, rudder_lim, can_setup.software_version())
    return DbcCommandOutput(cfg, port, codec, thrust_lim, rudder_lim)


def impair_can(can_out, sc, args):
    """The CAN output's bus through the impairment stage (drivers/can_impair.py) when
    ``--impair`` or ``[hil.impair]`` asks for it; None otherwise."""
    from shipbase.impair_spec import parse_spec

    spec = parse_spec(args.impair, where="--impair") if args.impair is not None else sc.hil.impair.resolved()
    if can_out is None or not spec.active:
        return None
    if args.mode != "realtime" and (args.mode != "lockstep" or can_out.profile != "dbc"):  # lockstep re-answers
        can_out.close()  # a re-sent state: it needs the DBC's stamped commands (README "Impairment")
        raise UsageError(f"--impair: realtime, or lockstep with the DBC profile, only (mode {args.mode!r})")
    from drivers.can_impair import impair_port

    return impair_port(can_out.port, spec, sc.hil.speed_factor)


def record_to(ap: Autopilot, recorder) -> None:
    """Attach the run's rows and events to a recorder (shiphil/recording.py)."""
    ap.recorder = recorder
    for ent, text in recording.scenario_texts(ap.sc).items():
        recorder.static_text(ent.replace("/static/", "/static/autopilot_"), text)
    hil = ap.sc.hil  # the clock and the link (shiphil inspect names the mode from it)
    recorder.static_text("/static/autopilot_run", f"# Run\n\nmode {ap.mode}, command profile "
                         f"{hil.command_profile}, command link {hil.command_link}")
    can = ap.sc.hil.command_link == "can"
    if can:
        recorder.static_text("/static/can", ap.commands.describe())
    recorder.attach(ap.rows, 1, recording.columns_for(ap.COLUMNS, AUTOPILOT_ROW.entity_map(can)), time_scale=1e-6)


def _report_port(path: str, link) -> None:
    """``--port-file``: the link's bound UDP port, written whole (a reader never sees half a
    number). UsageError (one line) for a link that is not udpin or a path that cannot be written."""
    port = link.local_port
    if port is None:
        link.close()
        raise UsageError(f"--port-file {path}: needs a udpin connection (--connect {link.connection.url()})")
    try:
        write_port_file(path, port)
    except OSError as exc:
        link.close()
        raise UsageError(f"--port-file {path}: cannot write: {exc.strerror}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autopilot", description="NFTSMC trajectory-tracking autopilot over MAVLink")
    p.add_argument("--config", required=True, help="scenario or autopilot TOML")
    p.add_argument("--connect", required=True, help="MAVLink connection string, e.g. udpin:127.0.0.1:14550")
    p.add_argument("--port-file", metavar="PATH",
                   help="write the UDP port the link is bound to here once it is (with udpin:HOST:0, the free "
                        "port the system chose: how shiphil run starts it, so no other process can take it first)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="realtime")
    p.add_argument("--controller", choices=["nftsmc", "smc"])
    p.add_argument("--profile", choices=["hil", "ardupilot"], help="command profile")
    p.add_argument("--filter", choices=["auto", "none", "complementary", "ekf"], help="state filter (hil.state_filter)")
    p.add_argument("--sensors", choices=["none", "rtk-ins", "standalone-gnss"],
                   help="the vessel's sensor profile (hil.sensors): the navigation filter's noise")
    can_setup.add_arguments(p, log=True)
    p.add_argument("--set-mode", choices=list(PILOT_MODES), metavar="MODE",
                   help="ask the vessel for this Rover mode first (MAV_CMD_DO_SET_MODE): one of "
                        f"{', '.join(PILOT_MODES)}; realtime only, off by default")
    p.add_argument("--arm", action="store_true",
                   help="ask the vessel to arm (MAV_CMD_COMPONENT_ARM_DISARM); realtime only, off by default: "
                        "a human arms a boat")
    p.add_argument("--duration", type=float, metavar="S")
    p.add_argument("--tlog", metavar="PATH.tlog",
                   help="write every MAVLink frame sent and received to this telemetry log (MAVProxy's format)")
    p.add_argument("--history", metavar="PATH.npz", help="write the per-step history here as it goes (.hist: a stream of .npy chunks; .npz: the old npz, assembled at the end)")
    p.add_argument("--signing-key", metavar="PATH",
                   help="MAVLink 2 signing with the 32-byte key in PATH (hil.signing.key_file): sign every frame, "
                        "drop every frame not signed with it")
    p.add_argument("--mission-file", metavar="PATH.json",
                   help="the mission's state (its start on the vessel's clock), written at start: a restarted "
                        "autopilot resumes from it (README \"Mission clock and restarts\")")
    m = p.add_mutually_exclusive_group()
    m.add_argument("--resume-mission", action="store_true",
                   help="continue the unfinished mission of --mission-file (or hil.mission_start_usec)")
    m.add_argument("--new-mission", action="store_true", help="start a new mission even if one is unfinished")
    p.add_argument("--impair", metavar="SPEC", help="impair the CAN commands sent (--link can; realtime, or lockstep "
                   "with the DBC profile; replaces [hil.impair]; README \"Impairment\")")
    recording.add_arguments(p, peer="emulator")
    return p


def main(argv: list[str] | None = None) -> int:
    if stopping.entry_script("autopilot"):  # the console script: this process is ours
        stopping.imports_done(run_imports(sys.argv[1:] if argv is None else argv))
    return stopping.run_main("autopilot", _main, argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)  # SIGINT/SIGTERM: stopping.run_main, from the first line
    try:
        sc = apply_cli_overrides(load_scenario(args.config, duration_s=args.duration), command_profile=args.profile,
                                 state_filter=args.filter, command_link=args.link, sensors=args.sensors)
        mission_start = mission_file.start_rule(args.mission_file, args.resume_mission, args.new_mission, sc)
        if (args.arm or args.set_mode) and args.mode != "realtime":
            raise UsageError(f"--arm and --set-mode: realtime only (mode {args.mode!r}): a lockstep HIL vessel "
                             "is armed from the start")
        signing = open_signing(sc.hil.signing, args.config, args.signing_key, "autopilot")
        can_out = open_can_output(sc, args.config, args) if sc.hil.command_link == "can" else None
        can_impair = impair_can(can_out, sc, args)  # README "Impairment": the CAN commands impaired
        try:
            link = MavLink.open(args.connect, sc.hil.autopilot_system_id, sc.hil.autopilot_component_id, tlog=args.tlog)
        except LinkError:
            if can_out is not None:
                can_out.close()
            raise
        if signing is not None:
            link.use_signing(signing)
        # the vessel is the endpoint of its first valid HEARTBEAT (README "Signing and source lock")
        pin = parse_endpoint(sc.hil.vessel_endpoint) if sc.hil.vessel_endpoint else None  # or the first one
        link.lock_source(sc.hil.vessel_system_id, heartbeat=True, peer="vessel", pinned=pin,
                         component_id=sc.hil.vessel_component_id)
        if args.port_file:
            _report_port(args.port_file, link)
    except UsageError as exc:  # config, link, bus: the user's mistake, one line
        print(f"autopilot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    ap = Autopilot.over_mavlink(sc, link, args.mode, args.controller, commands=can_out)
    ap.mission_start_usec = mission_start
    if args.mission_file:
        frame = mission_file.frame_of(args.mission_file, mission_start)  # a resumed mission keeps its frame
        if frame is not None:
            ap.sup.resume_frame(*frame)
            ap.source.origin_known()
        kept = {"frame": frame}

        def _frame_known(offset, origin):
            kept["frame"] = (offset, origin)
            if ap.mission_start_usec is not None:
                mission_file.write(args.mission_file, sc, ap.mission_start_usec, frame=kept["frame"])

        ap.sup.on_frame = _frame_known
        ap.on_mission_start = lambda start, resumed: mission_file.write(args.mission_file, sc, start,
                                                                        frame=kept["frame"])
    if args.set_mode:  # sent once the vessel's HEARTBEAT is seen, mode before arming
        ap.source.set_mode(rover_mode_number(args.set_mode))
    if args.arm:
        ap.source.arm()
    recorder = recording.from_arguments(args)
    if recorder is not None:
        record_to(ap, recorder)
    hist = HistoryOutput(args.history, ap.rows) if args.history else None
    if not ap.rows.sinks:  # neither recorded nor written: nothing is kept either
        ap.rows.add_sink(lambda arr: None)
    rc = 0
    try:
        ap.run(sc.duration_s)
        if args.mission_file and ap.mission_start_usec is not None:
            mission_file.write(args.mission_file, sc, ap.mission_start_usec, finished=True, frame=kept["frame"])
    except UsageError as exc:
        print(f"autopilot: error: {exc}", file=sys.stderr)
        rc = exc.exit_code
    except KeyboardInterrupt:
        print("autopilot: stopped by signal; neutral command sent", file=sys.stderr)
    except ShiphilError as exc:
        print(f"autopilot: {exc}", file=sys.stderr)
        rc = exc.exit_code
    finally:
        try:
            ap.send_neutral(0, final=True)  # a CAN port waits for it: the nodes should hear it
        except Exception:
            pass
        link.close()
        if can_out is not None:
            can_out.close()
        ap.rows.flush()  # the last rows to the history and the recorder
        if recorder is not None:
            recorder.close()  # every row up to the stop, and the footer
        if hist is not None:
            hist.close({**ap.counters(), **{f"link_{k}": v for k, v in link.stats().items()},
                        **(can_impair.counts() if can_impair is not None else {})})
    return rc


if __name__ == "__main__":
    sys.exit(main())
