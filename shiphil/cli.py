"""``shiphil``: the user's entry point.

    shiphil run SCENARIO.toml|NAME --mode offline [--controller nftsmc|smc]
                [--duration S] [--actuators ideal|propeller_rudder] [--summary PATH.json] [--quiet]
    shiphil paper [--out DIR] [--actuators ...] [--quiet]
    shiphil demo
    shiphil campaign FILE.toml|NAME [--out DIR] [--workers N] [--address ADDR] [--resume]
                     [--record failures|all|none]
    shiphil campaign-report DIR

A user mistake (bad file, bad field, bad option) prints one line on stderr and
exits with code 2; nothing runs. A stop signal (Ctrl-C, SIGTERM) before the
run started, while shiphil is still importing (numpy, pydantic, the command's
modules: most of its first second), prints one line, "shiphil: stopped by
signal before the run started", and exits 130 (as an interrupted run does).
"""

from __future__ import annotations

import os
import signal
import sys
import threading


def _stopped_before_the_run(signum, frame) -> None:
    """A stop signal while shiphil is importing: nothing is open yet, so say so and go at
    once (raised as KeyboardInterrupt instead, it came out of an import as a traceback, or as
    an ImportError of numpy's). 130, shipbase.errors.EXIT_INTERRUPTED: not imported yet."""
    os.write(2, b"shiphil: stopped by signal before the run started\n")
    os._exit(130)


def _hold_stop_signals() -> None:
    """SIGINT and SIGTERM end the process with one line until :func:`main` hands them to
    shiphil.stopping, once the command's modules are imported."""
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, _stopped_before_the_run)


# Run as the command (the ``shiphil`` script, ``python -m shiphil.cli``): from here, before
# the heavy imports below. Imported by anything else (tests, scripts): left alone.
if __name__ == "__main__" or os.path.basename(sys.argv[0] if sys.argv else "") in ("shiphil", "shiphil.exe"):
    _hold_stop_signals()
    # OpenBLAS's thread pool off before numpy loads (shiphil.stopping.single_threaded_blas):
    # this process and the children it starts inherit it
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # after the handler: these imports are most of the start-up
import json
import time
from pathlib import Path

from shipbase.config import ConfigError
from shipbase.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, RunError, ShiphilError
from shipbase.resources import campaign_path, scenario_path
from shiphil import stopping


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints usage too)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _summary(hist, scenario) -> dict:
    return {
        "scenario": scenario.name,
        "controller": hist.controller,
        "mode": hist.mode,
        "duration_s": hist.duration_s,
        "control_rate_hz": hist.control_rate_hz,
        "actuators": scenario.actuators,
        "metrics": hist.metrics(scenario.metrics.convergence_band_m),
    }


def _rrd_path(args, scenario, kind: str) -> str | None:
    """--rrd PATH, or a default under runs/; None when streaming to a viewer
    or with --no-record."""
    if args.viewer or args.no_record:
        return None
    if args.rrd:
        return args.rrd
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return str(Path("runs") / f"{scenario.name}-{kind}-{args.mode}-{stamp}.rrd")


def _check_signing_key(args, scenario, path: str) -> None:
    """The bridge modes' ``[hil.signing] key_file`` read now, as ``--signing-key`` is (which
    replaces it): a bad key is one line naming the scenario and the field, before any child
    starts (each child would say it and the run fail, exit 1)."""
    if args.mode == "offline" or args.signing_key is not None or not scenario.hil.signing.key_file:
        return
    from drivers.signing import load_key

    try:
        load_key(scenario.hil.signing.key_file)
    except ShiphilError as exc:
        raise ConfigError(f"{path}: hil.signing.key_file: {exc}") from None


