"""onnxruntime-friendly forms of an exported graph: pattern rewrites, exact up to float rounding, into standard
ONNX ops that onnxruntime's CPU kernels run faster (a bundle stays portable). `ort_friendly` applies them in passes,
re-inferring shapes between passes, because later rewrites match what earlier ones wrote (a sub-pixel DepthToSpace,
a ReLU mask). Each rewrite is judged by `tools/ab_graphs.py` on a real frame; the figures are in its docstring."""
from __future__ import annotations

from dataclasses import dataclass, field

INT8_ORT_PASSES = 1  # what an int8 graph is quantised from (bundle_writer): pass 1 keeps one conv per conv


# (op type → rewrite) per pass; a rewrite returns the nodes that replace its node, or None to leave it
def _passes() -> list[dict]:
    return [{"ConvTranspose": _conv_transpose_as_conv, "Where": _relu_grad_as_mul,
             "GatherND": _nearest_gather_as_resize},
            {"Conv": _conv_of_concat_as_sum},
            {"Conv": _small_conv_of_depth_to_space},
            {"DepthToSpace": _depth_to_space_as_conv_transpose},
            {"Conv": _channel_scale_into_weight}]


def ort_friendly(proto: "onnx.ModelProto", passes: int | None = None) -> "onnx.ModelProto":  # noqa: F821
    """Rewrite a shape-inferred model into forms onnxruntime's CPU kernels run faster; exact up to float rounding.
    `passes`: only the first so many (None: all).

    Pass 1
    - ConvTranspose → Conv (+ DepthToSpace when strided, one sub-pixel phase per output offset): onnxruntime's
      ConvTranspose is a GEMM and a col2im, 2–3× slower per FLOP than its blocked Conv. A weight used only by the
      rewritten node is stored rearranged; one the forward conv shares (a gradient graph) is rearranged by constant
      ops in the graph, which onnxruntime folds once at load, so the file still holds each weight once.
    - A conv input gradient of which only a channel range is used (the gradient of a Concat with a constant
      feature, e.g. cat([a, d4])) computes only that range: the weight is sliced, the Slice dropped.
    - ReLU's backward Where(y <= 0, 0, g) → g · mask(y): onnxruntime's Where is 5× slower. For a 4-D y the mask is
      Clip(depthwise 1×1 Conv(y, 2^100), 0, 1) (exactly 1 for y ≥ 2^-100, 0 for y = 0), which onnxruntime keeps in
      its blocked NCHWc layout, so the Mul runs blocked too and the reorders around it vanish; else Cast(y > 0).
    - Nearest upsampling by an integer factor, which the exporter writes as Transpose → GatherND (a constant index
      grid) → Transpose, → Resize (10× faster; encode's densified prior upsamples 60×80 → 240×320).
    Pass 2
    - Conv(Concat(x1, …, xn)) → Conv(x1, W1) + … + Conv(xn, Wn): the Concat (not blocked, so each input was
      reordered out of NCHWc and the result back in) disappears, and each Add fuses into its Conv.
    Pass 3
    - Conv(DepthToSpace(P)) with a small output (s²·Cout ≤ 16, e.g. the 1-channel depth head) → DepthToSpace(Conv'(P)):
      the same multiply-adds on the low-resolution phases, which onnxruntime pads to 16 output channels anyway,
      and the DepthToSpace moves s² times fewer values.
    Pass 4
    - DepthToSpace(x, s) → ConvTranspose(x, one-hot W, kernel s, stride s): onnxruntime's DepthToSpace is a generic
      6-D transpose, 2–4× slower than its ConvTranspose on the same move (exact: each output is one input × 1).
      When x comes from a Conv read by nothing else, that conv's output channels are permuted from DCR to CRD order
      (channel c·s² + k instead of k·C + c) so the move is a grouped ConvTranspose (s² inputs → 1 output per
      group), 1.2–3× faster still than the dense one-hot form used otherwise.
    Pass 5
    - Conv(x · s, W) with s a constant per-channel scale (a frozen BatchNorm's backward: γ/σ) → Conv(x, W · s over
      its input channels): the element-wise Mul before the conv disappears."""
    import onnx

    for rewrites in _passes()[:passes]:
        proto = onnx.shape_inference.infer_shapes(_rewrite_pass(proto, rewrites), strict_mode=True)
    return proto


