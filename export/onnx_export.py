"""The bundle's graphs as traced functions, and their ONNX export (docs/BUNDLE.md names every tensor).

Each graph is a plain function of named tensors; weights the device adapts (the decoder BN affine parameters
of the full variant) are graph inputs, passed through `torch.func.functional_call`, and everything else is a
constant. All graphs go through the same path: `gradient_graph.trace` (make_fx with the decomposition table)
then `torch.onnx.export(dynamo=True)` of the traced GraphModule, so forward and gradient graphs see identical
operator lowering.

After export, `ort_forms.ort_friendly` rewrites patterns into forms onnxruntime's CPU kernels run faster (exact up
to float rounding, standard ONNX ops only, so a bundle stays portable): ConvTranspose as sub-pixel Convs, ReLU's
backward as a blocked mask, a conv of a Concat as a sum of convs, the depth head on sub-pixel phases (see there).

Variants: "fast" keeps every BN in eval mode (running statistics); "full" makes the decoder BNs
export/stream_bn.StreamBatchNorm, exactly as the reference does (encode's BNs stay eval): their affine parameters,
their running statistics (`bn.<path>.running_mean/var`) and the frame-statistics weight `bn.alpha` are inputs, and
adapt_step and predict also output each BN's frame statistics (`bn_batch.<path>.mean/var`) so the device can carry
them over the stream. The loss constants and the objective are export/losses.frame_constants / objective, the
functions the reference calls. The proxy heads are always frozen and in eval mode."""
from __future__ import annotations

import contextlib
import copy
import io
import logging
import warnings
from dataclasses import dataclass, field
from typing import Callable, Iterator

import torch
import torch.nn as nn
from torch.func import functional_call
from torch.nn.utils.fusion import fuse_conv_bn_eval

from proxytta_edge.edge_runtime.bundle import (ADAPT_INPUTS, ADAPT_OUTPUTS, BN_ALPHA, BN_BATCH_PREFIX, BN_PREFIX, ENCODE_INPUTS,
                                 ENCODE_OUTPUTS, GRAD_BN_PREFIX, PREDICT_INPUTS, PREDICT_OUTPUTS, PROXY_INPUTS,
                                 PROXY_OUTPUTS, graph_file)

from .gradient_graph import GraphModuleWrapper, requires_grad_copies, trace
from .losses import FrameConstants, frame_constants, objective
from .model import EdgeDC, Encoded
from .ort_forms import ort_friendly
from .proxy import ProxyHeads
from .stream_bn import replace_batchnorms



@dataclass
class GraphSpec:
    role: str  # encode | proxy_target | adapt_step | predict
    variant: str  # fast | full (encode is shared and listed as fast)
    fn: Callable[..., tuple[torch.Tensor, ...]]
    inputs: dict[str, torch.Tensor]  # example inputs, in graph order
    outputs: list[str]

    @property
    def file(self) -> str:
        return graph_file(self.role, self.variant)


class _Call(nn.Module):
    """functional_call runs `forward`; this forwards to any method of the model (decode, proxy_feature)."""

    def __init__(self, model: EdgeDC):
        super().__init__()
        self.model = model

    def forward(self, method: str, *args: object) -> object:
        return getattr(self.model, method)(*args)


def variant_model(model: EdgeDC, variant: str) -> EdgeDC:
    """A frozen copy configured as the variant runs on the device."""
    m = copy.deepcopy(model).eval().requires_grad_(False)
    if variant == "full":
        replace_batchnorms(m, list(m.decoder_batchnorms()))
    elif variant != "fast":
        raise ValueError(f"unknown variant '{variant}' (fast or full)")
    return m


def fold_batchnorms(model: EdgeDC) -> EdgeDC:
    """An eval copy in which every (Conv|ConvTranspose, BatchNorm2d) pair inside a Sequential is one conv."""
    m = copy.deepcopy(model).eval().requires_grad_(False)
    for seq in [mod for mod in m.modules() if isinstance(mod, nn.Sequential)]:
        for i in range(len(seq) - 1):
            conv, bn = seq[i], seq[i + 1]
            if isinstance(conv, (nn.Conv2d, nn.ConvTranspose2d)) and isinstance(bn, nn.BatchNorm2d):
                seq[i] = fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, nn.ConvTranspose2d))
                seq[i + 1] = nn.Identity()
    return m


def graph_model(model: EdgeDC, variant: str, fold: bool = True) -> EdgeDC:
    """The model a variant's proxy_target / adapt_step / predict graph is traced from: the fast variant's frozen
    BatchNorms folded into their convs (onnxruntime fuses them at load anyway), so that all three hold the same conv
    weights and the frame-invariant work they share is computed once, in encode (export/hoist.py). `fold=False`:
    the variant as trained, BatchNorms apart (the reference the exported graphs are checked against)."""
    m = variant_model(model, variant)
    return fold_batchnorms(m) if variant == "fast" and fold else m


def bn_param_names(model: EdgeDC, only: set[str] | None = None) -> list[str]:
    """`<module path>.weight/.bias` of the decoder BNs (optionally only those in `only`), in model order."""
    return [f"{path}.{p}" for path in model.decoder_batchnorms() if only is None or path in only
            for p in ("weight", "bias")]