def _cmd_run(args) -> int:
    from shipbase.config import load_scenario
    from shiphil.metrics import format_metrics_table
    from shiphil.offline import run_offline

    path = str(scenario_path(args.scenario))  # a file, or a shipped scenario's name
    scenario = load_scenario(path, duration_s=args.duration, actuators=args.actuators)
    _check_signing_key(args, scenario, path)  # the scenario's key: one line, exit 2, nothing started
    if args.actuators and args.mode != "offline":
        raise ConfigError("--actuators: only with --mode offline (the processes read the scenario file)")
    if args.signing_key is not None and args.mode != "offline":  # a bad key: one line, exit 2, nothing started
        from drivers.signing import load_key

        load_key(args.signing_key)
    if args.mode == "offline":  # the link's options: never silently ignored (README "Impairment" for --impair)
        for flag, given in (("--impair", args.impair), ("--profile", args.profile), ("--link", args.link),
                            ("--signing-key", args.signing_key),
                            ("--resume-mission" if args.mission == "resume" else "--new-mission", args.mission)):
            if given is not None:
                what = "to impair" if flag == "--impair" else "nor processes"
                raise ConfigError(f"{flag}: realtime or lockstep only (mode 'offline' has no link {what})")
    controllers = [args.controller] if args.controller else [scenario.controller.kind]
    from autopilot.feasibility import check_reference

    finding = check_reference(scenario.make_trajectory(), scenario.duration_s, scenario.vessel, scenario.actuators)
    if finding is not None:  # a warning, not an error: the user may want to see it fail
        print(f"shiphil: warning: {scenario.name}: {finding.message(scenario.actuators)}", file=sys.stderr)
    rrds = {kind: _rrd_path(args, scenario, kind) for kind in controllers}
    # the outputs checked before the run: a path that cannot be written is one line, exit 2,
    # not a traceback once the run is done and its results are lost
    for rrd in rrds.values():
        if rrd is not None:
            check_writable(rrd, "--rrd" if args.rrd else "the recording")
    if args.summary:
        check_writable(args.summary, "--summary")
    rows, summaries = [], []
    for kind in controllers:
        t0 = time.perf_counter()
        rrd = rrds[kind]
        if args.mode == "offline":
            hist = run_offline(scenario, kind, rrd=rrd, viewer=args.viewer, sensors=args.sensors,
                               state_filter=args.filter, progress=not args.quiet)
            summ = _summary(hist, scenario)
            summ["sensors"] = hist.sensors
            summ["alarms"] = [text for _, text in hist.events]
            for t, text in hist.events:
                print(f"alarm at t = {t:.1f} s: {text}", file=sys.stderr)
        else:
            from shiphil.bridge import run_bridge, summarise

            run = run_bridge(path, scenario, args.mode, kind, args.profile, args.sensors, args.duration,
                             state_filter=args.filter, rrd=rrd, viewer=args.viewer, link=args.link,
                             progress=not args.quiet, signing_key=args.signing_key, mission=args.mission,
                             impair=args.impair)
            summ = summarise(run, scenario, kind, args.mode)
            # the children's stderr is read only at the end: their alarms are said here
            for text in summ["alarms"][:MAX_ALARMS_SAID]:
                print(f"alarm: {text}", file=sys.stderr)
            if len(summ["alarms"]) > MAX_ALARMS_SAID:
                print(f"alarm: ... and {len(summ['alarms']) - MAX_ALARMS_SAID} more (all in the summary's "
                      "\"alarms\" and the recording's /log/events)", file=sys.stderr)
        if rrd is not None:
            summ["recording"] = str(rrd)
            print(f"recording: {rrd}")
        summ["wall_time_s"] = time.perf_counter() - t0
        summaries.append(summ)
        rows.append((kind.upper(), summ["metrics"]))
    # (the description is the file's: an --actuators that replaces its actuators is said beside it)
    print(f"{scenario.name}: {scenario.description} ({args.mode}, {scenario.control_rate_hz:g} Hz"
          + (f", {scenario.actuators} actuators by --actuators)" if args.actuators else ")"))
    print(format_metrics_table(rows))
    for summ in summaries:
        if "timing" in summ:
            tm, ln = summ["timing"], summ["link"]
            print(
                f"{summ['controller']}: {tm['realtime_factor']:.0f}x real time, lateness p99 "
                f"{tm['lateness_ms']['p99']:.3f} ms, compute p99 {tm['compute_us']['p99']:.0f} us, "
                f"rx {ln['rx_frames']} frames ({ln['bad_frames']} bad), {ln['tx_commands']} commands, "
                f"{ln['failsafe_events']} failsafe events, {len(summ['alarms'])} alarm"
                + ("" if len(summ["alarms"]) == 1 else "s")
                + (f", {tm['steps_skipped']} steps skipped by a held-up loop (the longest hold-up "
                   f"{tm['held_up_max_ms']:.0f} ms)" if tm.get("steps_skipped") else "")
            )
    if args.summary:
        text = json.dumps(summaries[0] if len(summaries) == 1 else summaries, indent=2) + "\n"
        try:
            Path(args.summary).write_text(text)
        except OSError as exc:  # writable a moment ago (a full disk?): the table above stays the result
            raise RunError(f"--summary {args.summary}: cannot be written: {exc.strerror or exc}") from None
    return 0


