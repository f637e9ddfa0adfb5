"""Signing on one side only, or a source lock pinned elsewhere (issue 13, bad input):
the one line says why nothing was heard, naming signing or the lock, not only "no
HEARTBEAT". Real processes on 127.0.0.1, a 2 s connect timeout; the pairs run concurrently."""

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tests.conftest import scenario_copy

PY = sys.executable
HIL = "[hil]\nconnect_timeout_s = 2.0\n"


def _key(tmp_path, name: str) -> str:
    p = tmp_path / name
    p.write_bytes(os.urandom(32))
    p.chmod(0o600)
    return str(p)


def _pair(cfg, mode: str, ap_s: float, emu_s: float, ap_extra=(), emu_extra=(), foreground: str = "autopilot"):
    """Both processes on one port (the autopilot binds a free one and names it in a port file,
    which the vessel waits for): ``foreground`` runs to its end, the other in the background
    (killed after). Returns the foreground's CompletedProcess."""
    pf = Path(tempfile.mkdtemp(prefix="shiphil-pair-")) / "ap.port"
    common = ["--config", str(cfg), "--mode", mode]
    ap = [PY, "-m", "shiphil.autopilot_app", *common, "--duration", repr(ap_s),
          "--connect", "udpin:127.0.0.1:0", "--port-file", str(pf), *ap_extra]
    emu = [PY, "-m", "shiphil.emulator_app", *common, "--duration", repr(emu_s),
           "--connect", "udpout:127.0.0.1:0", "--connect-port-file", str(pf), *emu_extra]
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


SIGN_CASES = {
    "ap_only": ("a.key", None, "unsigned frames were dropped: signing is on here (hil.signing or --signing-key), "
                               "is it on at the vessel with the same key?"),
    "other_key": ("a.key", "b.key", "frames signed with another key were dropped: the vessel's key is not this one"),
}


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """The five pairs of this file, independent, run three at a time (each waits seconds for
    a connect timeout or its duration)."""
    from concurrent.futures import ThreadPoolExecutor

    def d(name):
        return tmp_path_factory.mktemp(name)

    jobs = {}
    for name, (ap_key, emu_key, _) in SIGN_CASES.items():
        t = d(name)
        jobs[name] = (scenario_copy(t, "paper_line", HIL), "realtime", 5, 8,
                      dict(ap_extra=["--signing-key", _key(t, ap_key)],
                           emu_extra=["--signing-key", _key(t, emu_key)] if emu_key else []))
    t = d("vessel_signs")
    jobs["vessel_signs"] = (scenario_copy(t, "paper_line", HIL), "realtime", 3, 6,
                            dict(emu_extra=["--signing-key", _key(t, "a.key")]))
    t = d("lockstep_vessel_signs")
    jobs["lockstep_vessel_signs"] = (scenario_copy(t, "paper_line", HIL), "lockstep", 5, 5,
                                     dict(emu_extra=["--signing-key", _key(t, "a.key")], foreground="emulator"))
    t = d("pinned")
    jobs["pinned"] = (scenario_copy(t, "paper_line", HIL + 'vessel_endpoint = "127.0.0.1:9"\n'), "realtime", 5, 8, {})
    with ThreadPoolExecutor(3) as pool:  # three at a time: a pair's start-up stays well inside 2 s
        futs = {k: pool.submit(_pair, *args[:4], **args[4]) for k, args in jobs.items()}
        return {k: f.result() for k, f in futs.items()}


@pytest.mark.parametrize("case", list(SIGN_CASES))
def test_the_autopilots_line_names_signing_when_only_one_side_has_the_key(pairs, case):
    last = _no_heartbeat_line(pairs[case])
    assert last.endswith(SIGN_CASES[case][2]), last


def test_a_signing_vessel_and_an_unsigned_autopilot_is_an_alarm_naming_the_key(pairs):
    """The other way round the autopilot hears the vessel (a side that does not sign
    takes signed frames, as MAVLink's spec has it) while the vessel drops its commands:
    the autopilot runs, saying so once a second; the vessel never applies a command."""
    ap = pairs["vessel_signs"]
    alarms = [ln for ln in ap.stderr.splitlines() if "the vessel signs and we do not, so it drops what we send: "
              "give this process the same key (hil.signing.key_file or --signing-key)" in ln]
    assert ap.returncode == 0 and len(alarms) >= 2, ap.stderr  # about once a second
    emu_err = ap.other_stderr
    assert "commands engaged" not in emu_err and "unsigned" in emu_err, emu_err


def test_a_lockstep_vessel_that_signs_names_the_unsigned_autopilot(pairs):
    """Lockstep, the vessel signs and the autopilot does not: the vessel never gets an
    answer it accepts, and its one line at the connect timeout says why."""
    emu = pairs["lockstep_vessel_signs"]
    last = emu.stderr.strip().splitlines()[-1]
    assert emu.returncode == 1 and "Traceback" not in emu.stderr, emu.stderr
    assert last.startswith("plant-emulator: lockstep: no ") and " answering t = 0.000 s within 2 s; " in last, last
    assert last.endswith("unsigned frames were dropped: signing is on here (hil.signing or --signing-key), "
                         "is it on at the autopilot with the same key?"), last


def test_a_vessel_endpoint_pinned_elsewhere_is_named_in_the_line(pairs):
    """hil.vessel_endpoint names another endpoint than the vessel's: nothing of the
    vessel is taken, and the autopilot's line says the source lock dropped it."""
    last = _no_heartbeat_line(pairs["pinned"])
    assert last.endswith("frames claiming the vessel's system id from another endpoint were dropped "
                         "(the source lock)"), last
