"""Frame-invariant work out of the per-step graphs, into encode: loop-invariant code motion across graphs.

On every inner step the engine runs proxy_target and adapt_step, and after the steps predict; each takes encode's
outputs (the sparse branch's features, z_in) and, beside the adapted feature, computes things from them alone: the
depth half of every fusion conv (Conv(cat(a, d4)) is Conv(a) + Conv(d4) once ort_forms has split it), the z_in half
of the output head, the prior's logit. Those are the same on every step of a frame, so they move into encode, which
runs once per frame, and reach the other graphs as inputs named `hoisted.<hash>`.

A moved tensor is named by a hash of how it is computed (op, attributes, the hashes of its inputs, the bytes of its
weights), so the same computation in several graphs is done once, and names cannot collide with encode's own. The
graphs keep every input they had (a caller that feeds the old inputs still can; an unused input costs nothing),
and the result is the same computation: exact up to the order of float additions."""
from __future__ import annotations

import hashlib
from typing import Iterable

from proxytta_edge.edge_runtime.bundle import HOISTED_PREFIX

HASH_CHARS = 16


def hoist_into_encode(encode: "onnx.ModelProto", graphs: Iterable["onnx.ModelProto"],  # noqa: F821
                      frame_inputs: Iterable[str]) -> "onnx.ModelProto":  # noqa: F821
    """A copy of `encode` that also computes every frame-invariant tensor the `graphs` use; each graph is changed in
    place to take those tensors as inputs. `frame_inputs`: the graph inputs encode produces (once per frame)."""
    import onnx

    encode = _copy(encode)
    frame = set(frame_inputs)
    have = {vi.name for vi in encode.graph.output} | {n for node in encode.graph.node for n in node.output}
    for g in graphs:
        moved = _hoist_one(g, frame)
        for node in moved.nodes:
            if not all(o in have for o in node.output):
                encode.graph.node.append(node)
                have.update(node.output)
        known = {t.name for t in encode.graph.initializer}
        encode.graph.initializer.extend(t for name, t in moved.initializers.items() if name not in known)
        outputs = {vi.name for vi in encode.graph.output}
        encode.graph.output.extend(vi for vi in moved.outputs if vi.name not in outputs)
    encode = onnx.shape_inference.infer_shapes(encode, strict_mode=True)
    onnx.checker.check_model(encode, full_check=True)
    return encode


def hoist_reusing(encode: "onnx.ModelProto", graph: "onnx.ModelProto",  # noqa: F821
                  frame_inputs: Iterable[str]) -> bool:
    """Let `graph` read the frame-invariant tensors `encode` already computes (a graph added after encode was
    written, e.g. a reduced-precision predict); changed in place only when encode has all it would need."""
    trial = _copy(graph)
    moved = _hoist_one(trial, set(frame_inputs))
    have = {vi.name for vi in encode.graph.output}
    if not moved.outputs or not all(vi.name in have for vi in moved.outputs):
        return False
    graph.CopyFrom(trial)
    return True


class _Moved:
    def __init__(self) -> None:
        self.nodes: list = []  # renamed copies, in topological order
        self.initializers: dict = {}  # hashed name → TensorProto
        self.outputs: list = []  # ValueInfo of the tensors the graph now takes as inputs


