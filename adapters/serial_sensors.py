"""Serial range sensors: streaming packet parsers (LDROBOT LD06/LD19 lidar, Benewake TFmini) and a live
`serial:` source that turns their bytes into time-stamped scans.

URI: `serial:///dev/ttyUSB0?model=ld06|ld19|tfmini[&baud=N][&timeout=S]` (any pyserial URL works as the path,
e.g. `serial:loop://?model=ld06` or `serial:rfc2217://host:port?model=tfmini`). A range sensor has no image, so
on its own it yields no Frames: pair it with a camera, `cam:0+serial:///dev/ttyUSB0?model=ld06&extrinsics=F`
(adapters.paired). Its `info()` waits for a scan and reports the sensor (rate, parser statistics).

Parsers never raise: they keep a buffer, resynchronise on the header after garbage, wait for the rest of a
packet split across reads, and count bad checksums and discarded bytes in `stats`. A candidate packet that
fails its checksum gives up only its first byte, so a real packet starting inside it is still found.
"""
from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, TypeVar

import numpy as np

from .live import Backoff, ReaderThread, TimedBuffer
from .source import FrameSource, SourceError, SourceURI

log = logging.getLogger(__name__)

P = TypeVar("P")

# ---------------------------------------------------------------------------------------------- checksums


def _crc8_table(poly: int) -> tuple[int, ...]:
    """MSB-first CRC-8 table (no reflection): entry i is the CRC register after shifting byte i through."""
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


_LD_CRC_TABLE = _crc8_table(0x4D)


def ld_crc8(data: bytes) -> int:
    """The LDROBOT packet CRC: CRC-8, polynomial 0x4D, initial value 0, no reflection, no final xor."""
    reg = 0
    for b in data:
        reg = _LD_CRC_TABLE[reg ^ b]
    return reg


def tfmini_checksum(data: bytes) -> int:
    """Benewake's checksum: the low byte of the sum of the bytes."""
    return sum(data) & 0xFF


# ---------------------------------------------------------------------------------------------- packets

LD06_HEADER = b"\x54\x2c"  # start byte, then ver_len (top 3 bits reserved, low 5 bits: 12 points)
LD06_POINTS = 12
LD06_LENGTH = 47
TFMINI_HEADER = b"\x59\x59"
TFMINI_LENGTH = 9


@dataclass(frozen=True)
class LD06Packet:
    speed_dps: int  # rotation speed, degrees per second
    start_angle: float  # degrees (0.01° resolution on the wire)
    end_angle: float  # degrees
    distances_mm: tuple[int, ...]
    intensities: tuple[int, ...]
    timestamp_ms: int  # sensor clock, wraps (at 30000 ms per the manual)

    def angles_deg(self) -> np.ndarray:
        """The 12 point angles, evenly spaced from start to end, across the 360° wrap when end < start."""
        span = (self.end_angle - self.start_angle) % 360.0
        step = span / (LD06_POINTS - 1)
        return (self.start_angle + step * np.arange(LD06_POINTS)) % 360.0


@dataclass(frozen=True)
class TFminiPacket:
    distance_cm: int
    strength: int
    aux: int  # bytes 6–7 as u16 LE: mode + reserved on the TFmini, temperature on the TFmini Plus

    @property
    def temperature_c(self) -> float:
        """TFmini Plus / TFmini-S only: chip temperature, °C = raw / 8 − 256."""
        return self.aux / 8.0 - 256.0


def encode_ld06(speed_dps: int, start_angle: float, end_angle: float, distances_mm: list[int],
                intensities: list[int], timestamp_ms: int) -> bytes:
    """The 47 wire bytes of one LD06/LD19 packet (a simulator's side of the protocol; tests use it)."""
    if len(distances_mm) != LD06_POINTS or len(intensities) != LD06_POINTS:
        raise ValueError(f"an LD06 packet carries {LD06_POINTS} points")
    body = bytearray(LD06_HEADER)
    body += struct.pack("<HH", speed_dps, round(start_angle * 100) % 36000)
    for d, i in zip(distances_mm, intensities):
        body += struct.pack("<HB", d, i)
    body += struct.pack("<HH", round(end_angle * 100) % 36000, timestamp_ms)
    return bytes(body + bytes([ld_crc8(body)]))


