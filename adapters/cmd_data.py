"""`proxytta data` — inspect a source.

  proxytta data info URI [--json] [--sample N]
      frame count, resolution, K, and from at most N (default 20) frames spread over the sequence: the depth
      range (of gt, or of sparse where there is no gt) and the mean sparse density. `--json` prints one JSON
      object as the last line: frames, height, width, K (3×3), fx, fy, cx, cy, depth_min_m, depth_max_m,
      depth_of ("gt" | "sparse"), sparse_density, frames_sampled, uri.
  proxytta data preview URI --out FILE.png [--frames N]
      a contact sheet: one row per frame (N spread over the sequence, default 4) of RGB | sparse (dilated so
      points show) | gt, depth in the turbo colour map over a range shared by the sheet, black = none.
"""
from __future__ import annotations

import argparse
import json
from typing import Any

from .errors import KitError

PANEL_WIDTH = 400  # px per panel in the contact sheet


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="frame count, resolution, K, depth range, sparse density")
    info.add_argument("uri", help="source URI, e.g. tum:/data/rgbd_dataset_freiburg1_desk")
    info.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    info.add_argument("--sample", type=int, default=20, metavar="N",
                      help="read at most N frames, spread over the sequence, for the depth figures (default 20)")
    prev = sub.add_parser("preview", help="write a contact sheet of RGB, sparse and gt")
    prev.add_argument("uri", help="source URI")
    prev.add_argument("--out", required=True, help="output image, e.g. preview.png")
    prev.add_argument("--frames", type=int, default=4, metavar="N", help="rows (frames) in the sheet (default 4)")


def _spread(n: int, k: int) -> list[int]:
    """k frame positions spread evenly over 0..n-1, first and last included."""
    import numpy as np

    if k <= 0:
        raise KitError(f"the number of frames to read must be positive, got {k}")
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, k))})


def _open(uri: str):
    from .source import open_source

    src = open_source(uri)
    if not hasattr(src, "__getitem__") or not hasattr(src, "__len__"):
        raise KitError(f"'{uri}' is a live source; `data` inspects recordings (record it first)")
    return src


def summarise(uri: str, sample: int = 20) -> dict[str, Any]:
    """The figures `data info` prints."""
    import numpy as np

    with _open(uri) as src:
        info = src.info()
        picks = _spread(len(src), sample)
        lo, hi, dens, of = np.inf, 0.0, [], "gt"
        frames = [src[i] for i in picks]
        if any(f.gt is None for f in frames):
            of = "sparse"
        for f in frames:
            d = f.gt if of == "gt" else f.sparse
            v = d[d > 0]
            if v.size:
                lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
            dens.append(np.count_nonzero(f.sparse) / f.sparse.size)
    K = info["K"]
    return {"uri": uri, "frames": info["frames"], "height": info["height"], "width": info["width"], "K": K,
            "fx": K[0][0], "fy": K[1][1], "cx": K[0][2], "cy": K[1][2],
            "depth_min_m": None if hi == 0 else lo, "depth_max_m": None if hi == 0 else hi, "depth_of": of,
            "sparse_density": float(np.mean(dens)), "frames_sampled": len(picks)}


def _live_info(src, args: argparse.Namespace) -> int:
    """A live source (camera, sensor): what it reports after its first frame or scan, as a device check."""
    with src:
        info = src.info()
    for key, value in info.items():
        print(f"{key:<12}{value}")
    if args.json:
        print(json.dumps(info, default=str))
    return 0


def _info(args: argparse.Namespace) -> int:
    import importlib

    from .source import SCHEMES, SourceURI, open_source

    parsed = None if "+serial:" in args.uri else SourceURI.parse(args.uri)  # a paired URI is split by open_source
    module = importlib.import_module(SCHEMES[parsed.scheme]) if parsed and parsed.scheme in SCHEMES else None
    listing = module.describe(parsed) if hasattr(module, "describe") else None  # e.g. a bag's topics
    if listing is not None:
        print(listing.pop("text"))
        if args.json:
            print(json.dumps(listing))
        return 0
    src = open_source(args.uri)
    if getattr(src, "live", False):
        return _live_info(src, args)
    src.close()
    s = summarise(args.uri, args.sample)
    rng = ("none (no valid depth)" if s["depth_max_m"] is None
           else f"{s['depth_min_m']:.3f} – {s['depth_max_m']:.3f} m")
    print(f"source      {s['uri']}")
    print(f"frames      {s['frames']}")
    print(f"resolution  {s['width']}×{s['height']} (W×H)")
    print(f"K           fx={s['fx']:.4f} fy={s['fy']:.4f} cx={s['cx']:.4f} cy={s['cy']:.4f}")
    print(f"depth       {rng} (of {s['depth_of']}, over {s['frames_sampled']} of {s['frames']} frames)")
    print(f"sparse      {100 * s['sparse_density']:.3f} % of pixels (mean over the same frames)")
    if args.json:
        print(json.dumps(s))
    return 0


def _colour(depth, lo: float, hi: float, dilate: int = 0):
    """BGR turbo image of depth on [lo, hi]; 0 = black. `dilate` grows points, the nearest one winning."""
    import cv2
    import numpy as np

    d = depth.astype(np.float32)
    if dilate:
        inv = np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0).astype(np.float32)
        inv = cv2.dilate(inv, np.ones((dilate, dilate), np.uint8))
        d = np.where(inv > 0, 1.0 / np.maximum(inv, 1e-12), 0).astype(np.float32)
    x = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * x).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[d <= 0] = 0
    return img


def _preview(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from .atomic import atomic_write_bytes

    with _open(args.uri) as src:
        frames = [src[i] for i in _spread(len(src), args.frames)]
    vals = np.concatenate([d[d > 0] for f in frames for d in (f.sparse, f.gt) if d is not None] or [np.zeros(0)])
    lo, hi = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0.0, 1.0)
    scale = PANEL_WIDTH / frames[0].width
    h = int(round(frames[0].height * scale))
    rows = []
    for f in frames:
        dil = max(1, int(round(2 / scale))) | 1  # ~2 output pixels per point, odd
        panels = [cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), _colour(f.sparse, lo, hi, dil),
                  _colour(f.gt, lo, hi) if f.gt is not None else np.zeros_like(f.rgb)]
        panels = [cv2.resize(p, (PANEL_WIDTH, h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST)
                  for p in panels]
        labels = [f"#{f.index} rgb", f"sparse {100 * np.count_nonzero(f.sparse) / f.sparse.size:.2f}%",
                  "gt" if f.gt is not None else "no gt"]
        for p, text in zip(panels, labels):
            cv2.putText(p, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(p, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate(panels, axis=1))
    sheet = np.concatenate(rows, axis=0)
    footer = np.zeros((24, sheet.shape[1], 3), np.uint8)
    cv2.putText(footer, f"{args.uri}   depth {lo:.2f}-{hi:.2f} m (turbo, near=blue)", (6, 17),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    sheet = np.concatenate([sheet, footer], axis=0)
    ext = "." + args.out.rsplit(".", 1)[-1] if "." in args.out else ""
    try:
        ok, buf = cv2.imencode(ext, sheet)
    except cv2.error:
        ok = False
    if not ok:
        raise KitError(f"--out {args.out}: cannot write that image type; use a .png or .jpg name")
    try:
        atomic_write_bytes(args.out, buf.tobytes())
    except OSError as exc:
        raise KitError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
    print(f"wrote {args.out} ({sheet.shape[1]}×{sheet.shape[0]}, {len(frames)} frames)")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.data_command == "info":
        return _info(args)
    return _preview(args)
