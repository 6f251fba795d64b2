"""The adaptation methods by name: what each one updates, how its BatchNorms behave, its loss weights and
optimiser settings. Shared by the pure-torch reference (export/) and the edge runtime, and written into
every bundle's manifest, so a bundle carries the presets it was exported with.

Everything else is derived from these fields, never from a method's name: the bundle variant a method needs
(`MethodSpec.variant`), whether it adapts, which reference class runs it (`algorithm`, looked up in
export/reference.py's registry), and the BatchNorm statistics schedule (`bn_alpha`).

Hyperparameters follow the MSG-CHN rows of docs/METHOD.md (our backbone is closest to MSG-CHN in size):
indoor = NYUv2 (lr 2e-4, w_sm 0.8, w_z 1.0, w_proxy 0.4, 3 inner steps), outdoor = VKITTI
(lr 2e-3, w_sm 1.0, w_z 1.0, w_proxy 0.2, 1 inner step). Override any field per run. One deliberate
departure: the proxy-loss cutoff (see MethodSpec.proxy_cutoff).

BatchNorm at batch 1 (`bn`): "running" normalises with the source running statistics; "stream-decoder" /
"stream-all" normalise the decoder's (or every) BN with μ = (1−α_t)·μ_run + α_t·μ_frame (likewise σ²), where
α_t = max(bn_momentum · bn_decay^t, bn_momentum_min) after t frames, and μ_run starts at the source statistics and,
when `bn_track`, becomes the frame's mixture after each frame (DUA, Mirza et al. 2022). α = 1 without tracking is
TENT's one-frame batch statistics; a constant α = 1/(N+1) without tracking is Schneider et al. 2020's prior N.
"""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, replace
from typing import Any

# what a method updates
NOTHING, ADAPTER, DECODER_BN, ADAPTER_AND_BN, WHOLE_MODEL = "nothing", "adapter", "decoder-bn", "adapter+decoder-bn", "all"
# BatchNorm behaviour during adaptation
BN_RUNNING, BN_STREAM_DECODER, BN_STREAM_ALL = "running", "stream-decoder", "stream-all"
# older manifests' names: one frame's batch statistics
_LEGACY_BN = {"batch-decoder": BN_STREAM_DECODER, "batch-all": BN_STREAM_ALL}
# reference classes (export/reference.py registers one per name)
GRADIENT, COTTA = "gradient", "cotta"


@dataclass(frozen=True)
class MethodSpec:
    name: str
    updates: str
    bn: str
    w_z: float = 1.0
    w_sm: float = 0.0
    w_proxy: float = 0.0
    lr: float = 2e-4
    inner_iter: int = 3
    # The official code switches ℓproxy off below 0.3 — a threshold tied to its heads. Ours converge to a BYOL loss
    # of ~0.08 on source validation and sit at 0.05–0.08 on the targets, so a 0.3 gate would disable the term for
    # good (proxytta-fast would equal lz-lsm). The presets keep it on (0); the gate stays a graph input.
    proxy_cutoff: float = 0.0
    algorithm: str = GRADIENT  # the reference class that runs it (registry in export/reference.py)
    # the stream BN schedule (bn = stream-*); see the module docstring
    bn_momentum: float = 1.0
    bn_decay: float = 1.0
    bn_momentum_min: float = 0.0
    bn_track: bool = False
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "variant": self.variant}  # variant: derived, written for readers of the manifest

    @classmethod
    def from_dict(cls, d: dict[str, Any], defaults: "MethodSpec | None" = None) -> "MethodSpec":
        """Tolerant of other kit versions: unknown fields are ignored, missing ones come from `defaults` (the
        current preset of the same name) or the field default; old BN names map to their stream equivalent."""
        known = {f.name for f in dataclasses.fields(cls)}
        base = {k: v for k, v in asdict(defaults).items()} if defaults is not None else {}
        base.update({k: v for k, v in d.items() if k in known})
        if base.get("bn") in _LEGACY_BN:  # what it meant then: one frame's statistics, nothing carried over
            base.update(bn=_LEGACY_BN[base["bn"]], bn_momentum=1.0, bn_decay=1.0, bn_momentum_min=0.0, bn_track=False)
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in base and
                   f.default is dataclasses.MISSING]
        if missing:
            from proxytta_edge.adapters.errors import KitError

            raise KitError(f"method preset '{d.get('name', '?')}': field(s) {', '.join(missing)} missing")
        return cls(**base)

    def with_overrides(self, **kw: Any) -> "MethodSpec":
        return replace(self, **{k: v for k, v in kw.items() if v is not None})

    @property
    def adapts(self) -> bool:
        return self.updates != NOTHING or self.bn != BN_RUNNING

    @property
    def uses_proxy(self) -> bool:
        return self.w_proxy > 0

    @property
    def updates_adapter(self) -> bool:
        return self.updates in (ADAPTER, ADAPTER_AND_BN, WHOLE_MODEL)

    @property
    def updates_decoder_bn(self) -> bool:
        return self.updates in (DECODER_BN, ADAPTER_AND_BN, WHOLE_MODEL)

    @property
    def variant(self) -> str | None:
        """The bundle variant the edge engine runs it on, from what it updates; None = torch backend only.
        fast: only the adaptation layer changes, BNs use the source statistics. full: the decoder BN affine
        and/or statistics change too (they are graph inputs)."""
        if self.algorithm != GRADIENT or self.updates == WHOLE_MODEL or self.bn == BN_STREAM_ALL:
            return None
        if self.updates_decoder_bn or self.bn == BN_STREAM_DECODER:
            return "full"
        return "fast"

    def bn_alpha(self, frames_seen: int) -> float:
        """α_t: the weight of the current frame's BN statistics after `frames_seen` frames (0 for running)."""
        if self.bn == BN_RUNNING:
            return 0.0
        return float(max(self.bn_momentum * self.bn_decay ** frames_seen, self.bn_momentum_min))


