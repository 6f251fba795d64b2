"""The pure-torch reference of test-time adaptation: the paper's protocol as a plain loop, written for clarity.

One pass over the stream in time order, batch 1, adapt then predict: for each frame, `inner_iter` steps of
(forward the null image for the proxy target through the current network, forward the real image, loss, backward,
Adam step), then one more forward to predict. Nothing is cached: this is what the edge runtime is checked and timed
against. The loss is `losses.objective` on `losses.frame_constants`, the same functions the exported graphs trace.

Every method is a subclass of `Adaptation`, registered under its `MethodSpec.algorithm`; the base class owns
configuration, parameter collection, the source snapshot (taken after `setup`, so it covers every model a method
builds there) and reset; a method overrides only what it updates and its loss (cf. mariodoebler/test-time-adaptation).
"""
from __future__ import annotations

import copy
from typing import Callable

import torch
import torch.nn as nn

from proxytta_edge.edge_runtime.methods import BN_STREAM_ALL, BN_STREAM_DECODER, COTTA, GRADIENT, WHOLE_MODEL, MethodSpec

from .losses import frame_constants, objective
from .model import EdgeDC
from .proxy import ProxyHeads
from .stream_bn import StreamBatchNorm, replace_batchnorms, set_alpha

_REGISTRY: dict[str, type["Adaptation"]] = {}


def register(algorithm: str) -> Callable[[type["Adaptation"]], type["Adaptation"]]:
    def add(cls: type["Adaptation"]) -> type["Adaptation"]:
        _REGISTRY[algorithm] = cls
        return cls
    return add


@register(GRADIENT)
class Adaptation(nn.Module):
    """Owns the model copy, what it updates, the optimiser, and the source state for reset."""

    def __init__(self, model: EdgeDC, heads: ProxyHeads | None, spec: MethodSpec, seed: int = 0):
        super().__init__()
        self.spec = spec
        self.model = copy.deepcopy(model)
        self.heads = copy.deepcopy(heads) if heads is not None else None
        if spec.uses_proxy and self.heads is None:
            raise ValueError(f"method '{spec.name}' needs proxy heads (train stage b first)")
        self.generator = torch.Generator().manual_seed(seed)
        self.configure()
        self.setup()
        self.params = self.collect_params()
        self.frames_seen = 0  # frames adapted on since the last reset (the BN momentum schedule's t)
        self._source = copy.deepcopy(self.state_dict())  # after setup: every model the method owns
        self.optimizer = self._make_optimizer()

    # -- what a method changes --------------------------------------------------------------------------
    def configure(self) -> None:
        self.model.eval()
        self.model.requires_grad_(False)
        if self.heads is not None:
            self.heads.eval()
            self.heads.requires_grad_(False)
        paths: list[str] = []
        if self.spec.bn == BN_STREAM_DECODER:
            paths = list(self.model.decoder_batchnorms())
        elif self.spec.bn == BN_STREAM_ALL:
            paths = [n for n, m in self.model.named_modules() if isinstance(m, nn.BatchNorm2d)]
        replace_batchnorms(self.model, paths)
        self._set_alpha()

    def setup(self) -> None:
        """Build what else the method owns (a teacher, ...); called before the source snapshot."""

    def collect_params(self) -> list[nn.Parameter]:
        s = self.spec
        params: list[nn.Parameter] = []
        if s.updates == WHOLE_MODEL:
            params += list(self.model.parameters())
        else:
            if s.updates_adapter:
                params += list(self.model.adapter.parameters())
            if s.updates_decoder_bn:
                for bn in self.model.decoder_batchnorms().values():
                    params += [bn.weight, bn.bias]
        for p in params:
            p.requires_grad_(True)
        return params

    def _make_optimizer(self) -> torch.optim.Optimizer | None:
        if not self.params or self.spec.inner_iter == 0:
            return None
        return torch.optim.Adam(self.params, lr=self.spec.lr, betas=(0.9, 0.999), weight_decay=0.0)

    def stream_batchnorms(self) -> list[StreamBatchNorm]:
        return [m for m in self.modules() if isinstance(m, StreamBatchNorm)]

    def _set_alpha(self) -> None:
        set_alpha(self.stream_batchnorms(), self.spec.bn_alpha(getattr(self, "frames_seen", 0)))

    def reset(self) -> None:
        """Back to the source weights and statistics, with a fresh optimiser (episodic reset)."""
        self.load_state_dict(self._source)
        self.frames_seen = 0
        self.optimizer = self._make_optimizer()

    # -- the loss -----------------------------------------------------------------------------------------
    def proxy_target(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        """p_t: the null image through the current network, a fixed target within the step."""
        m = self.model
        with torch.no_grad():
            f0 = m.encode(m.null_image(rgb), sparse)
            return self.heads.online(m.proxy_feature(m.adapt(f0.image), f0))

    def loss(self, rgb: torch.Tensor, sparse: torch.Tensor) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
        s = self.spec
        m = self.model
        # p_t first: its forward passes through stream BNs too, and the real image's statistics must be the last kept
        p_t = self.proxy_target(rgb, sparse) if s.uses_proxy else None
        feats = m.encode(rgb, sparse)
        depth, proxy_feat = m.decode(m.adapt(feats.image), feats)
        q = self.heads.target(proxy_feat) if s.uses_proxy else None
        c = frame_constants(rgb, sparse, m.profile.max_input_depth)
        total, lz, lsm, lp = objective(depth, c, s.w_z, s.w_sm, s.w_proxy, s.proxy_cutoff, p_t, q)
        terms = {"loss": total, "loss_z": lz, "loss_sm": lsm, **({"loss_proxy": lp} if s.uses_proxy else {})}
        return total, {k: float(v.detach()) for k, v in terms.items()}, depth

    # -- one frame ----------------------------------------------------------------------------------------
    def adapt_step(self, rgb: torch.Tensor, sparse: torch.Tensor) -> tuple[dict[str, float], torch.Tensor]:
        """One inner step; returns the loss terms and the step's (pre-update) depth."""
        total, terms, depth = self.loss(rgb, sparse)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.after_step()
        return terms, depth.detach()

    def after_step(self) -> None:
        """What a method does after each optimiser step (CoTTA: EMA teacher, stochastic restore)."""

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        return self.model(rgb, sparse)

    def end_frame(self) -> None:
        """Carry the frame's BN statistics over the stream (when the method tracks them) and advance t."""
        if self.spec.bn_track:
            for bn in self.stream_batchnorms():
                bn.commit()
        self.frames_seen += 1
        self._set_alpha()

    def process(self, rgb: torch.Tensor, sparse: torch.Tensor, adapt: bool = True, low_latency: bool = False
                ) -> tuple[torch.Tensor, list[dict[str, float]]]:
        """Adapt on the frame (unless `adapt` is False), then predict it: the paper's protocol. `low_latency`: the
        last step's forward pass is the prediction (no extra pass)."""
        log, depth = [], None
        if adapt and self.optimizer is not None:
            for _ in range(self.spec.inner_iter):
                terms, depth = self.adapt_step(rgb, sparse)
                log.append(terms)
        if depth is None or not low_latency:
            depth = self.predict(rgb, sparse)
        if adapt:
            self.end_frame()
        return depth, log

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor) -> tuple[torch.Tensor, list[dict[str, float]]]:
        return self.process(rgb, sparse)


