"""The [can] section turned into what a process needs, with user mistakes as
one-line :class:`ConfigError` (file, field, value). Shared by the autopilot,
the emulator and ``shiphil run`` (which checks before starting anything)."""

from __future__ import annotations

from drivers.can_codec import DEFAULT_DBC, CommandCodec
from drivers.can_local import check_interface
from shiphil.config import ConfigError


def check_can(sc, config_path: str) -> None:
    """Everything about the [can] section that can be known without a bus."""
    if sc.actuators != "propeller_rudder":
        raise ConfigError(
            f"{config_path}: actuators: {sc.actuators!r}: commands over CAN drive a propeller and a rudder "
            f'node; use actuators = "propeller_rudder" (e.g. configs/scenarios/can_line.toml)'
        )
    try:
        check_interface(sc.can.interface)
    except ValueError as exc:
        raise ConfigError(f"{config_path}: {exc}") from None
    if sc.can.profile == "dbc":
        make_codec(sc, config_path)


def make_codec(sc, config_path: str) -> CommandCodec:
    cfg = sc.can
    try:
        return CommandCodec(cfg.dbc or DEFAULT_DBC, cfg.messages.model_dump(), cfg.signals.model_dump())
    except ValueError as exc:
        raise ConfigError(f"{config_path}: {exc}") from None  # exc names the DBC file and the field
