"""``shiphil vessel-check``: a preflight of a vessel before the autopilot drives it.

    shiphil vessel-check --connect URL [--profile ardupilot|hil] [--seconds S] [--config FILE]
                         [--signing-key PATH]

Listens for a few seconds as the autopilot would (its HEARTBEAT at 1 Hz, the
stream-rate requests, SYSID_MYGCS with the ``ardupilot`` profile: the same
code, autopilot/ports.py MavlinkStateSource) and prints what it found and
what is wrong: the vessel's type and autopilot, armed and mode, each stream's
measured rate against what the autopilot needs, the fix, SYSID_MYGCS against
our system id, and the ArduPilot parameters to set. Sends no command.

Signing (``--signing-key PATH`` or the scenario's ``[hil.signing]``, as
``shiphil run`` takes them): every frame it sends is signed and every frame
it receives must be signed with the same key, by the autopilot's own
machinery (drivers/signing.py through drivers/mavlink_link.py, its link id,
its timestamps in ``KEY.autopilot.state``: the check speaks for the
autopilot); the report's "signing" line counts what was dropped (unsigned,
bad signature, replayed, timestamps from the future). Without a key, a
vessel that signs is a BAD line too: it drops what the autopilot would send.

Exit 0 when the vessel is usable as it is, 1 when it is not, 2 on bad input
(unknown profile, bad connection string, bad config: one line).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

from drivers.mav import mavlink2
from drivers.mavlink_codec import STREAM_OF_MESSAGE, STREAM_PARAM, encode_heartbeat, enum_name
from shipbase.clock import WALL
from shipbase.errors import UsageError

PROFILES = ("ardupilot", "hil")
MIN_SECONDS = 3.0  # the rates are measured over 2 s once the requests are answered


@dataclass
class Finding:
    what: str
    found: str
    ok: bool


@dataclass
class Report:
    url: str
    profile: str
    findings: list[Finding] = field(default_factory=list)
    params: list[str] = field(default_factory=list)  # ArduPilot parameters to set
    notes: list[str] = field(default_factory=list)

    @property
    def usable(self) -> bool:
        return bool(self.findings) and all(f.ok for f in self.findings)

    def add(self, what: str, found: str, ok: bool) -> None:
        self.findings.append(Finding(what, found, ok))

    def text(self) -> str:
        lines = [f"vessel-check on {self.url} (command profile {self.profile})"]
        w = max(len(f.what) for f in self.findings) if self.findings else 0
        for f in self.findings:
            lines.append(f"  {'ok ' if f.ok else 'BAD'}  {f.what:<{w}}  {f.found}")
        for n in self.notes:
            lines.append(f"  note: {n}")
        if self.params:
            lines.append("ArduPilot parameters to set on the vessel:")
            lines.extend(f"  {p}" for p in self.params)
        lines.append("usable: yes" if self.usable else "usable: NO (see BAD above)")
        return "\n".join(lines)


def run_check(source, link, hil, seconds: float, clock=WALL) -> Report:
    """Listen on ``link`` through ``source`` (a MavlinkStateSource on ``clock``)
    for ``seconds`` and judge what came."""
    deadline = clock.now() + seconds
    last_hb = -math.inf
    est = None
    lines: list[tuple[str, bool]] = []
    while clock.now() < deadline:
        now = clock.now()
        if now - last_hb >= 1.0:
            link.send(encode_heartbeat(link.mav, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID))
            last_hb = now
        e = source.poll(min(0.05, max(0.0, deadline - now)))
        if e is not None:
            est = e
        lines += [(text, alarm) for _, text, alarm in source.service()]
    return judge(source, hil, est, lines, seconds)


def _param_lines(hil, profile: str, ours: int) -> list[str]:
    out = []
    if profile == "ardupilot":
        out += [f"SYSID_MYGCS = {ours} (MAV_GCS_SYSID in 4.7+): Rover obeys MANUAL_CONTROL only from this system id "
                f"(default 255; or run the autopilot with hil.autopilot_system_id = the vessel's value)",
                "FS_GCS_ENABLE = 1 (default 0, off): the vessel's own failsafe (FS_ACTION, after FS_TIMEOUT) when "
                "the autopilot's HEARTBEATs stop",
                f"RC_OVERRIDE_TIME = 1..3 s (default 3): how long the last MANUAL_CONTROL holds if the autopilot "
                f"goes quiet (it sends one every {1.0 / hil.ins_rate_hz * 1e3:.0f} ms)"]
    streams: dict[int, float] = {}
    pos = "LOCAL_POSITION_NED" if hil.position_source == "local" else "GLOBAL_POSITION_INT"
    for name, hz in ((pos, hil.ins_rate_hz), ("ATTITUDE", hil.ins_rate_hz), ("GPS_RAW_INT", hil.gnss_rate_hz)):
        sid = STREAM_OF_MESSAGE[name]
        streams[sid] = max(streams.get(sid, 0.0), hz)
    if profile == "ardupilot":
        out += [f"SRn_{STREAM_PARAM[sid]} >= {hz:g} (MAVn_{STREAM_PARAM[sid]} in 4.7+; n = the port's MAVLink "
                f"channel) unless the vessel accepts MAV_CMD_SET_MESSAGE_INTERVAL" for sid, hz in streams.items()]
        out.append("mode MANUAL (or ACRO, STEERING) and armed, by a human (or autopilot --set-mode MANUAL --arm)")
    return out


def signing_line(stats: dict, signed: bool) -> tuple[str, bool] | None:
    """The report's "signing" line from the link's counters (drivers/mavlink_link.py
    ``stats()``): (what was found, ok), or None when there is nothing to say
    (signing off on both ends)."""
    peer_signs = stats.get("peer_signs", 0)
    if not signed:
        if peer_signs:
            return (f"the vessel signs its frames ({peer_signs} datagrams) and we do not: it drops what the "
                    "autopilot sends; give the same key (--signing-key or hil.signing.key_file)", False)
        return None
    kinds = (("rejected_unsigned", "unsigned"), ("rejected_bad_signature", "with a bad signature (another key, "
             "or forged)"), ("rejected_replay", "replayed"), ("rejected_future", "stamped more than 60 s ahead"))
    dropped = [f"{stats.get(k, 0)} {what}" for k, what in kinds if stats.get(k, 0)]
    accepted = stats.get("rx_frames", 0)
    bad = any(stats.get(k, 0) for k in ("rejected_unsigned", "rejected_bad_signature", "rejected_future"))
    text = f"on: {accepted} signed frames accepted"
    text += f"; dropped {', '.join(dropped)}" if dropped else ", none dropped"
    if stats.get("rejected_unsigned", 0) and not accepted:
        text += ": is signing on at the vessel?"
    return text, accepted > 0 and not bad


def judge(source, hil, est, lines, seconds: float) -> Report:
    """The report of what ``source`` saw (pure: no I/O)."""
    profile = source.profile
    ours = source.link.mav.srcSystem
    r = Report(source.describe().strip("'"), profile)
    link = source.link
    sig = signing_line(link.stats() if hasattr(link, "stats") else {}, getattr(link, "_signing", None) is not None)
    if sig is not None:
        r.add("signing", *sig)
    w = source.watch
    hb = w.last
    if hb is None:
        r.add("HEARTBEAT", f"none from system {w.system} component {w.component} in {seconds:g} s "
                           f"(check --connect and hil.vessel_system_id)", False)
        r.params = _param_lines(hil, profile, ours)
        return r
    wrong = w.wrong_type()
    r.add("vessel", f"system {hb.system}: {hb.type_name}, autopilot {hb.autopilot_name}", wrong is None)
    mismatch = w.profile_mismatch()
    if mismatch is not None:
        r.add("command profile", mismatch, False)
    if profile == "ardupilot" and hb.autopilot != mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
        r.notes.append(f"the autopilot is {hb.autopilot_name}, not ArduPilot: the ardupilot profile's mode "
                       "numbers are Rover's")
    why = w.why_not(source.now())
    r.add("armed and mode", w.describe() + ("" if why is None else f": {why}"), why is None)
    t = source.now()
    for name, need in source.needed.items():
        got = source.monitor.rate(name, t)
        ok = got >= source.monitor.slow_fraction * need
        r.add(f"{name}", f"{got:.1f} Hz (needs {need:g} Hz)", ok)
    fix = source.asm.fix_type
    if fix is None:
        r.add("fix", "no GPS_RAW_INT", False)
    else:
        fresh = est is not None and est.fix_ok
        r.add("fix", f"{enum_name('GPS_FIX_TYPE', fix)}" + ("" if fresh or fix < 3 else " (not recent)"),
              fresh and fix >= mavlink2.GPS_FIX_TYPE_3D_FIX)
    missing = source.missing()
    if missing is not None and fix is not None and fix >= 3:
        r.add("state", missing, False)
    if profile == "ardupilot":
        params = source._params
        name = next((n for n in source.PARAM_NAMES if n in params), None)
        if name is None:
            r.add("SYSID_MYGCS", f"not answered (PARAM_REQUEST_READ): it must be {ours}, our system id", False)
        else:
            v = int(round(params[name]))
            r.add("SYSID_MYGCS", f"{name} = {v}, ours {ours}" + ("" if v == ours else
                  f": MANUAL_CONTROL from us is ignored"), v == ours)
    for text, alarm in lines:
        if "SET_MESSAGE_INTERVAL" in text or "REQUEST_DATA_STREAM" in text:
            r.notes.append(text)
    r.params = _param_lines(hil, profile, ours)
    return r


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("vessel-check", help="preflight: what a vessel sends and what to set before the autopilot drives it")
    p.add_argument("--connect", required=True, help="MAVLink connection string, e.g. udpin:127.0.0.1:14550")
    p.add_argument("--profile", help="command profile: ardupilot or hil (default: the --config scenario's "
                                     "hil.command_profile; ardupilot without --config)")
    p.add_argument("--seconds", default="5", help=f"how long to listen (>= {MIN_SECONDS:g}, default 5)")
    p.add_argument("--config",
                   help="scenario whose [hil] settings (system ids, rates, position source, signing, command "
                        "profile) apply (default paper_line, with the ardupilot profile)")
    p.add_argument("--signing-key", metavar="PATH",
                   help="MAVLink 2 signing with the 32-byte key in PATH (as shiphil run; replaces hil.signing.key_file): "
                        "sign what is sent, drop and count what is not signed with it")
    return p


def parse(args) -> tuple[str, float]:
    """The profile (None: the scenario's) and seconds of the arguments, or UsageError (one line)."""
    if args.profile is not None and args.profile not in PROFILES:
        raise UsageError(f"--profile: {args.profile!r}: unknown profile (ardupilot, hil)")
    try:
        seconds = float(args.seconds)
    except ValueError:
        raise UsageError(f"--seconds: {args.seconds!r}: not a number") from None
    if not (MIN_SECONDS <= seconds <= 600.0):
        raise UsageError(f"--seconds: {args.seconds!r}: must be {MIN_SECONDS:g}..600 s (rates are measured over 2 s "
                         "after the requests are answered)")
    return args.profile, seconds


def checked_scenario(config: str | None, profile: str | None):
    """(the scenario's path, the scenario) the check speaks for: ``config`` (a file or a
    shipped name) with its own ``hil.command_profile`` unless ``profile`` replaces it;
    without ``config``, paper_line's settings with the ardupilot profile (a boat checked
    without a scenario is an ArduPilot's)."""
    from shipbase.config import apply_cli_overrides, load_scenario
    from shipbase.resources import scenario_path

    if config is None and profile is None:
        profile = "ardupilot"
    path = scenario_path(config or "paper_line")
    return path, apply_cli_overrides(load_scenario(path), command_profile=profile)


def main(args) -> int:
    """The subcommand (shiphil/cli.py): 0 usable, 1 not, UsageError on bad input."""
    from autopilot.ports import MavlinkStateSource
    from drivers.link import parse_connection
    from drivers.mavlink_link import MavLink
    from drivers.signing import open_signing
    profile, seconds = parse(args)
    parse_connection(args.connect)  # a bad string is one line before anything is loaded
    config, sc = checked_scenario(args.config, profile)
    profile = sc.hil.command_profile
    hil = sc.hil
    # the autopilot's signing: its key, link id and timestamps (the check speaks for it)
    signing = open_signing(hil.signing, config, getattr(args, "signing_key", None), "autopilot")
    try:
        link = MavLink.open(args.connect, hil.autopilot_system_id, hil.autopilot_component_id)
    except BaseException:
        if signing is not None:
            signing.close()
        raise
    if signing is not None:
        link.use_signing(signing, peer="vessel")
    try:
        source = MavlinkStateSource(link, hil, WALL, profile)
        report = run_check(source, link, hil, seconds)
    finally:
        link.close()
    print(report.text())
    return 0 if report.usable else 1

