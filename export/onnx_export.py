"""The bundle's graphs as traced functions, and their ONNX export (docs/BUNDLE.md names every tensor).

Each graph is a plain function of named tensors; weights the device adapts (the decoder BN affine parameters
of the full variant) are graph inputs, passed through `torch.func.functional_call`, and everything else is a
constant. All graphs go through the same path: `gradient_graph.trace` (make_fx with the decomposition table)
then `torch.onnx.export(dynamo=True)` of the traced GraphModule, so forward and gradient graphs see identical
operator lowering.

After export, `ort_friendly` rewrites a few patterns into forms onnxruntime's CPU kernels run faster (exact up to
float rounding, standard ONNX ops only, so a bundle stays portable): every ConvTranspose (the decoder's upsampling
and each conv's input gradient) becomes a Conv, over sub-pixel phases and a DepthToSpace when strided; an input
gradient of which a Concat uses only some channels computes only those; ReLU's backward `Where` becomes a Mul.
Measured on a width-32 bundle at 240×320 (2 cores): adapt_step about 1.5× faster, predict the same.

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

from proxytta_edge.edge_runtime.bundle import (ADAPT_INPUTS, ADAPT_OUTPUTS, BN_ALPHA, BN_BATCH_PREFIX, BN_PREFIX, ENCODE_INPUTS,
                                 ENCODE_OUTPUTS, GRAD_BN_PREFIX, PREDICT_INPUTS, PREDICT_OUTPUTS, PROXY_INPUTS,
                                 PROXY_OUTPUTS, graph_file)

from .gradient_graph import GraphModuleWrapper, requires_grad_copies, trace
from .losses import FrameConstants, frame_constants, objective
from .model import EdgeDC, Encoded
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


def proxy_target_spec(model: EdgeDC, heads: ProxyHeads, variant: str, pool: dict[str, torch.Tensor]) -> GraphSpec:
    """(a_null, d4, d8[, the BN affine the proxy path uses]) → p_t."""
    m = variant_model(model, variant)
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


def adapt_step_spec(model: EdgeDC, heads: ProxyHeads, variant: str, pool: dict[str, torch.Tensor]) -> GraphSpec:
    """(a, features, loss constants, p_t, loss weights[, BN affine]) → loss, terms, depth, dL/da[, dL/dBN]."""
    m = variant_model(model, variant)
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


def predict_spec(model: EdgeDC, variant: str, pool: dict[str, torch.Tensor]) -> GraphSpec:
    """(a, features[, BN affine]) → depth."""
    m = variant_model(model, variant)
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


# -- ORT-friendly forms ------------------------------------------------------------------------------------------
def ort_friendly(proto: "onnx.ModelProto") -> "onnx.ModelProto":  # noqa: F821
    """Rewrite a shape-inferred model into forms onnxruntime's CPU kernels run faster; exact up to float rounding.

    - ConvTranspose → Conv (+ DepthToSpace when strided, one sub-pixel phase per output offset): onnxruntime's
      ConvTranspose is a GEMM and a col2im, 2–3× slower per FLOP than its blocked Conv. A weight used only by the
      rewritten node is stored rearranged; one the forward conv shares (a gradient graph) is rearranged by constant
      ops in the graph, which onnxruntime folds once at load, so the file still holds each weight once.
    - A conv input gradient of which only a channel range is used (the gradient of a Concat with a constant
      feature, e.g. cat([a, d4])) computes only that range: the weight is sliced, the Slice dropped.
    - ReLU's backward Where(y <= 0, 0, g) → g · Cast(y > 0): onnxruntime's Where is 5× slower than the three.
    - Nearest upsampling by an integer factor, which the exporter writes as Transpose → GatherND (a constant index
      grid) → Transpose, → Resize (10× faster; encode's densified prior upsamples 60×80 → 240×320)."""
    import onnx

    graph = proto.graph
    shapes = {vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim]
              for vi in list(graph.input) + list(graph.value_info) + list(graph.output)}
    inits = {i.name: i for i in graph.initializer}
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    outputs = {o.name for o in graph.output}
    ctx = _Rewrite(shapes, inits, producer, consumers, outputs, list(proto.opset_import),
                   _Names({n.name for n in graph.node} | {o for n in graph.node for o in n.output} | set(inits)))
    new_nodes: list = []
    for node in graph.node:
        if id(node) in ctx.dropped:
            continue
        out = None
        if node.op_type == "ConvTranspose":
            out = _conv_transpose_as_conv(node, ctx)
        elif node.op_type == "Where":
            out = _relu_grad_as_mul(node, ctx)
        elif node.op_type == "GatherND":
            out = _nearest_gather_as_resize(node, ctx)
        new_nodes.extend(out if out is not None else [node])
    used = {i for n in new_nodes for i in n.input} | outputs
    # drop what the rewrites orphaned (the ReLU masks' comparisons, replaced weights), keeping the order
    while True:
        keep = [n for n in new_nodes if any(o in used for o in n.output)]
        if len(keep) == len(new_nodes):
            break
        new_nodes, used = keep, {i for n in keep for i in n.input} | outputs
    del graph.node[:]
    graph.node.extend(new_nodes)
    kept = [i for i in list(graph.initializer) + ctx.new_inits if i.name in used]
    del graph.initializer[:]
    graph.initializer.extend(kept)
    del graph.value_info[:]  # stale for rewritten tensors; the caller re-infers
    onnx.checker.check_model(proto)
    return proto


