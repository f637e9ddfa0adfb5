"""A live lockstep run over CAN with SecOC on (two processes, the host-local
bus, MAVLink on 127.0.0.1): the same trajectory as the plain CAN run."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from shiphil.bridge import run_bridge, summarise
from shipbase.config import load_scenario
from tests.integration.test_can_bridge import CAN_LINE, _one_line_exit_2

DURATION_S = 10.0


def _secoc_scenario(tmp_path, key_mode=0o600) -> str:
    key = tmp_path / "secoc.key"
    key.write_text(os.urandom(32).hex() + "\n")
    key.chmod(key_mode)
    vessels = os.path.join(os.path.dirname(CAN_LINE), "..", "vessels")
    text = open(CAN_LINE).read().replace('vessel = "../vessels/', f'vessel = "{os.path.abspath(vessels)}/')
    p = tmp_path / "can_line_secoc.toml"
    p.write_text(text + '\n[can.secoc]\nkey_file = "secoc.key"\nmac_bits = 48\nfreshness_bits = 16\n')
    return str(p)


def test_lockstep_with_secoc_is_the_plain_can_run(tmp_path):
    """SecOC adds a frame per command and changes no value: the trajectory is
    the plain CAN run's (bound: the CAN equivalence tolerance, 2e-2 m of
    test_can_bridge.py; measured: identical), every command authenticated."""
    path = _secoc_scenario(tmp_path)
    s = load_scenario(path, duration_s=DURATION_S)
    sec = run_bridge(path, s, "lockstep", "nftsmc", sensors="none", duration_s=DURATION_S, link="can")
    plain = run_bridge(CAN_LINE, load_scenario(CAN_LINE, duration_s=DURATION_S), "lockstep", "nftsmc",
                       sensors="none", duration_s=DURATION_S, link="can")
    a, b = sec["emulator"], plain["emulator"]
    n = int(DURATION_S * s.control_rate_hz)
    assert len(a["stamp_us"]) == len(b["stamp_us"]) == n
    d = np.hypot(a["x"] - b["x"], a["y"] - b["y"])
    assert d.max() < 2e-2
    np.testing.assert_allclose(a["psi"], b["psi"], atol=2e-3, rtol=0)
    for k in ("x", "y", "psi", "tau_u", "tau_r"):  # and in fact bit for bit: the same commands
        np.testing.assert_array_equal(a[k], b[k])
    summ = summarise(sec, s, "nftsmc", "lockstep")
    c, again = summ["can"], summ["link"]["lockstep_reanswers"]  # re-sent states answered again (a loaded machine)
    assert c["tx_commands"] == n + 3 + again and c["node_accepted"] >= n
    assert c["node_rejected_mac"] == 0 and c["node_rejected_freshness"] == 0 and c["node_faults"] == 0
    assert c["port_tx_frames"] == 2 * (n + 3 + again)  # each command and its authenticator


def test_a_key_readable_by_others_is_exit_2(tmp_path):
    path = _secoc_scenario(tmp_path, 0o644)
    r = subprocess.run([sys.executable, "-m", "shiphil.cli", "run", path, "--mode", "lockstep", "--duration", "1",
                        "--no-record"], capture_output=True, text=True, timeout=60)
    _one_line_exit_2(r, path, "can.secoc.key_file", "secoc.key", "mode 0644")
