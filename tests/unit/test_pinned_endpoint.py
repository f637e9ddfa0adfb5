"""hil.vessel_endpoint: the source lock pinned to a known endpoint. A spoofer whose
HEARTBEAT comes first is never bound (first-come binding would take it), the real
vessel's frames are taken from the start, commands go only there, and no stream from
elsewhere re-binds it, however long the vessel is silent. Real UDP on 127.0.0.1, the
lock's clock simulated; and the config's one-line errors."""

from __future__ import annotations

import pytest
from test_foreign_drop import Clock, _drain
from test_foreign_drop import _sock as _plain_sock
from test_foreign_drop import attitude as _attitude
from test_foreign_drop import heartbeat as _heartbeat

from drivers.mav import new_mav
from drivers.mavlink_link import MavLink
from shipbase.config import ConfigError, load_scenario_dotted, parse_endpoint
from shiphil.bridge import free_udp_port
from tests.conftest import scenario_path

LOOP = "127.0.0.1"


def _sock():
    s = _plain_sock()
    s.settimeout(0.5)  # a datagram that does not come is a TimeoutError, not a hang
    return s


def test_a_pinned_lock_never_takes_a_spoofer_whose_heartbeat_came_first():
    port = free_udp_port()
    vessel, spoofer = _sock(), _sock()
    ap = MavLink.open(f"udpin:{LOOP}:{port}", 245, 191)
    clock = Clock()
    ap._mono = clock
    try:
        ap.lock_source(1, heartbeat=True, peer="vessel", pinned=vessel.getsockname())
        assert ap.bound == vessel.getsockname()
        assert any("pinned to vessel system 1 at 127.0.0.1:" in text for _, text, _ in ap.take_events())
        vmav, smav = new_mav(1, 1), new_mav(1, 1)  # the spoofer claims the vessel's system id
        spoofer.sendto(_heartbeat(smav) + _attitude(smav, 0.9), (LOOP, port))  # first on the wire
        got = _drain(ap)
        assert [m for m in got if m.get_srcSystem() == 1] == [] and ap.rejected_source == 2
        assert ap.bound == vessel.getsockname()
        vessel.sendto(_attitude(vmav, 0.1), (LOOP, port))  # the vessel's state, before any heartbeat of it
        got = [m for m in _drain(ap) if m.get_type() == "ATTITUDE"]
        assert len(got) == 1 and got[0].roll == pytest.approx(0.1) and ap.unbound_dropped == 0
        ap.send(_heartbeat(new_mav(245, 191)))  # commands go to the pinned endpoint, not the spoofer
        assert vessel.recvfrom(4096)[1] == (LOOP, port)
        with pytest.raises(TimeoutError):
            spoofer.recvfrom(4096)
        # the vessel silent for a minute while the spoofer streams heartbeats: no re-bind
        for _ in range(30):
            clock.t += 2.0
            spoofer.sendto(_heartbeat(smav), (LOOP, port))
            _drain(ap, 0.01)
        assert ap.bound == vessel.getsockname() and ap._lock.rebinds == 0
        assert ap.rejected_source >= 30
    finally:
        ap.close()
        vessel.close()
        spoofer.close()


def test_first_heartbeat_binding_without_a_pin_takes_the_spoofer():
    """The control: without vessel_endpoint the first HEARTBEAT is believed (TOFU)."""
    port = free_udp_port()
    spoofer = _sock()
    ap = MavLink.open(f"udpin:{LOOP}:{port}", 245, 191)
    try:
        ap.lock_source(1, heartbeat=True, peer="vessel")
        spoofer.sendto(_heartbeat(new_mav(1, 1)), (LOOP, port))
        _drain(ap)
        assert ap.bound == spoofer.getsockname()
    finally:
        ap.close()
        spoofer.close()


def test_vessel_endpoint_config():
    assert parse_endpoint("127.0.0.1:14550") == ("127.0.0.1", 14550)
    s = load_scenario_dotted(scenario_path("paper_line"), {"hil.vessel_endpoint": "127.0.0.1:14551"})
    assert s.hil.vessel_endpoint == "127.0.0.1:14551"
    for bad, why in (("localhost:14550", "not an endpoint A.B.C.D:PORT"), ("127.0.0.1", "not an endpoint"),
                     ("127.0.0.1:0", "port 0 out of 1..65535"), ("127.0.0.1:x", "not an endpoint")):
        with pytest.raises(ConfigError) as e:
            load_scenario_dotted(scenario_path("paper_line"), {"hil.vessel_endpoint": bad})
        line = str(e.value)
        assert "\n" not in line and "hil.vessel_endpoint" in line and why in line and repr(bad) in line, line


def test_a_companion_computer_on_its_own_endpoint_neither_binds_nor_locks_out_the_vessel():
    """A companion computer (system 1, component 191) heard before the boat, from its own
    endpoint: bound to it, the lock dropped every frame of the boat's as "claiming the
    vessel's system id" and the autopilot never saw its vessel. The lock binds on the
    vessel component's HEARTBEAT only; the companion's frames pass to the readers (which
    read the vessel's component), never rejected, never a re-bind."""
    port = free_udp_port()
    vessel, companion = _sock(), _sock()
    ap = MavLink.open(f"udpin:{LOOP}:{port}", 245, 191)
    clock = Clock()
    ap._mono = clock
    try:
        ap.lock_source(1, heartbeat=True, peer="vessel", component_id=1)
        cmav, vmav = new_mav(1, 191), new_mav(1, 1)
        companion.sendto(_heartbeat(cmav) + _attitude(cmav, 0.9), (LOOP, port))
        _drain(ap)
        assert ap.bound is None and ap.rejected_source == 0
        vessel.sendto(_heartbeat(vmav) + _attitude(vmav, 0.1), (LOOP, port))
        got = _drain(ap)
        assert ap.bound == vessel.getsockname()
        assert any("bound to vessel system 1 component 1 at " in text for _, text, _ in ap.take_events())
        assert [m.roll for m in got if m.get_type() == "ATTITUDE"] == [pytest.approx(0.1)]
        for _ in range(10):  # the companion streams on while the vessel is silent for 20 s: no re-bind
            clock.t += 2.0
            companion.sendto(_heartbeat(cmav), (LOOP, port))
            _drain(ap, 0.01)
        assert ap.bound == vessel.getsockname() and ap._lock.rebinds == 0 and ap.rejected_source == 0
    finally:
        ap.close()
        vessel.close()
        companion.close()