class _Names:
    def __init__(self, taken: set[str]):
        self.taken, self.k = set(taken), 0

    def __call__(self, base: str) -> str:
        while True:
            self.k += 1
            name = f"{base}_ort{self.k}"
            if name not in self.taken:
                self.taken.add(name)
                return name


@dataclass
class _Rewrite:
    shapes: dict
    inits: dict
    producer: dict
    consumers: dict
    outputs: set  # the graph's output names
    opsets: list  # the model's opset imports
    names: _Names
    new_inits: list = field(default_factory=list)
    dropped: set = field(default_factory=set)  # id() of nodes a rewrite absorbed
    shared: dict = field(default_factory=dict)  # constants added once (e.g. the float zero)

    def const(self, name: str):
        """The value of an initializer, or None."""
        from onnx import numpy_helper

        return numpy_helper.to_array(self.inits[name]) if name in self.inits else None

    def add(self, value, base: str) -> str:
        from onnx import numpy_helper

        name = self.names(base)
        self.new_inits.append(numpy_helper.from_array(value, name))
        return name

    def value(self, name: str, limit: int = 12):
        """The value of a tensor that constant ops compute from initializers (evaluated), or None."""
        import onnx
        from onnx import helper
        from onnx.reference import ReferenceEvaluator

        if name in self.inits:
            return self.const(name)
        nodes, todo, leaves = [], [name], set()
        while todo:
            t = todo.pop()
            if t in self.inits:
                leaves.add(t)
                continue
            n = self.producer.get(t)
            if n is None or len(nodes) >= limit:
                return None
            if n not in nodes:
                nodes.append(n)
                todo.extend(i for i in n.input if i)
        graph = helper.make_graph(nodes[::-1], "const", [], [helper.make_empty_tensor_value_info(name)],
                                  [self.inits[i] for i in leaves])
        try:
            return ReferenceEvaluator(helper.make_model(graph, opset_imports=self.opsets)).run(None, {})[0]
        except Exception:  # an op the reference evaluator lacks: leave the node alone
            return None

    def zero(self) -> str:
        import numpy as np

        if "zero" not in self.shared:
            self.shared["zero"] = self.add(np.array(0.0, np.float32), "zero")
        return self.shared["zero"]


