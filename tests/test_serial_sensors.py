"""Serial range sensors: LD06/LD19 and TFmini parsers, through real pyserial ports (loop://, a pty)."""
import os
import time

import numpy as np
import pytest
import serial
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from proxytta_edge.adapters.serial_sensors import (LD06_LENGTH, TFMINI_LENGTH, LD06Packet, LD06Parser, SerialRangeSource,
                                     TFminiPacket, TFminiParser, encode_ld06, encode_tfmini, ld_crc8)
from proxytta_edge.adapters.source import SourceError, open_source

# The example packet printed in the LD06/LD19 development manual (CRC 0x50), and one captured from a unit as
# posted publicly (CRC 0x1F): both must check out against our own table.
MANUAL_PACKET = bytes.fromhex(
    "54 2C 68 08 AB 7E E0 00 E4 DC 00 E2 D9 00 E5 D5 00 E3 D3 00 E4 D0 00 E9 CD 00 E4 CA 00 E2 C7 00 E9 C5 00 "
    "E5 C2 00 E5 C0 00 E5 BE 82 3A 1A 50")
CAPTURED_PACKET = bytes.fromhex(
    "54 2C 74 08 B0 86 00 00 D4 00 00 D4 00 00 D4 00 00 D4 00 00 D4 00 00 D5 00 00 D5 00 00 49 00 00 5F 00 00 "
    "B0 00 00 D2 00 00 D4 02 89 1E 09 1F")


def ld06(start: float, end: float, dist: int = 1000, k: int = 0) -> bytes:
    return encode_ld06(3600, start, end, [dist + 10 * i for i in range(12)], [100 + i for i in range(12)], k)


def revolution(dist: int = 1500, packets: int = 30) -> bytes:
    """A full turn of `packets` packets of 12° each, plus the first packet of the next turn (the wrap)."""
    return b"".join(encode_ld06(3600, (k * 12) % 360, (k * 12 + 11) % 360, [dist] * 12, [200] * 12, k)
                    for k in range(packets + 1))


def read_all(port: serial.Serial, n: int) -> bytes:
    out = b""
    deadline = time.monotonic() + 2
    while len(out) < n and time.monotonic() < deadline:
        out += port.read(n - len(out))
    return out


def test_crc8_matches_known_vectors():
    assert ld_crc8(MANUAL_PACKET[:46]) == 0x50
    assert ld_crc8(CAPTURED_PACKET[:46]) == 0x1F
    assert ld_crc8(b"") == 0
    assert ld_crc8(b"\x01") == 0x4D  # the polynomial itself


def test_manual_packet_decodes_to_documented_values():
    (p,) = LD06Parser().feed(MANUAL_PACKET)
    assert (p.speed_dps, p.start_angle, p.end_angle, p.timestamp_ms) == (2152, 324.27, 334.70, 6714)
    assert p.distances_mm[0] == 224 and p.intensities[0] == 228 and p.distances_mm[-1] == 192
    np.testing.assert_allclose(p.angles_deg()[[0, 1, 11]], [324.27, 324.27 + 10.43 / 11, 334.70])


def test_ld06_values_roundtrip_through_loop_port():
    port = serial.serial_for_url("loop://", timeout=0.1)
    dist = [0, 1, 255, 256, 1000, 12000, 65535, 42, 7, 300, 301, 302]
    inten = [0, 1, 2, 3, 100, 200, 255, 9, 8, 7, 6, 5]
    wire = encode_ld06(2160, 355.5, 6.5, dist, inten, 29999)
    assert len(wire) == LD06_LENGTH
    port.write(wire)
    (p,) = LD06Parser().feed(read_all(port, LD06_LENGTH))
    assert p == LD06Packet(2160, 355.5, 6.5, tuple(dist), tuple(inten), 29999)
    # 11° span across the wrap: 355.5, 356.5, ..., 359.5, 0.5, ..., 6.5
    np.testing.assert_allclose(p.angles_deg(), (355.5 + np.arange(12)) % 360, atol=1e-9)


def test_ld06_garbage_truncated_and_bad_crc_are_skipped_and_counted():
    a, b, c, d, e = (ld06(10.0 * k, 10.0 * k + 9, 500 * (k + 1), k) for k in range(5))
    bad_d = d[:-1] + bytes([d[-1] ^ 0xFF])
    garbage = bytes(range(0x60, 0x80))  # no 0x54 in it
    truncated_b = b[:20]
    assert ld_crc8((truncated_b + c)[:46]) != c[26]  # the truncated packet cannot pass by chance
    stream = garbage + a + truncated_b + c + bad_d + e
    port = serial.serial_for_url("loop://", timeout=0.1)
    parser, got = LD06Parser(), []
    for k in range(0, len(stream), 13):  # packets split across reads
        port.write(stream[k:k + 13])
        got += parser.feed(read_all(port, len(stream[k:k + 13])))
    assert [p.timestamp_ms for p in got] == [0, 2, 4]
    assert got[1] == LD06Parser().feed(c)[0]
    assert parser.stats.packets == 3
    assert parser.stats.bad_checksum == 2  # the truncated one and the corrupted one
    assert parser.stats.discarded_bytes == len(garbage) + len(truncated_b) + LD06_LENGTH