def _hoist_one(model: "onnx.ModelProto", frame: set[str]) -> _Moved:  # noqa: F821
    import onnx

    g = model.graph
    types = {vi.name: vi for vi in [*g.value_info, *g.input, *g.output]}
    graph_outputs = {o.name for o in g.output}
    static = {t.name for t in g.initializer}  # weights, constants and what is computed from them alone
    invariant_out = set(frame)  # tensors that stay the same over a frame's steps
    invariant = []
    for node in g.node:
        ins = [i for i in node.input if i]
        if node.op_type == "Constant" or (ins and all(i in static for i in ins)):
            static.update(node.output)
        elif ins and all(i in static or i in invariant_out for i in ins) and not _has_subgraph(node):
            invariant.append(node)
            invariant_out.update(node.output)
    moved_set = invariant_out - frame
    # the frontier: invariant tensors that a step-dependent node (or a graph output) reads
    consumers = [n for n in g.node if not set(n.output) <= moved_set | static]
    frontier = [t for t in dict.fromkeys(i for n in consumers for i in n.input) if t in moved_set]
    frontier += [o for o in graph_outputs if o in moved_set and o not in frontier]
    result = _Moved()
    if not frontier:
        return result
    needed = _ancestors(frontier, invariant)
    moved = [n for n in invariant if n.output[0] in needed]
    # the weights the moved nodes read, as values (a weight that a gradient graph shares is sliced or permuted by
    # constant ops in the graph; folded here, the same weight hashes alike in every graph)
    values = _static_values(model, [i for n in moved for i in n.input if i in static])
    key: dict[str, str] = {name: _digest("frame", name) for name in frame}
    for name, arr in values.items():
        key[name] = _digest("value", arr.dtype, *arr.shape, arr.tobytes())
    rename: dict[str, str] = {}
    for node in moved:
        attrs = sorted(a.SerializeToString() for a in node.attribute)
        base = _digest(node.domain, node.op_type, *attrs, *[key[i] if i else "-" for i in node.input])
        for k, out in enumerate(node.output):
            key[out] = _digest(base, k)
            rename[out] = HOISTED_PREFIX + key[out][:HASH_CHARS]
        copy = onnx.NodeProto()
        copy.CopyFrom(node)
        copy.name = rename[node.output[0]]
        for k, i in enumerate(node.input):
            if i in values:
                wname = HOISTED_PREFIX + key[i][:HASH_CHARS]
                result.initializers.setdefault(wname, onnx.numpy_helper.from_array(values[i], wname))
                copy.input[k] = wname
            elif i in rename:
                copy.input[k] = rename[i]
        copy.output[:] = [rename[o] for o in node.output]
        result.nodes.append(copy)
    for t in frontier:
        vi = onnx.ValueInfoProto()
        vi.CopyFrom(types[t])
        vi.name = rename[t]
        result.outputs.append(vi)
    # the graph: drop the moved nodes, read the frontier from new inputs, drop what nothing reads any more
    gone = {id(n) for n in moved}
    keep = [n for n in g.node if id(n) not in gone]
    for n in keep:
        n.input[:] = [rename[i] if i in frontier else i for i in n.input]
    for o in g.output:
        if o.name in frontier:  # an output that is invariant: pass the input through
            keep.append(onnx.helper.make_node("Identity", [rename[o.name]], [o.name]))
    del g.node[:]
    g.node.extend(_live(keep, graph_outputs))
    g.input.extend(result.outputs)
    used = {i for n in g.node for i in n.input}
    kept_inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(kept_inits)
    del g.value_info[:]
    model.CopyFrom(onnx.shape_inference.infer_shapes(model, strict_mode=True))
    return result


def _static_values(model: "onnx.ModelProto", names: list[str]) -> dict:  # noqa: F821
    """The values of static tensors (initializers, or computed from initializers by constant ops)."""
    import onnx
    from onnx import helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    g = model.graph
    inits = {t.name: t for t in g.initializer}
    out = {n: numpy_helper.to_array(inits[n]) for n in dict.fromkeys(names) if n in inits}
    rest = [n for n in dict.fromkeys(names) if n not in inits]
    if rest:
        needed = _ancestors(rest, g.node)
        nodes = [n for n in g.node if set(n.output) & needed]
        types = {vi.name: vi for vi in [*g.value_info, *g.output]}
        sub = helper.make_graph(nodes, "static", [], [types[n] for n in rest],
                                [inits[i] for n in nodes for i in n.input if i in inits])
        values = ReferenceEvaluator(helper.make_model(sub, opset_imports=model.opset_import)).run(None, {})
        out.update(zip(rest, values))
    return out


def _ancestors(tensors: list[str], nodes) -> set[str]:
    """The tensors `tensors` are computed from, themselves included."""
    producer = {o: n for n in nodes for o in n.output}
    seen, todo = set(), list(tensors)
    while todo:
        t = todo.pop()
        if t in seen or not t:
            continue
        seen.add(t)
        if t in producer:
            todo.extend(producer[t].input)
    return seen


def _live(nodes: list, outputs: set[str]) -> list:
    """The nodes something still reads (static helpers of moved nodes are left behind otherwise)."""
    live, wanted = [], set(outputs)
    for n in reversed(nodes):
        if any(o in wanted for o in n.output):
            live.append(n)
            wanted.update(i for i in n.input if i)
    return live[::-1]


def _has_subgraph(node) -> bool:
    return any(a.type in (a.GRAPH, a.GRAPHS) for a in node.attribute)


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, bytes) else str(p).encode())
        h.update(b"\x00")
    return h.hexdigest()


def _copy(model):
    import onnx

    out = onnx.ModelProto()
    out.CopyFrom(model)
    return out
