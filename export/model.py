"""The model interface the kit adapts and exports, and its compact reference backbone.

The contract (wrap your own network in it):

    feats = model.encode(rgb, sparse)        # rgb B×3×H×W in [0, 1], sparse B×1×H×W metres (0 = none)
    a = model.adapt(feats.image)             # the adaptation layer m_φ, the only per-frame-updated module
    depth, proxy = model.decode(a, feats)    # dense depth B×1×H×W (metres) and the feature map the proxy heads read
    proxy = model.proxy_feature(a, feats)    # just the proxy feature map (a prefix of decode), for the cheap p_t

`feats` is an `Encoded`: the image-branch feature entering m_φ plus every tensor the rest of the network needs.
Everything in `encode` is frozen, so at run time it runs once per frame; `decode` is what the gradient graph
differentiates. The image branch reaches the decoder only through m_φ, so an image-domain shift can only be
corrected there (the paper's placement: image branch, late, before fusion, skip into the decoder).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from proxytta_edge.edge_runtime.layer import make_adaptation_layer

from .profiles import Profile, get_profile

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


@dataclass
class ModelConfig:
    arch: str = "edgedc"  # a name in export/archs.py or an import path `package.module:Class`
    profile: str = "indoor"
    width: int = 32  # channels C at 1/4 resolution (the adaptation layer is C→C there)
    adapter: str = "conv"  # "conv" (a single 3×3 conv, the paper's default) or "2layers" (residual)
    proxy_hidden: int = 256
    proxy_out: int = 256
    tau: float = 0.999  # EMA of the target projector (the base rate; stage b schedules it towards 1)
    # image-guided propagation of the decoder's depth (0 = the original EdgeDC, which may ignore its image):
    # this many CSPN-style steps over 8 neighbours, with affinities predicted from the adapted image feature only
    propagation: int = 0
    dilations: tuple[int, ...] = (1, 2, 4)  # neighbour distance per step, cycled
    extra: dict = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "ModelConfig":
        d = json.loads(text)
        if "dilations" in d:
            d["dilations"] = tuple(d["dilations"])
        return cls(**d)


class Encoded(NamedTuple):
    image: torch.Tensor  # B×C×H/4×W/4, enters the adaptation layer
    d2: torch.Tensor  # depth branch at 1/2
    d4: torch.Tensor  # depth branch at 1/4
    d8: torch.Tensor  # depth branch at 1/8
    z_in: torch.Tensor  # normalised sparse depth, validity and the pyramid-filled prior at full resolution, B×3×H×W


def conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=False))


def up_bn(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=False))


class ContractNet(nn.Module):
    """What every network the kit trains and exports shares (docs/BRING_YOUR_OWN_NETWORK.md). A subclass is built
    from a ModelConfig (`width` = the adaptation layer's channels, its own options in `extra`), creates
    `self.adapter = make_adaptation_layer(cfg.adapter, cfg.width)`, sets `proxy_channels` (channels of the
    proxy feature map) and implements encode / decode / proxy_feature / decoder_modules."""

    proxy_channels: int

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.profile: Profile = get_profile(cfg.profile)

    def adapt(self, image_feature: torch.Tensor) -> torch.Tensor:
        return self.adapter(image_feature)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        feats = self.encode(rgb, sparse)
        return self.decode(self.adapt(feats.image), feats)[0]

    def decoder_modules(self) -> list[nn.Module]:
        raise NotImplementedError

    def decoder_batchnorms(self) -> dict[str, nn.BatchNorm2d]:
        """The BatchNorm2d layers after the adaptation point, by module path (what ProxyTTA's full variant adapts)."""
        names = {id(m): n for n, m in self.named_modules()}
        return {names[id(m)]: m for mod in self.decoder_modules() for m in mod.modules()
                if isinstance(m, nn.BatchNorm2d)}

    def null_image(self, like: torch.Tensor) -> torch.Tensor:
        """The null image I0 of the paper: all zeros (black) in input space."""
        return torch.zeros_like(like)

    def sparse_inputs(self, sparse: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(clamped sparse depth, validity, the densified prior) in metres: the usual start of a depth branch."""
        z = sparse.clamp(0.0, self.profile.max_input_depth)
        valid = (z > 0).to(z.dtype)
        prior = densify(z, valid).clamp(self.profile.min_depth, self.profile.max_depth)
        return z, valid, prior


class EdgeDC(ContractNet):
    """Two-branch depth completion for small CPUs: image and sparse-depth encoders fused at 1/4 and 1/8,
    a decoder with depth-branch skips, BatchNorm everywhere after the adaptation point; optionally
    (cfg.propagation > 0) image-guided propagation of its depth as the last step."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        c = cfg.width
        self.proxy_channels = 2 * c
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False)
        # image branch (frozen at test time; its output is what m_φ adapts)
        self.img = nn.Sequential(conv_bn(3, 16, 2), conv_bn(16, 16), conv_bn(16, c, 2), conv_bn(c, c))
        # sparse-depth branch on (normalised depth, validity)
        self.dep2 = nn.Sequential(conv_bn(3, 16, 2), conv_bn(16, 16))
        self.dep4 = conv_bn(16, c, 2)
        self.dep8 = conv_bn(c, 2 * c, 2)
        self.adapter = make_adaptation_layer(cfg.adapter, c)
        # fusion and decoder (after the adaptation point)
        self.fuse4 = conv_bn(2 * c, c + c // 2)
        self.fuse8 = nn.Sequential(conv_bn(c + c // 2, 2 * c, 2))
        self.mix8 = conv_bn(4 * c, 2 * c)
        self.ctx16 = nn.Sequential(conv_bn(2 * c, 3 * c, 2), conv_bn(3 * c, 3 * c))
        self.up8 = up_bn(3 * c, 2 * c)
        self.dec8 = conv_bn(4 * c, 2 * c)
        self.up4 = up_bn(2 * c, c)
        self.dec4 = conv_bn(2 * c + c // 2, c)
        self.up2 = up_bn(c, 16)
        self.dec2 = conv_bn(32, 16)
        self.up1 = nn.ConvTranspose2d(16, 8, 4, 2, 1)
        self.out = nn.Conv2d(8 + 3, 1, 3, 1, 1)
        if cfg.propagation > 0:
            # the guidance head reads the adapted image feature alone, so the image decides how depth flows
            # between neighbours and m_φ steers it; the decoder cannot route around it (it runs last)
            # (at 1/4, then a pixel shuffle to full resolution: each 1/4 pixel predicts its 4×4 block's weights,
            # 6× cheaper than upsampling convolutions at full resolution)
            self.guide = nn.Sequential(conv_bn(c, c), conv_bn(c, c))
            self.affinity = nn.Sequential(nn.Conv2d(c, 9 * 16, 1), nn.PixelShuffle(4))
            nn.init.zeros_(self.affinity[0].weight)  # starts as a uniform 3×3 blend: a stable propagation
            nn.init.zeros_(self.affinity[0].bias)

    # -- the interface -------------------------------------------------------------------------------------
    def encode(self, rgb: torch.Tensor, sparse: torch.Tensor) -> Encoded:
        x = (rgb - self.mean) / self.std
        z, valid, prior = self.sparse_inputs(sparse)
        z_in = torch.cat([z / self.profile.max_input_depth, valid, prior / self.profile.max_depth], 1)
        d2 = self.dep2(z_in)
        d4 = self.dep4(d2)
        d8 = self.dep8(d4)
        return Encoded(self.img(x), d2, d4, d8, z_in)

    def proxy_feature(self, a: torch.Tensor, feats: Encoded) -> torch.Tensor:
        return self._fuse(a, feats)[1]

    def decode(self, a: torch.Tensor, feats: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        f4, f8 = self._fuse(a, feats)
        c16 = self.ctx16(f8)
        u8 = self.dec8(torch.cat([self.up8(c16), f8], 1))
        u4 = self.dec4(torch.cat([self.up4(u8), f4], 1))
        u2 = self.dec2(torch.cat([self.up2(u4), feats.d2], 1))
        depth = self.correct_prior(self.out(torch.cat([self.up1(u2), feats.z_in], 1)), feats.z_in)
        if self.cfg.propagation > 0:
            depth = self._propagate(depth, self.affinity(self.guide(a)), feats.z_in)
        return depth, f8

    # -- helpers -------------------------------------------------------------------------------------------
    def correct_prior(self, residual: torch.Tensor, z_in: torch.Tensor) -> torch.Tensor:
        """The output: the pyramid-filled prior corrected in logit space, so it stays inside the profile's range."""
        p = self.profile
        prior = (z_in[:, 2:3] * p.max_depth - p.min_depth) / (p.max_depth - p.min_depth)
        prior = prior.clamp(1e-4, 1 - 1e-4)
        return p.min_depth + (p.max_depth - p.min_depth) * torch.sigmoid(torch.logit(prior) + residual)

    def _fuse(self, a: torch.Tensor, feats: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        f4 = self.fuse4(torch.cat([a, feats.d4], 1))
        f8 = self.mix8(torch.cat([self.fuse8(f4), feats.d8], 1))
        return f4, f8

    def _propagate(self, depth: torch.Tensor, logits: torch.Tensor, z_in: torch.Tensor) -> torch.Tensor:
        """CSPN-style: each step every pixel becomes a convex blend of itself and its 8 neighbours at the step's
        dilation (weights: softmax of the affinity logits, neighbours outside the image get none), then the
        measured pixels are put back. Neighbours are slices of a zero-padded map (Pad + Slice in ONNX; their
        gradients are pads and slices, which the gradient export handles), 3× cheaper to train than a one-hot
        convolution."""
        p = self.profile
        valid = z_in[:, 1:2]
        z = z_in[:, 0:1] * p.max_input_depth
        w = torch.softmax(logits, 1)  # B×9×H×W: 8 neighbours, then the pixel itself
        weights: dict[int, list[torch.Tensor]] = {}
        for i in range(self.cfg.propagation):
            dil = self.cfg.dilations[i % len(self.cfg.dilations)]
            if dil not in weights:  # renormalised over the neighbours inside the image (constant per size)
                inside = neighbours(torch.ones_like(depth), dil)
                wk = [w[:, k:k + 1] * inside[k] for k in range(8)] + [w[:, 8:9]]
                total = sum(wk)
                weights[dil] = [x / total for x in wk]
            wd = weights[dil]
            blend = wd[8] * depth
            for k, nb in enumerate(neighbours(depth, dil)):
                blend = blend + wd[k] * nb
            depth = valid * z + (1 - valid) * blend
        return depth.clamp(p.min_depth, p.max_depth)

    def decoder_modules(self) -> list[nn.Module]:
        """The modules after the adaptation point, in order (their BatchNorms are what ProxyTTA adapts)."""
        mods = [self.fuse4, self.fuse8, self.mix8, self.ctx16, self.up8, self.dec8, self.up4, self.dec4,
                self.up2, self.dec2, self.up1, self.out]
        return mods + ([self.guide, self.affinity] if self.cfg.propagation > 0 else [])


def neighbours(x: torch.Tensor, dil: int) -> list[torch.Tensor]:
    """The 8 neighbours of every pixel at distance `dil` (zero outside the image), as 8 maps of x's shape."""
    h, w = x.shape[-2:]
    pad = F.pad(x, (dil, dil, dil, dil))
    return [pad[..., dil + dy * dil:dil + dy * dil + h, dil + dx * dil:dil + dx * dil + w]
            for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def densify(z: torch.Tensor, valid: torch.Tensor, grow_steps: int = 8, levels: int = 5) -> torch.Tensor:
    """A dense prior from the sparse points, with no learning, made of pooling ops (so it exports to ONNX and
    runs once per frame in encode). First the measured region grows by 2 px a step, each new pixel taking the
    mean of the measured pixels in its 5×5 window (close to nearest-neighbour fill, and as accurate: 49 vs 51 mm
    MAE on synthetic validation, 48.5 vs 49.1 on TUM fr1/desk); what is still empty takes the mean of the
    finest pyramid cell (4, 8, ... 2^levels px) that holds any measurement, and the global mean as a last resort.
    Measured pixels keep their value."""
    est, v = z * valid, valid
    for _ in range(grow_steps):
        num = F.avg_pool2d(est * v, 5, 1, 2)
        den = F.avg_pool2d(v, 5, 1, 2)
        est = torch.where(v > 0, est, num / den.clamp_min(1e-6))
        v = torch.maximum(v, (den > 0).to(v.dtype))
    ev = est * v
    coarse = ev.sum(dim=(2, 3), keepdim=True) / v.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
    for level in range(levels, 1, -1):
        k = 2**level
        v_k = F.avg_pool2d(v, k, k, ceil_mode=True)
        mean = F.avg_pool2d(ev, k, k, ceil_mode=True) / v_k.clamp_min(1e-6)
        coarse = torch.where(v_k > 0, mean, F.interpolate(coarse, size=mean.shape[2:], mode="nearest"))
    return torch.where(v > 0, est, F.interpolate(coarse, size=z.shape[2:], mode="nearest"))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def to_tensors(rgb_u8, sparse_m, device: str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """numpy H×W×3 uint8 and H×W float32 (or batches of them) → model inputs (B×3×H×W in [0,1], B×1×H×W)."""
    rgb = torch.as_tensor(rgb_u8, device=device)
    sparse = torch.as_tensor(sparse_m, device=device)
    if rgb.ndim == 3:
        rgb, sparse = rgb[None], sparse[None]
    return rgb.permute(0, 3, 1, 2).float().div_(255.0), sparse[:, None].float()


def resize_like(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="nearest")


def save_model(model: ContractNet, heads: nn.Module | None, out_dir: str | Path,
               extra_files: dict | None = None) -> None:
    """Weights in safetensors, config as JSON (with the architecture), written atomically."""
    from safetensors.torch import save_file

    from proxytta_edge.adapters.atomic import atomic_path, atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "model.safetensors") as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp))
    if heads is not None:
        with atomic_path(out / "proxy_heads.safetensors") as tmp:
            save_file({k: v.contiguous() for k, v in heads.state_dict().items()}, str(tmp))
    atomic_write_text(out / "config.json", model.cfg.to_json())
    for name, text in (extra_files or {}).items():
        atomic_write_text(out / name, text)


def load_model(model_dir: str | Path, arch: str | None = None) -> tuple[ContractNet, nn.Module | None]:
    """Load `model.safetensors`, `config.json` and, when present, `proxy_heads.safetensors`. The network class
    comes from the config's `arch`; `arch` (a command's --arch) must agree with it."""
    from safetensors.torch import load_file

    from proxytta_edge.adapters.errors import KitError

    from .archs import build_network
    from .proxy import ProxyHeads

    d = Path(model_dir)
    for name in ("config.json", "model.safetensors"):
        if not (d / name).is_file():
            raise KitError(f"{d / name}: missing (a model folder holds config.json and model.safetensors; "
                           "make one with `proxytta train`)")
    try:
        cfg = ModelConfig.from_json((d / "config.json").read_text())
    except (json.JSONDecodeError, TypeError) as exc:
        raise KitError(f"{d / 'config.json'}: not a model config ({exc})") from None
    if arch is not None and arch != cfg.arch:
        raise KitError(f"{d / 'config.json'}: the model is arch '{cfg.arch}', not --arch {arch}")
    model = build_network(cfg, where=str(d / "config.json"))
    try:
        model.load_state_dict(load_file(str(d / "model.safetensors")))
    except (RuntimeError, OSError) as exc:
        raise KitError(f"{d / 'model.safetensors'}: does not match config.json ({str(exc).splitlines()[0]})") from None
    heads = None
    if (d / "proxy_heads.safetensors").is_file():
        heads = ProxyHeads(model.proxy_channels, cfg.proxy_hidden, cfg.proxy_out, cfg.tau)
        try:
            heads.load_state_dict(load_file(str(d / "proxy_heads.safetensors")))
        except (RuntimeError, OSError) as exc:
            raise KitError(f"{d / 'proxy_heads.safetensors'}: does not match config.json "
                           f"({str(exc).splitlines()[0]})") from None
    model.eval()
    return model, heads