_BASE = {
    "indoor": dict(lr=2e-4, w_sm=0.8, w_z=1.0, w_proxy=0.4, inner_iter=3),
    "outdoor": dict(lr=2e-3, w_sm=1.0, w_z=1.0, w_proxy=0.2, inner_iter=1),
}
# DUA's schedule (Mirza et al. 2022): momentum 0.1, decay 0.94, floor 0.005, statistics carried over the stream
DUA = dict(bn_momentum=0.1, bn_decay=0.94, bn_momentum_min=0.005, bn_track=True)


def method_table(profile: str = "indoor") -> dict[str, MethodSpec]:
    b = _BASE[profile]
    sm = dict(lr=b["lr"], w_z=b["w_z"], w_sm=b["w_sm"], inner_iter=b["inner_iter"])
    return {
        "none": MethodSpec("none", NOTHING, BN_RUNNING, w_z=0.0, inner_iter=0, description="pretrained, no adaptation"),
        "bn-adapt": MethodSpec("bn-adapt", NOTHING, BN_STREAM_ALL, w_z=0.0, inner_iter=0, **DUA,
                               description="BatchNorm statistics re-estimated over the stream (DUA schedule)"),
        "bn-adapt-loss": MethodSpec("bn-adapt-loss", DECODER_BN, BN_RUNNING, **sm,
                                    description="TENT-style: decoder BN affine with ℓz+ℓsm (source statistics)"),
        "cotta": MethodSpec("cotta", WHOLE_MODEL, BN_STREAM_ALL, algorithm=COTTA, **sm,
                            description="EMA teacher, augmentation-averaged target, stochastic restore, +ℓz+ℓsm"),
        "lz": MethodSpec("lz", ADAPTER, BN_RUNNING, lr=b["lr"], w_z=b["w_z"], inner_iter=b["inner_iter"],
                         description="ablation: adaptation layer with ℓz"),
        "lz-lsm": MethodSpec("lz-lsm", ADAPTER, BN_RUNNING, **sm, description="ablation: adaptation layer with ℓz+ℓsm"),
        "proxytta-fast": MethodSpec("proxytta-fast", ADAPTER, BN_RUNNING, w_proxy=b["w_proxy"], **sm,
                                    description="adaptation layer with ℓz+ℓsm+ℓproxy"),
        "proxytta": MethodSpec("proxytta", ADAPTER_AND_BN, BN_RUNNING, w_proxy=b["w_proxy"], **sm,
                               description="adaptation layer + decoder BN affine (source statistics), ℓz+ℓsm+ℓproxy"),
    }


def get_method(name: str, profile: str = "indoor", table: dict[str, MethodSpec] | None = None) -> MethodSpec:
    table = table or method_table(profile)
    if name not in table:
        from proxytta_edge.adapters.errors import KitError

        raise KitError(f"unknown method '{name}' (known: {', '.join(table)})")
    return table[name]


def methods_from_manifest(presets: dict[str, dict[str, Any]], profile: str = "indoor") -> dict[str, MethodSpec]:
    """A bundle's presets, read tolerantly (MethodSpec.from_dict) with the kit's presets as defaults."""
    current = method_table(profile) if profile in _BASE else {}
    return {name: MethodSpec.from_dict(spec, current.get(name)) for name, spec in presets.items()}