def encode_tfmini(distance_cm: int, strength: int, aux: int = 0) -> bytes:
    body = TFMINI_HEADER + struct.pack("<HHH", distance_cm, strength, aux)
    return body + bytes([tfmini_checksum(body)])


def _decode_ld06(frame: bytes) -> LD06Packet:
    speed, start = struct.unpack_from("<HH", frame, 2)
    pts = [struct.unpack_from("<HB", frame, 6 + 3 * k) for k in range(LD06_POINTS)]
    end, stamp = struct.unpack_from("<HH", frame, 42)
    return LD06Packet(speed, start / 100.0, end / 100.0, tuple(p[0] for p in pts), tuple(p[1] for p in pts), stamp)


def _decode_tfmini(frame: bytes) -> TFminiPacket:
    return TFminiPacket(*struct.unpack_from("<HHH", frame, 2))


# ---------------------------------------------------------------------------------------------- parsers


@dataclass
class ParserStats:
    packets: int = 0
    bad_checksum: int = 0
    discarded_bytes: int = 0  # garbage skipped plus bytes of rejected packets

    def as_dict(self) -> dict[str, int]:
        return {"packets": self.packets, "bad_checksum": self.bad_checksum, "discarded_bytes": self.discarded_bytes}


class StreamParser(Generic[P]):
    """Fixed-length packets that start with a 2-byte header and end with a checksum byte."""

    header: bytes = b""
    length: int = 0

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = ParserStats()

    def _valid(self, frame: bytes) -> bool:
        raise NotImplementedError

    def _decode(self, frame: bytes) -> P:
        raise NotImplementedError

    def feed(self, data: bytes) -> list[P]:
        """Packets completed by these bytes, in stream order. Never raises."""
        buf = self._buf
        buf += data
        out: list[P] = []
        pos, n = 0, len(buf)
        while True:
            i = buf.find(self.header, pos)
            if i < 0:
                # nothing that starts a packet: drop all but a trailing first header byte (its pair may follow)
                keep = n - 1 if n > pos and buf[n - 1] == self.header[0] else n
                self.stats.discarded_bytes += keep - pos
                pos = keep
                break
            self.stats.discarded_bytes += i - pos
            pos = i
            if n - pos < self.length:
                break  # the rest of this packet is still on the wire
            frame = bytes(buf[pos:pos + self.length])
            if self._valid(frame):
                out.append(self._decode(frame))
                self.stats.packets += 1
                pos += self.length
            else:
                self.stats.bad_checksum += 1
                self.stats.discarded_bytes += 1
                pos += 1  # a real header may sit inside the rejected bytes
        del buf[:pos]
        return out


class LD06Parser(StreamParser[LD06Packet]):
    """LDROBOT LD06 / LD19 (same 47-byte packet, 230400 baud)."""

    header, length = LD06_HEADER, LD06_LENGTH

    def _valid(self, frame: bytes) -> bool:
        return ld_crc8(frame[:-1]) == frame[-1]

    def _decode(self, frame: bytes) -> LD06Packet:
        return _decode_ld06(frame)


class TFminiParser(StreamParser[TFminiPacket]):
    """Benewake TFmini / TFmini Plus / TFmini-S standard 9-byte output (115200 baud)."""

    header, length = TFMINI_HEADER, TFMINI_LENGTH

    def _valid(self, frame: bytes) -> bool:
        return tfmini_checksum(frame[:-1]) == frame[-1]

    def _decode(self, frame: bytes) -> TFminiPacket:
        return _decode_tfmini(frame)


# ---------------------------------------------------------------------------------------------- scans


@dataclass
class Scan:
    """One sweep in the sensor frame: point k is at angle `angles[k]` (rad) and range `ranges[k]` (m, 0 = no
    return). `t` is host `time.monotonic()` when the sweep completed (the clock camera frames use too)."""

    angles: np.ndarray  # float64 rad
    ranges: np.ndarray  # float32 m
    intensities: np.ndarray  # float32, sensor units
    t: float
    model: str
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def coverage_deg(self) -> float:
        if self.angles.size < 2:
            return 0.0
        return float(np.degrees(self.angles.max() - self.angles.min()))