def bn_stat_names(model: EdgeDC, only: set[str] | None = None) -> list[str]:
    """`<module path>.running_mean/.running_var` of the decoder BNs (optionally only those in `only`)."""
    return [f"{path}.{s}" for path in model.decoder_batchnorms() if only is None or path in only
            for s in ("running_mean", "running_var")]


def bn_values(model: EdgeDC, names: list[str]) -> dict[str, torch.Tensor]:
    params = dict(model.named_parameters())
    return {BN_PREFIX + n: params[n].detach().clone() for n in names}


def bn_stat_values(model: EdgeDC, alpha: float = 0.5) -> dict[str, torch.Tensor]:
    """The source running statistics as full-variant inputs, and `bn.alpha` (parity checks run at 0.5, so both the
    running and the frame statistics, and the gradient through the latter, are exercised)."""
    buffers = dict(model.named_buffers())
    out = {BN_PREFIX + n: buffers[n].detach().clone() for n in bn_stat_names(model)}
    out[BN_ALPHA] = torch.tensor(float(alpha))
    return out


def _bn_batch_outputs(model: EdgeDC) -> list[str]:
    return [f"{BN_BATCH_PREFIX}{path}.{s}" for path in model.decoder_batchnorms() for s in ("mean", "var")]


def _batch_stats(model: EdgeDC) -> list[torch.Tensor]:
    """The frame statistics each stream BN kept from the call just made (in _bn_batch_outputs' order)."""
    return [t for bn in model.decoder_batchnorms().values() for t in bn.last_stats]


def proxy_path_batchnorms(model: EdgeDC, a: torch.Tensor, feats: Encoded) -> set[str]:
    """The decoder BNs that model.proxy_feature runs through (found by running it with hooks)."""
    used: set[str] = set()
    hooks = [bn.register_forward_hook(lambda *_, p=path: used.add(p))
             for path, bn in model.decoder_batchnorms().items()]
    try:
        with torch.no_grad():
            model.proxy_feature(a, feats)
    finally:
        for h in hooks:
            h.remove()
    return used


def _feats(d2: torch.Tensor | None, d4: torch.Tensor, d8: torch.Tensor, z_in: torch.Tensor | None) -> Encoded:
    return Encoded(None, d2, d4, d8, z_in)  # the image feature is consumed by the adapter, never by decode


def _with_params(call: _Call, names: list[str], values: tuple[torch.Tensor, ...],
                 alpha: torch.Tensor | None = None) -> Callable[..., object]:
    """Run a model method with `names` (parameters or buffers) set to `values`, and every stream BN's alpha."""
    params = {"model." + n: v for n, v in zip(names, values)}
    if alpha is not None:
        params.update({f"model.{path}.alpha": alpha for path in call.model.decoder_batchnorms()})
    return lambda method, *args: functional_call(call, params, (method, *args))


def _full_inputs(m: EdgeDC, only: set[str] | None = None) -> tuple[list[str], list[str]]:
    """(affine names, statistics names) a full-variant graph takes, before `bn.alpha`."""
    return bn_param_names(m, only), bn_stat_names(m, only)


def _pick(pool: dict[str, torch.Tensor], names: tuple[str, ...] | list[str]) -> dict[str, torch.Tensor]:
    return {n: pool[n] for n in names}


