"""What every dataset reader shares: image loading with one-line errors, folder checks, small text-matrix
parsing, K from query keys, and a base class for readers whose frames are a list of file records."""
from __future__ import annotations

import re
import zlib
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from ..frame import Frame
from ..source import BASE_QUERY_KEYS, COMMON_QUERY_KEYS, RecordedSource, SourceError, SourceURI

K_QUERY_KEYS = ("fx", "fy", "cx", "cy")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_query(uri: SourceURI, extra: Sequence[str] = ()) -> None:
    """Reject unknown query keys, so a typo (`?camara=fr1`) is an error rather than silently ignored."""
    known = set(BASE_QUERY_KEYS) | set(COMMON_QUERY_KEYS) | set(extra)
    unknown = sorted(set(uri.query) - known)
    if unknown:
        raise SourceError(f"{uri.raw}: unknown query parameter(s) {', '.join(unknown)} "
                          f"(known for {uri.scheme}: {', '.join(sorted(known))})")


def require_dir(path: str | Path, uri: SourceURI, what: str = "folder") -> Path:
    p = Path(path).expanduser()
    if not p.exists():
        raise SourceError(f"{uri.raw}: {what} '{p}' does not exist")
    if not p.is_dir():
        raise SourceError(f"{uri.raw}: {what} '{p}' is not a folder")
    return p


def require_file(path: Path, uri: SourceURI, what: str) -> Path:
    if not path.is_file():
        raise SourceError(f"{uri.raw}: missing {what} '{path}'")
    return path


def list_images(folder: Path, exts: Sequence[str] = (".png", ".jpg", ".jpeg")) -> list[Path]:
    """Image files directly in `folder`, sorted by name (hidden and temporary files are skipped)."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir()
                  if p.suffix.lower() in exts and not p.name.startswith(".") and p.is_file())


def numeric_key(name: str) -> tuple:
    """Sort key that orders '2.png' before '10.png' and time stamps numerically."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SourceError(f"image file '{path}' does not exist") from None
    except OSError as exc:
        raise SourceError(f"cannot read image file '{path}': {exc.strerror or exc}") from None
    if not data:
        raise SourceError(f"image file '{path}' is empty (0 bytes)")
    # libpng/libjpeg would print their own complaint to stderr; truncation and damage are caught here first.
    if data[:8] == _PNG_SIGNATURE:
        why = _png_damage(data)
        if why:
            raise SourceError(f"image file '{path}' is truncated or corrupt: {why} ({len(data)} bytes)")
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-4096:]:
        raise SourceError(f"image file '{path}' is truncated or corrupt: no JPEG end marker ({len(data)} bytes)")
    return data


