"""Key files named in a config file are relative to that file, not to the
current directory: ``[hil.signing] key_file``/``state_file`` and ``[can.secoc]
key_file``/``state_file`` in a scenario (relative to the scenario), the same
as a campaign's overrides (relative to the campaign file), and a campaign's
lockstep case files (written elsewhere, read by workers in other
directories) carry absolute paths. A key file that is not there: one line
naming the config file, the field and the path. And vessel-check's
"signing" line from the link's counters."""

from __future__ import annotations

import os

import pytest

from drivers.signing import open_signing
from shipbase.config import OverrideError, load_scenario
from shipbase.errors import UsageError
from shiphil.campaign import write_case_files
from shiphil.campaign_spec import CampaignError, load_campaign
from shiphil.vessel_check import signing_line
from tests.conftest import SCENARIOS

KEY = bytes(range(60, 92))


def _key(path, mode=0o600):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(KEY)
    os.chmod(path, mode)
    return path


def _scenario(directory, extra: str = "", name="line", base="paper_line"):
    text = (SCENARIOS / f"{base}.toml").read_text()
    text = text.replace('vessel = "../vessels/', f'vessel = "{(SCENARIOS.parent / "vessels").as_posix()}/')
    directory.mkdir(parents=True, exist_ok=True)
    p = directory / f"{name}.toml"
    p.write_text(text + "\n" + extra)
    return p


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    d = tmp_path / "cwd"
    d.mkdir()
    monkeypatch.chdir(d)  # where the user (or a Ray worker) happens to be
    return d


def test_signing_paths_are_from_the_scenarios_directory(tmp_path, elsewhere):
    sdir = tmp_path / "scen"
    key = _key(sdir / "keys" / "boat.key")
    _key(elsewhere / "keys" / "boat.key")  # a decoy where the cwd would find it
    p = _scenario(sdir, '[hil.signing]\nkey_file = "keys/boat.key"\nstate_file = "state/ap.json"\n')
    sc = load_scenario(p)
    assert sc.hil.signing.key_file == str(key)
    assert sc.hil.signing.state_file == str(sdir / "state" / "ap.json")
    (sdir / "state").mkdir()
    s = open_signing(sc.hil.signing, p, None, "autopilot")
    assert s.state_file == sdir / "state" / "ap.json" and s.state_file.exists()
    s.close()


def test_secoc_paths_are_from_the_scenarios_directory(tmp_path, elsewhere):
    sdir = tmp_path / "scen"
    key = _key(sdir / "can.key")
    p = _scenario(sdir, '[can.secoc]\nkey_file = "can.key"\nstate_file = "fresh.json"\n', base="can_line")
    sc = load_scenario(p)
    assert sc.can.secoc.key_file == str(key) and sc.can.secoc.state_file == str(sdir / "fresh.json")


@pytest.mark.parametrize("section,field", [("hil.signing", "hil.signing.key_file"), ("can.secoc", "can.secoc.key_file")])
def test_a_missing_key_file_names_the_config_the_field_and_the_path(tmp_path, elsewhere, section, field):
    sdir = tmp_path / "scen"
    p = _scenario(sdir, f'[{section}]\nkey_file = "keys/none.key"\n',
                  base="can_line" if section == "can.secoc" else "paper_line")
    with pytest.raises(OverrideError) as e:
        load_scenario(p)
    full = sdir / "keys" / "none.key"
    assert str(e.value) == (f"{p}: {field}: 'keys/none.key' ({full}): key file not found "
                            f"(relative paths are from {sdir})")
    # given absolute, it is named as given
    p = _scenario(sdir, f'[{section}]\nkey_file = "{full}"\n', base="can_line" if section == "can.secoc" else "paper_line")
    with pytest.raises(OverrideError, match=f"^{p}: {field}: '{full}': key file not found$"):
        load_scenario(p)


def test_a_bad_key_from_the_config_names_the_config_and_the_field(tmp_path):
    sdir = tmp_path / "scen"
    key = _key(sdir / "k.key", 0o644)
    p = _scenario(sdir, '[hil.signing]\nkey_file = "k.key"\n')
    sc = load_scenario(p)  # there: the loader says nothing more; the process reads it
    with pytest.raises(UsageError) as e:
        open_signing(sc.hil.signing, p, None, "vessel")
    assert str(e.value).startswith(f"{p}: hil.signing.key_file: {key}: mode 0644: ") and "\n" not in str(e.value)


def _campaign(cdir, scenario, body):
    cdir.mkdir(parents=True, exist_ok=True)
    c = cdir / "camp.toml"
    c.write_text(f'name = "k"\nscenario = "{scenario.as_posix()}"\nmode = "lockstep"\ncontrollers = ["nftsmc"]\n'
                 f"duration_s = 5.0\n{body}")
    return c