@register(COTTA)
class CoTTA(Adaptation):
    """CoTTA for depth: the student matches an EMA teacher's augmentation-averaged prediction, plus ℓz+ℓsm;
    each weight is restored to its source value with probability `restore_p` after every step."""

    ema = 0.999
    restore_p = 0.01
    n_aug = 4  # the CIFAR config used 32; 4 keeps a CPU run affordable (override on the instance)

    def setup(self) -> None:
        self.teacher = copy.deepcopy(self.model).requires_grad_(False)
        self._source_params = [p.detach().clone() for p in self.model.parameters()]

    @torch.no_grad()
    def _teacher_target(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        preds = [self.teacher(rgb, sparse)]
        for _ in range(self.n_aug):
            gain = 1.0 + 0.2 * (torch.rand(1, generator=self.generator).item() - 0.5)
            flip = torch.rand(1, generator=self.generator).item() < 0.5
            x, z = (rgb * gain).clamp(0, 1), sparse
            if flip:
                x, z = x.flip(-1), z.flip(-1)
            d = self.teacher(x, z)
            preds.append(d.flip(-1) if flip else d)
        return torch.stack(preds).mean(0)

    def loss(self, rgb: torch.Tensor, sparse: torch.Tensor) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
        target = self._teacher_target(rgb, sparse)  # before the student: the student's BN statistics are kept last
        base, terms, depth = super().loss(rgb, sparse)
        consistency = (depth - target).abs().mean()
        total = base + consistency
        terms.update(loss=float(total.detach()), loss_consistency=float(consistency.detach()))
        return total, terms, depth

    def after_step(self) -> None:
        with torch.no_grad():
            for pt, p in zip(self.teacher.parameters(), self.model.parameters()):
                pt.mul_(self.ema).add_(p, alpha=1 - self.ema)
            for p, p0 in zip(self.model.parameters(), self._source_params):
                keep = torch.rand(p.shape, generator=self.generator) >= self.restore_p
                p.copy_(torch.where(keep, p, p0))

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        return self.teacher(rgb, sparse)  # CoTTA predicts with the teacher


def make_adaptation(model: EdgeDC, heads: ProxyHeads | None, spec: MethodSpec, seed: int = 0) -> Adaptation:
    """The registered class of the method's algorithm."""
    if spec.algorithm not in _REGISTRY:
        from proxytta_edge.adapters.errors import KitError

        raise KitError(f"method '{spec.name}': unknown algorithm '{spec.algorithm}' (known: {', '.join(_REGISTRY)})")
    return _REGISTRY[spec.algorithm](model, heads, spec, seed)
