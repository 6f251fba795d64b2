"""The device service: the live loop that `proxytta run` starts, usable from any host (a ROS node, a test).

`Service(options).run()` owns the engine, the state file (resume, cadence, save at shutdown), the error
counting, the stop and the outputs:

- Stop: `stop()` (thread-safe; `handle_signals()` maps SIGINT/SIGTERM to it, a second signal exits at once).
  Frames are read on a pump thread into a one-frame queue, so the loop sees a stop within 0.1 s whatever the
  source is doing (a lost camera that reconnects forever included); the source is told to stop too, the state
  is saved first, then outputs and source are closed with bounded waits.
- Errors: what the libraries really raise on a frame (onnxruntime's own exception classes, which derive from
  Exception only, OpenCV's, ValueError/RuntimeError, a bad frame) is counted and logged; after `max_failures`
  in a row the run ends non-zero (ServiceError) so that the service manager's restart policy takes over.
  Anything else is a bug and propagates (after the state is saved).
- State: resumed at start (weights, optimiser moments and step; the configured hyperparameters stay); a refused
  file (corrupt, other bundle or method) is moved aside to NAME.rejected-TIME, never overwritten; saved
  atomically every `state_every` frames and at shutdown.
- Viewer: the `viewer` hook (`--rerun`, viewer.LiveViewer) runs inside the frame's error handling, after the
  frame's outputs are written: whatever it raises (onnxruntime, the Rerun SDK, a viewer bug) never ends the run
  nor counts as a failed frame; after VIEWER_MAX_FAILURES in a row it is switched off with one warning.
- Outputs: each start records and predicts into a run folder of its own (RECORD/RUN, PREDICTIONS/RUN; RUN is
  the next number of a sequence kept in those folders, runs.py, never the wall clock), so a restart never meets
  the last run's files; `append` continues one recording and one numbering instead.
- Bundle: one whose checks failed at export is refused unless `allow_unverified` (bundle.require_verified).
"""
from __future__ import annotations

import contextlib
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Iterator

from proxytta_edge.adapters.errors import KitError

from .run_options import RunOptions, resolve_method

POLL_S = 0.1  # how often the loop looks at the stop event while it waits for a frame
CLOSE_TIMEOUT_S = 2.0  # each of outputs and source gets this long to close at shutdown
VIEWER_MAX_FAILURES = 3  # viewer calls in a row that may fail before the viewer is switched off


class ServiceError(KitError):
    """The run ended because it could not go on (too many failed frames, the state could not be saved)."""


def frame_errors() -> tuple[type[BaseException], ...]:
    """The exceptions a frame may raise without ending the service: onnxruntime's (bundle.ort_error_types,
    self-tested once per process), OpenCV's, numeric and value errors, and the kit's own (a malformed frame)."""
    import cv2

    from .bundle import ort_error_types

    return (ValueError, RuntimeError, ArithmeticError, KitError, cv2.error, *ort_error_types())


class _End:
    """The pump's last item: the stream ended (error None) or failed."""

    def __init__(self, error: BaseException | None = None):
        self.error = error


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def _open_fds() -> int | None:
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return None


