"""Signing on one side only, or a source lock pinned elsewhere (issue 13, bad input):
the one line says why nothing was heard, naming signing or the lock, not only "no
HEARTBEAT". Real processes on 127.0.0.1, a 2 s connect timeout."""

import os
import subprocess
import sys

import pytest

from shiphil.bridge import free_udp_port
from tests.conftest import scenario_path

PY = sys.executable


def _scenario(tmp_path):
    base = scenario_path("paper_line")
    text = base.read_text().replace('"../vessels/', f'"{base.parent.parent / "vessels"}/')
    cfg = tmp_path / "paper_line.toml"
    cfg.write_text(text + "\n[hil]\nconnect_timeout_s = 2.0\n")
    return cfg


def _key(tmp_path, name: str) -> str:
    p = tmp_path / name
    p.write_bytes(os.urandom(32))
    p.chmod(0o600)
    return str(p)


@pytest.mark.parametrize(
    ("ap_key", "emu_key", "expect"),
    [
        ("a.key", None, "unsigned frames were dropped: signing is on here (hil.signing or --signing-key), "
                        "is it on at the vessel with the same key?"),
        ("a.key", "b.key", "frames signed with another key were dropped: the vessel's key is not this one"),
    ],
)
def test_the_autopilots_line_names_signing_when_only_one_side_has_the_key(tmp_path, ap_key, emu_key, expect):
    cfg = str(_scenario(tmp_path))
    port = free_udp_port()
    common = ["--config", cfg, "--mode", "realtime"]
    emu_cmd = [PY, "-m", "shiphil.emulator_app", *common, "--duration", "8", "--connect", f"udpout:127.0.0.1:{port}"]
    ap_cmd = [PY, "-m", "shiphil.autopilot_app", *common, "--duration", "5", "--connect", f"udpin:127.0.0.1:{port}"]
    if emu_key:
        emu_cmd += ["--signing-key", _key(tmp_path, emu_key)]
    if ap_key:
        ap_cmd += ["--signing-key", _key(tmp_path, ap_key)]
    emu = subprocess.Popen(emu_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        ap = subprocess.run(ap_cmd, capture_output=True, text=True, timeout=60)
    finally:
        emu.kill()
        emu.wait()
    last = ap.stderr.strip().splitlines()[-1]
    assert ap.returncode == 2 and "Traceback" not in ap.stderr, ap.stderr
    assert last.startswith("autopilot: error: no HEARTBEAT from vessel system 1 on "), last
    assert " within 2 s; " in last and last.endswith(expect), last


def test_a_signing_vessel_and_an_unsigned_autopilot_is_an_alarm_naming_the_key(tmp_path):
    """The other way round the autopilot hears the vessel (a side that does not sign
    takes signed frames, as MAVLink's spec has it) while the vessel drops its commands:
    the autopilot runs, saying so once a second; the vessel never applies a command."""
    cfg = str(_scenario(tmp_path))
    port = free_udp_port()
    common = ["--config", cfg, "--mode", "realtime"]
    emu = subprocess.Popen([PY, "-m", "shiphil.emulator_app", *common, "--duration", "6", "--connect",
                            f"udpout:127.0.0.1:{port}", "--signing-key", _key(tmp_path, "a.key")],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ap = subprocess.run([PY, "-m", "shiphil.autopilot_app", *common, "--duration", "3", "--connect",
                             f"udpin:127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
        _, emu_err = emu.communicate(timeout=60)
    finally:
        emu.kill()
    alarms = [ln for ln in ap.stderr.splitlines() if "the vessel signs and we do not, so it drops what we send: "
              "give this process the same key (hil.signing.key_file or --signing-key)" in ln]
    assert ap.returncode == 0 and len(alarms) >= 2, ap.stderr  # about once a second
    assert "commands engaged" not in emu_err and "unsigned" in emu_err, emu_err


def test_a_lockstep_vessel_that_signs_names_the_unsigned_autopilot(tmp_path):
    """Lockstep, the vessel signs and the autopilot does not: the vessel never gets an
    answer it accepts, and its one line at the connect timeout says why."""
    cfg = str(_scenario(tmp_path))
    port = free_udp_port()
    common = ["--config", cfg, "--mode", "lockstep", "--duration", "5"]
    ap = subprocess.Popen([PY, "-m", "shiphil.autopilot_app", *common, "--connect", f"udpin:127.0.0.1:{port}"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        emu = subprocess.run([PY, "-m", "shiphil.emulator_app", *common, "--connect", f"udpout:127.0.0.1:{port}",
                              "--signing-key", _key(tmp_path, "a.key")], capture_output=True, text=True, timeout=60)
    finally:
        ap.kill()
        ap.wait()
    last = emu.stderr.strip().splitlines()[-1]
    assert emu.returncode == 1 and "Traceback" not in emu.stderr, emu.stderr
    assert last.startswith("plant-emulator: lockstep: no ") and " answering t = 0.000 s within 2 s; " in last, last
    assert last.endswith("unsigned frames were dropped: signing is on here (hil.signing or --signing-key), "
                         "is it on at the autopilot with the same key?"), last


def test_a_vessel_endpoint_pinned_elsewhere_is_named_in_the_line(tmp_path):
    """hil.vessel_endpoint names another endpoint than the vessel's: nothing of the
    vessel is taken, and the autopilot's line says the source lock dropped it."""
    cfg = _scenario(tmp_path)
    cfg.write_text(cfg.read_text().replace("connect_timeout_s = 2.0\n",
                                           'connect_timeout_s = 2.0\nvessel_endpoint = "127.0.0.1:9"\n'))
    port = free_udp_port()
    common = ["--config", str(cfg), "--mode", "realtime"]
    emu = subprocess.Popen([PY, "-m", "shiphil.emulator_app", *common, "--duration", "8", "--connect",
                            f"udpout:127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        ap = subprocess.run([PY, "-m", "shiphil.autopilot_app", *common, "--duration", "5", "--connect",
                             f"udpin:127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
    finally:
        emu.kill()
        emu.wait()
    last = ap.stderr.strip().splitlines()[-1]
    assert ap.returncode == 2 and "Traceback" not in ap.stderr, ap.stderr
    assert last.startswith("autopilot: error: no HEARTBEAT from vessel system 1 on "), last
    assert last.endswith("frames claiming the vessel's system id from another endpoint were dropped "
                         "(the source lock)"), last