class LD06ScanAssembler:
    """Accumulates packets into revolutions; a revolution ends where the point angle wraps past 360°.

    The first scan after start-up usually covers only part of a turn (see `Scan.coverage_deg`)."""

    def __init__(self, model: str = "ld06", clock: Callable[[], float] = time.monotonic):
        self.model, self._clock = model, clock
        self._angles: list[float] = []
        self._ranges: list[int] = []
        self._intens: list[int] = []
        self._speed = 0

    def push(self, packet: LD06Packet) -> list[Scan]:
        out = []
        for a, d, i in zip(packet.angles_deg().tolist(), packet.distances_mm, packet.intensities):
            if self._angles and a < self._angles[-1]:
                out.append(self._emit())
            self._angles.append(a)
            self._ranges.append(d)
            self._intens.append(i)
        self._speed = packet.speed_dps
        return out

    def _emit(self) -> Scan:
        scan = Scan(np.radians(np.asarray(self._angles, np.float64)),
                    np.asarray(self._ranges, np.float32) / np.float32(1000.0),
                    np.asarray(self._intens, np.float32), self._clock(), self.model,
                    {"speed_dps": self._speed})
        self._angles, self._ranges, self._intens = [], [], []
        return scan


def tfmini_scan(packet: TFminiPacket, t: float, min_strength: int = 100) -> Scan:
    """A one-point scan at angle 0; per Benewake, readings with strength < 100 or = 65535 are unreliable."""
    ok = min_strength <= packet.strength < 65535 and packet.distance_cm < 65535
    rng = packet.distance_cm / 100.0 if ok else 0.0
    return Scan(np.zeros(1), np.array([rng], np.float32), np.array([packet.strength], np.float32), t, "tfmini",
                {"strength": packet.strength})


# ---------------------------------------------------------------------------------------------- the source

MODELS: dict[str, tuple[str, int]] = {"ld06": ("LD06", 230400), "ld19": ("LD19", 230400), "tfmini": ("TFmini", 115200)}
READ_TIMEOUT_S = 0.1  # pyserial read timeout: the reader thread wakes at least this often


