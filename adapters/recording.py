"""`folder:PATH` — the kit's own recording format: `RecordingWriter` writes it, `open_source` reads it.

Layout of PATH:
  recording.json   {"format": "proxytta-recording", "version": 1, "depth_units_per_m": 800, "depth_max_m",
                    "sensor": {...sensor metadata...}, "created", and after close "frames", "clipped_pixels"}
  index.jsonl      one JSON object per completed frame: n, index, t, source, height, width, K (3×3), rgb,
                   sparse, gt (file names relative to PATH, gt null when absent), extra ({meta key: {file,
                   encoding}}), meta (the JSON-serialisable rest of frame.meta), clipped, dropped_meta
  rgb/NNNNNN.png  sparse/NNNNNN.png  gt/NNNNNN.png  extra/KEY/NNNNNN.png|.npy   (NNNNNN = write order)

Depth (sparse, gt, and non-negative float H×W arrays in meta such as meta["stereo_depth"]) is a lossless
uint16 PNG of 800 units per metre: 1.25 mm steps (error ≤ 0.625 mm) covering 0–81.91875 m. Deeper values are
clipped to that maximum: the writer counts them per frame ("clipped" in the index) and in total
(`RecordingWriter.clipped`, recording.json) and warns. A positive depth below half a step is stored as one
step, so no measurement turns into "none". Other H×W meta arrays: uint8/uint16/bool as PNG, anything else
(e.g. floats with negative values) as .npy (no pickle). Small arrays elsewhere in meta (a 4×4 pose) are kept
in the JSON as {"__ndarray__": [...], "dtype", "shape"} and come back as arrays; values JSON cannot hold are
dropped and named in "dropped_meta".

Crash safety: the index is the commit point. A frame's files are written under their final names, then, for
a batch of frames (every COMMIT_EVERY frames or COMMIT_EVERY_S seconds, and on close), one durability barrier
(`atomic.make_durable`: syncfs of the recording's filesystem on Linux, else an fsync per file) makes them
durable, and only then are the batch's index lines appended, flushed and fsynced: about two syncs per batch
instead of 6-8 per frame (on
SD/eMMC storage those ate the frame budget). A crash loses at most the last uncommitted batch; the reader
ignores a trailing partial line, any index line whose files are missing, and files no index line names.
`RecordingWriter(..., background=True)` writes on its own thread from a bounded queue: when the disk falls
behind, frames are dropped and counted (`dropped`) instead of blocking the caller (a live adaptation loop);
`block=True` waits instead (for `proxytta record`, where every frame counts).
The frames come back with source = this folder's URI (the recorded source is meta["recorded_source"]) and
their original index, t and K; native_sparse = True.

Runs: a device service writes each start's frames into a run folder of its own inside the configured one,
PATH/run-NNNNNN (numbered by edge_runtime/runs.py, never by the clock), so a restart never meets a finished
recording. `folder:PATH` reads a recording, or a folder of runs: every run in start order (numbered runs by
number, after any clock-named runs of an older kit), one stream. `RecordingWriter(...,
append=True)` instead continues a recording in place: the index's partial tail line (a writer killed mid-append)
is cut off and numbering resumes after the last committed frame.
"""
from __future__ import annotations

import io
import json
import logging
import queue
import re
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .atomic import atomic_write_text, fsync_file, make_durable
from .frame import Frame
from .readers.common import check_query, read_depth, read_raw, read_rgb, require_dir
from .source import RecordedSource, SourceError, SourceURI

FORMAT = "proxytta-recording"
VERSION = 1
DEPTH_UNITS_PER_M = 800.0
DEPTH_MAX_M = 65535 / DEPTH_UNITS_PER_M  # 81.91875 m
SMALL_ARRAY = 4096  # meta arrays up to this many elements go into the JSON
_KEY_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
COMMIT_EVERY = 16  # frames per commit (durability barrier + index append) ...
COMMIT_EVERY_S = 0.5  # ... or seconds since the last one, whichever comes first
QUEUE_FRAMES = 8  # frames a background writer holds before it drops