def test_tfmini_values_garbage_and_bad_checksum():
    f1, f2, f3 = encode_tfmini(123, 2000, 0x0901), encode_tfmini(65535, 50), encode_tfmini(7, 65534)
    assert f1 == bytes([0x59, 0x59, 123, 0, 0xD0, 0x07, 0x01, 0x09, (0x59 * 2 + 123 + 0xD0 + 0x07 + 0x01 + 0x09) & 0xFF])
    bad = f2[:-1] + bytes([(f2[-1] + 1) & 0xFF])
    stream = b"\x00\x11\x59" + f1 + f2[:4] + f3 + bad + f2
    port = serial.serial_for_url("loop://", timeout=0.1)
    port.write(stream)
    parser = TFminiParser()
    got = parser.feed(read_all(port, 5)) + parser.feed(read_all(port, len(stream) - 5))
    assert got == [TFminiPacket(123, 2000, 0x0901), TFminiPacket(7, 65534, 0), TFminiPacket(65535, 50, 0)]
    # three rejected candidates: the stray 0x59 before f1, the truncated f2, the corrupted one
    assert parser.stats.bad_checksum == 3
    assert parser.stats.discarded_bytes == 3 + 4 + TFMINI_LENGTH


def _pair_positions(data: bytes, header: bytes) -> list[int]:
    return [i for i in range(len(data) - 1) if data[i:i + 2] == header]


chunks = st.lists(st.integers(1, 64), min_size=1, max_size=40)


def _feed_chunked(parser, data: bytes, sizes: list[int]) -> list:
    out, pos, k = [], 0, 0
    while pos < len(data):
        n = sizes[k % len(sizes)]
        out += parser.feed(data[pos:pos + n])
        pos, k = pos + n, k + 1
    return out


packet_fields = {
    "ld06": st.builds(lambda spd, a, b, d, i, t: encode_ld06(spd, a / 100, b / 100, d, i, t),
                      st.integers(0, 65535), st.integers(0, 35999), st.integers(0, 35999),
                      st.lists(st.integers(0, 65535), min_size=12, max_size=12),
                      st.lists(st.integers(0, 255), min_size=12, max_size=12), st.integers(0, 65535)),
    "tfmini": st.builds(encode_tfmini, st.integers(0, 65535), st.integers(0, 65535), st.integers(0, 65535)),
}
header_bytes = st.sampled_from([0x54, 0x2C, 0x59, 0x00, 0xFF])
garbage = st.lists(st.one_of(header_bytes, st.integers(0, 255)), max_size=200).map(bytes)


def streams(model: str):
    """Byte streams mixing garbage rich in header bytes, valid packets, truncated and corrupted packets."""
    pkt = packet_fields[model]
    segment = st.one_of(garbage, pkt, st.tuples(pkt, st.integers(1, 40)).map(lambda pn: pn[0][:pn[1]]),
                        st.tuples(pkt, st.integers(0, 46)).map(
                            lambda pn: pn[0][:pn[1] % len(pn[0])] + b"\xa5" + pn[0][pn[1] % len(pn[0]) + 1:]))
    return st.lists(segment, max_size=12).map(b"".join)


@pytest.mark.parametrize("model,parser_cls,length",
                         [("ld06", LD06Parser, LD06_LENGTH), ("tfmini", TFminiParser, TFMINI_LENGTH)])
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_parser_never_raises_and_accounts_for_every_byte(model, parser_cls, length, data):
    stream = data.draw(streams(model))
    parser = parser_cls()
    got = _feed_chunked(parser, stream, data.draw(chunks))
    assert got == parser_cls().feed(stream)  # how the bytes were split across reads changes nothing
    s = parser.stats
    assert s.packets == len(got)
    assert s.packets * length + s.discarded_bytes + len(parser._buf) == len(stream)
    assert len(parser._buf) < length


@pytest.mark.parametrize("model", ["ld06", "tfmini"])
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_valid_packet_after_garbage_is_recovered(model, data):
    """Garbage may end in a partial header, and a candidate packet starting in the garbage may even pass its
    checksum by chance (1 in 256) and swallow the start of the real packet that follows. So the property
    appends the packet twice: a candidate starting before the first copy ends before the second starts, and
    (given that the packet holds no header pair except at its start, nor across the join) no candidate can
    start inside the first copy; hence the second copy is always the last packet decoded, whatever the
    garbage and however the bytes are split across reads."""
    parser_cls = LD06Parser if model == "ld06" else TFminiParser
    pkt = data.draw(packet_fields[model])
    assume(_pair_positions(pkt + pkt, pkt[:2]) == [0, len(pkt)])
    junk = data.draw(garbage)
    parser = parser_cls()
    got = _feed_chunked(parser, junk + pkt + pkt, data.draw(chunks))
    expected = parser_cls().feed(pkt)[0]
    assert got and got[-1] == expected
    # With a single copy the packet is lost only to a candidate from the garbage that passed its checksum
    # by chance, and then that candidate was decoded: a rejected candidate gives up one byte, not a packet.
    single = _feed_chunked(parser_cls(), junk + pkt, data.draw(chunks))
    assert single and (single[-1] == expected or any(x != expected for x in single))


