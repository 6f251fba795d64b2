"""One cell, as a Ray task runs it: one trial of one method on one stream, through edge_runtime.replay.replay
with the same engine factory as `proxytta replay`, so its rows are exactly those of the equivalent replay.

The bundle travels in Ray's object store (a cluster's nodes need not share the driver's disk): the first task on
a node writes it to a local cache folder named by its hash; every later task there reuses the folder, and a worker
process keeps the loaded bundle (and its onnxruntime sessions) between the cells it runs."""
from __future__ import annotations

import argparse
import os
import shutil
import socket
import tempfile
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

_LOADED: dict[str, Any] = {}  # bundle hash -> Bundle, per worker process
# the decoded (and sparse-sampled) frames of the last streams this worker read, by (URI, query): the cells of one
# stream and trial (every method and setting) share them instead of reading and sampling the stream again
_FRAMES: OrderedDict[tuple, list[Any]] = OrderedDict()
FRAME_CACHE_STREAMS = 2  # at 240×320 about 0.85 MB a frame: two 150-frame streams ≈ 250 MB per worker


def cached_stream(max_frames: int | None):
    """An `open_stream` for edge_runtime.replay.replay that keeps the first `max_frames` frames (all when None)
    of the streams it opened, least recently used out first."""
    from proxytta_edge.adapters import open_source

    def open_stream(uri: str, **query: Any) -> list[Any]:
        key = (uri, max_frames, tuple(sorted(query.items())))
        if key in _FRAMES:
            _FRAMES.move_to_end(key)
            return _FRAMES[key]
        src = open_source(uri, **query)
        n = len(src) if max_frames is None else min(len(src), max_frames)
        frames = [src[i] for i in range(n)]
        _FRAMES[key] = frames
        while len(_FRAMES) > FRAME_CACHE_STREAMS:
            _FRAMES.popitem(last=False)
        return frames

    return open_stream


def bundle_files(folder: str | Path, manifest: dict[str, Any]) -> dict[str, bytes]:
    """The bytes of a bundle folder (manifest + every listed file), for ray.put."""
    folder = Path(folder)
    names = ["manifest.json", *manifest["files"]]
    return {name: (folder / name).read_bytes() for name in names}


def _cached_folder(bhash: str, ref: list[Any]) -> Path:
    root = Path(os.environ.get("PROXYTTA_SWEEP_CACHE", Path(tempfile.gettempdir()) / "proxytta-sweep-bundles"))
    folder = root / bhash
    if (folder / "manifest.json").is_file():
        return folder
    import ray

    files: dict[str, bytes] = ray.get(ref[0])
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{bhash}.", dir=root))
    for name, data in files.items():
        (staging / name).write_bytes(data)
    try:
        os.rename(staging, folder)  # atomic: another worker of this node may have won the race, which is fine
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
    return folder


def run_cell(cell: dict[str, Any], bundle_src: dict[str, Any], threads: int) -> dict[str, Any]:
    """The rows (one per frame) and guard counters of one cell, plus where and how long it ran."""
    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.edge_runtime.methods import MethodSpec
    from proxytta_edge.edge_runtime.replay import replay
    from proxytta_edge.defaults import engine_factory, set_threads

    t0 = time.perf_counter()
    bhash = bundle_src["hash"]
    if bhash not in _LOADED:
        folder = bundle_src.get("path") or _cached_folder(bhash, bundle_src["ref"])
        _LOADED[bhash] = load_bundle(folder)
    bundle = _LOADED[bhash]
    set_threads(threads)
    spec = MethodSpec.from_dict(cell["method"])
    ns = argparse.Namespace(mode=cell["mode"], providers=None, threads=threads, budget_ms=None, precision="fp32")
    result = replay(cell["data"], [spec], engine_factory(bundle, ns), trials=cell["trial"] + 1,
                    trial_ids=[cell["trial"]], height=bundle.height, width=bundle.width, profile=bundle.profile,
                    progress=False, max_frames=cell["frames"], open_stream=cached_stream(cell["frames"]))
    return {"rows": result.rows, "frames": result.frames, "guard": result.methods[spec.name].get("guard"),
            "wall_s": time.perf_counter() - t0, "threads": threads, "node": socket.gethostname(), "pid": os.getpid()}
