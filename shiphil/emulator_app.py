"""The plant emulator process's entry point (the ``plant-emulator`` command).

    plant-emulator --config SCENARIO.toml --connect URL [--mode lockstep|realtime] [--link mavlink|can]
                   [--vessel-profile hil|ardupilot-rover]

Arguments, overrides and the rules joining a scenario to a clock mode, the
MAVLink link and the CAN bus with its nodes, the recorder and exit codes; the
vessel itself is plant_emulator/emulator.py.
"""

from __future__ import annotations

if __name__ == "__main__":  # python -m shiphil.emulator_app (shiphil run): stop signals handled before the imports
    import sys

    from shiphil import stopping

    sys.exit(stopping.run_module("plant-emulator", "shiphil.emulator_app"))

from shiphil import stopping  # noqa: E402 (stdlib only: before numpy, for the console script)

if stopping.entry_script("plant-emulator"):  # the console script: stop signals taken before the imports
    stopping.stop_before_run("plant-emulator")
    stopping.single_threaded_blas()

import argparse
import sys

from drivers.link import LinkError, await_port_file
from drivers.mavlink_link import MavLink
from drivers.signing import open_signing
from plant_emulator.emulator import Emulator
from plant_emulator.vessel_profiles import VESSEL_PROFILES, check_vessel_profile
from shipbase.config import apply_cli_overrides, check_mode, load_scenario
from shipbase.errors import EXIT_USAGE, ShiphilError, UsageError
from shipbase.rows import EMULATOR_ROW
from shiphil import can_setup, recording
from shiphil.history import HistoryOutput

#: what a run imports on first use, imported before stop signals are taken (shiphil.stopping.preload):
#: numpy.random (numpy imports it on the first ``np.random``; its compiled modules swallowed a
#: stop signal taken inside them), the scenario's trajectory, the recorder's pipe, the version
#: the heartbeat's AUTOPILOT_VERSION names (importlib.metadata parses with email) and the idna
#: codec the link's host name is encoded with. The CAN nodes' modules only for a CAN run (:func:`run_imports`).
RUN_IMPORTS = ("numpy.random", "shipbase.trajectory", "multiprocessing.connection", "email.parser",
               "encodings.idna")


#: ``--connect-port-file``: how long the vessel waits for the port (its autopilot's start-up, seconds
#: on a loaded machine; whoever started both stops it sooner if that autopilot fails)
PORT_FILE_WAIT_S = 120.0


def run_imports(argv) -> tuple[str, ...]:
    """:data:`RUN_IMPORTS`, and the CAN modules when this run's link is CAN (``--link``, or the
    scenario's ``hil.command_link``)."""
    can = can_setup.run_imports(argv)
    return RUN_IMPORTS + can + ("plant_emulator.can_nodes",) if can else RUN_IMPORTS


def open_can_nodes(sc, config_path: str, args):
    """(CanPort, nodes) of the scenario's [can] section; ConfigError or
    CanPortError (one line) on anything wrong."""
    # python-can and cantools load only when CAN is used
    from drivers.can_link import CanPort
    from plant_emulator.can_nodes import DbcNodes, DroneCanNodes

    codec = can_setup.check_can(sc, config_path)  # the DBC codec, None for DroneCAN
    cfg = sc.can
    if cfg.profile == "dronecan":
        nodes = DroneCanNodes(cfg, sc.vessel, can_setup.software_version())
    else:
        nodes = DbcNodes(cfg, codec, sc.vessel)
    port = CanPort.open(cfg, interface=args.can_interface, channel=args.can_channel)
    return port, nodes


