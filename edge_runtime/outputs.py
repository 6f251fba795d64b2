"""What the device service writes while it adapts: the incoming frames (folder: format, on a writer thread),
predictions as 16-bit PNGs, and a preview video. Each file is complete or absent, never half-written; an output
that fails (disk full, folder gone) is reported once and switched off, it never stops the adaptation."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

PREDICTION_SCALE = 1000  # predictions are stored in millimetres (uint16: up to 65.5 m)


class LiveOutputs:
    def __init__(self, record: str | None, predictions: str | None, preview: str | None, manifest: dict[str, Any],
                 *, background: bool = True, report=print, append: bool = False):
        from proxytta_edge.adapters.recording import RecordingWriter

        self._report = report
        self.errors: dict[str, str] = {}
        self.writer = None
        self.pred_dir = Path(predictions) if predictions else None
        self.preview_path = preview
        self.video = None
        self.vmax = float(manifest["profile"]["eval_max"])
        if self.pred_dir:
            self.pred_dir.mkdir(parents=True, exist_ok=True)
        if record:  # last: nothing to undo if the folders above fail
            # a live loop must not wait for the disk: a full queue drops frames (counted), never blocks
            self.writer = RecordingWriter(record, sensor_meta={"bundle_input": manifest["input"]},
                                          background=background, block=False, append=append)

    @property
    def dropped(self) -> int:
        return self.writer.dropped if self.writer is not None else 0

    def _fail(self, what: str, exc: BaseException) -> None:
        self.errors[what] = f"{type(exc).__name__}: {exc}"
        self._report(f"{what}: {self.errors[what]}; this output is switched off")

    def write(self, raw_frame: Any, frame: Any, depth: np.ndarray, n: int) -> None:
        import cv2

        from proxytta_edge.adapters.errors import KitError

        if self.writer is not None:
            try:
                self.writer.write(raw_frame)
            except (OSError, KitError) as exc:
                self._fail("record", exc)
                self.writer = None
        if self.pred_dir is not None:
            from proxytta_edge.adapters.atomic import atomic_write_bytes

            try:
                mm = np.clip(depth * PREDICTION_SCALE, 0, 65535).astype(np.uint16)
                ok, png = cv2.imencode(".png", mm)
                # atomic (never half a PNG) but not synced per frame: a power loss may lose the last few
                atomic_write_bytes(self.pred_dir / f"{n:06d}.png", png.tobytes(), durable=False)
            except (OSError, cv2.error) as exc:
                self._fail("predictions", exc)
                self.pred_dir = None
        if self.preview_path:
            try:
                colour = cv2.applyColorMap(np.clip(depth / self.vmax * 255, 0, 255).astype(np.uint8),
                                           cv2.COLORMAP_TURBO)
                tile = np.hstack([cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), colour])
                if self.video is None:
                    fourcc = cv2.VideoWriter_fourcc(*("mp4v" if str(self.preview_path).endswith(".mp4") else "MJPG"))
                    self.video = cv2.VideoWriter(str(self.preview_path), fourcc, 15.0, (tile.shape[1], tile.shape[0]))
                self.video.write(tile)
            except cv2.error as exc:
                self._fail("preview", exc)
                self.preview_path = None

    def close(self, timeout: float = 2.0) -> None:
        if self.writer is not None:
            try:
                self.writer.close(timeout=timeout)
            except (OSError, ValueError) as exc:
                self._fail("record", exc)
        if self.video is not None:
            self.video.release()
