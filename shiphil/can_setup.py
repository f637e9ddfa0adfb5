"""The [can] section turned into what a process needs, with user mistakes as
one-line :class:`ConfigError` (file, field, value). Shared by the autopilot,
the emulator and ``shiphil run`` (which checks before starting anything)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from shipbase.config import ConfigError

if TYPE_CHECKING:  # cantools and python-can load only when CAN is used
    from drivers.can_codec import CommandCodec


#: what a run over CAN imports on first use, for shiphil.stopping.preload (python-can, cantools, the DBC
#: codec and our CAN modules: 50-100 ms of CPU, so only for a run whose link is CAN: :func:`run_imports`)
CAN_IMPORTS = ("drivers.can_codec", "drivers.can_local", "drivers.can_link", "encodings.cp1252")  # the DBC's encoding
DRONECAN_IMPORTS = ("drivers.dronecan_codec",)  # pydronecan and its DSDL, the DroneCAN profile's


def run_imports(argv, config_path: str | None = None) -> tuple[str, ...]:
    """What a run over CAN imports on first use (:data:`CAN_IMPORTS`, and
    :data:`DRONECAN_IMPORTS` for that profile); () for a MAVLink run. The link is ``--link`` in
    ``argv``, else the scenario file's ``[hil] command_link`` (``--config`` in ``argv``, or
    ``config_path``), the profile its ``[can] profile``. Read before anything is validated,
    only to choose what to import early: an unreadable file or a bad value is the run's own
    one-line error later, not this one's."""
    import argparse
    from pathlib import Path

    from shipbase.config import _read_toml

    # the two options alone, abbreviated as argparse takes them; a mistake is the process's parser's to say
    p = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    p.add_argument("--link")
    p.add_argument("--config")
    try:
        known, _ = p.parse_known_args(list(argv or ()))
    except argparse.ArgumentError:
        return ()
    link, config_path = known.link, known.config or config_path
    data = {}
    if config_path is not None:
        try:
            data = _read_toml(Path(config_path))
        except (ConfigError, OSError):
            pass
    hil, can = data.get("hil"), data.get("can")
    if link is None:
        link = hil.get("command_link", "mavlink") if isinstance(hil, dict) else "mavlink"
    if link != "can":
        return ()
    profile = can.get("profile", "dbc") if isinstance(can, dict) else "dbc"
    return CAN_IMPORTS + (DRONECAN_IMPORTS if profile == "dronecan" else ())


def software_version() -> tuple[int, int]:
    """(major, minor) of shiphil, what its DroneCAN nodes answer GetNodeInfo with."""
    from shiphil import __version__

    major, minor, *_ = (__version__.split(".") + ["0", "0"])
    return int(major) % 256, int(minor) % 256


def add_arguments(p, log: bool = False) -> None:
    """The processes' CAN options (``log``: the autopilot's frame log)."""
    p.add_argument("--link", choices=["mavlink", "can"], help="command link (hil.command_link)")
    p.add_argument("--can-interface", metavar="NAME", help="python-can interface (can.interface), e.g. socketcan")
    p.add_argument("--can-channel", metavar="NAME", help="CAN channel (can.channel), e.g. can0")
    if log:
        p.add_argument("--can-log", metavar="PATH.asc", help="log every CAN frame here (.asc, .blf, .log, .csv)")


def check_can(sc, config_path: str) -> CommandCodec | None:
    """Everything about the [can] section that can be known without a bus;
    the DBC profile's codec (None for DroneCAN)."""
    from drivers.can_local import check_interface

    if sc.actuators != "propeller_rudder":
        raise ConfigError(
            f"{config_path}: actuators: {sc.actuators!r}: commands over CAN drive a propeller and a rudder "
            f'node; use actuators = "propeller_rudder" (e.g. configs/scenarios/can_line.toml)'
        )
    try:
        check_interface(sc.can.interface)
    except ValueError as exc:
        raise ConfigError(f"{config_path}: {exc}") from None
    return make_codec(sc, config_path) if sc.can.profile == "dbc" else None


def make_codec(sc, config_path: str) -> CommandCodec:
    from drivers.can_codec import DEFAULT_DBC, CommandCodec

    cfg = sc.can
    try:
        codec = CommandCodec(cfg.dbc or DEFAULT_DBC, cfg.messages.model_dump(), cfg.signals.model_dump())
    except ValueError as exc:
        raise ConfigError(f"{config_path}: {exc}") from None  # exc names the DBC file and the field
    if cfg.secoc.enabled:
        codec.auth = make_auth(cfg.secoc, codec, config_path)
    return codec


def make_auth(sec, codec: CommandCodec, config_path: str):
    """The SecOC authenticator codec of ``[can.secoc]`` (drivers/can_secoc.py):
    the key file checked (owner-only, 16..64 bytes) and the DBC's frame."""
    from drivers.can_secoc import SECOC_DBC, AuthCodec, Secoc, load_key, state_path

    try:
        key = load_key(sec.key_file)
    except ValueError as exc:
        raise ConfigError(f"{config_path}: can.secoc.key_file: {exc}") from None
    try:  # the freshness values persist across restarts (README "CAN authentication")
        secoc = Secoc(key, sec.mac_bits, sec.freshness_bits, state_file=state_path(sec.key_file, sec.state_file))
    except ValueError as exc:
        raise ConfigError(f"{config_path}: can.secoc.state_file: {exc}") from None
    try:
        return AuthCodec(secoc, sec.dbc or SECOC_DBC, sec.message, taken_ids=codec.role_ids)
    except ValueError as exc:
        raise ConfigError(f"{config_path}: can.secoc: {exc}") from None
