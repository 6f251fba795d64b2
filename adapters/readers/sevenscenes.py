"""`7scenes:PATH` — one Microsoft 7-Scenes sequence folder (e.g. redkitchen/seq-01).

Files: `frame-XXXXXX.color.png|jpg`, `frame-XXXXXX.depth.png` (uint16 mm; 0 and 65535 invalid) and
`frame-XXXXXX.pose.txt` (4×4 camera-to-world, into meta["pose"]; optional). t = XXXXXX / 30 (30 Hz Kinect).
The depth is the dense gt; there is no sparse input (the `sparse=` sampler, default harris, makes one).

Intrinsics (decision): never guessed silently. `?fx=&fy=&cx=&cy=` if given, else `camera-intrinsics.txt`
(a 3×3 matrix, in the folder or its parent, as tsdf-fusion ships it), else an error that names the published
7-Scenes depth-camera values to pass (`?fx=585&fy=585&cx=320&cy=240`). Those are the DEPTH camera's
intrinsics: 7-Scenes RGB is not registered to depth, noted in meta["note"].

Registration (`?register=1`): the colour image is warped into the depth camera, so that image edges fall on depth
edges, which an image-guided network must learn from. 7-Scenes publishes no colour calibration; the model below
was fitted on the redkitchen frames 0:500:20 (normalised correlation of image-gradient and log-depth-gradient
magnitudes, grid search): the colour camera sees the scene 0.905× as large (f ≈ 529 vs 585 px), shifted by
(−2, −1) px, with a parallax of −10 px·m / Z (a baseline of about 2 cm), at 640×480. Without it the colour image is
off by up to 30 px at the borders. `edge_agreement` on frames 5:500:25 (not fitted on) at 240×320: 0.316 as recorded,
0.427 registered (TUM fr1/desk, registered by its driver: 0.412).
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from ..source import SourceError, SourceURI
from .common import K_QUERY_KEYS, K_from_query, ListedSource, check_K, check_query, check_same_size, \
    load_matrix, read_depth, read_rgb, require_dir

MM_PER_M = 1000.0
_COLOR_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
NOTE = "7-Scenes RGB is not registered to depth (offset of a few pixels); K is the depth camera's"
REGISTERED_NOTE = "7-Scenes RGB warped into the depth camera (fitted model, see adapters/readers/sevenscenes.py)"
# colour pixel = scale·(depth pixel − centre) + centre + shift + parallax / Z, at 640×480 (fitted, see above)
REGISTRATION = {"scale": 0.905, "dx": -2.0, "dy": -1.0, "parallax_px_m": -10.0}


class SevenScenesSource(ListedSource):
    def __init__(self, uri: SourceURI):
        check_query(uri, K_QUERY_KEYS + ("register",))
        flag = uri.query.get("register", "0").lower()
        if flag not in ("0", "1", "true", "false", "yes", "no"):
            raise SourceError(f"{uri.raw}: register={flag!r}: expected 1 (warp the colour image into the depth "
                              "camera) or 0 (as recorded)")
        self.register = flag in ("1", "true", "yes")
        self.folder = require_dir(uri.path, uri, "7-Scenes sequence folder")
        colors: dict[int, Path] = {}
        depth_names: set[str] = set()
        for p in self.folder.iterdir():
            if m := _COLOR_RE.match(p.name):
                colors[int(m.group(1))] = p
            elif p.name.endswith(".depth.png"):
                depth_names.add(p.name)
        if not colors:
            seqs = sorted(p.name for p in self.folder.glob("seq-*") if p.is_dir())
            hint = f"; pick a sequence, e.g. 7scenes:{self.folder / seqs[0]}" if seqs else ""
            raise SourceError(f"{uri.raw}: no frame-XXXXXX.color.png/jpg files in '{self.folder}'{hint}")
        records = []
        for n in sorted(colors):
            stem = colors[n].name.split(".color.")[0]
            if f"{stem}.depth.png" not in depth_names:
                raise SourceError(f"{uri.raw}: '{colors[n].name}' has no '{stem}.depth.png' in '{self.folder}'")
            records.append((n, colors[n], self.folder / f"{stem}.depth.png", self.folder / f"{stem}.pose.txt"))
        self.K = self._intrinsics(uri)
        super().__init__(uri, records)

    def _intrinsics(self, uri: SourceURI) -> np.ndarray:
        K = K_from_query(uri)
        if K is not None:
            return check_K(K, uri.raw)
        for folder in (self.folder, self.folder.parent):
            path = folder / "camera-intrinsics.txt"
            if path.is_file():
                return check_K(load_matrix(path, (3, 3), uri, "intrinsics file"), f"'{path}'")
        raise SourceError(f"{uri.raw}: missing camera-intrinsics.txt in '{self.folder}'; give the intrinsics in "
                          "the URI, e.g. ?fx=585&fy=585&cx=320&cy=240 (the published 7-Scenes depth camera)")

    def _read(self, i: int):
        n, color, depth_path, pose_path = self.records[i]
        rgb = read_rgb(color)
        depth = read_depth(depth_path, MM_PER_M, invalid=(0, 65535))
        check_same_size(rgb, depth, color, depth_path)
        if self.register:
            rgb = register_rgb(rgb, depth)
        meta = {"frame": n, "rgb_file": color.name, "depth_file": depth_path.name,
                "note": REGISTERED_NOTE if self.register else NOTE}
        if pose_path.is_file():
            pose = load_matrix(pose_path, (4, 4), self.uri, "pose file", finite=False)
            if np.isfinite(pose).all():  # tracking-lost frames carry inf poses: keep the images, drop the pose
                meta["pose"] = pose
        return self.make_frame(i, rgb, None, depth, self.K.copy(), n / 30.0, meta)


def register_rgb(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """The colour image resampled at the depth camera's pixels (REGISTRATION; holes in the depth use the median
    valid depth for their parallax). rgb and depth share one size; the model's pixels scale with the width."""
    h, w = depth.shape
    k = w / 640.0
    r = REGISTRATION
    valid = depth > 0
    z = np.where(valid, depth, np.median(depth[valid]) if valid.any() else 1.0).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    map_x = r["scale"] * (xx - cx) + cx + k * r["dx"] + k * r["parallax_px_m"] / z
    map_y = r["scale"] * (yy - cy) + cy + k * r["dy"]
    return cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def edge_agreement(rgb: np.ndarray, depth: np.ndarray, border: int = 20) -> float:
    """How well a colour image's edges fall on its depth's edges: the normalised correlation of the image-gradient
    and the (clipped) log-depth-gradient magnitudes, both lightly blurred, inside a border (what REGISTRATION was
    fitted by; 1 = the same map, ~0.3 for 7-Scenes as recorded). `tools/edge_agreement.py URI...` prints it."""
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gi = cv2.GaussianBlur(np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)), (0, 0), 1)
    v = depth > 0
    ld = np.log(np.where(v, depth, 1)).astype(np.float32)
    gd = np.hypot(cv2.Sobel(ld, cv2.CV_32F, 1, 0), cv2.Sobel(ld, cv2.CV_32F, 0, 1))
    inner = cv2.erode(v.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # no edges from holes in the depth
    gd = cv2.GaussianBlur(np.minimum(np.where(inner, gd, 0), 1.0), (0, 0), 1)
    a, b = gd[border:-border, border:-border], gi[border:-border, border:-border]
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-12))


def open_source(uri: SourceURI) -> SevenScenesSource:
    return SevenScenesSource(uri)