log = logging.getLogger(__name__)


def encode_depth(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """uint16 at 800 units/m and the number of pixels clipped at DEPTH_MAX_M."""
    d = np.asarray(depth, np.float64)
    clipped = int(np.count_nonzero(d > DEPTH_MAX_M))
    units = np.rint(np.clip(d, 0, DEPTH_MAX_M) * DEPTH_UNITS_PER_M)
    units[(d > 0) & (units == 0)] = 1  # keep a tiny measurement a measurement
    return units.astype(np.uint16), clipped


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise SourceError(f"cannot encode a {img.dtype} {img.shape} array as PNG")
    return buf.tobytes()


def _npy(arr: np.ndarray) -> bytes:
    bio = io.BytesIO()
    np.save(bio, np.ascontiguousarray(arr), allow_pickle=False)
    return bio.getvalue()


class _NotJSON(Exception):
    pass


def _to_json(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        if value.size > SMALL_ARRAY or value.dtype.kind not in "biuf":
            raise _NotJSON
        return {"__ndarray__": value.tolist(), "dtype": str(value.dtype), "shape": list(value.shape)}
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _to_json(v) for k, v in value.items()}
    raise _NotJSON


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if "__ndarray__" in value:
            return np.array(value["__ndarray__"], dtype=value["dtype"]).reshape(value["shape"])
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


class RecordingWriter:
    """Write Frames into a `folder:` recording; use as a context manager (`with RecordingWriter(...) as w`).

    Frames are never modified after `write` (the kit treats them as immutable), so a background writer keeps
    references, not copies. Counters: `count` frames stored, `committed` in the index, `dropped` (background
    mode, queue full), `syncs` durability calls made (syncfs or fsync, the index's included)."""

    def __init__(self, path: str | Path, *, sensor_meta: dict[str, Any], background: bool = False,
                 block: bool = True, queue_frames: int = QUEUE_FRAMES, commit_every: int = COMMIT_EVERY,
                 commit_every_s: float = COMMIT_EVERY_S, append: bool = False):
        self.path = Path(path).expanduser()
        index = self.path / "index.jsonl"
        resumed = 0
        self._created = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        if index.is_file() and index.stat().st_size > 0:
            if not append:
                raise SourceError(f"'{self.path}' already holds a recording (index.jsonl is not empty); "
                                  "choose a new folder, or append to it")
            resumed, self._created = _resume_index(self.path)
        try:
            self.sensor_meta = _to_json(dict(sensor_meta))
        except _NotJSON:
            raise SourceError("sensor_meta must be JSON-serialisable (numbers, strings, lists, dicts)") from None
        for sub in ("rgb", "sparse", "gt"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        self.count = self.committed = resumed  # appending: numbering goes on after the last committed frame
        self.dropped = self.syncs = 0
        self.clipped = 0
        self.error: str | None = None  # the background writer's failure, raised by the next write()
        self._warned = False
        self._commit_every, self._commit_every_s = max(1, commit_every), commit_every_s
        self._pending: list[tuple[str, list[Path]]] = []  # (index line, files) stored but not yet committed
        self._last_commit = time.monotonic()
        self._write_header()
        self._index = open(index, "a", encoding="utf-8")
        self._block = block
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(1, queue_frames))
            self._thread = threading.Thread(target=self._run, name=f"recording {self.path.name}", daemon=True)
            self._thread.start()

    def _write_header(self, **extra: Any) -> None:
        header = {"format": FORMAT, "version": VERSION, "depth_units_per_m": DEPTH_UNITS_PER_M,
                  "depth_max_m": DEPTH_MAX_M, "created": self._created, "sensor": self.sensor_meta, **extra}
        atomic_write_text(self.path / "recording.json", json.dumps(header, indent=1) + "\n")

    # -- the caller's side
    def write(self, frame: Frame) -> bool:
        """Store a frame (background: queue it). False when a background writer's queue was full and the frame
        was dropped (counted in `dropped`)."""
        if self._index.closed:
            raise SourceError(f"recording '{self.path}' is closed")
        if self.error:
            raise SourceError(f"recording '{self.path}' failed: {self.error}")
        frame.validate()
        if self._queue is None:
            self._store(frame)
            if self._commit_due():
                self._commit()
            return True
        try:
            self._queue.put(frame, block=self._block)
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 100 == 0:
                log.warning("recording '%s': the disk falls behind; %d frame(s) dropped so far", self.path,
                            self.dropped)
            return False
        return True

    # -- the writer's side
    def _run(self) -> None:
        assert self._queue is not None
        while True:
            try:
                item = self._queue.get(timeout=self._commit_every_s)
            except queue.Empty:
                item = None
            try:
                if item is _CLOSE:
                    self._commit()
                    return
                if item is not None:
                    self._store(item)
                if self._pending and (item is None or self._commit_due()):
                    self._commit()
            except Exception as exc:  # disk full, folder gone: the caller hears of it at its next write()
                self.error = f"{type(exc).__name__}: {exc}"
                log.error("recording '%s': %s; recording stopped", self.path, self.error)
                return

    def _commit_due(self) -> bool:
        return len(self._pending) >= self._commit_every or \
            time.monotonic() - self._last_commit >= self._commit_every_s

    def _put(self, rel: str, data: bytes, files: list[Path]) -> str:
        target = self.path / rel
        with open(target, "wb") as fh:  # under its final name: only the index line makes it part of the recording
            fh.write(data)
        files.append(target)
        return rel

    def _store(self, frame: Frame) -> None:
        n, name = self.count, f"{self.count:06d}.png"
        files: list[Path] = []
        sparse, clipped = encode_depth(frame.sparse)
        rec: dict[str, Any] = {"n": n, "index": int(frame.index), "t": float(frame.t), "source": frame.source,
                               "height": frame.height, "width": frame.width, "K": frame.K.tolist(),
                               "rgb": self._put(f"rgb/{name}", _png(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)), files),
                               "sparse": self._put(f"sparse/{name}", _png(sparse), files), "gt": None}
        if frame.gt is not None:
            gt, c = encode_depth(frame.gt)
            clipped += c
            rec["gt"] = self._put(f"gt/{name}", _png(gt), files)
        extra, meta, dropped = {}, {}, []
        for key, val in frame.meta.items():
            dense = isinstance(val, np.ndarray) and val.shape == frame.sparse.shape
            if dense and _KEY_RE.match(str(key)):
                extra[key], c = self._put_array(str(key), n, val, files)
                clipped += c
                continue
            try:
                meta[str(key)] = _to_json(val)
            except _NotJSON:
                dropped.append(str(key))
        rec.update(extra=extra, meta=meta, clipped=clipped, dropped_meta=dropped)
        self._pending.append((json.dumps(rec), files))
        self.count += 1
        if clipped:
            self.clipped += clipped
            if not self._warned:
                warnings.warn(f"recording '{self.path}': frame {frame.index}: {clipped} depth pixels beyond "
                              f"{DEPTH_MAX_M:.2f} m clipped to it (the total is reported on close)", stacklevel=3)
                self._warned = True

    def _commit(self) -> None:
        """Make the pending frames' files durable, then append their index lines: the commit point."""
        self._last_commit = time.monotonic()
        if not self._pending:
            return
        self.syncs += make_durable([f for _, files in self._pending for f in files], self.path)
        self._index.write("".join(line + "\n" for line, _ in self._pending))
        fsync_file(self._index)
        self.syncs += 1
        self.committed += len(self._pending)
        self._pending = []

    def _put_array(self, key: str, n: int, val: np.ndarray, files: list[Path]) -> tuple[dict[str, str], int]:
        folder = f"extra/{key}"
        (self.path / folder).mkdir(parents=True, exist_ok=True)
        if val.dtype.kind == "f" and np.isfinite(val).all() and (val >= 0).all():
            units, clipped = encode_depth(val)
            return {"file": self._put(f"{folder}/{n:06d}.png", _png(units), files), "encoding": "depth"}, clipped
        if val.dtype in (np.uint8, np.uint16, np.bool_):
            img = val.astype(np.uint8) if val.dtype == np.bool_ else val
            return {"file": self._put(f"{folder}/{n:06d}.png", _png(img), files),
                    "encoding": "bool" if val.dtype == np.bool_ else "png"}, 0
        return {"file": self._put(f"{folder}/{n:06d}.npy", _npy(val), files), "encoding": "npy"}, 0

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued (a background writer gets `timeout` seconds; frames still queued after that are
        dropped and counted), commit, and finish the header."""
        if self._index.closed:
            return
        if self._thread is not None and self._queue is not None:
            deadline = time.monotonic() + timeout
            while self._thread.is_alive():
                try:
                    self._queue.put(_CLOSE, timeout=0.1)
                    break
                except queue.Full:
                    if time.monotonic() >= deadline:
                        break
            self._thread.join(max(0.0, deadline - time.monotonic()))
            if self._thread.is_alive():  # the disk hangs: leave the thread (a daemon) and count what it holds
                left = self._queue.qsize() + len(self._pending)
                self.dropped += left
                log.warning("recording '%s': %d frame(s) not written within %g s of close", self.path, left,
                            timeout)
                self._pending = []
        else:
            self._commit()
        self._index.close()
        self._write_header(frames=self.committed, clipped_pixels=self.clipped, dropped=self.dropped)
        if self.clipped:
            warnings.warn(f"recording '{self.path}': {self.clipped} depth pixels beyond {DEPTH_MAX_M:.2f} m were "
                          f"clipped in {self.count} frames", stacklevel=2)

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


_CLOSE = object()  # the background writer's end-of-queue marker


def _resume_index(folder: Path) -> tuple[int, str]:
    """Prepare a recording for appending: cut the index's partial tail line off (a writer killed mid-append);
    (the number after the last committed frame, the recording's `created`)."""
    head = folder / "recording.json"
    try:
        header = json.loads(head.read_text())
        if header["format"] != FORMAT or float(header["depth_units_per_m"]) != DEPTH_UNITS_PER_M:
            raise ValueError
    except (OSError, ValueError, KeyError, TypeError):
        raise SourceError(f"'{head}': not a {FORMAT} header this kit can append to") from None
    index = folder / "index.jsonl"
    data = index.read_bytes()
    complete = data[:data.rfind(b"\n") + 1]
    if len(complete) < len(data):
        with open(index, "r+b") as fh:
            fh.truncate(len(complete))
            fsync_file(fh)
    last = -1
    for num, raw in enumerate(complete.split(b"\n")[:-1], 1):
        try:
            last = max(last, int(json.loads(raw)["n"]) if raw.strip() else -1)
        except (ValueError, KeyError, TypeError):
            raise SourceError(f"'{index}' line {num}: not a frame record; cannot append") from None
    return last + 1, str(header.get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")))


_NUMBERED_RUN = re.compile(r"^run-(\d+)$")


def _start_order(run: Path) -> tuple[int, int, str]:
    # numbered runs (edge_runtime/runs.py) by number; older clock-named runs came first, in name order
    m = _NUMBERED_RUN.match(run.name)
    return (1, int(m.group(1)), "") if m else (0, 0, run.name)


def run_folders(path: Path) -> list[Path]:
    """The runs of a folder of runs (sub-folders holding a recording), in start order."""
    return sorted((p for p in path.iterdir() if p.is_dir() and (p / "recording.json").is_file()), key=_start_order)


def read_index(path: Path, uri: SourceURI) -> tuple[list[dict], int, bool]:
    """(complete records whose files exist, how many lines were skipped for missing files, partial tail?)"""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SourceError(f"{uri.raw}: missing index file '{path}'") from None
    lines = data.split(b"\n")
    partial = lines[-1].strip() != b""  # the last write was cut short: not a completed frame
    records, skipped = [], 0
    for num, raw in enumerate(lines[:-1], 1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
            files = [rec["rgb"], rec["sparse"], *([rec["gt"]] if rec.get("gt") else []),
                     *(e["file"] for e in rec.get("extra", {}).values())]
        except (ValueError, KeyError, TypeError):
            raise SourceError(f"'{path}' line {num}: not a frame record") from None
        if all((path.parent / f).is_file() for f in files):
            records.append(rec)
        else:
            skipped += 1
    return records, skipped, partial


class FolderSource(RecordedSource):
    native_sparse = True

    def __init__(self, uri: SourceURI):
        check_query(uri)
        self.folder = require_dir(uri.path, uri, "recording folder")
        if (self.folder / "recording.json").is_file():
            self.runs = [self.folder]
        else:
            self.runs = run_folders(self.folder)
            if not self.runs:
                raise SourceError(f"{uri.raw}: '{self.folder}' is not a recording (missing recording.json) nor a "
                                  "folder of runs (sub-folders with one)")
        self.records: list[dict] = []  # each with "_dir": the run folder its files are relative to
        self.skipped, self.partial_tail = 0, False
        for run in self.runs:
            self.header = self._header(run / "recording.json")
            records, skipped, partial = read_index(run / "index.jsonl", uri)
            self.records += [{**rec, "_dir": run} for rec in records]
            self.skipped += skipped
            self.partial_tail |= partial
        self.sensor_meta = self.header.get("sensor", {})
        if len(self.runs) > 1 or self.runs[0] != self.folder:
            self.sensor_meta = {**self.sensor_meta, "runs": [r.name for r in self.runs]}
        super().__init__(uri)

    def _header(self, head_path: Path) -> dict[str, Any]:
        try:
            header = json.loads(head_path.read_text())
            fmt, version = header["format"], int(header["version"])
            units = float(header["depth_units_per_m"])
        except (ValueError, KeyError, TypeError):
            raise SourceError(f"'{head_path}': not a recording header (format, version, depth_units_per_m)") from None
        if fmt != FORMAT or version > VERSION:
            raise SourceError(f"'{head_path}': format {fmt!r} version {version}; this kit reads {FORMAT!r} "
                              f"up to version {VERSION}")
        if getattr(self, "units", units) != units:
            raise SourceError(f"'{head_path}': depth_units_per_m {units:g} differs from the other runs' "
                              f"{self.units:g}")
        self.units = units
        return header

    def _count(self) -> int:
        return len(self.records)

    def _read(self, i: int) -> Frame:
        rec = self.records[i]
        f = rec["_dir"]
        rgb = read_rgb(f / rec["rgb"])
        sparse = read_depth(f / rec["sparse"], self.units)
        gt = read_depth(f / rec["gt"], self.units) if rec.get("gt") else None
        meta = _from_json(rec.get("meta", {}))
        for key, e in rec.get("extra", {}).items():
            meta[key] = self._read_array(f / e["file"], e["encoding"])
        meta["recorded_source"] = rec.get("source", "?")
        return Frame(rgb, sparse, gt, np.array(rec["K"], np.float64), float(rec["t"]), self.uri.raw,
                     int(rec["index"]), meta)

    def _read_array(self, path: Path, encoding: str) -> np.ndarray:
        if encoding == "depth":
            return read_depth(path, self.units)
        if encoding == "npy":
            try:
                return np.load(path, allow_pickle=False)
            except (ValueError, OSError) as exc:
                raise SourceError(f"array file '{path}' is corrupt ({exc})") from None
        raw = read_raw(path)
        return raw.astype(bool) if encoding == "bool" else raw

    def info(self) -> dict[str, Any]:
        if self._size is not None:  # the base reads a frame to report the resized K
            out = super().info()
        else:
            first = self.records[self.indices[0]]
            out = {"uri": self.uri.raw, "frames": len(self), "height": first["height"], "width": first["width"],
                   "K": first["K"]}
        return {**out, "sensor": self.sensor_meta}


def open_source(uri: SourceURI) -> FolderSource:
    return FolderSource(uri)