def test_source_assembles_a_revolution_from_loop_port():
    src = SerialRangeSource("serial:loop://?model=ld06&timeout=2")
    try:
        before = time.monotonic()
        src.port.write(revolution(dist=1500))
        scan = src.wait_first()
        after = time.monotonic()
        assert scan.ranges.size == 360 and scan.model == "ld06"
        np.testing.assert_allclose(scan.ranges, 1.5)
        np.testing.assert_allclose(np.degrees(scan.angles), np.arange(360), atol=1e-6)
        assert before <= scan.t <= after
        assert abs(scan.coverage_deg - 359) < 1e-6
        assert src.stats["packets"] == 31 and src.stats["bad_checksum"] == 0
        assert [s.t for s in src.poll()] == [scan.t] and src.poll() == []
    finally:
        src.close()


def test_tfmini_source_through_a_pty():
    master, slave = os.openpty()
    try:
        src = open_source(f"serial://{os.ttyname(slave)}?model=tfmini&timeout=2")
        assert src.baud == 115200 and src.port.is_open
        os.write(master, b"\x13\x37" + encode_tfmini(250, 800) + encode_tfmini(99, 40))  # 2nd: too weak
        assert src.scans.wait_for(2, 2.0)
        (_, s1), (_, s2) = src.scans.recent(2)
        assert s1.ranges.tolist() == [2.5] and s1.angles.tolist() == [0.0] and s1.meta["strength"] == 800
        assert s2.ranges.tolist() == [0.0]  # strength < 100: unreliable, no return
        assert src.stats["discarded_bytes"] == 2
        src.close()
    finally:
        os.close(master)
        os.close(slave)


def test_source_reopens_a_port_that_failed():
    port = serial.serial_for_url("loop://", timeout=0.1)
    src = SerialRangeSource("serial:loop://?model=ld06&timeout=2", port=port)
    try:
        port.close()  # the reader's next read fails: it must log, back off and reopen
        deadline = time.monotonic() + 3
        while not (src.stats["failures"] >= 1 and port.is_open) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert src.stats["failures"] >= 1 and port.is_open
        port.write(revolution())
        assert src.wait_first().ranges.size == 360
    finally:
        src.close()


def test_silent_source_fails_clearly_within_its_timeout():
    src = open_source("serial:loop://?model=ld06&timeout=0.5")
    t0 = time.monotonic()
    with pytest.raises(SourceError, match=r"^no LD06 packet from loop:// in 0.5 s: check the port, baud and power"):
        src.wait_first()
    assert time.monotonic() - t0 < 1.5
    src.port.write(bytes(range(0x60, 0x80)) * 3)  # bytes, but never a packet: the message says so
    with pytest.raises(SourceError, match="wrong baud"):
        src.wait_first(0.3)
    src.close()


def test_missing_port_and_bad_model_fail_clearly():
    src = open_source("serial:///dev/ttyNOPE0?model=ld19&timeout=0.3")
    with pytest.raises(SourceError, match=r"no LD19 packet from /dev/ttyNOPE0 .*cannot open it"):
        src.wait_first()
    src.close()
    with pytest.raises(SourceError, match="'model' must be one of ld06, ld19, tfmini"):
        open_source("serial:///dev/ttyUSB0?model=xv11")
    src = open_source("serial:loop://?model=tfmini")
    with pytest.raises(SourceError, match="pair it with a camera"):
        iter(src)
    src.close()


def test_close_stops_the_reader_before_the_port_is_closed():
    """The reader thread, not close(), closes the port: after close() the thread has ended and the port is shut,
    while bytes were still streaming in over a real pty."""
    import threading

    master, slave = os.openpty()
    stop = threading.Event()

    def feed():
        while not stop.is_set():
            os.write(master, revolution())
            time.sleep(0.01)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        src = open_source(f"serial://{os.ttyname(slave)}?model=ld06&timeout=2")
        src.wait_first()
        port = src.port
        t0 = time.monotonic()
        src.close()
        assert time.monotonic() - t0 < 1.0
        assert not src._reader.is_alive() and not port.is_open
        assert src.stats["failures"] == 0  # no read ever hit a closed port
    finally:
        stop.set()
        th.join(1)
        os.close(master)
        os.close(slave)


def test_unknown_serial_query_key_is_refused_before_the_port_opens():
    with pytest.raises(SourceError, match=r"unknown query parameter\(s\) bauds \(known for serial: .*baud.*model"):
        open_source("serial:///dev/ttyNOPE0?model=ld06&bauds=9600")


def test_wait_first_ends_on_stop():
    import threading

    src = open_source("serial:loop://?model=ld06&timeout=30")
    threading.Timer(0.3, src.stop).start()
    t0 = time.monotonic()
    with pytest.raises(SourceError, match="stopped while waiting"):
        src.wait_first()
    assert time.monotonic() - t0 < 1.5
    src.close()