class SerialRangeSource(FrameSource):
    """A serial range sensor read by a background thread into a buffer of time-stamped scans.

    Pass `port=` to use a `serial.Serial` you opened yourself (tests write packets into a `loop://` port);
    otherwise the port is opened from the URI path with `serial.serial_for_url` and exposed as `.port`. A lost
    device (SerialException, unplugged adapter) is logged and reopened with capped exponential backoff."""

    live = True
    query_keys = ("model", "baud", "timeout")

    def __init__(self, uri: SourceURI | str, port: Any = None, *, buffer: int = 128):
        uri = uri if isinstance(uri, SourceURI) else SourceURI.parse(uri)
        super().__init__(uri)
        model = uri.query.get("model", "").lower()
        if model not in MODELS:
            raise SourceError(f"{uri.raw}: query parameter 'model' must be one of {', '.join(MODELS)}, "
                              f"got '{uri.query.get('model', '')}'")
        if not uri.path and port is None:
            raise SourceError(f"{uri.raw}: no port given: expected serial:///dev/ttyUSB0?model={model}")
        self.model = model
        self.label, default_baud = MODELS[model]
        self.baud = uri.int("baud", default_baud)
        self.timeout = uri.float("timeout", 5.0)
        self.url = uri.path or getattr(port, "port", None) or "?"
        self.port = port
        self._owns_port = port is None
        self.parser: StreamParser = LD06Parser() if model in ("ld06", "ld19") else TFminiParser()
        self._assembler = LD06ScanAssembler(model) if model in ("ld06", "ld19") else None
        self.scans: TimedBuffer[Scan] = TimedBuffer(buffer)
        self.bytes_read = 0
        self._opened = False  # ever opened: tells "cannot open" from "lost" in the error line
        self._polled_t = float("-inf")
        first = None
        try:
            first = self._open()  # at once, so `.port` is there for the caller; failures are retried
        except Exception as exc:
            log.warning("%s: %s (will keep trying)", self.url, exc)
            self._first_error = f"{type(exc).__name__}: {exc}"
        else:
            self._first_error = None
        self._reader = ReaderThread(f"{self.label} {self.url}", self._open, self._step, self._close_port, log,
                                    Backoff(0.2, 2.0, 5.0), first_handle=first)
        self._reader.start()

    # -- the reader thread's three callbacks
    def _open(self) -> Any:
        if self.port is not None and not self._owns_port:
            if not self.port.is_open:
                self.port.open()
            self._opened = True
            return self.port
        import serial

        self.port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=READ_TIMEOUT_S)
        self._opened = True
        return self.port

    def _step(self, port: Any) -> None:
        data = port.read(max(1, min(port.in_waiting, 4096)))
        if not data:
            return
        self.bytes_read += len(data)
        now = time.monotonic()
        for packet in self.parser.feed(data):
            if self._assembler is not None:
                for scan in self._assembler.push(packet):
                    self.scans.append(scan.t, scan)
            else:
                self.scans.append(now, tfmini_scan(packet, now))

    def _close_port(self, port: Any) -> None:
        port.close()

    # -- consumers
    @property
    def stats(self) -> dict[str, Any]:
        return {**self.parser.stats.as_dict(), "bytes": self.bytes_read, "scans": self.scans.total,
                "failures": self._reader.failures}

    def wait_first(self, timeout: float | None = None) -> Scan:
        """The first scan, waiting at most `timeout` (default: the URI's `timeout=`, 5 s); SourceError if none."""
        timeout = self.timeout if timeout is None else timeout
        if not self.scans.wait_for(1, timeout, self._stop_event):
            if self.stopping:
                raise SourceError(f"{self.url}: stopped while waiting for the first {self.label} scan")
            raise SourceError(self._silence_message(timeout))
        return self.scans.since(float("-inf"))[0][1]

    def _silence_message(self, timeout: float) -> str:
        st = self.parser.stats
        msg = f"no {self.label} packet from {self.url} in {timeout:g} s: check the port, baud and power"
        err = self._reader.last_error or self._first_error
        if err and not self._reader.connected.is_set():
            return f"{msg} ({'lost it' if self._opened else 'cannot open it'}: {err})"
        if st.packets:
            return (f"no complete {self.label} scan from {self.url} in {timeout:g} s although {st.packets} "
                    "packets arrived: is the motor spinning?")
        if self.bytes_read:
            return (f"{msg} ({self.bytes_read} bytes arrived but none formed a valid packet, {st.bad_checksum} "
                    f"bad checksums: wrong baud (now {self.baud}) or wrong model?)")
        return f"{msg} (no bytes arrived at {self.baud} baud)"

    def poll(self) -> list[Scan]:
        """Scans completed since the last poll, oldest first; never waits."""
        new = self.scans.since(self._polled_t)
        if new:
            self._polled_t = new[-1][0]
        return [s for _, s in new]

    def __iter__(self):
        raise SourceError(f"{self.uri.raw}: a range sensor yields no images; pair it with a camera, e.g. "
                          f"cam:0+serial://{self.url}?model={self.model}&extrinsics=T_cam_from_sensor.json")

    def info(self) -> dict[str, Any]:
        first = self.wait_first()
        times = [t for t, _ in self.scans.since(float("-inf"))]
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else None
        return {"uri": self.uri.raw, "frames": None, "model": self.model, "port": self.url, "baud": self.baud,
                "points_per_scan": int(first.ranges.size), "scan_rate_hz": rate, "stats": self.stats}

    def close(self) -> None:
        """Stop the reader thread first: it closes the port itself on its way out, so the port is never closed
        under a read in progress. A reader that does not stop in time keeps the port (it is a daemon thread)."""
        self.stop()
        self._reader.stop(join_timeout=2.0)
        if self._reader.is_alive():
            log.warning("%s: the reader thread did not stop within 2 s; leaving the port to it", self.url)
            return
        if self._owns_port and self.port is not None:
            try:
                self.port.close()  # the reader never ran, or closed it already (closing twice is harmless)
            except Exception:  # already gone
                pass


def open_source(uri: SourceURI) -> SerialRangeSource:
    return SerialRangeSource(uri)
