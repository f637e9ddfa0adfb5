"""``shiphil vessel-check`` against a vessel that requires signing: the real
plant emulator in realtime with ``--signing-key`` on 127.0.0.1, the check as
a user runs it (a subprocess). With the key (here from the scenario's
``[hil.signing] key_file``, relative to the scenario, run from another
directory) the vessel is usable, and the emulator binds to the check (it
took the check's signed HEARTBEATs); with an unsigned vessel the frames are
dropped, counted and reported. The four checks run at once, about 6 s (mostly
waiting)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from shiphil.bridge import free_udp_port

from conftest import scenario_path

KEY = bytes(range(7, 39))
LOOP = "127.0.0.1"


def _key(path, key=KEY):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(key)
    os.chmod(path, 0o600)
    return path


def _scenario_with_key(tmp_path, key_file: str):
    """paper_line with ``[hil.signing] key_file`` set, in tmp_path/scen/."""
    text = scenario_path("paper_line").read_text()
    vessels = scenario_path("paper_line").parent.parent / "vessels"
    text = text.replace('vessel = "../vessels/', f'vessel = "{vessels}/')
    assert "[hil.signing]" not in text
    p = tmp_path / "scen" / "signed.toml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text + f'\n[hil.signing]\nkey_file = "{key_file}"\n')
    return p


def _check_against_emulator(tmp_path, check_args, emu_key, seconds=3):
    """(vessel-check's (rc, stdout, stderr), the emulator's stderr). The emulator
    runs until the check is done (then it is stopped, as Ctrl-C does): however
    slow its start on a loaded machine, it streams through the check's window."""
    port = free_udp_port()
    cwd = tmp_path / "elsewhere"
    cwd.mkdir(exist_ok=True)
    check = subprocess.Popen([sys.executable, "-m", "shiphil.cli", "vessel-check", "--connect",
                              f"udpin:{LOOP}:{port}", "--profile", "hil", "--seconds", str(seconds), *check_args],
                             cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)  # the check binds its port first
    emu_cmd = [sys.executable, "-m", "shiphil.emulator_app", "--config", str(scenario_path("paper_line")),
               "--connect", f"udpout:{LOOP}:{port}", "--mode", "realtime", "--duration", "60"]
    if emu_key is not None:
        emu_cmd += ["--signing-key", str(emu_key)]
    emu = subprocess.Popen(emu_cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        out, err = check.communicate(timeout=60)
        emu.send_signal(signal.SIGINT)
        _, emu_err = emu.communicate(timeout=30)
    finally:
        for p in (check, emu):
            if p.poll() is None:
                p.kill()
                p.wait()
    return (check.returncode, out, err), emu_err


def _line(out: str, what: str) -> str:
    (line,) = [ln for ln in out.splitlines() if ln.split()[1:2] == [what]]
    return line


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    """The four checks at once (about 6 s in all, mostly waiting): a signed vessel with
    the key from the scenario; an unsigned vessel checked with a key (every frame
    dropped, counted), a vessel signing with another key (bad signatures), and a signed
    vessel checked without a key (the vessel drops us). Each: ((rc, stdout, stderr),
    the emulator's stderr)."""
    import concurrent.futures as cf

    tmp = tmp_path_factory.mktemp("checks")
    signed = tmp / "signed"
    key = _key(signed / "scen" / "keys" / "boat.key")
    scen = _scenario_with_key(signed, "keys/boat.key")  # relative to the scenario, not to the cwd
    ours, theirs = _key(tmp / "ours.key"), _key(tmp / "theirs.key", bytes(range(100, 132)))
    dirs = [tmp / n for n in ("unsigned", "other", "nokey")]
    for d in dirs:
        d.mkdir()
    with cf.ThreadPoolExecutor(4) as ex:
        futures = {"signed": ex.submit(_check_against_emulator, signed, ["--config", str(scen)], key, 4),
                   "unsigned": ex.submit(_check_against_emulator, dirs[0], ["--signing-key", str(ours)], None),
                   "other": ex.submit(_check_against_emulator, dirs[1], ["--signing-key", str(ours)], theirs),
                   "nokey": ex.submit(_check_against_emulator, dirs[2], [], ours)}
        out = {k: f.result() for k, f in futures.items()}
    out["key"] = key
    return out


def test_signed_vessel_with_the_key_from_the_scenario_is_usable(checks):
    key = checks["key"]
    (rc, out, err), emu_err = checks["signed"]
    assert rc == 0, out + err + emu_err
    sig = _line(out, "signing")
    assert sig.split()[0] == "ok" and "none dropped" in sig, out
    accepted = int(sig.split("on: ")[1].split()[0])
    assert accepted >= 2 * 100, out  # 2 s (the rates' window) of 50 Hz state at least, every frame checked
    assert "usable: yes" in out and "Traceback" not in err
    # the vessel took our signed HEARTBEATs (it binds to the first valid one) and dropped nothing of ours
    assert "bound to autopilot system 245" in emu_err and "unsigned" not in emu_err, emu_err
    assert "bad signature" not in emu_err
    # the check's timestamps persisted beside the key, as the autopilot's are
    assert (key.parent / "boat.key.autopilot.state").exists()


def test_unsigned_vessel_other_key_and_no_key_are_counted_and_reported(checks):
    """An unsigned vessel checked with a key (every frame dropped, counted), a vessel
    signing with another key (bad signatures), and a signed vessel checked without a key
    (the vessel drops us)."""
    (unsigned, emu_u), (other, emu_o), (nokey, emu_n) = checks["unsigned"], checks["other"], checks["nokey"]
    for rc, out, err in (unsigned, other, nokey):
        assert rc == 1 and "usable: NO" in out and "Traceback" not in err, out + err
    # an unsigned vessel: every frame dropped and counted, none used
    out = unsigned[1]
    sig = _line(out, "signing")
    assert sig.split()[0] == "BAD" and "0 signed frames accepted" in sig and "is signing on at the vessel?" in sig
    assert int(sig.split("dropped ")[1].split()[0]) >= 100, out  # 1 s of 50 Hz state at least
    assert _line(out, "HEARTBEAT").split()[0] == "BAD"
    assert "bound to autopilot system 245" in emu_u  # a vessel without a key takes signed frames
    # another key: bad signatures, and the vessel takes nothing of ours either
    sig = _line(other[1], "signing")
    assert sig.split()[0] == "BAD" and "with a bad signature" in sig and "0 signed frames accepted" in sig, other[1]
    assert "bad signature" in emu_o and "bound to autopilot" not in emu_o
    # no key, a vessel that signs: said, and the vessel drops what we send
    sig = _line(nokey[1], "signing")
    assert sig.split()[0] == "BAD" and "the vessel signs its frames" in sig, nokey[1]
    assert "unsigned" in emu_n and "bound to autopilot" not in emu_n, emu_n
