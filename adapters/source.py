"""Source URIs and the base classes every reader and live sensor builds on.

A URI is `scheme:path?key=value&...` (`oak://id`, `serial:///dev/ttyUSB0?...` alike). Common query keys for
recorded sources: `sparse=harris:1500|uniform:0.005|lines:64|native`, `frames=START:STOP[:STEP]`,
`size=HxW` (centre-crop to the aspect ratio, then resize), `trial=N` (the sparse sampler's seed: replay trials
differ by it; generated sources use `seed=` for their content). Every source declares the keys it reads
(`FrameSource.query_keys`) and refuses any other with the list of known ones, so a typo is an error rather than
a silently different stream; COMMON_QUERY_KEYS are accepted by every source.

Every source can be stopped from another thread (`stop()`, also done by `close()`): its waits end within a
fraction of a second and its iterator returns, so a service can always shut down, whatever the sensor does.
"""
from __future__ import annotations

import abc
import importlib
import threading
from dataclasses import dataclass, field
from typing import Any, Iterator
from urllib.parse import parse_qsl, urlencode

import numpy as np

from .errors import KitError
from .frame import Frame, center_crop_to_aspect, resize_frame


BASE_QUERY_KEYS = ("frames", "size", "sparse", "seed", "trial")  # what RecordedSource itself reads
# accepted by every source, live or recorded: the common corruptions of the image / the sparse input
COMMON_QUERY_KEYS = ("corrupt", "corrupt_sparse")
# live schemes; `cam:` is live for a device index or a /dev path, a recorded video otherwise
LIVE_SCHEMES = ("oak", "serial")


class SourceError(KitError):
    """A source that cannot be opened or read; the message is one line meant for the user."""


@dataclass(frozen=True)
class SourceURI:
    raw: str
    scheme: str
    path: str
    query: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, uri: str) -> "SourceURI":
        if ":" not in uri:
            raise SourceError(f"'{uri}' is not a source URI: expected SCHEME:PATH, e.g. tum:/data/fr1_desk "
                              f"(schemes: {', '.join(sorted(SCHEMES))})")
        scheme, rest = uri.split(":", 1)
        scheme = scheme.lower()
        path, _, q = rest.partition("?")
        if path.startswith("//") and scheme in ("oak", "serial"):
            path = path[2:]
        try:
            query = dict(parse_qsl(q, keep_blank_values=True, strict_parsing=bool(q)))
        except ValueError as exc:
            raise SourceError(f"'{uri}': malformed query string '{q}' ({exc})") from None
        return cls(uri, scheme, path, query)

    def with_query(self, **updates: Any) -> "SourceURI":
        q = dict(self.query)
        q.update({k: str(v) for k, v in updates.items() if v is not None})
        qs = encode_query(q)
        sep = "//" if self.scheme in ("oak", "serial") else ""
        return SourceURI.parse(f"{self.scheme}:{sep}{self.path}" + (f"?{qs}" if qs else ""))

    def int(self, key: str, default: int | None = None) -> int | None:
        if key not in self.query:
            return default
        try:
            return int(self.query[key])
        except ValueError:
            raise SourceError(f"{self.raw}: query parameter '{key}' must be an integer, got '{self.query[key]}'") from None

    def float(self, key: str, default: float | None = None) -> float | None:
        if key not in self.query:
            return default
        try:
            return float(self.query[key])
        except ValueError:
            raise SourceError(f"{self.raw}: query parameter '{key}' must be a number, got '{self.query[key]}'") from None

    def flag(self, key: str, default: bool | None = None) -> bool | None:
        """A yes/no key: 1, true, yes or 0, false, no (any case)."""
        if key not in self.query:
            return default
        value = self.query[key].strip().lower()
        if value not in ("1", "true", "yes", "0", "false", "no"):
            raise SourceError(f"{self.raw}: query parameter '{key}' must be 1 or 0 (true/false, yes/no), "
                              f"got '{self.query[key]}'")
        return value in ("1", "true", "yes")

    def size(self) -> tuple[int, int] | None:
        if "size" not in self.query:
            return None
        try:
            h, w = (int(x) for x in self.query["size"].lower().split("x"))
        except ValueError:
            raise SourceError(f"{self.raw}: size must be HxW (e.g. 240x320), got '{self.query['size']}'") from None
        if h <= 0 or w <= 0:
            raise SourceError(f"{self.raw}: size must be positive, got {h}x{w}")
        return h, w

    def frame_range(self, count: int) -> range:
        spec = self.query.get("frames")
        if spec is None or ":" not in spec:
            return range(count)  # `frames=N` is a length parameter for generated sources
        try:
            parts = [int(p) if p else None for p in spec.split(":")]
            return range(count)[slice(*parts)]
        except (ValueError, TypeError):
            raise SourceError(f"{self.raw}: frames must be START:STOP[:STEP], got '{spec}'") from None


