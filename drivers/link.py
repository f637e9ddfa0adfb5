"""Connection strings as MAVLink tools take them, parsed and checked up front.

Accepted (pymavlink's forms, so users type what they already know)::

    udpin:0.0.0.0:14550     listen for UDP on an address and port
    udpout:127.0.0.1:14550  send UDP to an address and port
    udp:...                 pymavlink's alias of udpin
    tcp:127.0.0.1:5760      connect to a TCP server
    tcpin:0.0.0.0:5760      listen for one TCP client
    /dev/ttyUSB0[,57600]    a serial device, with an optional baud rate (default 57600)
    serial:/dev/ttyUSB0:115200

:func:`parse_connection` is pure; a malformed string raises :class:`LinkError`
with a one-line message naming it. Opening the link is left to the MAVLink
module (``drivers.mav``), which owns pymavlink's global state.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from shipbase.errors import UsageError

DEFAULT_BAUD = 57600
_BAUDS = {9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1500000}


class LinkError(UsageError):
    """A user mistake in a connection string or link setting."""


@dataclass(frozen=True, slots=True)
class Connection:
    kind: str  # "udpin" | "udpout" | "tcp" | "tcpin" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def url(self) -> str:
        """The string pymavlink's ``mavlink_connection`` expects."""
        if self.kind == "serial":
            return self.device
        return f"{self.kind}:{self.host}:{self.port}"

    @property
    def is_loopback(self) -> bool:
        if self.kind == "serial":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return self.host == "localhost"


def _host_port(text: str, spec: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise LinkError(f"connection {spec!r}: expected HOST:PORT after the scheme")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise LinkError(f"connection {spec!r}: {host!r} is not an IP address or localhost") from None
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkError(f"connection {spec!r}: port {port!r} is not in 1..65535")
    return host, int(port)


def _baud(text: str, spec: str) -> int:
    if not text.isdigit() or int(text) not in _BAUDS:
        raise LinkError(f"connection {spec!r}: baud rate {text!r} is not one of {sorted(_BAUDS)}")
    return int(text)


def parse_connection(spec: str) -> Connection:
    """Parse a MAVLink connection string (see the module docstring)."""
    if not isinstance(spec, str) or not spec.strip() or spec != spec.strip():
        raise LinkError(f"connection {spec!r}: empty or padded connection string")
    scheme, sep, rest = spec.partition(":")
    if spec.startswith("/") or spec.upper().startswith("COM"):
        dev, _, baud = spec.partition(",")
        return Connection("serial", device=dev, baud=_baud(baud, spec) if baud else DEFAULT_BAUD)
    if not sep:
        raise LinkError(f"connection {spec!r}: no scheme (udpin:, udpout:, tcp:, tcpin:, serial:)")
    scheme = scheme.lower()
    if scheme == "udp":
        scheme = "udpin"
    if scheme in ("udpin", "udpout", "tcp", "tcpin"):
        host, port = _host_port(rest, spec)
        return Connection(scheme, host=host, port=port)
    if scheme == "serial":
        dev, sep2, baud = rest.rpartition(":")
        if not sep2:
            dev, baud = rest, ""
        if not dev:
            raise LinkError(f"connection {spec!r}: no serial device")
        return Connection("serial", device=dev, baud=_baud(baud, spec) if baud else DEFAULT_BAUD)
    raise LinkError(f"connection {spec!r}: unknown scheme {scheme!r} (udpin, udpout, tcp, tcpin, serial)")
