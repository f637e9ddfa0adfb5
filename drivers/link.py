"""Connection strings as MAVLink tools take them, parsed and checked up front.

Accepted (pymavlink's forms, so users type what they already know)::

    udpin:0.0.0.0:14550     listen for UDP on an address and port (port 0: any free one,
                            which the link reports: ``shiphil run`` takes its port so)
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
import os
import time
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


def _host_port(text: str, spec: str, any_port: bool = False) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise LinkError(f"connection {spec!r}: expected HOST:PORT after the scheme")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise LinkError(f"connection {spec!r}: {host!r} is not an IP address or localhost") from None
    if not port.isdigit() or not (0 if any_port else 1) <= int(port) < 65536:
        span = "0..65535 (0: any free port)" if any_port else "1..65535"
        raise LinkError(f"connection {spec!r}: port {port!r} is not in {span}")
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
        host, port = _host_port(rest, spec, any_port=scheme == "udpin")
        return Connection(scheme, host=host, port=port)
    if scheme == "serial":
        dev, sep2, baud = rest.rpartition(":")
        if not sep2:
            dev, baud = rest, ""
        if not dev:
            raise LinkError(f"connection {spec!r}: no serial device")
        return Connection("serial", device=dev, baud=_baud(baud, spec) if baud else DEFAULT_BAUD)
    raise LinkError(f"connection {spec!r}: unknown scheme {scheme!r} (udpin, udpout, tcp, tcpin, serial)")


# -------------------------------------------------------------- port files
def write_port_file(path: str | os.PathLike, port: int) -> None:
    """Write ``port`` (a link's bound port) to ``path`` whole: a reader never sees half a
    number (how ``shiphil run`` learns the free port its autopilot was given). OSError as open."""
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(f"{port}\n")
    os.replace(tmp, path)


def read_port_file(path: str | os.PathLike) -> int | None:
    """The port in a file :func:`write_port_file` wrote, or None while there is none."""
    try:
        with open(path, encoding="utf-8") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


def await_port_file(path: str | os.PathLike, timeout_s: float, what: str, alive=None) -> int | None:
    """Wait up to ``timeout_s`` for the port in ``path``; None as soon as ``alive()`` (the
    writer still running, when given) is false; LinkError (one line naming ``what`` and the
    path) if no port comes in time."""
    end = time.monotonic() + timeout_s
    while True:
        port = read_port_file(path)
        if port is not None:
            return port
        if alive is not None and not alive():
            return None
        if time.monotonic() > end:
            raise LinkError(f"{what} {os.fspath(path)}: no port written within {timeout_s:g} s")
        time.sleep(0.005)
