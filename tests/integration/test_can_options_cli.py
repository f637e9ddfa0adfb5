"""can.options the interface does not take: one line naming the key, exit 2,
from the scenario (shiphil run) and when a process's --can-interface opens
another interface than the scenario's. Through each main in this process
(liveruns_b.py); each entry point's own process exit 2 is test_can_bridge.py's."""

from __future__ import annotations

import pytest

from tests.integration.liveruns_b import main_in_process, one_line_exit_2
from tests.integration.test_can_bridge import _scenario_with, _shiphil_in_process


def test_shiphil_run_refuses_an_unknown_option(tmp_path):
    p = _scenario_with(tmp_path, "bitrate = 500000", 'bitrate = 500000\noptions = {recieve_own_messages = true}')
    one_line_exit_2(_shiphil_in_process(p), "bad.toml", "can.options.recieve_own_messages", "True",
                    "not an option of the 'local' interface")


@pytest.mark.parametrize("prog", ["shiphil.autopilot_app", "shiphil.emulator_app"])
def test_a_process_refuses_options_its_interface_does_not_take(tmp_path, prog):
    """socket_dir is the local bus's; --can-interface virtual does not take it."""
    p = _scenario_with(tmp_path, "bitrate = 500000", f'bitrate = 500000\noptions = {{socket_dir = "{tmp_path}"}}')
    url = "udpin:127.0.0.1:0" if prog == "shiphil.autopilot_app" else "udpout:127.0.0.1:9"
    r = main_in_process(prog, ["--config", p, "--connect", url, "--link", "can", "--can-interface", "virtual"])
    one_line_exit_2(r, "can.options.socket_dir", str(tmp_path), "'virtual'", "--can-interface virtual")