def _rewrite_pass(proto: "onnx.ModelProto", rewrites: dict) -> "onnx.ModelProto":  # noqa: F821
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
        rewrite = rewrites.get(node.op_type)
        out = rewrite(node, ctx) if rewrite is not None else None
        new_nodes.extend(out if out is not None else [node])
    used = {i for n in new_nodes for i in n.input} | outputs
    # drop what the rewrites orphaned (the ReLU masks' comparisons, replaced weights, Concats), keeping the order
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
    del graph.value_info[:]  # stale for rewritten tensors; the next pass re-infers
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

    def value(self, name: str):
        """The value of a tensor that constant ops compute from initializers (evaluated), or None."""
        return constant_value(name, self.inits, self.producer, self.opsets)

    def zero(self) -> str:
        return self._scalar("zero", 0.0)

    def one(self) -> str:
        return self._scalar("one", 1.0)

    def _scalar(self, base: str, value: float) -> str:
        import numpy as np

        if base not in self.shared:
            self.shared[base] = self.add(np.array(value, np.float32), base)
        return self.shared[base]


def constant_value(name: str, inits: dict, producer: dict, opsets: list, limit: int = 12):
    """The value of `name` when initializers alone determine it through at most `limit` nodes (a weight, or a
    Slice / rearrangement of a shared one), evaluated by onnx's reference evaluator; else None."""
    from onnx import helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    if name in inits:
        return numpy_helper.to_array(inits[name])
    nodes, todo, leaves = [], [name], set()
    while todo:
        t = todo.pop()
        if t in inits:
            leaves.add(t)
            continue
        n = producer.get(t)
        if n is None or len(nodes) >= limit:
            return None
        if n not in nodes:
            nodes.append(n)
            todo.extend(i for i in n.input if i)
    graph = helper.make_graph(nodes[::-1], "const", [], [helper.make_empty_tensor_value_info(name)],
                              [inits[i] for i in leaves])
    try:
        return ReferenceEvaluator(helper.make_model(graph, opset_imports=opsets)).run(None, {})[0]
    except Exception:  # an op the reference evaluator lacks: leave the node alone
        return None


def node_attrs(node) -> dict:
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

    a = node_attrs(node)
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
            nodes.append(_channel_slice_node(w_name, lo, hi, src, ctx))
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
    """Where(LessOrEqual(relu_out, 0), 0, g) → Mul(g, mask(relu_out)) (see ort_friendly for the mask's forms)."""
    import numpy as np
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
    mask = ctx.names(f"{y}_mask")
    mul = helper.make_node("Mul", [g, mask], [node.output[0]], name=node.name or ctx.names("mul"))
    if len(shape) == 4 and shape[1] > 0:
        scaled = ctx.names(f"{y}_scaled")
        scale = ctx.add(np.full((shape[1], 1, 1, 1), 2.0 ** 100, np.float32), f"{y}_mask_scale")
        return [helper.make_node("Conv", [y, scale], [scaled], name=ctx.names("mask_scale"), kernel_shape=[1, 1],
                                 group=shape[1]),
                helper.make_node("Clip", [scaled, ctx.zero(), ctx.one()], [mask], name=ctx.names("mask_clip")), mul]
    positive = ctx.names(f"{y}_positive")
    return [helper.make_node("Greater", [y, ctx.zero()], [positive], name=ctx.names("greater")),
            helper.make_node("Cast", [positive], [mask], name=ctx.names("cast"), to=TensorProto.FLOAT), mul]