def encode_query(query: dict[str, str]) -> str:
    """The query string of `query`, URL-encoded (a value holding '&', '=' or '+' survives the round trip);
    '/', ':' and ',' stay readable (paths, `harris:1500`, `a,b`)."""
    return urlencode(query, safe="/:,")


def check_query_keys(uri: SourceURI, known: tuple[str, ...] | list[str] | set[str], kind: str | None = None) -> None:
    """Refuse query keys this source does not read, naming the ones it does."""
    allowed = set(known) | set(COMMON_QUERY_KEYS)
    unknown = sorted(set(uri.query) - allowed)
    if unknown:
        raise SourceError(f"{uri.raw}: unknown query parameter(s) {', '.join(unknown)} "
                          f"(known for {kind or uri.scheme}: {', '.join(sorted(allowed))})")


def is_live_uri(raw: str) -> bool:
    """Whether a URI names a live sensor (decided from the URI alone, before anything is opened)."""
    if "+serial:" in raw:
        return True
    scheme, _, rest = raw.partition(":")
    scheme = scheme.lower()
    if scheme in LIVE_SCHEMES:
        return True
    path = rest.partition("?")[0]
    return scheme == "cam" and (path.isdigit() or path.startswith("/dev/"))


def require_recorded(raw: str, why: str = "this command needs a recording") -> None:
    """A one-line error for a live URI where only a recording will do (e.g. replay, which needs ground truth)."""
    if is_live_uri(raw):
        raise SourceError(f"'{raw}' is a live sensor; {why}: record it first (proxytta record --source "
                          f"'{raw}' --out DIR), then use folder:DIR")