def _attrs(node) -> dict:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def subpixel_taps(k: int, s: int, p: int, out_pad: int, n_in: int) -> tuple[int, int, int, list[list[int]]] | None:
    """One dimension of ConvTranspose(k, stride s, pad p, output_padding) as s Conv phases over the input.

    Output o = s·m + r takes tap t = (r + p) mod s + s·j from input m + (r + p) // s − j. Returns the common
    kernel length L, the Conv's begin/end pads and, per phase r, the tap index at each of the L positions (k: a
    zero tap); None when the phases do not tile the output (output length not a multiple of s, negative pad)."""
    n_out = (n_in - 1) * s - 2 * p + k + out_pad
    if n_out % s:
        return None
    phases = []
    for r in range(s):
        q, t0 = (r + p) // s, (r + p) % s
        phases.append([(q - j, t0 + s * j) for j in range((k - t0 + s - 1) // s)])
    offsets = [d for taps in phases for d, _ in taps]
    lo, hi = min(offsets), max(offsets)
    length, pad_begin = hi - lo + 1, -lo
    pad_end = n_out // s - n_in + length - 1 - pad_begin
    if pad_begin < 0 or pad_end < 0:
        return None
    table = [[k] * length for _ in range(s)]
    for r, taps in enumerate(phases):
        for d, t in taps:
            table[r][d + pad_begin] = t
    return length, pad_begin, pad_end, table


def subpixel_weight(w, s: int, table_h: list[list[int]], table_w: list[list[int]]):
    """ConvTranspose weight [Cin, Cout, kh, kw] → Conv weight [s·s·Cout, Cin, Lh, Lw] (phase-major, for DepthToSpace
    DCR); numpy, the same steps `_conv_transpose_as_conv` writes as graph ops."""
    import numpy as np

    cin, cout = w.shape[:2]
    wp = np.pad(w, ((0, 0), (0, 0), (0, 1), (0, 1)))
    g = np.take(np.take(wp, np.asarray(table_h), axis=2), np.asarray(table_w), axis=4)  # [cin, cout, s, Lh, s, Lw]
    g = g.transpose(2, 4, 1, 0, 3, 5)
    return np.ascontiguousarray(g.reshape(s * s * cout, cin, len(table_h[0]), len(table_w[0])))


def _channel_slice(node, ctx: _Rewrite) -> tuple[int, int, object] | None:
    """(lo, hi, the Slice node) when a stride-1 conv's output is read only by one channel Slice (step 1)."""
    users = ctx.consumers.get(node.output[0], [])
    if len(users) != 1 or users[0].op_type != "Slice" or node.output[0] in ctx.outputs:
        return None
    sl = users[0]
    vals = [ctx.const(i) if i else None for i in list(sl.input[1:]) + [""] * (5 - len(sl.input))]
    starts, ends, axes, steps = vals[:4]
    shape = ctx.shapes.get(node.output[0])
    if starts is None or ends is None or not shape or starts.size != 1:
        return None
    axis = int(axes.reshape(-1)[0]) % len(shape) if axes is not None else 0
    if axis != 1 or (steps is not None and int(steps.reshape(-1)[0]) != 1):
        return None
    c = shape[1]
    lo, hi = (int(v.reshape(-1)[0]) for v in (starts, ends))
    lo, hi = (min(max(v + c if v < 0 else v, 0), c) for v in (lo, hi))
    return (lo, hi, sl) if 0 <= lo < hi <= c and (lo, hi) != (0, c) else None


def _conv_transpose_as_conv(node, ctx: _Rewrite) -> list | None:
    import numpy as np
    from onnx import helper

    a = _attrs(node)
    w_name = node.input[1]
    x_shape = ctx.shapes.get(node.input[0])
    if w_name not in ctx.inits or not x_shape or len(x_shape) != 4 or 0 in x_shape:
        return None
    w_dims = list(ctx.inits[w_name].dims)
    strides, pads = list(a.get("strides", [1, 1])), list(a.get("pads", [0, 0, 0, 0]))
    out_pad, dil = list(a.get("output_padding", [0, 0])), list(a.get("dilations", [1, 1]))
    if (a.get("group", 1) != 1 or dil != [1, 1] or a.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET")
            or "output_shape" in a or len(w_dims) != 4 or strides[0] != strides[1] or pads[:2] != pads[2:]):
        return None
    s = strides[0]
    taps = [subpixel_taps(w_dims[2 + i], s, pads[i], out_pad[i], x_shape[2 + i]) for i in range(2)]
    if None in taps:
        return None
    (lh, pbh, peh, th), (lw, pbw, pew, tw) = taps
    cin, cout = w_dims[:2]
    narrow = _channel_slice(node, ctx) if s == 1 else None
    lo, hi = (narrow[0], narrow[1]) if narrow else (0, cout)
    output = narrow[2].output[0] if narrow else node.output[0]
    if narrow:
        ctx.dropped.add(id(narrow[2]))
    nodes = []
    bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
    if len(ctx.consumers.get(w_name, [])) == 1:  # only this node reads the weight: store it rearranged
        kernel = ctx.add(subpixel_weight(ctx.const(w_name)[:, lo:hi], s, th, tw), f"{w_name}_subpixel")
    else:  # shared with the forward conv: rearrange in the graph (constant-folded at load)
        src = w_name
        if narrow:
            src = ctx.names(f"{w_name}_channels")
            nodes.append(helper.make_node("Slice", [w_name, ctx.add(np.array([lo], np.int64), "lo"),
                                                    ctx.add(np.array([hi], np.int64), "hi"),
                                                    ctx.add(np.array([1], np.int64), "axis")], [src]))
        padded, gh, gw, tr, kernel = (ctx.names(f"{w_name}_{x}") for x in ("padded", "gh", "gw", "perm", "subpixel"))
        nodes += [helper.make_node("Pad", [src, ctx.add(np.array([0, 0, 0, 0, 0, 0, 1, 1], np.int64), "pads")],
                                   [padded], mode="constant"),
                  helper.make_node("Gather", [padded, ctx.add(np.array(th, np.int64), "taps_h")], [gh], axis=2),
                  helper.make_node("Gather", [gh, ctx.add(np.array(tw, np.int64), "taps_w")], [gw], axis=4),
                  helper.make_node("Transpose", [gw], [tr], perm=[2, 4, 1, 0, 3, 5]),
                  helper.make_node("Reshape", [tr, ctx.add(np.array([s * s * (hi - lo), cin, lh, lw], np.int64),
                                                           "shape")], [kernel])]
    conv_in = [node.input[0], kernel]
    if bias:
        b = ctx.const(bias)
        if s == 1 and not narrow:
            conv_in.append(bias)
        elif b is not None:  # one copy per phase (DCR order: phase-major)
            conv_in.append(ctx.add(np.tile(b[lo:hi], s * s), f"{bias}_phases"))
        else:
            return None  # a computed bias: leave the node as it is
    phases = output if s == 1 else ctx.names(f"{output}_phases")
    nodes.append(helper.make_node("Conv", conv_in, [phases], name=node.name or ctx.names("conv"), kernel_shape=[lh, lw],
                                  pads=[pbh, pbw, peh, pew], strides=[1, 1], dilations=[1, 1], group=1))
    if s > 1:
        nodes.append(helper.make_node("DepthToSpace", [phases], [output], name=ctx.names("depth_to_space"),
                                      blocksize=s, mode="DCR"))
    return nodes


def _relu_grad_as_mul(node, ctx: _Rewrite) -> list | None:
    """Where(LessOrEqual(relu_out, 0), 0, g) → Mul(g, Cast(Greater(relu_out, 0)))."""
    from onnx import TensorProto, helper

    cond, zero, g = node.input
    le = ctx.producer.get(cond)
    if le is None or le.op_type != "LessOrEqual" or ctx.producer.get(le.input[0]) is None \
            or ctx.producer[le.input[0]].op_type != "Relu":
        return None
    for c in (le.input[1], zero):
        value = ctx.const(c)
        if value is None or value.size != 1 or value.any():
            return None
    y = le.input[0]
    shape = ctx.shapes.get(y)
    if not shape or shape != ctx.shapes.get(g) or shape != ctx.shapes.get(node.output[0]):
        return None
    positive, mask = ctx.names(f"{y}_positive"), ctx.names(f"{y}_mask")
    return [helper.make_node("Greater", [y, ctx.zero()], [positive], name=ctx.names("greater")),
            helper.make_node("Cast", [positive], [mask], name=ctx.names("cast"), to=TensorProto.FLOAT),
            helper.make_node("Mul", [g, mask], [node.output[0]], name=node.name or ctx.names("mul"))]


def _nearest_gather_as_resize(node, ctx: _Rewrite) -> list | None:
    """Transpose(x, 2301) → GatherND(·, idx) → Transpose(2301) with idx[i, j] = (i·h // H, j·w // W) and H/h, W/w
    integers is a nearest upsampling of x [N, C, h, w] to [N, C, H, W]: one Resize (exact, asymmetric + floor)."""
    import numpy as np
    from onnx import helper

    before, users = ctx.producer.get(node.input[0]), ctx.consumers.get(node.output[0], [])
    if (before is None or before.op_type != "Transpose" or _attrs(before).get("perm") != [2, 3, 0, 1]
            or len(users) != 1 or users[0].op_type != "Transpose" or _attrs(users[0]).get("perm") != [2, 3, 0, 1]
            or _attrs(node).get("batch_dims", 0) != 0 or node.output[0] in ctx.outputs):
        return None
    x_shape = ctx.shapes.get(before.input[0])
    idx = ctx.value(node.input[1])
    if not x_shape or len(x_shape) != 4 or 0 in x_shape or idx is None or idx.ndim != 3 or idx.shape[2] != 2:
        return None
    (h, w), (big_h, big_w) = x_shape[2:], idx.shape[:2]
    if big_h % h or big_w % w:
        return None
    rows, cols = np.meshgrid(np.arange(big_h), np.arange(big_w), indexing="ij")
    if not (np.array_equal(idx[..., 0], rows * h // big_h) and np.array_equal(idx[..., 1], cols * w // big_w)):
        return None
    ctx.dropped.add(id(users[0]))
    scales = ctx.add(np.array([1, 1, big_h // h, big_w // w], np.float32), "scales")
    return [helper.make_node("Resize", [before.input[0], "", scales], [users[0].output[0]], name=node.name or
                             ctx.names("resize"), mode="nearest", coordinate_transformation_mode="asymmetric",
                             nearest_mode="floor")]
