"""drivers/keyfile.py: the one reader of key files, for the MAVLink signing
key (32 bytes) and the SecOC key (16..64 bytes): the same forms, the same
checks and the same one-line messages, naming the file and the problem."""

from __future__ import annotations

import base64
import os

import pytest

from drivers import can_secoc, signing
from drivers.keyfile import SECOC_KEY, SIGNING_KEY, read_key
from shipbase.errors import UsageError

KEY32 = bytes(range(200, 232))
KINDS = [SIGNING_KEY, SECOC_KEY]


def _key(tmp_path, data: bytes, mode=0o600, name="k.key"):
    p = tmp_path / name
    p.write_bytes(data)
    os.chmod(p, mode)
    return p


def _error(path, kind) -> str:
    with pytest.raises(UsageError) as e:
        read_key(path, kind)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return msg


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
@pytest.mark.parametrize("form", ["raw", "hex", "hex-newline", "HEX", "base64", "base64-newline"])
def test_the_three_forms_give_the_same_key(tmp_path, kind, form):
    data = {"raw": KEY32, "hex": KEY32.hex().encode(), "hex-newline": KEY32.hex().encode() + b"\n",
            "HEX": KEY32.hex().upper().encode(), "base64": base64.b64encode(KEY32),
            "base64-newline": base64.b64encode(KEY32) + b"\r\n"}[form]
    assert read_key(_key(tmp_path, data), kind) == KEY32


def test_lengths_each_kind_accepts(tmp_path):
    for n in (16, 24, 48, 64):  # SecOC: 16..64 bytes, in every form
        k = bytes((i * 7 + 3) % 256 for i in range(n))
        for data in (k, k.hex().encode(), base64.b64encode(k)):
            assert read_key(_key(tmp_path, data), SECOC_KEY) == k
            if len(data) == 32:  # 32 characters are a raw 32-byte signing key (as they always were)
                assert read_key(_key(tmp_path, data), SIGNING_KEY) == data
            else:
                assert "not a 32-byte signing key" in _error(_key(tmp_path, data), SIGNING_KEY)


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
def test_missing_file_and_directory(tmp_path, kind):
    msg = _error(tmp_path / "nope.key", kind)
    assert msg == f"{tmp_path / 'nope.key'}: cannot read the key: {kind.name} file not found"
    msg = _error(tmp_path, kind)
    assert msg == f"{tmp_path}: {kind.name} file is not a regular file (a directory)"


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o601, 0o610])
def test_group_or_other_access_is_refused(tmp_path, kind, mode):
    p = _key(tmp_path, KEY32, mode)
    msg = _error(p, kind)
    assert msg.startswith(f"{p}: mode {mode:04o}: {kind.name} file is accessible by group or others")
    assert msg.endswith(f"(chmod 600 {p})")
    os.chmod(p, 0o400)  # owner read-only is fine
    assert read_key(p, kind) == KEY32


@pytest.mark.parametrize(("kind", "data", "n"), [
    (SIGNING_KEY, KEY32[:31], 31), (SIGNING_KEY, KEY32 + b"x", 33), (SIGNING_KEY, b"", 0),
    (SIGNING_KEY, KEY32[:20].hex().encode(), 20), (SECOC_KEY, KEY32[:15], 15), (SECOC_KEY, bytes(65), 65),
    (SECOC_KEY, bytes(range(65)).hex().encode(), 65), (SECOC_KEY, b"\n", 1),
])  # fmt: skip
def test_wrong_lengths_say_how_long_the_key_is(tmp_path, kind, data, n):
    msg = _error(_key(tmp_path, data), kind)
    assert f"not a {kind.size}-byte {kind.name} (the key is {n} bytes;" in msg, msg


def test_sixty_four_letters_that_are_not_hex(tmp_path):
    msg = _error(_key(tmp_path, b"zq" * 32 + b"\n"), SIGNING_KEY)
    assert "not a 32-byte signing key: 64 characters, but not hex" in msg


def test_both_modules_read_through_it(tmp_path):
    """signing.load_key and can_secoc.load_key are this reader: the same key, the same message."""
    good = _key(tmp_path, KEY32.hex().encode(), name="good.key")
    assert signing.load_key(good) == can_secoc.load_key(good) == KEY32
    bad = _key(tmp_path, KEY32, 0o644, name="bad.key")
    for load, kind in ((signing.load_key, SIGNING_KEY), (can_secoc.load_key, SECOC_KEY)):
        with pytest.raises(UsageError) as e:
            load(bad)
        assert str(e.value) == _error(bad, kind)
    with pytest.raises(ValueError):  # SecOC's callers catch ValueError: UsageError is one
        can_secoc.load_key(tmp_path / "none.key")
