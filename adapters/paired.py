"""A camera paired with a serial range sensor:
`cam:0+serial:///dev/ttyUSB0?model=ld06&extrinsics=FILE[&tolerance=0.05]`.

The URI splits at `+serial:`. The query after the serial path is shared: `model`, `baud` go to the sensor;
`extrinsics` (required, see adapters.projection for the file and its conventions) and `tolerance` (seconds,
default 0.05) to the pairing; `timeout` to both; every other key (calib, fx…, size, frames) to the camera.
The camera part may also carry its own query: `cam:0?calib=c.yaml+serial:...`. Any image source works on the
left (`cam:`, `oak://`, a recording).

Each frame is paired with the scan whose completion time is nearest to the frame's host time
(`meta["host_t"]`, the clock the serial reader stamps scans with). When the sensor's rhythm says the next
scan is due nearer than the best one so far, the frame waits for it, never past frame time + tolerance, so
pairing never blocks longer than the tolerance. A frame with no scan in tolerance is kept, with a zero
sparse map, `meta["paired"] = False`, and counted in `stats["unpaired"]`: the stream keeps its rate and the
runtime skips adaptation on frames without measurements. Paired frames get the scan projected with their own
K (after any `size=` resize), and `meta["scan_dt"]` = scan time − frame time.
"""
from __future__ import annotations

import logging
import time
from typing import Any, Iterator
from urllib.parse import parse_qsl

import numpy as np

from .frame import Frame
from .projection import load_extrinsics, project_scan
from .serial_sensors import Scan, SerialRangeSource
from .source import FrameSource, SourceError, SourceURI, encode_query, open_source as open_any

log = logging.getLogger(__name__)

SEPARATOR = "+serial:"
SENSOR_KEYS = {"model", "baud"}
PAIRING_KEYS = {"extrinsics", "tolerance"}
SHARED_KEYS = {"timeout"}


def split_uri(raw: str, **overrides: Any) -> tuple[str, str, dict[str, str]]:
    """(camera URI, serial URI, pairing options) from a `CAMERA+serial:PORT?query` URI."""
    if raw.count(SEPARATOR) != 1:
        raise SourceError(f"'{raw}': expected exactly one '{SEPARATOR}', as in "
                          "cam:0+serial:///dev/ttyUSB0?model=ld06&extrinsics=T.json")
    cam_part, serial_part = raw.split(SEPARATOR)
    port, _, q = serial_part.partition("?")
    try:
        query = dict(parse_qsl(q, keep_blank_values=True, strict_parsing=bool(q)))
    except ValueError as exc:
        raise SourceError(f"'{raw}': malformed query string '{q}' ({exc})") from None
    query.update({k: str(v) for k, v in overrides.items() if v is not None})
    sensor = {k: v for k, v in query.items() if k in SENSOR_KEYS | SHARED_KEYS}
    pairing = {k: v for k, v in query.items() if k in PAIRING_KEYS}
    camera = {k: v for k, v in query.items() if k not in SENSOR_KEYS | PAIRING_KEYS}
    if camera:
        cam_part += ("&" if "?" in cam_part else "?") + encode_query(camera)
    serial_uri = f"serial:{port}" + (f"?{encode_query(sensor)}" if sensor else "")
    return cam_part, serial_uri, pairing


class PairedSource(FrameSource):
    def __init__(self, raw: str, camera: FrameSource, ranges: SerialRangeSource, T_cam_from_sensor: np.ndarray,
                 tolerance: float):
        super().__init__(SourceURI(raw, "paired", raw))
        self.camera, self.ranges = camera, ranges
        self.T = T_cam_from_sensor
        self.tolerance = tolerance
        self.live = camera.live
        self.stats = {"frames": 0, "paired": 0, "unpaired": 0}

    def _scan_for(self, t: float) -> tuple[float, Scan] | None:
        """The scan nearest to host time t within the tolerance.

        When every scan so far precedes t and the sensor's rhythm says the next one is due nearer to t than
        the best so far (and within the tolerance), wait for it; never past t + tolerance, and not at all
        when the sensor is behind schedule (a late sensor must not stall the camera)."""
        buf = self.ranges.scans
        while True:
            seen = buf.total
            best = buf.nearest(t)
            d_best = abs(best[0] - t) if best is not None else float("inf")
            recent = [ti for ti, _ in buf.recent(9)]
            wait_until = t + min(self.tolerance, d_best)
            now = time.monotonic()
            if len(recent) >= 2 and recent[-1] < t and now < wait_until:
                period = float(np.median(np.diff(recent)))
                expected = recent[-1] + period
                if now - 0.25 * period < expected <= wait_until and not self.stopping:
                    buf.wait_for(seen + 1, wait_until - now, self._stop_event)
                    continue
            return best if d_best <= self.tolerance else None

    def __iter__(self) -> Iterator[Frame]:
        try:
            self.ranges.wait_first()  # a silent sensor fails here, clearly, within its timeout
        except SourceError:
            if self.stopping:
                return
            raise
        for frame in self.camera:
            if self.stopping:
                return
            host_t = float(frame.meta.get("host_t", frame.t))
            found = self._scan_for(host_t)
            meta = dict(frame.meta)
            self.stats["frames"] += 1
            if found is None:
                self.stats["unpaired"] += 1
                sparse = np.zeros_like(frame.sparse)
                meta.update(paired=False)
            else:
                scan_t, scan = found
                self.stats["paired"] += 1
                sparse = project_scan(scan.angles, scan.ranges, self.T, frame.K, frame.height, frame.width)
                meta.update(paired=True, scan_dt=scan_t - host_t, scan_points=int(scan.ranges.size))
            meta["sparse_points"] = int(np.count_nonzero(sparse))
            yield Frame(frame.rgb, sparse, frame.gt, frame.K, frame.t, self.uri.raw, frame.index, meta)

    def info(self) -> dict[str, Any]:
        info = dict(self.camera.info())
        info.update(uri=self.uri.raw, range_sensor=self.ranges.info())
        return info

    def stop(self) -> None:
        super().stop()
        self.ranges.stop()
        self.camera.stop()

    def close(self) -> None:
        self.stop()
        self.ranges.close()
        self.camera.close()


def open_paired(raw: str, **overrides: Any) -> PairedSource:
    cam_uri, serial_uri, pairing = split_uri(raw, **overrides)
    if "extrinsics" not in pairing:
        raise SourceError(f"'{raw}': query parameter 'extrinsics' is required: a file with the 4×4 "
                          "T_cam_from_sensor (JSON {\"T_cam_from_sensor\": [[...]]} or a text matrix)")
    T = load_extrinsics(pairing["extrinsics"])
    try:
        tolerance = float(pairing.get("tolerance", 0.05))
    except ValueError:
        raise SourceError(f"'{raw}': tolerance must be a number of seconds, got '{pairing['tolerance']}'") from None
    if tolerance < 0:
        raise SourceError(f"'{raw}': tolerance must be ≥ 0 s, got {tolerance:g}")
    ranges = SerialRangeSource(serial_uri)
    try:
        camera = open_any(cam_uri)
    except Exception:
        ranges.close()
        raise
    return PairedSource(raw, camera, ranges, T, tolerance)


def open_source(uri: SourceURI) -> PairedSource:
    return open_paired(uri.raw)
