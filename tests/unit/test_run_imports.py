"""What a process imports before its stop signals become a KeyboardInterrupt
(shiphil.stopping.preload): the CAN stack only for a run whose link is CAN, read
from the arguments or the scenario file before anything is validated. The live
check that nothing is imported later is tests/integration/test_cli_early_signal.py."""

from __future__ import annotations

from shiphil import autopilot_app, can_setup, emulator_app
from shiphil.can_setup import CAN_IMPORTS, DRONECAN_IMPORTS, run_imports

from conftest import scenario_path

CAN_LINE, DRONECAN_LINE, PAPER_LINE = (str(scenario_path(n)) for n in ("can_line", "can_line_dronecan", "paper_line"))


def test_the_link_is_the_flag_then_the_scenario_s():
    assert run_imports(["--config", PAPER_LINE]) == ()
    assert run_imports(["--config", CAN_LINE]) == CAN_IMPORTS
    assert run_imports(["--config", DRONECAN_LINE]) == CAN_IMPORTS + DRONECAN_IMPORTS
    assert run_imports(["--config", CAN_LINE, "--link", "mavlink"]) == ()  # the flag wins (shiphil run passes it)
    assert run_imports(["--link=can", f"--config={PAPER_LINE}"]) == CAN_IMPORTS
    assert run_imports(["--conf", CAN_LINE]) == CAN_IMPORTS  # abbreviated, as the process's parser takes it
    assert run_imports(["--link", "can"], PAPER_LINE) == CAN_IMPORTS  # the cli: its scenario given apart
    assert run_imports([], DRONECAN_LINE) == CAN_IMPORTS + DRONECAN_IMPORTS


def test_a_file_it_cannot_read_is_left_to_the_run_s_own_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[hil\ncommand_link = 'can'\n")
    assert run_imports(["--config", str(bad)]) == ()
    assert run_imports(["--config", str(tmp_path / "missing.toml")]) == ()
    odd = tmp_path / "odd.toml"
    odd.write_text('hil = "can"\ncan = 3\n')  # wrong types: the schema says so later
    assert run_imports(["--config", str(odd)]) == ()
    assert run_imports(["--config"]) == ()  # a flag without its value: argparse's error later


def test_each_process_adds_its_own_can_modules_and_every_module_exists():
    import importlib.util

    assert autopilot_app.run_imports(["--config", PAPER_LINE]) == autopilot_app.RUN_IMPORTS
    assert emulator_app.run_imports(["--config", PAPER_LINE]) == emulator_app.RUN_IMPORTS
    ap = autopilot_app.run_imports(["--config", DRONECAN_LINE])
    emu = emulator_app.run_imports(["--config", CAN_LINE])
    assert "autopilot.can_output" in ap and set(CAN_IMPORTS + DRONECAN_IMPORTS) <= set(ap)
    assert "plant_emulator.can_nodes" in emu and set(CAN_IMPORTS) <= set(emu) and not set(DRONECAN_IMPORTS) & set(emu)
    for m in set(ap) | set(emu) | set(can_setup.CAN_IMPORTS):
        assert importlib.util.find_spec(m) is not None, m
