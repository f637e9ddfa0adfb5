"""SecOC on the CAN link, bad input: a key file others can read is refused.

The live lockstep run over CAN with SecOC on (the same trajectory as the plain CAN
run, bit for bit) is test_can_bridge.py's test_lockstep_with_secoc_is_the_plain_can_run:
it compares with that file's clean 60 s run instead of a plain run of its own."""

from __future__ import annotations

from tests.integration.liveruns_b import main_in_process, one_line_exit_2, secoc_scenario


def test_a_key_readable_by_others_is_exit_2(tmp_path):
    path = secoc_scenario(tmp_path, 0o644)
    r = main_in_process("shiphil.cli", ["run", path, "--mode", "lockstep", "--duration", "1", "--no-record"])
    one_line_exit_2(r, path, "can.secoc.key_file", "secoc.key", "mode 0644")