def encode_spec(model: EdgeDC, pool: dict[str, torch.Tensor]) -> GraphSpec:
    """(rgb, sparse) → the Encoded fields and the per-frame loss constants."""
    m = variant_model(model, "fast")
    max_in = m.profile.max_input_depth

    def encode(rgb: torch.Tensor, sparse: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (*m.encode(rgb, sparse), *frame_constants(rgb, sparse, max_in))

    return GraphSpec("encode", "fast", encode, _pick(pool, ENCODE_INPUTS), list(ENCODE_OUTPUTS))


def proxy_target_spec(model: EdgeDC, heads: ProxyHeads, variant: str, pool: dict[str, torch.Tensor],
                      fold: bool = True) -> GraphSpec:
    """(a_null, d4, d8[, the BN affine the proxy path uses]) → p_t."""
    m = graph_model(model, variant, fold)
    h = copy.deepcopy(heads).eval().requires_grad_(False)
    names, alpha = [], []
    if variant == "full":
        used = proxy_path_batchnorms(m, pool["adapted_null_feature"], _feats(None, pool["d4"], pool["d8"], None))
        names, alpha = sum(_full_inputs(m, used), []), [BN_ALPHA]
    call = _Call(m)

    def proxy_target(a_null: torch.Tensor, d4: torch.Tensor, d8: torch.Tensor, *bn: torch.Tensor):
        net = _with_params(call, names, bn[:len(names)], bn[len(names)] if alpha else None)
        return (h.online(net("proxy_feature", a_null, _feats(None, d4, d8, None))),)

    inputs = _pick(pool, list(PROXY_INPUTS) + [BN_PREFIX + n for n in names] + alpha)
    return GraphSpec("proxy_target", variant, proxy_target, inputs, list(PROXY_OUTPUTS))


def adapt_step_spec(model: EdgeDC, heads: ProxyHeads, variant: str, pool: dict[str, torch.Tensor],
                    fold: bool = True) -> GraphSpec:
    """(a, features, loss constants, p_t, loss weights[, BN affine]) → loss, terms, depth, dL/da[, dL/dBN]."""
    m = graph_model(model, variant, fold)
    h = copy.deepcopy(heads).eval().requires_grad_(False)
    full = variant == "full"
    names, stats = _full_inputs(m) if full else ([], [])
    call = _Call(m)

    def adapt_step(a, d2, d4, d8, z_in, z, z_valid, edge_wx, edge_wy, p_t, w_z, w_sm, w_proxy, proxy_cutoff, *bn):
        with torch.enable_grad():
            a_leaf, *bn_leaves = requires_grad_copies(a, *bn[:len(names)])
            net = _with_params(call, names + stats, (*bn_leaves, *bn[len(names):len(names) + len(stats)]),
                               bn[-1] if full else None)
            depth, proxy_feat = net("decode", a_leaf, _feats(d2, d4, d8, z_in))
            batch = _batch_stats(m) if full else []
            total, lz, lsm, lp = objective(depth, FrameConstants(z, z_valid, edge_wx, edge_wy), w_z, w_sm, w_proxy,
                                           proxy_cutoff, p_t, h.target(proxy_feat))
            grads = torch.autograd.grad(total, [a_leaf, *bn_leaves])
        return (total, lz, lsm, lp, depth, *grads, *[t.detach() for t in batch])

    inputs = _pick(pool, list(ADAPT_INPUTS) + [BN_PREFIX + n for n in names + stats] + ([BN_ALPHA] if full else []))
    outputs = list(ADAPT_OUTPUTS) + [GRAD_BN_PREFIX + n for n in names] + (_bn_batch_outputs(m) if full else [])
    return GraphSpec("adapt_step", variant, adapt_step, inputs, outputs)


def predict_spec(model: EdgeDC, variant: str, pool: dict[str, torch.Tensor], fold: bool = True) -> GraphSpec:
    """(a, features[, BN affine]) → depth."""
    m = graph_model(model, variant, fold)
    full = variant == "full"
    names = sum(_full_inputs(m), []) if full else []
    call = _Call(m)

    def predict(a, d2, d4, d8, z_in, *bn):
        net = _with_params(call, names, bn[:len(names)], bn[-1] if full else None)
        depth = net("decode", a, _feats(d2, d4, d8, z_in))[0]
        return (depth, *(_batch_stats(m) if full else []))

    inputs = _pick(pool, list(PREDICT_INPUTS) + [BN_PREFIX + n for n in names] + ([BN_ALPHA] if full else []))
    return GraphSpec("predict", variant, predict, inputs, list(PREDICT_OUTPUTS) + (_bn_batch_outputs(m) if full else []))


def run_spec(spec: GraphSpec, pool: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Evaluate a graph's function eagerly in torch (the reference the ONNX file is checked against)."""
    with torch.no_grad():
        outs = spec.fn(*[pool[n] for n in spec.inputs])
    return {n: o.detach() for n, o in zip(spec.outputs, outs)}


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The exporter prints progress lines, logs absent torchvision ops, warns about deprecations and, for an older
    opset, prints the version converter's fallback notes (errors still raise)."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(level)


def export_graph(spec: GraphSpec, opset: int | None = None, ort_forms: bool = True) -> "onnx.ModelProto":  # noqa: F821
    """Trace and export one graph; the ONNX inputs/outputs are exactly spec.inputs / spec.outputs.
    `ort_forms`: apply `ort_friendly` (the rewrites onnxruntime runs faster)."""
    import onnx

    example = tuple(spec.inputs.values())
    with torch.no_grad():
        gm = trace(spec.fn, example)
    with _quiet_exporter():
        program = torch.onnx.export(GraphModuleWrapper(gm), example, dynamo=True, input_names=list(spec.inputs),
                                    output_names=spec.outputs, opset_version=opset, optimize=True, verbose=False)
    proto = program.model_proto
    got_in = [i.name for i in proto.graph.input]
    got_out = [o.name for o in proto.graph.output]
    if got_in != list(spec.inputs) or got_out != spec.outputs:
        raise RuntimeError(f"{spec.file}: exported names differ from the contract: inputs {got_in} vs "
                           f"{list(spec.inputs)}, outputs {got_out} vs {spec.outputs}")
    proto = onnx.shape_inference.infer_shapes(proto, strict_mode=True)
    if ort_forms:
        proto = onnx.shape_inference.infer_shapes(ort_friendly(proto), strict_mode=True)
    onnx.checker.check_model(proto, full_check=True)
    return proto


def null_feature(model: EdgeDC, like_rgb: torch.Tensor) -> torch.Tensor:
    """Image branch of the null image (a constant of the bundle)."""
    m = variant_model(model, "fast")
    with torch.no_grad():
        return m.encode(m.null_image(like_rgb), torch.zeros_like(like_rgb[:, :1])).image.contiguous()