MAX_ALARMS_SAID = 20  # a bridge run's alarms on the console; the summary has them all


def _not_a_directory(p: Path, what: str, path) -> None:
    for d in (p, *p.parents):
        if d.exists():
            if not d.is_dir():
                raise ConfigError(f"{what} {path}: {d} is not a directory")
            return


def check_dir_writable(path, what: str) -> None:
    """The output directory ``path`` exists or can be made, and takes a file (probed with
    a temporary one), or a ConfigError naming it: before the work, not a traceback after."""
    import tempfile

    p = Path(path)
    _not_a_directory(p, what, path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot be written: {exc.strerror or exc}") from None


def check_writable(path, what: str) -> None:
    """``path`` can be created or written (its directory made if need be), or a
    ConfigError naming it: probed by opening it for appending (a file made by the
    probe is removed again), which also catches what a permission test cannot
    (a read-only file system, /proc, a file where a directory must be)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} {path}: is a directory")
    _not_a_directory(p.parent, what, path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        existed = p.exists()
        with open(p, "ab"):
            pass
        if not existed:
            p.unlink()
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot be written: {exc.strerror or exc}") from None


def _cmd_paper(args) -> int:
    from shiphil.paper import make_paper

    out = Path(args.out)
    check_dir_writable(out, "--out")
    check_dir_writable(args.runs, "--runs")
    results = make_paper(out, actuators=args.actuators, runs_dir=args.runs, progress=not args.quiet)
    print((out / "results.md").read_text())
    print(f"figures and tables written to {out}/ ({len(results)} scenarios)")
    return 0


def _cmd_inspect(args) -> int:
    from shiphil.inspect import inspect_text, metrics_from_recording

    if args.json:
        check_writable(args.json, "--json")
    print(inspect_text(args.rrd, args.band))
    if args.json:
        Path(args.json).write_text(json.dumps(metrics_from_recording(args.rrd, args.band), indent=2) + "\n")
    return 0


def _cmd_compare(args) -> int:
    from shiphil.inspect import compare_text

    print(compare_text(args.rrd, args.band))
    return 0


def _cmd_report(args) -> int:
    from shiphil.paper import report

    check_dir_writable(args.out, "--out")
    for p in report(args.rrd, args.out):
        print(p)
    return 0


def _cmd_demo(args) -> int:
    """The straight line, both controllers, autopilot and emulator as two
    processes in lockstep over MAVLink on loopback; the comparison printed."""
    from shiphil.bridge import run_bridge, summarise
    from shipbase.config import load_scenario
    from shiphil.metrics import format_metrics_table

    path = scenario_path("paper_line")  # the shipped one, wherever shiphil is installed
    scenario = load_scenario(path, duration_s=args.duration)
    rows, notes = [], []
    for kind in ("nftsmc", "smc"):
        rrd = Path("runs") / f"demo-{scenario.name}-{kind}.rrd"
        run = run_bridge(str(path), scenario, "lockstep", kind, rrd=rrd, progress=not args.quiet)
        summ = summarise(run, scenario, kind, "lockstep")
        rows.append((kind.upper(), summ["metrics"]))
        tm, ln = summ["timing"], summ["link"]
        notes.append(
            f"{kind}: {tm['realtime_factor']:.0f}x real time over MAVLink/UDP, {ln['rx_frames']} frames in, "
            f"{ln['tx_commands']} commands out, {ln['failsafe_events']} failsafe events; recording {rrd}"
        )
    print(f"{scenario.name}: {scenario.description}")
    print(f"lockstep, autopilot and plant-emulator processes, {scenario.control_rate_hz:g} Hz, "
          f"sensors {scenario.hil.sensors}, command profile {scenario.hil.command_profile}")
    print(format_metrics_table(rows))
    print("\n".join(notes))
    return 0


def _cmd_campaign(args) -> int:
    """Every case of a campaign file on Ray; the table, summary and report in DIR."""
    from shiphil.campaign import default_out, run_campaign
    from shiphil.campaign_spec import load_campaign

    file = str(campaign_path(args.file))  # a file, or a shipped campaign's name
    spec = load_campaign(file)
    out = Path(args.out) if args.out else default_out(spec)
    planned = len(spec.cases) * len(spec.controllers)
    where = f"Ray at {args.address}" if args.address else f"local Ray, {args.workers or os.cpu_count()} workers"
    print(f"campaign {spec.name}: {len(spec.cases)} cases x {len(spec.controllers)} controllers = {planned} runs "
          f"({spec.data.mode}); {where}; results in {out}", file=sys.stderr)
    outcome = run_campaign(spec, out, workers=args.workers, address=args.address, resume=args.resume,
                           record=args.record)
    s = outcome.summary
    rates = ", ".join(f"{c} {100 * r:.1f}%" if r is not None else f"{c} -" for c, r in s["success_rate"].items())
    print(f"{s['name']}: {s['runs']}/{s['planned']} runs, ok {s['ok']}, failed {s['failed']}, errors {s['errors']}; "
          f"success rate {rates}; {s['ran_this_time']} run in {s['wall_s']:.1f} s")
    if outcome.interrupted:
        print(f"shiphil: interrupted: {s['runs']} of {s['planned']} runs kept in {out}; continue with: "
              f"shiphil campaign {file} --out {out} --resume", file=sys.stderr)
        return 130
    print(f"table: {out / 'results.parquet'} (and .csv); report: {out / 'report.md'}")
    return 0


def _cmd_campaign_report(args) -> int:
    from shiphil.campaign_report import write_report

    for p in write_report(args.dir):
        print(p)
    return 0


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n}: must be >= 1")
    return n


def _version() -> str:
    """The installed distribution's version (the package's own when run from a tree)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("shiphil")
    except PackageNotFoundError:
        from shiphil import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="shiphil", description="HIL autopilot bridge for underactuated ships")
    p.add_argument("--version", action="version", version=f"shiphil {_version()}")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="run a scenario")
    r.add_argument("scenario", help="scenario TOML file, or a shipped scenario's name (paper_line, can_line, ...)")
    r.add_argument("--mode", choices=["offline", "lockstep", "realtime"], default="offline")
    r.add_argument("--profile", choices=["hil", "ardupilot"], help="command profile (bridge modes)")
    r.add_argument("--sensors", choices=["none", "rtk-ins", "standalone-gnss"],
                   help="sensor profile (default: hil.sensors in the bridge modes, none offline)")
    r.add_argument("--filter", choices=["auto", "none", "complementary", "ekf"],
                   help="autopilot state filter (default hil.state_filter; auto: the EKF unless --sensors none)")
    r.add_argument("--link", choices=["mavlink", "can"],
                   help="command link (bridge modes; default hil.command_link): MAVLink, or the [can] bus")
    r.add_argument("--controller", choices=["nftsmc", "smc"])
    r.add_argument("--duration", type=float, metavar="S", help="override duration_s")
    r.add_argument("--actuators", choices=["ideal", "propeller_rudder"])
    r.add_argument("--summary", metavar="PATH.json", help="write the summary JSON here")
    r.add_argument("--rrd", metavar="PATH.rrd", help="Rerun recording (default runs/SCENARIO-CONTROLLER-MODE-TIME.rrd)")
    r.add_argument("--viewer", metavar="URL", help="stream to a running Rerun viewer (e.g. rerun+http://127.0.0.1:9876/proxy)")
    r.add_argument("--no-record", action="store_true", help="do not record")
    r.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    r.add_argument("--signing-key", metavar="PATH",
                   help="bridge modes: MAVLink 2 signing with the 32-byte key in PATH, passed to both processes")
    rm = r.add_mutually_exclusive_group()  # the autopilot's mission file, RUN.mission.json (README)
    rm.add_argument("--resume-mission", dest="mission", action="store_const", const="resume",
                    help="resume the unfinished mission of RUN.mission.json (bridge modes)")
    rm.add_argument("--new-mission", dest="mission", action="store_const", const="new",
                    help="start over even if RUN.mission.json holds an unfinished mission (bridge modes)")
    r.add_argument("--impair", metavar="SPEC", help="impair the link (realtime or lockstep; replaces [hil.impair]), e.g. "
                   "'loss=5%%,delay=20ms,jitter=10ms,dup=1%%,reorder=1%%,corrupt=0.1%%,outage=35s+2s,dir=both,seed=1'")
    r.set_defaults(func=_cmd_run)

    pp = sub.add_parser("paper", help="reproduce the paper's comparison (figures and table)")
    pp.add_argument("--out", default="docs/paper", help="output directory")
    pp.add_argument("--actuators", choices=["ideal", "propeller_rudder"])
    pp.add_argument("--runs", default="runs/paper", help="where the recordings of the runs go")
    pp.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    pp.set_defaults(func=_cmd_paper)

    i = sub.add_parser("inspect", help="a recording's summary: the metrics computed from the .rrd")
    i.add_argument("rrd", help="RUN.rrd")
    i.add_argument("--band", type=float, default=1.0, metavar="M", help="convergence band (m)")
    i.add_argument("--json", metavar="PATH", help="also write the metrics as JSON")
    i.set_defaults(func=_cmd_inspect)

    c = sub.add_parser("compare", help="runs side by side")
    c.add_argument("rrd", nargs="+", help="A.rrd B.rrd ...")
    c.add_argument("--band", type=float, default=1.0, metavar="M")
    c.set_defaults(func=_cmd_compare)

    rp = sub.add_parser("report", help="paper-style PNG figures from recordings")
    rp.add_argument("rrd", nargs="+", help="RUN.rrd [MORE.rrd ...]")
    rp.add_argument("--out", required=True, metavar="DIR")
    rp.set_defaults(func=_cmd_report)

    d = sub.add_parser("demo", help="the straight line, both controllers, lockstep over MAVLink")
    d.add_argument("--duration", type=float, metavar="S", help="a shorter (or longer) run than the scenario's")
    d.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    d.set_defaults(func=_cmd_demo)

    cp = sub.add_parser("campaign", help="many runs on Ray (local or a cluster): one table and figures")
    cp.add_argument("file", help="campaign TOML file, or a shipped campaign's name (demo, robustness)")
    cp.add_argument("--out", metavar="DIR", help="output directory (default runs/campaigns/NAME-TIME/)")
    cp.add_argument("--workers", type=_workers, metavar="N", help="parallel cases (default: the machine's cores)")
    cp.add_argument("--address", metavar="ADDR",
                    help="join a running Ray cluster (auto, ray://host:10001); default: start Ray locally")
    cp.add_argument("--resume", action="store_true", help="skip the runs already in DIR's results")
    cp.add_argument("--record", choices=["failures", "all", "none"], default="failures",
                    help="Rerun recordings kept in DIR/recordings/ (default: the runs that are not ok)")
    cp.set_defaults(func=_cmd_campaign)

    cr = sub.add_parser("campaign-report", help="redraw a campaign's figures and report.md")
    cr.add_argument("dir", metavar="DIR", help="the campaign's output directory")
    cr.set_defaults(func=_cmd_campaign_report)

    from shiphil import vessel_check

    vessel_check.add_parser(sub).set_defaults(func=_cmd_vessel_check)
    return p


