"""The UDP haptic device protocol: struct codec, bad datagrams, sequence order, clipping."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from services.drivers.haptic import (
    COMMAND_STRUCT,
    SAMPLE_STRUCT,
    SEQ_MOD,
    HapticDecodeError,
    UdpDeviceEndpoint,
    UdpHapticDevice,
    decode_command,
    decode_sample,
    encode_command,
    encode_sample,
    seq_newer,
)


def test_struct_layouts() -> None:
    """The wire structs are the documented little-endian layouts and sizes."""
    assert SAMPLE_STRUCT.format == "<4sIq3d3d" and SAMPLE_STRUCT.size == 64
    assert COMMAND_STRUCT.format == "<4sIq3d" and COMMAND_STRUCT.size == 40


def test_sample_round_trip() -> None:
    """A sample survives encode/decode bit for bit; the byte layout is fixed."""
    data = encode_sample(7, 123_456_789, [0.01, -0.02, 0.03], [1.5, 0.0, -2.25])
    assert data[:4] == b"DKBH" and struct.unpack_from("<I", data, 4) == (7,)
    assert struct.unpack_from("<q", data, 8) == (123_456_789,)
    s = decode_sample(data, received_ns=42)
    assert (s.seq, s.stamp_ns, s.received_ns) == (7, 123_456_789, 42)
    np.testing.assert_array_equal(s.position_m, [0.01, -0.02, 0.03])
    np.testing.assert_array_equal(s.force_n, [1.5, 0.0, -2.25])


def test_command_round_trip_and_seq_wrap() -> None:
    """A command survives encode/decode; seq is taken modulo 2^32."""
    c = decode_command(encode_command(SEQ_MOD + 5, 9, [0.001, 0.0, -0.004]))
    assert (c.seq, c.stamp_ns) == (5, 9)
    np.testing.assert_array_equal(c.servo_ref_m, [0.001, 0.0, -0.004])


def _raw_sample(**kw: object) -> bytes:
    f: dict[str, object] = {"magic": b"DKBH", "seq": 1, "t": 5, "p": (0.0,) * 3, "f": (0.0,) * 3}
    f.update(kw)
    return SAMPLE_STRUCT.pack(f["magic"], f["seq"], f["t"], *f["p"], *f["f"])  # type: ignore[misc]


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"", "length 0, expected 64"),
        (b"DKBH" + b"\x00" * 10, "length 14, expected 64"),
        (_raw_sample() + b"\x00", "length 65, expected 64"),
        (_raw_sample(magic=b"DKBC"), "magic b'DKBC', expected b'DKBH'"),
        (_raw_sample(t=-1), "negative t_ns"),
        (_raw_sample(p=(math.nan, 0.0, 0.0)), "sample.position_m: non-finite"),
        (_raw_sample(f=(0.0, math.inf, 0.0)), "sample.force_n: non-finite"),
        (_raw_sample(p=(0.0, 0.0, 11.0)), "sample.position_m: 11.0 beyond"),
        (_raw_sample(f=(-2e4, 0.0, 0.0)), "sample.force_n: -20000.0 beyond"),
    ],
)
def test_bad_samples_are_refused(data: bytes, needle: str) -> None:
    """Short, long, wrongly marked or non-finite samples raise an error saying what is wrong."""
    with pytest.raises(HapticDecodeError, match=needle.replace("(", r"\(").replace("+", r"\+")):
        decode_sample(data, 0)


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"DKBC", "length 4, expected 40"),
        (COMMAND_STRUCT.pack(b"XXXX", 0, 0, 0.0, 0.0, 0.0), "magic b'XXXX'"),
        (COMMAND_STRUCT.pack(b"DKBC", 0, 0, 0.0, math.nan, 0.0), "servo_ref_m: non-finite"),
        (SAMPLE_STRUCT.pack(b"DKBC", 0, 0, *(0.0,) * 6), "length 64, expected 40"),
    ],
)
def test_bad_commands_are_refused(data: bytes, needle: str) -> None:
    """The device side refuses bad commands the same way."""
    with pytest.raises(HapticDecodeError, match=needle):
        decode_command(data)


def test_encoders_refuse_non_finite() -> None:
    """Nothing non-finite is ever put on the wire."""
    with pytest.raises(ValueError, match="servo_ref_m"):
        encode_command(0, 0, [0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="force_n"):
        encode_sample(0, 0, [0.0] * 3, [0.0, 0.0])


def test_seq_newer_wraps() -> None:
    """Serial-number order: later is newer, also across the 2^32 wrap."""
    assert seq_newer(2, 1) and not seq_newer(1, 2) and not seq_newer(3, 3)
    assert seq_newer(0, SEQ_MOD - 1) and not seq_newer(SEQ_MOD - 1, 0)


def test_host_counts_bad_and_old_datagrams() -> None:
    """Bad datagrams are counted and dropped; an older sample never replaces a newer one."""
    dev = UdpHapticDevice("127.0.0.1", 9)
    assert dev.offer_datagram(b"junk", 1) is None
    assert dev.bad_datagrams == 1 and "length 4" in dev.last_error
    s5 = dev.offer_datagram(encode_sample(5, 50, [0.0] * 3, [1.0, 0, 0]), 2)
    assert s5 is not None and s5.received_ns == 2
    assert dev.offer_datagram(encode_sample(4, 40, [0.0] * 3, [9.0, 0, 0]), 3) is None
    assert dev.old_datagrams == 1
    s6 = dev.offer_datagram(encode_sample(6, 60, [0.0] * 3, [2.0, 0, 0]), 4)
    assert s6 is not None and dev.samples == 2
    assert dev.offer_datagram(_raw_sample(seq=7, p=(math.nan, 0, 0)), 5) is None
    assert dev.bad_datagrams == 2
    c = dev.counters()
    assert (c.samples, c.bad_datagrams, c.old_datagrams, c.send_errors) == (2, 2, 1, 0)
    assert "position_m: non-finite" in c.last_error


def test_host_checks_its_arguments() -> None:
    """A bad port or workspace is refused; read/command need an open device."""
    with pytest.raises(ValueError, match="port"):
        UdpHapticDevice("127.0.0.1", 0)
    with pytest.raises(ValueError, match="workspace_m"):
        UdpHapticDevice("127.0.0.1", 9, workspace_m=(0.1, -1.0, 0.1))
    dev = UdpHapticDevice("127.0.0.1", 9)
    assert not dev.is_open
    with pytest.raises(RuntimeError, match="not open"):
        dev.read()
    with pytest.raises(RuntimeError, match="not open"):
        dev.command(np.zeros(3))


def test_float64_arrays_are_checked_on_the_fast_path() -> None:
    """A float64 3-vector is encoded as a list is, and a non-finite one is refused."""
    assert encode_sample(1, 2, np.array([0.01, 0.0, -0.01]), np.array([1.0, 2.0, 3.0])) == \
        encode_sample(1, 2, [0.01, 0.0, -0.01], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="position_m"):
        encode_sample(0, 0, np.array([0.0, math.inf, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match="servo_ref_m"):
        encode_command(0, 0, np.array([math.nan, 0.0, 0.0]))


def test_both_ends_drain_every_queued_datagram_and_keep_the_newest() -> None:
    """Datagrams queued since the last call (loopback queues them as they are sent) are all
    taken in one poll or read: the newest wins, the bad ones are counted, then nothing."""
    with UdpDeviceEndpoint("127.0.0.1", 0) as ep:
        dev = UdpHapticDevice(*ep.address)
        with dev:
            dev.command(np.array([0.01, 0.0, 0.0]))
            dev.command(np.array([0.02, 0.0, 0.0]))
            assert dev._sock is not None
            dev._sock.send(b"junk")
            cmd = ep.poll()
            assert cmd is not None and cmd.servo_ref_m == (0.02, 0.0, 0.0)
            assert (ep.commands, ep.bad_datagrams) == (3, 1)  # the zero reference of open()
            assert ep.poll() is None
            for seq in (1, 2):
                assert ep.send(seq, 5, (0.001 * seq, 0.0, 0.0), (1.0, 2.0, 3.0))
            s = dev.read()
            assert s is not None and s.seq == 2 and dev.samples == 2
            np.testing.assert_array_equal(s.position_m, [0.002, 0.0, 0.0])
            assert dev.read() is s
