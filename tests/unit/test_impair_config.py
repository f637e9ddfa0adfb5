"""[hil.impair] and `shiphil run --impair`: bad input is one line naming the
file, field or flag and the value, exit 2, nothing started."""

from __future__ import annotations

import pytest

from shipbase.config import ConfigError, load_scenario
from shipbase.impair_spec import ImpairSpecError
from shiphil import cli
from shiphil.impair_proxy import resolve

from conftest import SCENARIOS


def _scenario(tmp_path, table: str) -> str:
    text = (SCENARIOS / "paper_line.toml").read_text().replace(
        '"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/')
    p = tmp_path / "impaired.toml"
    p.write_text(text + "\n[hil.impair]\n" + table)
    return str(p)


def test_table_resolves_with_its_defaults_and_the_spec_items_win(tmp_path):
    sc = load_scenario(_scenario(tmp_path, 'spec = "loss=5%,outage=35s+2s"\ndirection = "down"\nseed = 4\n'))
    sp = sc.hil.impair.resolved()
    assert (sp.loss, sp.outages, sp.direction, sp.seed) == (0.05, ((35.0, 2.0),), "down", 4)
    sc = load_scenario(_scenario(tmp_path, 'spec = "loss=5%,dir=up,seed=9"\ndirection = "down"\nseed = 4\n'))
    assert (sc.hil.impair.resolved().direction, sc.hil.impair.resolved().seed) == ("up", 9)
    assert not load_scenario(SCENARIOS / "paper_line.toml").hil.impair.resolved().active  # none by default


@pytest.mark.parametrize(
    "table, message",
    [
        ('spec = "loss=5"\n', "hil.impair.spec 'loss=5': expected a percentage like 5%"),
        ('spec = "delay=20s"\n', "hil.impair.spec 'delay=20s': 20s is out of range (0 to 10 s)"),
        ('direction = "sideways"\n', "hil.impair.direction: 'sideways': Input should be 'both', 'up' or 'down'"),
        ("seed = -1\n", "hil.impair.seed: -1: Input should be greater than or equal to 0"),
        ("losss = 1\n", "hil.impair.losss: unknown field"),
    ],
)
def test_bad_table_names_file_field_value(tmp_path, table, message):
    path = _scenario(tmp_path, table)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert str(exc.value).startswith(f"{path}: {message}"), str(exc.value)


def test_resolve_flag_replaces_table_and_lockstep_takes_it_with_stamped_commands(tmp_path):
    path = _scenario(tmp_path, 'spec = "loss=5%"\n')
    sc = load_scenario(path)
    assert resolve(sc, None, "realtime", path).loss == 0.05
    assert resolve(sc, "delay=20ms", "realtime", path).loss == 0.0  # the flag replaces the table
    assert resolve(sc, "", "lockstep", path) is None  # --impair "": none
    # lockstep re-sends until the answer naming the state comes (README "Impairment")
    assert resolve(sc, None, "lockstep", path).loss == 0.05
    assert resolve(sc, "loss=1%", "lockstep", path).loss == 0.01
    with pytest.raises(ImpairSpecError, match=rf"^{path}: hil.impair: lockstep through an impaired link .*"
                                              r"command profile 'ardupilot'"):
        resolve(sc, None, "lockstep", path, profile="ardupilot")
    dc = sc.model_copy(update={"can": sc.can.model_copy(update={"profile": "dronecan"})})
    with pytest.raises(ImpairSpecError, match=r"^--impair: lockstep .*can.profile 'dronecan'"):
        resolve(dc, "loss=1%", "lockstep", path, link="can")
    assert resolve(sc, "loss=1%", "lockstep", path, link="can").loss == 0.01  # the DBC's StampMs names it


@pytest.mark.parametrize(
    "args, message",
    [
        (["--mode", "realtime", "--impair", "loss=5"], "shiphil: error: --impair 'loss=5': expected a percentage like 5%"),
        (["--mode", "realtime", "--impair", "outage=35s"],
         "shiphil: error: --impair 'outage=35s': expected START+LENGTH in seconds like 35s+2s"),
        (["--mode", "lockstep", "--profile", "ardupilot", "--impair", "loss=5%"],
         "shiphil: error: --impair: lockstep through an impaired link re-sends a state until its answer comes"),
        (["--mode", "offline", "--impair", "loss=5%"],
         "shiphil: error: --impair: realtime or lockstep only (mode 'offline'"),
    ],
)
def test_cli_bad_impair_one_line_exit_2(capsys, args, message):
    rc = cli.main(["run", "paper_line", "--no-record", "--quiet", "--duration", "1", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith(message), err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