def _cmd_vessel_check(args) -> int:
    from shiphil import vessel_check

    return vessel_check.main(args)


#: what each command imports when it starts (its own lazy imports): imported before
#: the stop signals go to shiphil.stopping, so a signal during them is "before the run
#: started" (one line), never a KeyboardInterrupt out of an import (or lost inside one:
#: shiphil.stopping.preload)
_COMMAND_MODULES = {
    "run": ("numpy", "numpy.random", "shipbase.config", "shipbase.trajectory", "shiphil.metrics", "shiphil.offline",
            "autopilot.feasibility", "shiphil.recording"),
    "paper": ("shiphil.paper",),
    "inspect": ("shiphil.inspect",),
    "compare": ("shiphil.inspect",),
    "report": ("shiphil.paper",),
    "demo": ("shiphil.bridge", "shipbase.config", "shiphil.metrics"),
    "campaign": ("shiphil.campaign", "shiphil.campaign_spec"),
    "campaign-report": ("shiphil.campaign_report",),
    "vessel-check": ("autopilot.ports", "drivers.link", "drivers.mavlink_link", "drivers.signing",
                     "shipbase.config"),
}


#: ``shiphil run`` in a bridge mode (its impairment proxy is resolved, and started, from here)
_BRIDGE_MODULES = ("shiphil.bridge", "shiphil.impair_proxy", "shiphil.launcher")
#: a recorded run: the recorders are forked from a forkserver (shiphil/recording.py)
_RECORDER_MODULES = ("multiprocessing.forkserver", "multiprocessing.popen_forkserver", "multiprocessing.connection")


