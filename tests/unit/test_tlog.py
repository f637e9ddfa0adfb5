"""drivers/tlog.py: MAVProxy's .tlog records, byte for byte (no sockets)."""

import struct

import pytest

from drivers.mav import new_mav
from drivers.mavlink_codec import encode_heartbeat, encode_system_time
from drivers.tlog import TlogWriter, split_frames
from shipbase.errors import UsageError


def test_records_are_a_big_endian_stamp_then_the_frame(tmp_path):
    tx = new_mav(1, 1)
    hb, stime = encode_heartbeat(tx, 11, 0), encode_system_time(tx, 5, 6)
    stamps = iter((1_700_000_000_000_001, 1_700_000_000_000_002))
    path = tmp_path / "a.tlog"
    with TlogWriter(path, now_us=lambda: next(stamps)) as log:
        log.frame(hb)
        log.frames([stime, hb])  # one datagram: one stamp
        assert log.records == 3
    log.frame(hb)  # closed: ignored, no error
    log.close()
    data = path.read_bytes()
    assert data == (struct.pack(">Q", 1_700_000_000_000_001) + hb + struct.pack(">Q", 1_700_000_000_000_002) + stime
                    + struct.pack(">Q", 1_700_000_000_000_002) + hb)  # fmt: skip


def test_wall_clock_stamps_and_split(tmp_path):
    import time

    tx = new_mav(1, 1)
    frames = [encode_heartbeat(tx, 11, 0), encode_system_time(tx, 5, 6)]
    assert split_frames(b"".join(frames)) == frames
    assert split_frames(b"\x00" + frames[0]) is None and split_frames(frames[0][:-1]) is None
    t0 = time.time_ns() // 1000
    with TlogWriter(tmp_path / "b.tlog") as log:
        log.frame(frames[0])
    (stamp,) = struct.unpack_from(">Q", (tmp_path / "b.tlog").read_bytes())
    assert t0 <= stamp <= time.time_ns() // 1000


def test_unwritable_path_is_one_line_naming_it(tmp_path):
    bad = tmp_path / "no-such-dir" / "x.tlog"
    with pytest.raises(UsageError) as ei:
        TlogWriter(bad)
    msg = str(ei.value)
    assert "\n" not in msg and str(bad) in msg and "tlog" in msg
