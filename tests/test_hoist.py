"""export/hoist.py: frame-invariant work moves from the per-step graphs into encode, computed once, same results."""
from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from proxytta_edge.edge_runtime.bundle import HOISTED_PREFIX
from proxytta_edge.export.hoist import hoist_into_encode, hoist_reusing

C, H, W = 4, 6, 8
RNG = np.random.default_rng(0)
WEIGHT = RNG.standard_normal((C, C, 3, 3)).astype(np.float32)
WIDE = np.concatenate([WEIGHT, RNG.standard_normal((C, C, 3, 3)).astype(np.float32)], 1)  # [W | other], in C


def _vi(name: str, shape: list[int]) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _model(nodes, inputs, outputs, inits) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "g", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


def encode_graph() -> onnx.ModelProto:
    """x → feat = Relu(x): the frame's feature."""
    return _model([helper.make_node("Relu", ["x"], ["feat"])], [_vi("x", [1, C, H, W])], [_vi("feat", [1, C, H, W])],
                  [])


def step_graph(sliced_weight: bool = False) -> onnx.ModelProto:
    """out = Relu(Conv(a) + Conv(feat, W)) · 2: the Conv on feat is invariant over steps, the rest is not. With
    `sliced_weight` W is a Slice of a wider stored weight (what ort_forms writes when a gradient shares it)."""
    nodes = [helper.make_node("Conv", ["a", "wa"], ["ca"]),
             helper.make_node("Conv", ["feat", "wf"], ["cf"], pads=[1, 1, 1, 1]),
             helper.make_node("Add", ["ca", "cf"], ["s"]),
             helper.make_node("Relu", ["s"], ["r"]),
             helper.make_node("Mul", ["r", "two"], ["out"])]
    inits = [numpy_helper.from_array(np.full((C, C, 1, 1), 0.5, np.float32), "wa"),
             numpy_helper.from_array(np.array(2.0, np.float32), "two")]
    if sliced_weight:
        nodes.insert(0, helper.make_node("Slice", ["wide", "lo", "hi", "ax"], ["wf"]))
        inits += [numpy_helper.from_array(WIDE, "wide"), numpy_helper.from_array(np.array([0], np.int64), "lo"),
                  numpy_helper.from_array(np.array([C], np.int64), "hi"),
                  numpy_helper.from_array(np.array([1], np.int64), "ax")]
    else:
        inits.append(numpy_helper.from_array(WEIGHT, "wf"))
    return _model(nodes, [_vi("a", [1, C, H, W]), _vi("feat", [1, C, H, W])], [_vi("out", [1, C, H, W])], inits)


def _run(model: onnx.ModelProto, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    out = sess.run(None, {i.name: feeds[i.name] for i in sess.get_inputs()})
    return dict(zip([o.name for o in sess.get_outputs()], out))


def _chain(encode: onnx.ModelProto, step: onnx.ModelProto, x: np.ndarray, a: np.ndarray) -> np.ndarray:
    pool = {"x": x, "a": a}
    pool.update(_run(encode, pool))
    return _run(step, pool)["out"]


def test_invariant_conv_moves_into_encode_with_the_same_result():
    x = RNG.standard_normal((1, C, H, W)).astype(np.float32)
    a = RNG.standard_normal((1, C, H, W)).astype(np.float32)
    before = _chain(encode_graph(), step_graph(), x, a)
    step = step_graph()
    encode = hoist_into_encode(encode_graph(), [step], ["feat"])
    hoisted = [o.name for o in encode.graph.output if o.name.startswith(HOISTED_PREFIX)]
    assert len(hoisted) == 1
    # the step graph no longer convolves the frame feature: it reads the result, and keeps its old inputs
    assert [n.op_type for n in step.graph.node] == ["Conv", "Add", "Relu", "Mul"]
    assert step.graph.node[0].input[0] == "a"
    assert [i.name for i in step.graph.input] == ["a", "feat", hoisted[0]]
    assert "wf" not in {t.name for t in step.graph.initializer}  # the moved weight lives in encode only
    np.testing.assert_allclose(_chain(encode, step, x, a), before, rtol=1e-6, atol=1e-6)
    # every step of a frame now reuses the one encode result: a second "step" with another a is still right
    a2 = a * -3.0
    np.testing.assert_allclose(_chain(encode, step, x, a2), _chain(encode_graph(), step_graph(), x, a2),
                               rtol=1e-6, atol=1e-6)


def test_the_same_computation_in_several_graphs_is_hoisted_once():
    """Named by what it computes: a stored weight and the same weight sliced in the graph hash alike."""
    graphs = [step_graph(), step_graph(sliced_weight=True), step_graph()]
    encode = hoist_into_encode(encode_graph(), graphs, ["feat"])
    hoisted = {o.name for o in encode.graph.output if o.name.startswith(HOISTED_PREFIX)}
    assert len(hoisted) == 1
    assert sum(n.op_type == "Conv" for n in encode.graph.node) == 1
    for g in graphs:
        assert hoisted <= {i.name for i in g.graph.input}
        assert not any(n.op_type == "Slice" for n in g.graph.node)  # the weight's slice went with its conv


def test_a_different_weight_is_a_different_tensor():
    other = step_graph()
    w = next(t for t in other.graph.initializer if t.name == "wf")
    w.CopyFrom(numpy_helper.from_array(WEIGHT * 2.0, "wf"))
    encode = hoist_into_encode(encode_graph(), [step_graph(), other], ["feat"])
    assert sum(o.name.startswith(HOISTED_PREFIX) for o in encode.graph.output) == 2


def test_a_graph_without_invariant_work_is_left_alone():
    nodes = [helper.make_node("Add", ["a", "feat"], ["out"])]
    g = _model(nodes, [_vi("a", [1, C, H, W]), _vi("feat", [1, C, H, W])], [_vi("out", [1, C, H, W])], [])
    before = g.SerializeToString()
    encode = hoist_into_encode(encode_graph(), [g], ["feat"])
    assert g.SerializeToString() == before
    assert [o.name for o in encode.graph.output] == ["feat"]


def test_reusing_only_what_encode_already_computes():
    encode = hoist_into_encode(encode_graph(), [step_graph()], ["feat"])
    late = step_graph(sliced_weight=True)  # the same work: reads encode's tensor
    assert hoist_reusing(encode, late, ["feat"])
    assert not any(n.op_type == "Conv" and n.input[0] == "feat" for n in late.graph.node)
    other = step_graph()  # other work: encode is written already, so the graph keeps computing it itself
    next(t for t in other.graph.initializer if t.name == "wf").CopyFrom(numpy_helper.from_array(WEIGHT * 2, "wf"))
    before = other.SerializeToString()
    assert not hoist_reusing(encode, other, ["feat"])
    assert other.SerializeToString() == before