def record_to(emu: Emulator, recorder) -> None:
    """Attach the vessel's rows (ground truth, sensors, commands) and events to a recorder."""
    emu.recorder = recorder
    sc = emu.sc
    for ent, text in recording.scenario_texts(sc).items():
        recorder.static_text(ent, text)
    recorder.static_map(recording.reference_path(sc.make_trajectory(), sc.duration_s), sc.vessel.length_m,
                        sc.vessel.beam_m)
    emap = EMULATOR_ROW.entity_map(can=emu.can_nodes is not None)
    recorder.attach(emu.rows, 0, recording.columns_for(emu.COLUMNS, emap), pose=(1, 2, 3), time_scale=1e-6)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plant-emulator", description="the plant emulator: the ship, its environment, "
                                "actuators and a GNSS-aided INS, speaking MAVLink 2 as a boat does")
    p.add_argument("--config", required=True, help="scenario TOML")
    p.add_argument("--connect", required=True, help="MAVLink connection string, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--connect-port-file", metavar="PATH",
                   help="the port of --connect (given as HOST:0) is the one written to PATH (an autopilot's "
                        "--port-file), waited for up to 120 s: how shiphil run starts both at once")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="realtime")
    p.add_argument("--duration", type=float, metavar="S")
    p.add_argument("--sensors", choices=["none", "rtk-ins", "standalone-gnss"])
    p.add_argument("--profile", choices=["hil", "ardupilot"], help="command profile")
    p.add_argument("--vessel-profile", metavar="NAME",
                   help=f"the vessel on the wire (hil.vessel_profile): {' or '.join(VESSEL_PROFILES)}")
    can_setup.add_arguments(p)
    p.add_argument("--tlog", metavar="PATH.tlog",
                   help="write every MAVLink frame sent and received to this telemetry log (MAVProxy's format)")
    p.add_argument("--history", metavar="PATH.npz", help="write the ground truth per step here as it goes (.hist, or .npz assembled at the end)")
    p.add_argument("--signing-key", metavar="PATH",
                   help="MAVLink 2 signing with the 32-byte key in PATH (hil.signing.key_file): sign every frame, "
                        "drop every frame not signed with it")
    recording.add_arguments(p, peer="autopilot")
    return p


def main(argv: list[str] | None = None) -> int:
    if stopping.entry_script("plant-emulator"):  # the console script: this process is ours
        stopping.imports_done(run_imports(sys.argv[1:] if argv is None else argv))
    return stopping.run_main("plant-emulator", _main, argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)  # SIGINT/SIGTERM: stopping.run_main, from the first line
    try:
        if args.vessel_profile is not None:  # checked here: a flag's mistake names the flag
            check_vessel_profile(args.vessel_profile, args.mode, "--vessel-profile")
        sc = apply_cli_overrides(load_scenario(args.config, duration_s=args.duration), sensors=args.sensors,
                                 command_profile=args.profile, command_link=args.link,
                                 vessel_profile=args.vessel_profile)
        check_mode(sc, args.mode, args.config)
        check_vessel_profile(sc.hil.vessel_profile, args.mode, f"{args.config}: hil.vessel_profile")
        signing = open_signing(sc.hil.signing, args.config, args.signing_key, "vessel")
        can = open_can_nodes(sc, args.config, args) if sc.hil.command_link == "can" else None
        try:
            connect = args.connect
            if args.connect_port_file:
                if not connect.endswith(":0"):
                    raise LinkError(f"--connect-port-file: --connect {connect!r} must end in :0 (the port is the file's)")
                port = await_port_file(args.connect_port_file, PORT_FILE_WAIT_S, "--connect-port-file")
                connect = f"{connect[:-2]}:{port}"
            link = MavLink.open(connect, sc.hil.vessel_system_id, sc.hil.vessel_component_id, tlog=args.tlog)
        except BaseException:  # a link mistake, or a stop while it waited for the port
            if can is not None:
                can[0].close()
            raise
        if signing is not None:
            link.use_signing(signing)
        # commands are the autopilot's: the endpoint of its first valid frame
        link.lock_source(sc.hil.autopilot_system_id, heartbeat=False, peer="autopilot")
    except UsageError as exc:  # config, link, bus: the user's mistake, one line
        print(f"plant-emulator: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    emu = Emulator(sc, link, args.mode, can=can)
    recorder = recording.from_arguments(args)
    if recorder is not None:
        record_to(emu, recorder)
    hist = HistoryOutput(args.history, emu.rows) if args.history else None
    if not emu.rows.sinks:  # neither recorded nor written: nothing is kept either
        emu.rows.add_sink(lambda arr: None)
    rc = 0
    try:
        emu.run(sc.duration_s)
    except KeyboardInterrupt:
        print("plant-emulator: stopped by signal", file=sys.stderr)
    except ShiphilError as exc:
        print(f"plant-emulator: {exc}", file=sys.stderr)
        rc = exc.exit_code
    finally:
        link.close()
        if can is not None:
            can[0].close()
        emu.rows.flush()  # the last rows to the history and the recorder
        if recorder is not None:
            recorder.close()  # every row up to the stop, and the footer
        if hist is not None:
            hist.close({
                "latency_hist": emu.latency_histogram().to_dict(),
                "watchdog_events": emu.watchdog_events,
                "loop_wall_s": emu.loop_wall_s,
                "commands_ok": emu.commands_ok,
                "commands_bad": emu.commands_bad,
                **emu.commands.counts(),
                **{f"services_{k}": v for k, v in emu.services.counts.items()},
                **{f"link_{k}": v for k, v in link.stats().items()},
            })
    return rc


if __name__ == "__main__":
    sys.exit(main())