def _png_damage(data: bytes) -> str | None:
    """Walk the PNG chunks (length, type, data, CRC); say what is wrong, or None. ~1 ms per MB."""
    pos, n = 8, len(data)
    while pos + 12 <= n:
        length = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 12 + length
        if end > n:
            return f"the chunk at byte {pos} runs past the end of the file"
        if zlib.crc32(data[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return f"CRC error in the {data[pos + 4:pos + 8].decode('latin-1')!r} chunk at byte {pos}"
        if data[pos + 4:pos + 8] == b"IEND":
            return None
        pos = end
    return "no IEND end chunk"


def _decode(path: Path, flags: int) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(_read_bytes(path), np.uint8), flags)
    if img is None:
        raise SourceError(f"image file '{path}' is corrupt or not an image OpenCV can decode")
    return img


def read_rgb(path: Path) -> np.ndarray:
    """uint8 H×W×3 RGB from any 8/16-bit colour or grey image file."""
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise SourceError(f"image file '{path}': expected an 8-bit colour image, got dtype {img.dtype}")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise SourceError(f"image file '{path}': expected 1, 3 or 4 channels, got {img.shape[2]}")


def read_raw(path: Path) -> np.ndarray:
    """The image exactly as stored (IMREAD_UNCHANGED), e.g. a uint16 depth or a uint8 validity map."""
    return _decode(path, cv2.IMREAD_UNCHANGED)


def read_depth(path: Path, units_per_m: float, invalid: Sequence[int] = (0,)) -> np.ndarray:
    """float32 metres from a single-channel uint16 PNG holding `units_per_m` units per metre; `invalid`
    values become 0."""
    raw = read_raw(path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise SourceError(f"depth file '{path}': expected a single-channel 16-bit PNG, got "
                          f"{raw.dtype} with shape {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(units_per_m)
    for v in invalid:
        if v != 0:
            depth[raw == v] = 0
    return depth


def check_same_size(rgb: np.ndarray, other: np.ndarray, rgb_path: Path, other_path: Path) -> None:
    if rgb.shape[:2] != other.shape[:2]:
        raise SourceError(f"'{other_path}' is {other.shape[1]}×{other.shape[0]} but its image '{rgb_path}' is "
                          f"{rgb.shape[1]}×{rgb.shape[0]}")


def load_matrix(path: Path, shape: tuple[int, ...], uri: SourceURI, what: str, finite: bool = True) -> np.ndarray:
    """A whitespace-separated numeric matrix file (comments with #) reshaped to `shape`, as float64;
    `finite=False` lets NaN/inf through (a tracking-lost pose) for the caller to judge."""
    require_file(path, uri, what)
    text = " ".join(ln.split("#")[0] for ln in path.read_text(errors="replace").splitlines())
    try:
        vals = np.array(text.replace(",", " ").split(), dtype=np.float64)
    except ValueError:
        raise SourceError(f"{what} '{path}': expected {int(np.prod(shape))} numbers, found non-numeric text") from None
    if vals.size != int(np.prod(shape)):
        raise SourceError(f"{what} '{path}': expected {int(np.prod(shape))} numbers ({'×'.join(map(str, shape))}), "
                          f"found {vals.size}")
    if finite and not np.isfinite(vals).all():
        raise SourceError(f"{what} '{path}': holds NaN or inf")
    return vals.reshape(shape)


def K_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float64)


def K_from_query(uri: SourceURI) -> np.ndarray | None:
    """K from `?fx=&fy=&cx=&cy=` (all four or none)."""
    given = [k for k in K_QUERY_KEYS if k in uri.query]
    if not given:
        return None
    if len(given) != 4:
        missing = [k for k in K_QUERY_KEYS if k not in uri.query]
        raise SourceError(f"{uri.raw}: intrinsics need all of fx, fy, cx, cy; missing {', '.join(missing)}")
    return K_matrix(*(uri.float(k) for k in K_QUERY_KEYS))


def check_K(K: np.ndarray, where: str) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 \
            or abs(K[2, 2] - 1.0) > 1e-9 or abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 0:
        raise SourceError(f"{where}: expected intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, "
                          f"got {np.array2string(K, precision=4, separator=',').replace(chr(10), '')}")
    K = K.copy()
    K[2, 2] = 1.0
    return K


def parse_calib(path: Path, uri: SourceURI, keys: dict[str, int]) -> dict[str, np.ndarray]:
    """KITTI-style `key: v1 v2 ...` calibration text; `keys` maps each needed key to its number count."""
    require_file(path, uri, "calibration file")
    entries: dict[str, str] = {}
    for line in path.read_text(errors="replace").splitlines():
        key, sep, val = line.partition(":")
        if sep:
            entries[key.strip()] = val
    out = {}
    for key, n in keys.items():
        if key not in entries:
            raise SourceError(f"calibration file '{path}': missing entry '{key}'")
        try:
            vals = np.array(entries[key].split(), np.float64)
        except ValueError:
            raise SourceError(f"calibration file '{path}': entry '{key}' is not numeric") from None
        if vals.size != n:
            raise SourceError(f"calibration file '{path}': entry '{key}' needs {n} numbers, has {vals.size}")
        out[key] = vals
    return out


class ListedSource(RecordedSource):
    """A recording whose frames are a list built at open (`self.records`, one item per frame, in time order)."""

    scheme_name = "?"

    def __init__(self, uri: SourceURI, records: list[Any]):
        self.records = records
        super().__init__(uri)

    def _count(self) -> int:
        return len(self.records)

    def make_frame(self, i: int, rgb: np.ndarray, sparse: np.ndarray | None, gt: np.ndarray | None,
                   K: np.ndarray, t: float, meta: dict[str, Any]) -> Frame:
        if sparse is None:
            sparse = np.zeros(rgb.shape[:2], np.float32)
        return Frame(rgb, sparse, gt, K, float(t), self.uri.raw, i, meta)