def test_a_campaigns_key_files_are_from_the_campaigns_directory(tmp_path, elsewhere):
    scen = _scenario(tmp_path / "scen")
    cdir = tmp_path / "camp"
    a, b = _key(cdir / "a.key"), _key(cdir / "keys" / "b.key")
    c = _campaign(cdir, scen, '[grid]\n"hil.signing.key_file" = ["a.key", "keys/b.key"]\n'
                              '[[case]]\nhil.signing = { state_file = "st.json" }\n')
    spec = load_campaign(c)
    assert [s.hil.signing.key_file for s in spec.scenarios] == [str(a), str(b)]
    assert {s.hil.signing.state_file for s in spec.scenarios} == {str(cdir / "st.json")}


def test_a_campaigns_missing_key_file_is_one_line(tmp_path, elsewhere):
    scen = _scenario(tmp_path / "scen")
    cdir = tmp_path / "camp"
    c = _campaign(cdir, scen, '[grid]\n"hil.signing.key_file" = ["gone.key"]\n')
    with pytest.raises(CampaignError) as e:
        load_campaign(c)
    assert str(e.value) == (f'{c}: grid."hil.signing.key_file": \'gone.key\' ({cdir / "gone.key"}): key file not '
                            f"found (relative paths are from {cdir})")
    # in the base scenario: named as the scenario's own mistake
    scen = _scenario(tmp_path / "scen", '[hil.signing]\nkey_file = "gone.key"\n', name="keyed")
    with pytest.raises(CampaignError, match=f"^{c}: scenario: {scen}: hil.signing.key_file: 'gone.key' "):
        load_campaign(_campaign(cdir, scen, ""))


def test_case_files_written_elsewhere_still_find_the_key(tmp_path, elsewhere):
    """A lockstep case's scenario.toml is written in a temporary directory and
    read by the processes there: the key is the scenario's, not one beside it."""
    sdir = tmp_path / "scen"
    key = _key(sdir / "keys" / "boat.key")
    _key(sdir / "can.key")
    scen = _scenario(sdir, '[hil.signing]\nkey_file = "keys/boat.key"\n[can.secoc]\nkey_file = "can.key"\n',
                     base="can_line")
    spec = load_campaign(_campaign(tmp_path / "camp", scen, ""))
    case = write_case_files(spec.scenarios[0], tmp_path / "worker" / "case")
    back = load_scenario(case)
    assert back.hil.signing.key_file == str(key) and back.can.secoc.key_file == str(sdir / "can.key")
    s = open_signing(back.hil.signing, case, None, "autopilot")
    assert s.state_file == key.with_name("boat.key.autopilot.state")
    s.close()


# ------------------------------------------------------------ vessel-check's line


def test_vessel_check_signing_line():
    assert signing_line({}, False) is None  # neither end signs: nothing to say
    text, ok = signing_line({"peer_signs": 12}, False)
    assert not ok and "the vessel signs its frames (12 datagrams)" in text
    assert signing_line({"rx_frames": 300}, True) == ("on: 300 signed frames accepted, none dropped", True)
    text, ok = signing_line({"rx_frames": 0, "rejected_unsigned": 250}, True)
    assert not ok and text == "on: 0 signed frames accepted; dropped 250 unsigned: is signing on at the vessel?"
    text, ok = signing_line({"rx_frames": 200, "rejected_bad_signature": 3, "rejected_replay": 2}, True)
    assert not ok and "dropped 3 with a bad signature (another key, or forged), 2 replayed" in text
    text, ok = signing_line({"rx_frames": 200, "rejected_replay": 2}, True)
    assert ok and "2 replayed" in text  # a duplicated datagram is a replay: counted, not a fault
    text, ok = signing_line({"rx_frames": 200, "rejected_future": 1}, True)
    assert not ok and "1 stamped more than 60 s ahead" in text
    assert not signing_line({"rx_frames": 0}, True)[1]  # nothing heard at all is not a working link


def test_shiphil_run_reads_the_scenarios_key_before_starting_anything(tmp_path, elsewhere, capsys):
    from shiphil import cli

    sdir = tmp_path / "scen"
    key = _key(sdir / "k.key", 0o644)
    p = _scenario(sdir, '[hil.signing]\nkey_file = "k.key"\n')
    assert cli.main(["run", str(p), "--mode", "lockstep", "--no-record", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"shiphil: error: {p}: hil.signing.key_file: {key}: mode 0644: ") and "\n" not in err
    assert not list(elsewhere.iterdir())  # nothing started, nothing written


def test_vessel_check_bad_keys_are_one_line_exit_2(tmp_path, capsys):
    """Before any socket opens: --signing-key's file, and the scenario's key named with its field."""
    from shiphil import cli

    sdir = tmp_path / "scen"
    key = _key(sdir / "k.key", 0o640)
    p = _scenario(sdir, '[hil.signing]\nkey_file = "k.key"\n')
    for extra, start in ((["--signing-key", str(key)], f"shiphil: error: {key}: mode 0640: "),
                         (["--config", str(p)], f"shiphil: error: {p}: hil.signing.key_file: {key}: mode 0640: "),
                         (["--signing-key", str(tmp_path / "nope.key")],
                          f"shiphil: error: {tmp_path / 'nope.key'}: cannot read the key: signing key file not found")):
        assert cli.main(["vessel-check", "--connect", "udpin:127.0.0.1:14999", *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(start) and "\n" not in err, err