class FrameSource(abc.ABC):
    """Anything that yields Frames in time order.

    `query_keys`: the query keys the source reads; others are refused at construction (None: the subclass checks
    them itself, as the dataset readers do with readers.common.check_query)."""

    live: bool = False
    query_keys: tuple[str, ...] | None = None

    def __init__(self, uri: SourceURI):
        self.uri = uri
        self._stop_event = threading.Event()
        if self.query_keys is not None:
            check_query_keys(uri, self.query_keys)

    def stop(self) -> None:
        """Ask the source to end: waits return within a fraction of a second and iteration ends. Thread-safe."""
        self._stop_event.set()

    @property
    def stopping(self) -> bool:
        return self._stop_event.is_set()

    @abc.abstractmethod
    def __iter__(self) -> Iterator[Frame]: ...

    def info(self) -> dict[str, Any]:
        """Frame count (None when live), resolution and intrinsics, without reading the whole stream."""
        first = next(iter(self))
        return {"uri": self.uri.raw, "frames": None, "height": first.height, "width": first.width,
                "K": first.K.tolist()}

    def close(self) -> None:
        self.stop()

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class RecordedSource(FrameSource):
    """A lazy, random-access recording. Subclasses implement `_count` and `_read(i)` at native resolution.

    `_read` returns the frame with its own sparse map, or zeros where the dataset has none (then
    `native_sparse` is False and the sampler of the `sparse=` query, by default `harris`, makes one
    from the ground truth after resizing)."""

    native_sparse: bool = False
    default_sparse: str = "harris"

    def __init__(self, uri: SourceURI):
        super().__init__(uri)
        self._size = uri.size()
        self._seed = uri.int("seed", 0)
        self._trial = uri.int("trial", 0)
        spec = uri.query.get("sparse", "native" if self.native_sparse else self.default_sparse)
        self._sampler = None
        if spec != "native":
            from .sparse import make_sampler

            try:
                self._sampler = make_sampler(spec)
            except ValueError as exc:
                raise SourceError(f"{uri.raw}: sparse={spec}: {exc}") from None
        elif not self.native_sparse:
            raise SourceError(f"{uri.raw}: this dataset has no sparse input; choose a sampler, "
                              "e.g. sparse=harris:1500 or sparse=uniform:0.005")
        self._indices: range | None = None

    @abc.abstractmethod
    def _count(self) -> int: ...

    @abc.abstractmethod
    def _read(self, i: int) -> Frame: ...

    @property
    def indices(self) -> range:
        if self._indices is None:
            n = self._count()
            if n == 0:
                raise SourceError(f"{self.uri.raw}: no frames found")
            self._indices = self.uri.frame_range(n)
            if len(self._indices) == 0:
                raise SourceError(f"{self.uri.raw}: the frame range '{self.uri.query.get('frames')}' "
                                  f"selects none of the {n} frames")
        return self._indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        frame = self._read(self.indices[i])
        return self.postprocess(frame)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            if self.stopping:
                return
            yield self[i]

    def postprocess(self, frame: Frame) -> Frame:
        if self._size is not None:
            frame = resize_frame(center_crop_to_aspect(frame, *self._size), *self._size)
        if self._sampler is not None:
            if frame.gt is None:
                raise SourceError(f"{self.uri.raw} frame {frame.index}: no dense depth to sample sparse points from")
            rng = np.random.default_rng([self._seed, self._trial, frame.index])
            frame = Frame(frame.rgb, self._sampler(frame.gt, frame.rgb, rng), frame.gt, frame.K, frame.t,
                          frame.source, frame.index, frame.meta)
        return frame

    def info(self) -> dict[str, Any]:
        first = self[0]
        return {"uri": self.uri.raw, "frames": len(self), "height": first.height, "width": first.width,
                "K": first.K.tolist()}


# scheme -> module that defines `open_source(uri: SourceURI) -> FrameSource`; imported on first use so that
# opening a TUM folder never imports depthai or pyserial.
SCHEMES: dict[str, str] = {
    "tum": "proxytta_edge.adapters.readers.tum",
    "nyu": "proxytta_edge.adapters.readers.nyu",
    "7scenes": "proxytta_edge.adapters.readers.sevenscenes",
    "kitti-raw": "proxytta_edge.adapters.readers.kitti",
    "kitti-dc": "proxytta_edge.adapters.readers.kitti",
    "void": "proxytta_edge.adapters.readers.void",
    "graspnet": "proxytta_edge.adapters.readers.graspnet",
    "folder": "proxytta_edge.adapters.recording",
    "rosbag": "proxytta_edge.adapters.readers.rosbag",
    "synthetic": "proxytta_edge.adapters.synthetic",
    "cam": "proxytta_edge.adapters.camera",
    "oak": "proxytta_edge.adapters.oak",
    "serial": "proxytta_edge.adapters.serial_sensors",
}


def open_source(uri: str | SourceURI, **query: Any) -> FrameSource:
    """Open any source by URI; keyword arguments override query parameters (e.g. seed=3)."""
    raw = uri.raw if isinstance(uri, SourceURI) else uri
    if "+serial:" in raw:  # a camera paired with a range sensor: the pairing module splits the two URIs
        return importlib.import_module("proxytta_edge.adapters.paired").open_paired(raw, **query)
    parsed = uri if isinstance(uri, SourceURI) else SourceURI.parse(uri)
    if query:
        parsed = parsed.with_query(**query)
    if parsed.scheme not in SCHEMES:
        raise SourceError(f"'{parsed.raw}': unknown scheme '{parsed.scheme}' (known: {', '.join(sorted(SCHEMES))})")
    module = importlib.import_module(SCHEMES[parsed.scheme])
    # `corrupt=NAME:SEVERITY` (a COMMON key): the image shifts, whatever the source (adapters/corruptions.py)
    return importlib.import_module("proxytta_edge.adapters.corruptions").with_corruption(module.open_source(parsed))