def _import_command(args) -> None:
    mods = _COMMAND_MODULES.get(args.cmd, ())
    if args.cmd == "run" and getattr(args, "mode", "offline") != "offline":
        mods += _BRIDGE_MODULES
        from shiphil import can_setup

        try:
            path = str(scenario_path(args.scenario))
        except ConfigError:
            path = None  # the run says so, one line
        mods += can_setup.run_imports(["--link", args.link] if args.link else (), path)
    if args.cmd == "run" and not getattr(args, "no_record", True):
        mods += _RECORDER_MODULES
    stopping.preload(mods)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _import_command(args)  # run as the command: a stop signal until here is one line, exit 130
    if stopping.entry_script("shiphil", "shiphil.exe") or __name__ == "__main__":
        stopping.imports_done()
    try:
        # SIGTERM stops a run like Ctrl-C, once: the bridge then stops both children. Inside the
        # try: a signal taken between its two handlers being set is already the run's interrupt
        stopping.stop_once()
        return args.func(args)
    except ShiphilError as exc:  # a user mistake (2) or a failed run (1): one line
        print(f"shiphil: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("shiphil: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `shiphil inspect RUN.rrd | head`: the reader has what it wanted
        # (stdout to /dev/null, so that the interpreter's own flush at exit does not fail again)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