def _changed_weight(w_name: str, ctx: _Rewrite, suffix: str, change, graph_op, user_count: int = 1
                    ) -> tuple[list, str]:
    """(nodes, name) of a weight changed by `change` (numpy): stored changed when only the rewritten nodes read the
    weight, else the same change as the graph node `graph_op(w_name, out)` makes (onnxruntime folds it once at load
    when the weight is constant, so the file holds the weight once)."""
    if w_name in ctx.inits and len(ctx.consumers.get(w_name, [])) <= user_count:
        return [], ctx.add(change(ctx.const(w_name)), f"{w_name}_{suffix}")
    out = ctx.names(f"{w_name}_{suffix}")
    return [graph_op(w_name, out)], out


def _weight_channels(w_name: str, lo: int, hi: int, ctx: _Rewrite, user_count: int) -> tuple[list, str]:
    """(nodes, name) of input channels lo:hi of a conv weight (`_changed_weight`)."""
    import numpy as np

    return _changed_weight(w_name, ctx, f"in{lo}", lambda w: np.ascontiguousarray(w[:, lo:hi]),
                           lambda src, out: _channel_slice_node(src, lo, hi, out, ctx), user_count)


def _channel_slice_node(w_name: str, lo: int, hi: int, out: str, ctx: _Rewrite):
    """Slice(w)[:, lo:hi] → out, a graph op on a weight (onnxruntime folds it once at load)."""
    import numpy as np
    from onnx import helper

    return helper.make_node("Slice", [w_name, ctx.add(np.array([lo], np.int64), "lo"),
                                      ctx.add(np.array([hi], np.int64), "hi"),
                                      ctx.add(np.array([1], np.int64), "axis")], [out])


def _conv_of_concat_as_sum(node, ctx: _Rewrite) -> list | None:
    """Conv(Concat(x1..xn, axis 1), W, b) → Conv(x1, W[:, c1], b) + Conv(x2, W[:, c2]) + … (same attributes)."""
    from onnx import helper

    cat = ctx.producer.get(node.input[0])
    if cat is None or cat.op_type != "Concat" or node.input[0] in ctx.outputs \
            or len(ctx.consumers.get(node.input[0], [])) != 1 or node_attrs(node).get("group", 1) != 1:
        return None
    shape = ctx.shapes.get(node.input[0])
    axis = node_attrs(cat).get("axis")
    if not shape or len(shape) != 4 or axis is None or axis % 4 != 1 or ctx.value(node.input[1]) is None:
        return None
    channels = [ctx.shapes.get(x, [0, 0])[1] for x in cat.input]
    if 0 in channels or sum(channels) != shape[1]:
        return None
    ctx.dropped.add(id(cat))
    attrs = node_attrs(node)
    nodes, parts, lo = [], [], 0
    for k, (x, c) in enumerate(zip(cat.input, channels)):
        w_nodes, w = _weight_channels(node.input[1], lo, lo + c, ctx, user_count=1)
        lo += c
        nodes += w_nodes
        part = ctx.names(f"{node.output[0]}_part")
        bias = [node.input[2]] if k == 0 and len(node.input) > 2 and node.input[2] else []
        nodes.append(helper.make_node("Conv", [x, w] + bias, [part], name=ctx.names(node.name or "conv"), **attrs))
        parts.append(part)
    total = parts[0]
    for k, part in enumerate(parts[1:], 1):
        out = node.output[0] if k == len(parts) - 1 else ctx.names(f"{node.output[0]}_sum")
        nodes.append(helper.make_node("Add", [total, part], [out], name=ctx.names("add")))
        total = out
    return nodes


