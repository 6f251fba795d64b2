"""`--rerun [FILE.rrd | ADDRESS]`: log what the adaptation does, per frame, to a Rerun viewer or recording.

Target: none given (bare `--rerun`) spawns a local viewer; `FILE.rrd` saves a recording to open later
(`rerun FILE.rrd`; written under a temporary name and renamed on close); anything else is the address of a
running viewer (`HOST:PORT`, or a full `rerun+http://HOST:PORT/proxy` URL), e.g. a laptop's viewer while the
robot runs. Off by default: without the flag no viewer object exists and the loops only test for None.

Entities (timelines: `frame`, the frame's position in the stream; `stamp`, the frame's own time):
  world                               view coordinates RDF (x right, y down, z forward: the camera's optical frame)
  world/camera                        Pinhole: K and resolution of the frames the network sees (after the crop
                                      and resize to the bundle's input size), camera_xyz RDF, image plane drawn
                                      at IMAGE_PLANE_M metres, so every depth image below shows as a point
                                      cloud in the 3D view
  world/camera/rgb                    Image: the colour image
  world/camera/sparse                 DepthImage: the sparse input
  world/camera/gt                     DepthImage: the dense ground truth, where the source has one
  world/camera/prediction/METHOD      DepthImage: each method's prediction; `none` is the network before any
                                      adaptation, an adapting method's is after its steps on the frame
  error/METHOD                        DepthImage (turbo colour map): |prediction − gt| where gt > 0, else 0
Depth images are uint16 millimetres with meter=1000 (the viewer shows metres; depths beyond 65.5 m clip).
  metrics/METHOD/mae_mm               Scalars: the frame's MAE as replay scores it (gt inside the bundle's
                                      evaluation range)
  losses/METHOD/TERM                  Scalars: the loss terms of the frame's last adaptation step (loss, loss_z,
                                      loss_sm, loss_proxy), on frames that adapted
  monitor/METHOD/heldout_err_adapted_mm, heldout_err_source_mm
                                      Scalars: the accuracy monitor's held-out errors, on probe frames
  monitor/METHOD/decision             Scalars: 1 on frames where the monitor or the guard acted (reset, pause,
                                      rollback, undone frame, dropped step, budget or sparse skip), 0 otherwise
  events/METHOD                       TextLog: each such event, with its kind and detail
  timing/METHOD/total_ms              Scalars: the frame's processing time
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from proxytta_edge.adapters.errors import KitError

from .metrics import evaluation_mask

log = logging.getLogger(__name__)

SPAWN = "spawn"  # the bare flag's value
FLUSH_S = 10.0  # how long close() waits for buffered frames to reach a viewer
APP_ID = "proxytta"
IMAGE_PLANE_M = 1.0  # where the 3D view draws the camera's image plane, in metres (the depth images' unit)
EPOCH_S = 1e8  # stamps above this are wall-clock times (a bag's), below it seconds since the stream began


def _mm(depth: np.ndarray) -> np.ndarray:
    """uint16 millimetres (meter=1000 tells Rerun): half the bytes of float32 metres, nothing the eye misses."""
    return np.rint(np.clip(depth, 0, 65.535) * 1000.0).astype(np.uint16)


def _address(target: str) -> str:
    if "://" in target:
        return target
    return f"rerun+http://{target}/proxy"


class Viewer:
    """One Rerun recording stream; `log(n, frame, results)` logs one frame's entities. Use `close()` at the end."""

    def __init__(self, target: str = SPAWN, profile: Mapping[str, Any] | None = None,
                 application_id: str = APP_ID):
        try:
            import rerun as rr
        except ImportError:
            raise KitError("--rerun needs the Rerun SDK (pip install 'proxytta-edge[viewer]')") from None
        self.rr = rr
        self.target = target
        self.set_profile(profile)
        self.rec = rr.RecordingStream(application_id)
        self._file: Path | None = None
        self._tmp: Path | None = None
        if target.lower().endswith(".rrd"):
            self._file = Path(target).expanduser()
            if not self._file.parent.is_dir():
                raise KitError(f"--rerun {target}: folder '{self._file.parent}' does not exist")
            self._tmp = self._file.with_name(f".{self._file.name}.partial-{os.getpid()}")
        try:
            if target == SPAWN:
                self.rec.spawn()
            elif self._tmp is not None:
                self.rec.save(self._tmp)
            else:
                self.rec.connect_grpc(_address(target))
        except Exception as exc:  # no viewer application, no display, a malformed address: the SDK's own reason
            what = "spawn a viewer" if target == SPAWN else f"open {target}"
            raise KitError(f"--rerun: cannot {what}: {' '.join(str(exc).split())}") from None
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._K: tuple | None = None

    def set_profile(self, profile: Mapping[str, Any] | None) -> None:
        """The bundle's evaluation range (eval_min, eval_max, bottom_crop) for the logged MAE; None: all gt > 0."""
        p = profile or {}
        self._eval = (p.get("eval_min", 0.0), p.get("eval_max", np.inf), p.get("bottom_crop"))

    def log(self, n: int, frame: Any, results: Mapping[str, Any]) -> None:
        """Frame `n` (a Frame at the network's input size) and each method's FrameResult."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=n)
        if frame.t > EPOCH_S:
            rec.set_time("stamp", timestamp=frame.t)
        else:
            rec.set_time("stamp", duration=frame.t)
        K = tuple(frame.K.reshape(-1)) + (frame.width, frame.height)
        if K != self._K:  # the camera changes rarely: log it when it does
            rec.log("world/camera", rr.Pinhole(image_from_camera=frame.K, resolution=[frame.width, frame.height],
                                               camera_xyz=rr.ViewCoordinates.RDF,
                                               image_plane_distance=IMAGE_PLANE_M))
            self._K = K
        rec.log("world/camera/rgb", rr.Image(frame.rgb))
        rec.log("world/camera/sparse", rr.DepthImage(_mm(frame.sparse), meter=1000.0))
        gt = frame.gt
        if gt is not None:
            rec.log("world/camera/gt", rr.DepthImage(_mm(gt), meter=1000.0))
        for name, res in results.items():
            depth = np.asarray(res.depth, np.float32)
            rec.log(f"world/camera/prediction/{name}", rr.DepthImage(_mm(depth), meter=1000.0))
            if gt is not None and depth.shape == gt.shape:
                err = np.where(gt > 0, np.abs(depth - gt), 0)
                rec.log(f"error/{name}", rr.DepthImage(_mm(err), meter=1000.0, colormap="turbo"))
                mask = evaluation_mask(gt, *self._eval)
                if mask.any():  # replay's MAE (metrics.depth_metrics), without the figures nobody plots here
                    mae = np.abs(depth[mask].astype(np.float64) - gt[mask].astype(np.float64)).mean() * 1000.0
                    rec.log(f"metrics/{name}/mae_mm", rr.Scalars(float(mae)))
            for term, value in (res.losses or {}).items():
                rec.log(f"losses/{name}/{term}", rr.Scalars(float(value)))
            for key, value in (getattr(res, "monitor", None) or {}).items():
                if key.endswith("_mm"):
                    rec.log(f"monitor/{name}/{key}", rr.Scalars(float(value)))
            events = getattr(res, "events", None) or []
            rec.log(f"monitor/{name}/decision", rr.Scalars(float(bool(events))))
            for ev in events:
                rec.log(f"events/{name}", rr.TextLog(f"{ev.kind}: {ev.detail}", level="WARN"))
            rec.log(f"timing/{name}/total_ms", rr.Scalars(float(res.timings_ms.get("total", 0.0))))

    def close(self) -> None:
        """Send what is buffered (at most FLUSH_S to a viewer that is not there); a file recording gets its final
        name. Never raises for the viewer: what the run did matters more than what could not be shown."""
        try:
            self.rec.flush(timeout_sec=FLUSH_S)
        except RuntimeError as exc:  # the SDK's report of an unreachable viewer
            log.warning("--rerun %s: %s", self.target, " ".join(str(exc).split()))
        self.rec.disconnect()
        if self._tmp is not None and self._tmp.exists():
            os.replace(self._tmp, self._file)
            self._tmp = None


def open_viewer(target: str | None, profile: Mapping[str, Any] | None = None) -> Viewer | None:
    """The viewer for a `--rerun` value, or None when the flag was not given."""
    return None if target is None else Viewer(target, profile)


class LiveViewer:
    """`proxytta run --rerun`: a live loop runs one method, so the un-adapted network's prediction (`none`) is made
    beside it with the running engine's own onnxruntime sessions and the source weights of its adaptation layer
    (the engine's monitor pass): one extra encode and predict per frame while the viewer is on, and no second set
    of sessions in memory. Service calls it inside the frame's error handling (service.Service's `viewer`)."""

    def __init__(self, viewer: Viewer, service: Any):
        self.viewer, self.service = viewer, service
        self._started = False

    def source_prediction(self, engine: Any, frame: Any) -> Any:
        """The network before any adaptation on `frame`, as a FrameResult-like record (depth H×W, no losses)."""
        from .optimizer import torch_threads
        from .results import FrameResult

        t = time.perf_counter()
        with torch_threads(engine.layer_threads):
            depth = engine._predict(engine._encode(frame.rgb, frame.sparse, {}), source=True)[0][0, 0]
        return FrameResult(depth, {}, {"total": (time.perf_counter() - t) * 1000.0}, 0)

    def __call__(self, n: int, frame: Any, result: Any) -> None:
        engine = self.service.engine
        if not self._started:  # the first frame: the service's engine exists now
            self._started = True
            self.viewer.set_profile(engine.profile)
        results = {"none": self.source_prediction(engine, frame)} if engine.method.adapts else {}
        results[engine.method.name] = result
        self.viewer.log(n, frame, results)

    def close(self) -> None:
        self.viewer.close()
