"""Signing on one side only, or a source lock pinned elsewhere (issue 13, bad input):
the one line says why nothing was heard, naming signing or the lock, not only "no
HEARTBEAT". Real processes on 127.0.0.1, a 2 s connect timeout."""

import os
import subprocess
import sys

import pytest

from shiphil.bridge import free_udp_port
from tests.conftest import scenario_copy

PY = sys.executable
HIL = "[hil]\nconnect_timeout_s = 2.0\n"


def _key(tmp_path, name: str) -> str:
    p = tmp_path / name
    p.write_bytes(os.urandom(32))
    p.chmod(0o600)
    return str(p)


def _pair(cfg, mode: str, ap_s: float, emu_s: float, ap_extra=(), emu_extra=(), foreground: str = "autopilot"):
    """Both processes on one port: ``foreground`` runs to its end, the other in the
    background (killed after). Returns the foreground's CompletedProcess."""
    port = free_udp_port()
    common = ["--config", str(cfg), "--mode", mode]
    ap = [PY, "-m", "shiphil.autopilot_app", *common, "--duration", repr(ap_s),
          "--connect", f"udpin:127.0.0.1:{port}", *ap_extra]
    emu = [PY, "-m", "shiphil.emulator_app", *common, "--duration", repr(emu_s),
           "--connect", f"udpout:127.0.0.1:{port}", *emu_extra]
    fg, bg = (ap, emu) if foreground == "autopilot" else (emu, ap)
    other = subprocess.Popen(bg, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        out = subprocess.run(fg, capture_output=True, text=True, timeout=60)
    finally:
        other.kill()
        _, other_stderr = other.communicate()
    out.other_stderr = other_stderr
    return out


def _no_heartbeat_line(ap) -> str:
    last = ap.stderr.strip().splitlines()[-1]
    assert ap.returncode == 2 and "Traceback" not in ap.stderr, ap.stderr
    assert last.startswith("autopilot: error: no HEARTBEAT from vessel system 1 on "), last
    assert " within 2 s; " in last, last
    return last


@pytest.mark.parametrize(
    ("ap_key", "emu_key", "expect"),
    [
        ("a.key", None, "unsigned frames were dropped: signing is on here (hil.signing or --signing-key), "
                        "is it on at the vessel with the same key?"),
        ("a.key", "b.key", "frames signed with another key were dropped: the vessel's key is not this one"),
    ],
)
def test_the_autopilots_line_names_signing_when_only_one_side_has_the_key(tmp_path, ap_key, emu_key, expect):
    ap = _pair(scenario_copy(tmp_path, "paper_line", HIL), "realtime", 5, 8,
               ap_extra=["--signing-key", _key(tmp_path, ap_key)],
               emu_extra=["--signing-key", _key(tmp_path, emu_key)] if emu_key else [])
    last = _no_heartbeat_line(ap)
    assert last.endswith(expect), last


def test_a_signing_vessel_and_an_unsigned_autopilot_is_an_alarm_naming_the_key(tmp_path):
    """The other way round the autopilot hears the vessel (a side that does not sign
    takes signed frames, as MAVLink's spec has it) while the vessel drops its commands:
    the autopilot runs, saying so once a second; the vessel never applies a command."""
    ap = _pair(scenario_copy(tmp_path, "paper_line", HIL), "realtime", 3, 6,
               emu_extra=["--signing-key", _key(tmp_path, "a.key")])
    alarms = [ln for ln in ap.stderr.splitlines() if "the vessel signs and we do not, so it drops what we send: "
              "give this process the same key (hil.signing.key_file or --signing-key)" in ln]
    assert ap.returncode == 0 and len(alarms) >= 2, ap.stderr  # about once a second
    emu_err = ap.other_stderr
    assert "commands engaged" not in emu_err and "unsigned" in emu_err, emu_err


def test_a_lockstep_vessel_that_signs_names_the_unsigned_autopilot(tmp_path):
    """Lockstep, the vessel signs and the autopilot does not: the vessel never gets an
    answer it accepts, and its one line at the connect timeout says why."""
    emu = _pair(scenario_copy(tmp_path, "paper_line", HIL), "lockstep", 5, 5,
                emu_extra=["--signing-key", _key(tmp_path, "a.key")], foreground="emulator")
    last = emu.stderr.strip().splitlines()[-1]
    assert emu.returncode == 1 and "Traceback" not in emu.stderr, emu.stderr
    assert last.startswith("plant-emulator: lockstep: no ") and " answering t = 0.000 s within 2 s; " in last, last
    assert last.endswith("unsigned frames were dropped: signing is on here (hil.signing or --signing-key), "
                         "is it on at the autopilot with the same key?"), last


def test_a_vessel_endpoint_pinned_elsewhere_is_named_in_the_line(tmp_path):
    """hil.vessel_endpoint names another endpoint than the vessel's: nothing of the
    vessel is taken, and the autopilot's line says the source lock dropped it."""
    cfg = scenario_copy(tmp_path, "paper_line", HIL + 'vessel_endpoint = "127.0.0.1:9"\n')
    last = _no_heartbeat_line(_pair(cfg, "realtime", 5, 8))
    assert last.endswith("frames claiming the vessel's system id from another endpoint were dropped "
                         "(the source lock)"), last