def phase_conv_weight(w, s: int, p: int):
    """A 'same' conv's weight [Cout, Cin, k, k] (pad p, k = 2p + 1) on the full-resolution image of s×s phases,
    re-expressed on the phases themselves (DCR channel order, as DepthToSpace reads them): [s²·Cout, s²·Cin, L, L]
    with L = δmax − δmin + 1 low-resolution taps, and the conv's pads (−δmin, δmax). Output phase r, kernel tap t
    reads full-resolution offset r + t − p, i.e. phase (r + t − p) mod s at low-resolution offset ⌊(r + t − p)/s⌋."""
    import numpy as np

    cout, cin, k, _ = w.shape
    d_min, d_max = (-p) // s, (s - 1 + k - 1 - p) // s
    big = np.zeros((s * s * cout, s * s * cin, d_max - d_min + 1, d_max - d_min + 1), w.dtype)
    for rh in range(s):
        for rw in range(s):
            for th in range(k):
                for tw in range(k):
                    vh, vw = rh + th - p, rw + tw - p
                    o, i = (rh * s + rw) * cout, ((vh % s) * s + vw % s) * cin
                    big[o:o + cout, i:i + cin, vh // s - d_min, vw // s - d_min] += w[:, :, th, tw]
    return big, (-d_min, d_max)


def _small_conv_of_depth_to_space(node, ctx: _Rewrite) -> list | None:
    """Conv(DepthToSpace(P, s, DCR), W, b), 'same' and small (s²·Cout ≤ 16) → DepthToSpace(Conv(P, W', b tiled))."""
    import numpy as np
    from onnx import helper

    dts = ctx.producer.get(node.input[0])
    if dts is None or dts.op_type != "DepthToSpace" or node.input[0] in ctx.outputs \
            or len(ctx.consumers.get(node.input[0], [])) != 1:
        return None
    d, a = node_attrs(dts), node_attrs(node)
    s = d.get("blocksize")
    mode = d.get("mode", b"DCR")
    w = ctx.value(node.input[1])
    if w is None or w.ndim != 4 or mode not in (b"DCR", "DCR") or not s:
        return None
    cout, cin, k, kw = w.shape
    pads = list(a.get("pads", [0, 0, 0, 0]))
    if (ctx.shapes.get(dts.input[0], [0, 0])[1] != s * s * cin or k != kw or k % 2 == 0 or pads != [k // 2] * 4 or a.get("group", 1) != 1
            or list(a.get("strides", [1, 1])) != [1, 1] or list(a.get("dilations", [1, 1])) != [1, 1]
            or a.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET") or s * s * cout > 16):
        return None
    bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
    b = ctx.value(bias) if bias else None
    if bias and b is None:
        return None
    big, (pb, pe) = phase_conv_weight(w, s, k // 2)
    conv_in = [dts.input[0], ctx.add(big, f"{node.input[1]}_phases")]
    if bias:
        conv_in.append(ctx.add(np.tile(b, s * s), f"{bias}_phases"))
    ctx.dropped.add(id(dts))
    phases = ctx.names(f"{node.output[0]}_phases")
    return [helper.make_node("Conv", conv_in, [phases], name=node.name or ctx.names("conv"),
                             kernel_shape=list(big.shape[2:]), pads=[pb, pb, pe, pe]),
            helper.make_node("DepthToSpace", [phases], [node.output[0]], name=ctx.names("depth_to_space"),
                             blocksize=s, mode="DCR")]


def _nearest_gather_as_resize(node, ctx: _Rewrite) -> list | None:
    """Transpose(x, 2301) → GatherND(·, idx) → Transpose(2301) with idx[i, j] = (i·h // H, j·w // W) and H/h, W/w
    integers is a nearest upsampling of x [N, C, h, w] to [N, C, H, W]: one Resize (exact, asymmetric + floor)."""
    import numpy as np
    from onnx import helper

    before, users = ctx.producer.get(node.input[0]), ctx.consumers.get(node.output[0], [])
    if (before is None or before.op_type != "Transpose" or node_attrs(before).get("perm") != [2, 3, 0, 1]
            or len(users) != 1 or users[0].op_type != "Transpose" or node_attrs(users[0]).get("perm") != [2, 3, 0, 1]
            or node_attrs(node).get("batch_dims", 0) != 0 or node.output[0] in ctx.outputs):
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


def pixel_shuffle_weight(channels: int, s: int, grouped: bool):
    """The ConvTranspose weight (kernel s, stride s) that moves s² phases into an s×s block, exactly: grouped
    (group = channels, CRD input order c·s² + k) → [channels·s², 1, s, s]; dense (DCR order k·channels + c) →
    [channels·s², channels, s, s]. Phase k lands at block offset (k // s, k % s), as DepthToSpace puts it."""
    import numpy as np

    w = np.zeros((channels * s * s, 1 if grouped else channels, s, s), np.float32)
    for c in range(channels):
        for k in range(s * s):
            if grouped:
                w[c * s * s + k, 0, k // s, k % s] = 1.0
            else:
                w[k * channels + c, c, k // s, k % s] = 1.0
    return w


def _depth_to_space_as_conv_transpose(node, ctx: _Rewrite) -> list | None:
    """DepthToSpace(x, s, DCR) → ConvTranspose (see ort_friendly, pass 4)."""
    import numpy as np
    from onnx import helper

    a = node_attrs(node)
    s, mode = a.get("blocksize"), a.get("mode", b"DCR")
    shape = ctx.shapes.get(node.input[0])
    if mode not in (b"DCR", "DCR") or not s or not shape or len(shape) != 4 or 0 in shape or shape[1] % (s * s):
        return None
    cout = shape[1] // (s * s)
    conv = ctx.producer.get(node.input[0])
    nodes, x = [], node.input[0]
    grouped = (conv is not None and conv.op_type == "Conv" and node_attrs(conv).get("group", 1) == 1
               and len(ctx.consumers.get(node.input[0], [])) == 1 and node.input[0] not in ctx.outputs)
    if grouped:
        # new channel c·s² + k is old channel k·cout + c
        perm = np.array([k * cout + c for c in range(cout) for k in range(s * s)], np.int64)
        order = ctx.add(perm, "crd_order")
        conv_in = [conv.input[0]]
        for name in conv.input[1:]:  # the weight, and the bias if there is one
            w_nodes, changed = _changed_weight(
                name, ctx, "crd", lambda v: v[perm],
                lambda src, out: helper.make_node("Gather", [src, order], [out], axis=0)) if name else ([], name)
            nodes += w_nodes
            conv_in.append(changed)
        x = ctx.names(f"{node.input[0]}_crd")
        ctx.dropped.add(id(conv))
        nodes.append(helper.make_node("Conv", conv_in, [x], name=conv.name or ctx.names("conv"),
                                      **node_attrs(conv)))
    w = ctx.add(pixel_shuffle_weight(cout, s, grouped), "pixel_shuffle")
    nodes.append(helper.make_node("ConvTranspose", [x, w], [node.output[0]], name=node.name or ctx.names("shuffle"),
                                  kernel_shape=[s, s], strides=[s, s], group=cout if grouped else 1))
    return nodes


def _channel_scale_into_weight(node, ctx: _Rewrite) -> list | None:
    """Conv(Mul(x, s), W, b), s constant of shape [1, C, 1, 1] or [C, 1, 1], group 1 → Conv(x, W · s[None, :], b)."""
    import numpy as np
    from onnx import helper

    mul = ctx.producer.get(node.input[0])
    if (mul is None or mul.op_type != "Mul" or node_attrs(node).get("group", 1) != 1
            or mul.output[0] in ctx.outputs):
        return None
    x_shape = ctx.shapes.get(node.input[0])
    for j in (0, 1):
        scale = ctx.value(mul.input[1 - j])
        if (scale is not None and x_shape and len(x_shape) == 4 and ctx.shapes.get(mul.input[j]) == x_shape
                and scale.ndim in (3, 4) and scale.shape[-3:] == (x_shape[1], 1, 1) and scale.size == x_shape[1]):
            x = mul.input[j]
            break
    else:
        return None
    per_in = scale.reshape(1, -1, 1, 1).astype(np.float32)
    nodes, w_scaled = _changed_weight(
        node.input[1], ctx, "scaled", lambda w: w * per_in,
        lambda src, out: helper.make_node("Mul", [src, ctx.add(per_in, "channel_scale")], [out]))
    nodes.append(helper.make_node("Conv", [x, w_scaled] + list(node.input[2:]), list(node.output),
                                  name=node.name or ctx.names("conv"), **node_attrs(node)))
    return nodes