class Service:
    """One run of the device loop. `on_frame(n, frame, result)` and `on_error(n, exc)` are optional hooks
    (called on the loop's thread) for hosts that want the predictions or the failures; `viewer(n, frame,
    result)` is one whose failures never end the run (it is switched off instead)."""

    def __init__(self, options: RunOptions, *, default_bundle: str | Path | None = None,
                 out: Callable[[str], None] | None = None, err: Callable[[str], None] | None = None,
                 on_frame: Callable[[int, Any, Any], None] | None = None,
                 on_error: Callable[[int, BaseException], None] | None = None,
                 viewer: Callable[[int, Any, Any], None] | None = None):
        self.opts = options
        self.default_bundle = default_bundle
        self._out = out or (lambda s: print(s, flush=True))
        self._err = err or (lambda s: print(s, file=sys.stderr, flush=True))
        self.on_frame, self.on_error, self.viewer = on_frame, on_error, viewer
        self.viewer_failures = 0  # in a row; the viewer is switched off (None) at VIEWER_MAX_FAILURES
        self.stop_event = threading.Event()
        self.stop_reason: str | None = None
        self.engine: Any = None
        self.source: Any = None
        self.outputs: Any = None
        self.received = 0  # frames that reached the loop
        self.processed = 0  # frames adapted on and predicted
        self.failures = 0  # frames that failed, in total
        self.consecutive_failures = 0
        self.state_saves = 0
        self.last_save_frame: int | None = None
        self.rss_mb: list[tuple[int, float]] = []  # (frames, MB) at each status line
        self.run_id: str | None = None  # this start's folder inside record / predictions (None: append)
        self.prediction_offset = 0  # append: the number of the first prediction this start writes
        self._pump_thread: threading.Thread | None = None
        self._counts_at_start: dict[str, int] = {}  # the engine's counters when this run began (after a resume)

    # -- stop ------------------------------------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        """End the run soon (within POLL_S plus the frame in progress); safe from any thread or signal handler."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self.stop_event.set()
        src = self.source
        if src is not None:
            src.stop()

    @contextlib.contextmanager
    def handle_signals(self, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
        """SIGINT/SIGTERM → stop() (the state is saved); a second one exits at once (exit status 128 + signal).
        The previous handlers are back when the block ends, however it ends. Main thread only."""

        def handler(signum: int, _frame: Any) -> None:
            name = signal.Signals(signum).name
            if self.stop_event.is_set():
                os.write(2, f"proxytta run: second {name}: exiting at once\n".encode())
                os._exit(128 + signum)
            self.stop(f"{name} received")

        old = {}
        try:
            for s in signals:
                old[s] = signal.signal(s, handler)
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # -- set-up ----------------------------------------------------------------------------------------------
    def build_engine(self) -> Any:
        """Bundle, method and engine, and the resumed state: everything before a device is opened."""
        from .bundle import load_bundle, require_verified
        from .engine import Engine

        o = self.opts
        if o.threads:
            import torch

            torch.set_num_threads(o.threads)
        bundle = require_verified(load_bundle(o.bundle or self.default_bundle), o.allow_unverified, self._err)
        method = resolve_method(bundle, o.method, o.overrides, o.presets)
        self.engine = Engine(bundle, method, mode=o.mode, providers=o.providers.split(",") if o.providers else None,
                             threads=o.threads, budget_ms=o.budget_ms, guard=o.guard_config(),
                             predict_precision=o.precision, monitor=o.monitor_config())
        if o.state:
            self._resume(o.state)
        # a resumed engine's counters continue the earlier runs'; this run's summary counts from here
        self._counts_at_start = self._counts()
        return self.engine

    def _counts(self) -> dict[str, int]:
        s = self.engine.stats
        return {k: getattr(s, k) for k in s.COUNTERS}

    def run_counts(self) -> dict[str, int]:
        """The engine's counters (EngineStats.COUNTERS) for this run only, not the resumed state's earlier runs."""
        return {k: v - self._counts_at_start.get(k, 0) for k, v in self._counts().items()}

    def _resume(self, state: str) -> None:
        from proxytta_edge.adapters.atomic import remove_stale_temps

        from .statefile import move_aside

        for tmp in remove_stale_temps(state):
            self._err(f"state: removed {tmp.name}, left by a writer that was killed mid-save")
        if not Path(state).exists():
            self._err(f"state: none at {state} yet; starting from the source weights")
            return
        msg = self.engine.load_state(state)
        if msg is None:
            note = getattr(self.engine, "resume_note", None)
            self._err(f"state: resumed from {state}" + (f" ({note})" if note else ""))
            return
        aside = move_aside(state)
        self._err(f"state: {msg}; the refused file was moved to {aside.name}")

    def save_state(self) -> bool:
        state = self.opts.state
        if not state or self.engine is None:
            return False
        try:
            self.engine.save_state(state)
        except OSError as exc:  # disk full, read-only: the loop goes on, the next save may work
            self._err(f"state: cannot save {state}: {exc.strerror or exc}")
            return False
        self.state_saves += 1
        self.last_save_frame = self.processed
        return True

    # -- the loop --------------------------------------------------------------------------------------------
    def run(self) -> int:
        """Run until the stream ends, `frames` are done or stop(); 0 on a normal end. ServiceError when it must
        end early (the state is saved first)."""
        from proxytta_edge.adapters import open_source

        o = self.opts
        if not o.source:
            raise KitError("no source: give --source URI or [run] source in the config")
        if self.engine is None:
            self.build_engine()
        if self.stop_event.is_set():
            return 0
        manifest = self.engine.bundle.manifest
        failure: BaseException | None = None
        self._pump_thread = None
        try:
            self.outputs = self._open_outputs(manifest)
            self.source = open_source(o.source)
            if self.stop_event.is_set():
                self.source.stop()
            frames: queue.Queue = queue.Queue(maxsize=1)
            self._pump_thread = threading.Thread(target=self._pump, args=(self.source, frames), name="frame pump",
                                                 daemon=True)
            self._pump_thread.start()
            self._loop(frames, manifest["input"]["height"], manifest["input"]["width"])
        except BaseException as exc:
            failure = exc
            raise
        finally:
            self._shutdown(failure)
        return 0

    def _open_outputs(self, manifest: dict[str, Any]) -> Any:
        """Each start writes into run folders of its own (RECORD/RUN, PREDICTIONS/RUN; RUN from the folders'
        sequence, runs.py), so a restart never meets the last run's files; `append` continues the folders
        themselves (the recording's index, the predictions' numbering after the highest one there)."""
        from .outputs import LiveOutputs
        from .runs import next_run_id

        o = self.opts
        record, predictions = o.record, o.predictions
        if o.append:
            self.run_id = None
            if predictions and Path(predictions).is_dir():
                numbers = [int(p.stem) for p in Path(predictions).glob("*.png") if p.stem.isdigit()]
                self.prediction_offset = max(numbers, default=-1) + 1
        elif record or predictions:
            self.run_id = next_run_id(record, predictions)
            record = record and str(Path(record) / self.run_id)
            predictions = predictions and str(Path(predictions) / self.run_id)
            self._err(f"run {self.run_id}: " + ", ".join(f"{what} in {path}" for what, path in
                                                        (("recording", record), ("predictions", predictions)) if path))
        return LiveOutputs(record, predictions, o.preview, manifest, report=self._err, append=o.append)

    def _pump(self, source: Any, frames: queue.Queue) -> None:
        """Read the source on this thread, so the loop never blocks inside it."""
        end = _End()
        try:
            for frame in source:
                if not self._offer(frames, frame):
                    return
        except BaseException as exc:  # handed to the loop, which decides
            end = _End(exc)
        self._offer(frames, end)

    def _offer(self, frames: queue.Queue, item: Any) -> bool:
        while not self.stop_event.is_set():
            try:
                frames.put(item, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _loop(self, frames: queue.Queue, H: int, W: int) -> None:
        from proxytta_edge.adapters.frame import center_crop_to_aspect, resize_frame

        o = self.opts
        errors = frame_errors()
        lat: deque[float] = deque(maxlen=200)
        last_losses: dict[str, float] = {}
        now = time.monotonic()
        last_status = window_start = last_frame_t = now
        window_frames = 0
        while not self.stop_event.is_set():
            try:
                item = frames.get(timeout=POLL_S)
            except queue.Empty:
                now = time.monotonic()
                if now - last_frame_t >= 5 and now - last_status >= 5:  # a silent source: say so, calmly
                    self._out(f"[{self.processed} frames] waiting for the source ({now - last_frame_t:.0f} s "
                              f"without a frame)")
                    last_status = now
                continue
            if isinstance(item, _End):
                if item.error is not None:
                    raise item.error
                return
            n = self.received
            self.received += 1
            last_frame_t = time.monotonic()
            try:
                f = item if (item.height, item.width) == (H, W) else \
                    resize_frame(center_crop_to_aspect(item, H, W), H, W)
                res = self.engine.process(f.rgb, f.sparse, n)
            except errors as exc:  # a failed frame must not end a live loop, unless they keep failing
                self._frame_failed(n, exc)
                continue
            self.consecutive_failures = 0
            self.processed += 1
            window_frames += 1
            self.outputs.write(item, f, res.depth, self.prediction_offset + n)
            for ev in res.events:
                self._err(f"frame {ev.frame}: {ev.kind}: {ev.detail}")
            if self.viewer is not None:
                self._view(n, f, res)
            if self.on_frame is not None:
                self.on_frame(n, f, res)
            lat.append(res.timings_ms["total"])
            last_losses = res.losses or last_losses
            if o.state and self.processed % o.state_every == 0:
                self.save_state()
            now = time.monotonic()
            if now - last_status >= o.status_every_s:
                self._status(window_frames / max(now - window_start, 1e-9), lat, last_losses)
                last_status, window_start, window_frames = now, now, 0
            if o.frames and self.processed >= o.frames:
                self.stop(f"{o.frames} frames done")

    def _view(self, n: int, frame: Any, res: Any) -> None:
        """The viewer's call for a frame that succeeded: what the run did matters more than what could not be shown,
        so any Exception is caught here (a viewer is never the reason a service restarts)."""
        try:
            self.viewer(n, frame, res)
        except Exception as exc:
            self.viewer_failures += 1
            if self.viewer_failures >= VIEWER_MAX_FAILURES:
                line = f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"
                self._err(f"viewer: switched off after {self.viewer_failures} failures in a row (last, frame {n}: "
                          f"{line}); the run goes on without it")
                self.viewer = None
            return
        self.viewer_failures = 0

    def _frame_failed(self, n: int, exc: BaseException) -> None:
        self.failures += 1
        self.consecutive_failures += 1
        if self.on_error is not None:
            self.on_error(n, exc)
        line = f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"
        if self.failures <= 20 or self.failures % 100 == 0:  # the journal gets the pattern, not a flood
            self._err(f"frame {n}: failed ({line}); {self.consecutive_failures} in a row, {self.failures} in total")
        if self.consecutive_failures >= self.opts.max_failures:
            raise ServiceError(f"{self.consecutive_failures} frames in a row failed (last: {line}); exiting "
                               "non-zero so that the service manager restarts the service")

    def _status(self, fps: float, lat: deque, losses: dict[str, float]) -> None:
        import numpy as np

        s = self.run_counts()
        rss, fds = _rss_mb(), _open_fds()
        if rss is not None:
            self.rss_mb.append((self.processed, rss))
        loss = " ".join(f"{k}={v:.4f}" for k, v in losses.items())
        saved = f" | state saved at {self.last_save_frame}" if self.last_save_frame is not None else ""
        dropped = f" dropped-recorded {self.outputs.dropped}" if self.outputs is not None and self.outputs.dropped else ""
        self._out(f"[{self.processed} frames] {fps:.1f} fps | latency median {np.median(lat):.1f} ms p95 "
                  f"{np.percentile(lat, 95):.1f} ms | {loss} | nan-steps {s['nan_steps']} restores {s['restores']} "
                  f"budget-skips {s['budget_skipped']} failed-frames {self.failures}{dropped} | "
                  f"rss {rss or 0:.0f} MB fds {fds if fds is not None else '?'}{saved}")

    def _shutdown(self, failure: BaseException | None) -> None:
        """State first (what matters most), then outputs and source, each with a bounded wait."""
        self.stop_event.set()  # the pump hands over nothing more
        if self.source is not None:
            self.source.stop()
        saved = self.save_state() if self.opts.state and self.engine is not None else False
        if saved:
            self._err(f"state saved: {self.opts.state}")
        if self.outputs is not None:
            _bounded(lambda: self.outputs.close(CLOSE_TIMEOUT_S), CLOSE_TIMEOUT_S + 0.5, "outputs", self._err)
        pump = self._pump_thread
        if pump is not None:  # it leaves the source's wait on the stop; native code must not run at exit
            pump.join(CLOSE_TIMEOUT_S)
        if self.source is not None:
            _bounded(self.source.close, CLOSE_TIMEOUT_S, "source", self._err)
        if self.engine is not None and (failure is None or isinstance(failure, KitError)):
            s = self.run_counts()
            rec = f", {self.outputs.dropped} recorded frames dropped" if self.outputs and self.outputs.dropped else ""
            why = f" (stopped: {self.stop_reason})" if self.stop_reason else ""
            off = self.viewer_failures >= VIEWER_MAX_FAILURES
            view = f", viewer off after {self.viewer_failures} failures" if off else ""
            self._out(f"done: {self.processed} frames, {s['steps']} adaptation steps, {s['nan_steps']} dropped steps, "
                      f"{s['restores']} restores, {self.failures} failed frames{rec}{view}{why}")
        if self.opts.state and self.engine is not None and not saved and failure is None:
            raise ServiceError(f"the state could not be saved to {self.opts.state} at shutdown")


def _bounded(fn: Callable[[], None], timeout: float, what: str, report: Callable[[str], None]) -> None:
    """Run a close on a helper thread and wait at most `timeout`: a hung driver must not hold the exit."""
    errors: list[BaseException] = []

    def target() -> None:
        try:
            fn()
        except Exception as exc:  # a failing close is reported, it cannot undo the run
            errors.append(exc)

    th = threading.Thread(target=target, name=f"close {what}", daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        report(f"{what}: did not close within {timeout:g} s; leaving it")
    elif errors:
        report(f"{what}: close failed: {type(errors[0]).__name__}: {errors[0]}")
