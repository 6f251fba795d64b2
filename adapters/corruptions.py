"""Common image corruptions (`?corrupt=NAME:SEVERITY` on any source): the 18 families of RoboDepth, which are
ImageNet-C's 15 plus `dark`, `color_quant` and `iso_noise`, at severities 1-5; and sensor shifts (SENSOR_SHIFTS:
another camera's white balance, colour response, gamma, field of view or resolution, a rolling shutter,
colour-to-depth misregistration; with `motion_blur`), each one fixed setting a stream, as a different rig gives.

Written here with numpy + OpenCV rather than taken from a package: `imagecorruptions` 1.1.2 does not import with
this environment's setuptools (it needs `pkg_resources`), and `albumentations` 2.0.8 runs but has no frost or
low-light transform, defines no severity levels (each would be our own table anyway) and pulls a second OpenCV
build (`opencv-python` beside `opencv-python-headless`, both owning `cv2`).

Severity tables follow the ImageNet-C levels where that benchmark defines a family (noise strengths, contrast
and brightness steps, blur sizes, JPEG qualities, pixelation factors); spatial sizes (blur radii, displacement
amplitudes, textures) are set for a 240-pixel short side and scale with the image. Frost uses a procedural ice
texture (ImageNet-C pastes photographs of frost, which we do not ship).

Every corruption is a pure function of (image, severity, rng); sources draw the rng from
(seed, trial, frame index, family, severity), so a corrupted stream is the same on every read and every machine
with the same numpy, and replay trials differ as their sparse samples do.

By default the sparse input is left as it was sampled from the clean frame (a separate depth sensor is not
affected by the camera's shift); `corrupt_sparse=1` re-samples it on the corrupted image, as a VIO front end
tracking corners in that image would (only for sources whose sparse input is sampled from dense depth).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from .frame import Frame
from .source import FrameSource, SourceError

Image = np.ndarray  # float32 H×W×3 in [0, 1], RGB
Corrupt = Callable[[Image, int, np.random.Generator], Image]
REFERENCE_SIDE = 240.0  # spatial parameters are given for this short side


def _scale(img: Image) -> float:
    return min(img.shape[:2]) / REFERENCE_SIDE


def _level(table: tuple, severity: int) -> Any:
    return table[severity - 1]


def _fractal_noise(h: int, w: int, rng: np.random.Generator, decay: float, base: int = 4) -> np.ndarray:
    """Multi-octave value noise in [0, 1]: octave k has 2^k·base cells along the short side and amplitude
    decay^-k, so a larger decay gives a smoother field (the role of the plasma fractal's wibble in ImageNet-C)."""
    out = np.zeros((h, w), np.float32)
    amp, total, cells = 1.0, 0.0, base
    while cells <= 2 * max(h, w):
        ch, cw = max(2, round(cells * h / min(h, w))), max(2, round(cells * w / min(h, w)))
        out += amp * cv2.resize(rng.random((ch, cw), dtype=np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp /= decay
        cells *= 2
    out /= total
    return (out - out.min()) / max(float(np.ptp(out)), 1e-6)


def _gray(img: Image) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


# -- weather and light -------------------------------------------------------------------------------------
def brightness(img: Image, s: int, rng: np.random.Generator) -> Image:
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    hsv[..., 2] = np.clip(hsv[..., 2] + _level((0.1, 0.2, 0.3, 0.4, 0.5), s), 0, 1)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def dark(img: Image, s: int, rng: np.random.Generator) -> Image:
    """Low light: exposure cut in linear intensity, then the sensor's shot and read noise, then the gamma back."""
    exposure, photons = _level(((0.45, 200.0), (0.3, 120.0), (0.2, 80.0), (0.12, 50.0), (0.07, 30.0)), s)
    lin = np.power(img, 2.2) * exposure
    lin = rng.poisson(lin * photons).astype(np.float32) / photons
    lin += rng.normal(0.0, 0.004 * s, img.shape).astype(np.float32)
    return np.power(np.clip(lin, 0, 1), 1 / 2.2)


def fog(img: Image, s: int, rng: np.random.Generator) -> Image:
    strength, decay = _level(((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4)), s)
    haze = _fractal_noise(*img.shape[:2], rng, decay)[..., None]
    peak = float(img.max())
    return (img + strength * 0.35 * haze) * peak / (peak + strength * 0.35)


def _ice(h: int, w: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    """A frost texture: needle crystals (short bright strokes at random angles) over a fine mottled film."""
    film = _fractal_noise(h, w, rng, decay=1.3, base=16)
    needles = np.zeros((h, w), np.float32)
    n = int(0.02 * h * w / max(scale, 0.5))
    xs, ys = rng.integers(0, w, n), rng.integers(0, h, n)
    angles = rng.uniform(0, np.pi, n)
    lengths = rng.uniform(3, 12, n) * scale
    for x, y, a, ln, v in zip(xs, ys, angles, lengths, rng.uniform(0.4, 1.0, n)):
        dx, dy = ln * np.cos(a), ln * np.sin(a)
        cv2.line(needles, (int(x - dx), int(y - dy)), (int(x + dx), int(y + dy)), float(v), 1, cv2.LINE_AA)
    needles = cv2.GaussianBlur(needles, (0, 0), 0.7 * scale)
    return np.clip(0.55 * film + 0.8 * needles, 0, 1)


def frost(img: Image, s: int, rng: np.random.Generator) -> Image:
    keep, ice = _level(((1.0, 0.4), (0.8, 0.6), (0.7, 0.7), (0.65, 0.7), (0.6, 0.75)), s)
    texture = _ice(*img.shape[:2], rng, _scale(img))[..., None] * np.array([0.85, 0.92, 1.0], np.float32)
    return np.clip(keep * img + ice * texture, 0, 1)


def snow(img: Image, s: int, rng: np.random.Generator) -> Image:
    """Flakes (thresholded noise, enlarged and streaked by a motion blur) over a whitened, dimmed image."""
    density, size, streak, whiten = _level(((0.10, 1.0, 5, 0.8), (0.16, 1.2, 7, 0.7), (0.22, 1.4, 9, 0.7),
                                            (0.28, 1.6, 11, 0.65), (0.34, 1.8, 13, 0.55)), s)
    h, w = img.shape[:2]
    k = _scale(img)
    small = (max(2, int(h / (size * k))), max(2, int(w / (size * k))))
    flakes = (rng.random(small, dtype=np.float32) < density * 0.25).astype(np.float32)
    flakes = cv2.resize(flakes, (w, h), interpolation=cv2.INTER_LINEAR)
    flakes = cv2.filter2D(flakes, -1, _line_kernel(max(3, int(streak * k)), rng.uniform(-135, -45)))
    flakes = np.clip(flakes * 2.0, 0, 1)[..., None]
    gray = _gray(img)[..., None]
    base = whiten * img + (1 - whiten) * np.maximum(img, gray * 1.5 + 0.5)
    return np.clip(base * (1 - 0.3 * flakes) + flakes, 0, 1)


def contrast(img: Image, s: int, rng: np.random.Generator) -> Image:
    c = _level((0.4, 0.3, 0.2, 0.1, 0.05), s)
    mean = img.mean(axis=(0, 1), keepdims=True)
    return (img - mean) * c + mean


# -- blur --------------------------------------------------------------------------------------------------
def _disk(radius: float) -> np.ndarray:
    r = max(1, int(np.ceil(radius)))
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    k = (x**2 + y**2 <= radius**2).astype(np.float32)
    return k / k.sum()


def _line_kernel(length: int, angle_deg: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    dx, dy = c * np.cos(np.deg2rad(angle_deg)), c * np.sin(np.deg2rad(angle_deg))
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1,
             cv2.LINE_AA)
    return k / k.sum()


def defocus_blur(img: Image, s: int, rng: np.random.Generator) -> Image:
    radius, alias = _level(((3, 0.1), (4, 0.5), (6, 0.5), (8, 0.5), (10, 0.5)), s)
    k = cv2.GaussianBlur(_disk(max(1.0, radius * _scale(img))), (0, 0), alias)
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


def glass_blur(img: Image, s: int, rng: np.random.Generator) -> Image:
    """Blur, then every pixel takes a random neighbour's value (frosted glass), repeated, then blur again."""
    sigma, delta, rounds = _level(((0.7, 1, 2), (0.9, 2, 1), (1.0, 2, 3), (1.1, 3, 2), (1.5, 4, 2)), s)
    k = _scale(img)
    h, w = img.shape[:2]
    out = cv2.GaussianBlur(img, (0, 0), sigma * k)
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = max(1, int(round(delta * k)))
    for _ in range(rounds):
        mx = np.clip(gx + rng.integers(-d, d + 1, (h, w)), 0, w - 1).astype(np.float32)
        my = np.clip(gy + rng.integers(-d, d + 1, (h, w)), 0, h - 1).astype(np.float32)
        out = cv2.remap(out, mx, my, cv2.INTER_NEAREST)
    return cv2.GaussianBlur(out, (0, 0), sigma * k)


def motion_blur(img: Image, s: int, rng: np.random.Generator) -> Image:
    length = _level((7, 11, 15, 21, 29), s)
    kernel = _line_kernel(max(3, int(round(length * _scale(img)))) | 1, rng.uniform(-45, 45))
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)


def zoom_blur(img: Image, s: int, rng: np.random.Generator) -> Image:
    """Mean of the image and copies zoomed about its centre (a zoom during the exposure)."""
    top, step = _level(((0.11, 0.01), (0.16, 0.01), (0.21, 0.02), (0.26, 0.02), (0.31, 0.03)), s)
    h, w = img.shape[:2]
    acc = img.copy()
    zooms = np.arange(1.0 + step, 1.0 + top, step)
    for z in zooms:
        m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 0.0, float(z))
        acc += cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return acc / (len(zooms) + 1)


def elastic_transform(img: Image, s: int, rng: np.random.Generator) -> Image:
    """A smooth random displacement field (amplitude in pixels, smoothness sigma) after a small random affine."""
    amplitude, sigma, affine = _level(((2.0, 6.0, 0.01), (3.0, 5.0, 0.02), (4.0, 4.0, 0.03), (5.0, 4.0, 0.04),
                                       (6.0, 3.0, 0.05)), s)
    k = _scale(img)
    h, w = img.shape[:2]
    arm = min(h, w) / 3
    src = np.float32([[w / 2, h / 2], [w / 2 + arm, h / 2], [w / 2, h / 2 + arm]])
    dst = src + rng.uniform(-affine, affine, src.shape).astype(np.float32) * min(h, w)
    warped = cv2.warpAffine(img, cv2.getAffineTransform(src, dst), (w, h), borderMode=cv2.BORDER_REFLECT)
    fields = []
    for _ in range(2):
        f = cv2.GaussianBlur(rng.uniform(-1, 1, (h, w)).astype(np.float32), (0, 0), sigma * k)
        fields.append(f / max(float(np.abs(f).max()), 1e-6) * amplitude * k)
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(warped, gx + fields[0], gy + fields[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


# -- digital -----------------------------------------------------------------------------------------------
def color_quant(img: Image, s: int, rng: np.random.Generator) -> Image:
    bits = _level((5, 4, 3, 2, 1), s)
    levels = 2**bits
    return np.floor(img * (levels - 1e-6)) / (levels - 1)


def pixelate(img: Image, s: int, rng: np.random.Generator) -> Image:
    factor = _level((0.6, 0.5, 0.4, 0.3, 0.25), s)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, int(w * factor)), max(1, int(h * factor))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def jpeg(img: Image, s: int, rng: np.random.Generator) -> Image:
    quality = _level((25, 18, 15, 10, 7), s)
    u8 = _to_u8(img)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise SourceError("jpeg corruption: OpenCV could not encode the frame")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


# -- noise -------------------------------------------------------------------------------------------------
def gaussian_noise(img: Image, s: int, rng: np.random.Generator) -> Image:
    return img + rng.normal(0.0, _level((0.08, 0.12, 0.18, 0.26, 0.38), s), img.shape).astype(np.float32)


def shot_noise(img: Image, s: int, rng: np.random.Generator) -> Image:
    photons = _level((60, 25, 12, 5, 3), s)
    return rng.poisson(np.clip(img, 0, 1) * photons).astype(np.float32) / photons


def impulse_noise(img: Image, s: int, rng: np.random.Generator) -> Image:
    amount = _level((0.03, 0.06, 0.09, 0.17, 0.27), s)
    out = img.copy()
    hit = rng.random(img.shape) < amount  # per channel, as salt-and-pepper on each colour plane
    out[hit] = (rng.random(int(hit.sum())) < 0.5).astype(np.float32)
    return out


def iso_noise(img: Image, s: int, rng: np.random.Generator) -> Image:
    """High-ISO sensor noise: luminance noise growing with brightness (shot-like) plus coarser chroma noise."""
    luma, chroma = _level(((0.05, 0.03), (0.08, 0.05), (0.11, 0.07), (0.15, 0.09), (0.2, 0.12)), s)
    h, w = img.shape[:2]
    lum = rng.normal(0.0, 1.0, (h, w, 1)).astype(np.float32) * luma * np.sqrt(np.clip(_gray(img), 0, 1))[..., None]
    half = (max(1, h // 2), max(1, w // 2))
    col = cv2.resize(rng.normal(0.0, chroma, (*half, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return img + lum + col - col.mean(axis=2, keepdims=True)


# -- sensor shifts: another camera or rig than the source's (one setting a stream: no per-frame draw) -------
def _linear(img: Image) -> Image:
    return np.power(np.clip(img, 0, 1), 2.2)


def _display(lin: Image) -> Image:
    return np.power(np.clip(lin, 0, 1), 1 / 2.2)


def white_balance(img: Image, s: int, rng: np.random.Generator) -> Image:
    """A white balance set for another light: warm (tungsten-like) channel gains in linear intensity, renormalised
    to keep the mean grey level."""
    k = _level((0.08, 0.16, 0.25, 0.35, 0.5), s)
    gains = np.array([1 + k, 1.0, 1 - k], np.float32)
    return _display(_linear(img) * gains / gains.mean())


# 3×3 colour matrices of a sensor whose primaries differ (rows: output R, G, B from input R, G, B), each row
# summing to one so that greys stay grey: channels mixed towards their neighbours, then hue turned
_RESPONSE_MIX = (0.06, 0.12, 0.2, 0.3, 0.42)


def color_response(img: Image, s: int, rng: np.random.Generator) -> Image:
    """Another camera's colour response: its primaries mixed (a 3×3 matrix applied in linear intensity) and its
    tone curve flatter in the shadows and brighter in the highlights (an S-curve), as a second sensor's ISP makes."""
    m = _level(_RESPONSE_MIX, s)
    mix = np.array([[1 - m, m, 0.0], [0.0, 1 - m, m], [m, 0.0, 1 - m]], np.float32)
    lin = np.clip(_linear(img) @ mix.T, 0, 1)
    out = _display(lin)
    strength = m * 1.5
    return (1 - strength) * out + strength * (0.5 - 0.5 * np.cos(np.pi * out))


def gamma(img: Image, s: int, rng: np.random.Generator) -> Image:
    """A tone curve the source never used: the image raised to a power (> 1: a linear-output camera read as sRGB)."""
    return np.power(np.clip(img, 0, 1), _level((1.3, 1.6, 2.0, 2.5, 3.0), s))


def fov(img: Image, s: int, rng: np.random.Generator) -> Image:
    """A colour camera with a narrower field of view registered as if it had the depth camera's: the image zoomed
    about its centre, so that its edges drift from the depth edges towards the borders."""
    zoom = _level((1.04, 1.08, 1.12, 1.18, 1.25), s)
    h, w = img.shape[:2]
    mat = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 0.0, zoom)
    return cv2.warpAffine(img, mat, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def low_res(img: Image, s: int, rng: np.random.Generator) -> Image:
    """A lower-resolution colour sensor upsampled to the depth's grid (area down, bilinear up)."""
    f = _level((1.5, 2.0, 3.0, 4.0, 6.0), s)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, round(w / f)), max(1, round(h / f))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def rolling_shutter(img: Image, s: int, rng: np.random.Generator) -> Image:
    """A rolling shutter during a pan: each row read later than the one above, so rows are shifted horizontally in
    proportion to their height (a skew; zero at the middle row), px at a 240-pixel short side."""
    skew = _level((4.0, 8.0, 12.0, 18.0, 26.0), s) * _scale(img)
    h, w = img.shape[:2]
    mat = np.float32([[1, skew / h, -skew / 2], [0, 1, 0]])
    return cv2.warpAffine(img, mat, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def misregistration(img: Image, s: int, rng: np.random.Generator) -> Image:
    """Colour-to-depth misregistration beyond what training saw (up to 2 px there): the colour image shifted by a
    constant offset (a calibration error), px at a 240-pixel short side, right and down."""
    d = _level((3.0, 5.0, 8.0, 12.0, 16.0), s) * _scale(img)
    h, w = img.shape[:2]
    mat = np.float32([[1, 0, d], [0, 1, 0.5 * d]])
    return cv2.warpAffine(img, mat, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


SENSOR_SHIFTS = ("white_balance", "color_response", "gamma", "fov", "low_res", "rolling_shutter", "misregistration",
                 "motion_blur")

CORRUPTIONS: dict[str, Corrupt] = {
    "brightness": brightness, "dark": dark, "fog": fog, "frost": frost, "snow": snow, "contrast": contrast,
    "defocus_blur": defocus_blur, "glass_blur": glass_blur, "motion_blur": motion_blur, "zoom_blur": zoom_blur,
    "elastic_transform": elastic_transform, "color_quant": color_quant, "gaussian_noise": gaussian_noise,
    "impulse_noise": impulse_noise, "shot_noise": shot_noise, "iso_noise": iso_noise, "pixelate": pixelate,
    "jpeg": jpeg,
    "white_balance": white_balance, "color_response": color_response, "gamma": gamma, "fov": fov,
    "low_res": low_res, "rolling_shutter": rolling_shutter, "misregistration": misregistration,
}
ALIASES = {"elastic": "elastic_transform", "jpeg_compression": "jpeg", "color_quantization": "color_quant",
           "quantize": "color_quant", "low_light": "dark", "wb": "white_balance", "zoom": "fov",
           "resolution": "low_res", "misregister": "misregistration"}


def _to_u8(img: Image) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


@dataclass(frozen=True)
class Corruption:
    name: str
    severity: int

    @classmethod
    def parse(cls, spec: str) -> "Corruption":
        """`NAME:SEVERITY` (e.g. `fog:3`); raises ValueError with the reason."""
        name, sep, sev = spec.strip().partition(":")
        name = ALIASES.get(name.lower(), name.lower())
        if name not in CORRUPTIONS:
            raise ValueError(f"unknown corruption '{name}' (known: {', '.join(CORRUPTIONS)})")
        if not sep or not sev.isdigit() or not 1 <= int(sev) <= 5:
            raise ValueError(f"expected NAME:SEVERITY with a severity 1-5, e.g. {name}:3, got '{spec}'")
        return cls(name, int(sev))

    def __str__(self) -> str:
        return f"{self.name}:{self.severity}"

    def rng(self, seed: int, trial: int, index: int) -> np.random.Generator:
        return np.random.default_rng([seed & 0xFFFFFFFF, trial, index, zlib.crc32(self.name.encode()), self.severity])

    def apply(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """uint8 H×W×3 RGB → the corrupted uint8 image of the same size."""
        img = np.ascontiguousarray(rgb, dtype=np.float32) / 255.0
        return _to_u8(CORRUPTIONS[self.name](img, self.severity, rng))


class CorruptedSource(FrameSource):
    """Any source with its images corrupted; everything else (length, random access, stats) is the inner
    source's. With `resample`, the sparse input is drawn again, on the corrupted image, with the very rng the
    inner source used for the clean one."""

    def __init__(self, inner: FrameSource, corruption: Corruption, resample: bool):
        super().__init__(inner.uri)
        self.inner, self.corruption, self.resample = inner, corruption, resample
        self.live = inner.live
        self._seed, self._trial = inner.uri.int("seed", 0) or 0, inner.uri.int("trial", 0) or 0
        if resample and getattr(inner, "_sampler", None) is None:
            raise SourceError(f"{inner.uri.raw}: corrupt_sparse=1 re-samples the sparse input from dense depth, but "
                              "this source keeps its own sparse input (a sensor's, or sparse=native)")

    def __getattr__(self, name: str) -> Any:
        if name == "inner":  # not yet set (during construction): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _apply(self, frame: Frame) -> Frame:
        rgb = self.corruption.apply(frame.rgb, self.corruption.rng(self._seed, self._trial, frame.index))
        sparse = frame.sparse
        if self.resample:
            # the RecordedSource's own seeding of its sampler (adapters/source.py, postprocess), on the new image
            inner = self.inner
            sparse = inner._sampler(frame.gt, rgb, np.random.default_rng([inner._seed, inner._trial, frame.index]))
        meta = {**frame.meta, "corrupt": str(self.corruption), "corrupt_sparse": self.resample}
        return Frame(rgb, sparse, frame.gt, frame.K, frame.t, frame.source, frame.index, meta)

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, i: int) -> Frame:
        return self._apply(self.inner[i])

    def __iter__(self) -> Iterator[Frame]:
        for frame in self.inner:
            yield self._apply(frame)

    def info(self) -> dict[str, Any]:
        return {**self.inner.info(), "corrupt": str(self.corruption), "corrupt_sparse": self.resample}

    def stop(self) -> None:
        super().stop()
        getattr(self.inner, "stop", lambda: None)()

    def close(self) -> None:
        super().close()
        self.inner.close()


def with_corruption(source: FrameSource) -> FrameSource:
    """The source itself, or wrapped in its `corrupt=NAME:SEVERITY` (and `corrupt_sparse=0|1`) query."""
    q = source.uri.query
    if "corrupt" not in q:
        if "corrupt_sparse" in q:
            raise SourceError(f"{source.uri.raw}: corrupt_sparse needs corrupt=NAME:SEVERITY")
        return source
    try:
        corruption = Corruption.parse(q["corrupt"])
    except ValueError as exc:
        source.close()
        raise SourceError(f"{source.uri.raw}: corrupt={q['corrupt']}: {exc}") from None
    flag = q.get("corrupt_sparse", "0")
    if flag not in ("0", "1"):
        source.close()
        raise SourceError(f"{source.uri.raw}: corrupt_sparse must be 0 or 1, got '{flag}'")
    try:
        return CorruptedSource(source, corruption, flag == "1")
    except SourceError:
        source.close()
        raise


def parse_list(specs: str) -> list[Corruption]:
    """`dark:3,fog:3,...` → corruptions; raises ValueError naming the bad item."""
    out = [Corruption.parse(s) for s in specs.split(",") if s.strip()]
    if not out:
        raise ValueError("expected at least one NAME:SEVERITY")
    return out
