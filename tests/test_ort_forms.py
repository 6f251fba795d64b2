"""export/ort_forms.py: each rewrite on a small graph of the pattern it matches, run in onnxruntime before and after
(same outputs, the ops it removes gone, the useful work unchanged), and the cases it must leave alone."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from proxytta_edge.edge_runtime.bench.flops import graph_macs
from proxytta_edge.export.ort_forms import ort_friendly, phase_conv_weight, pixel_shuffle_weight


def _model(nodes, inputs, outputs, inits):
    vi = lambda n, s: helper.make_tensor_value_info(n, TensorProto.FLOAT, s)  # noqa: E731
    graph = helper.make_graph(nodes, "g", [vi(*i) for i in inputs], [vi(*o) for o in outputs],
                              [numpy_helper.from_array(v, k) for k, v in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(model, full_check=True)
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


def _run(model, feeds):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, feeds)


def _ops(model) -> list[str]:
    return [n.op_type for n in model.graph.node]


def _same(tmp_path, before, after, feeds, tol=1e-5):
    for x, y in zip(_run(before, feeds), _run(after, feeds)):
        np.testing.assert_allclose(y, x, rtol=tol, atol=tol)
    paths = []
    for name, m in (("before.onnx", before), ("after.onnx", after)):
        onnx.save(m, str(tmp_path / name))
        paths.append(tmp_path / name)
    assert graph_macs(paths[1]) == graph_macs(paths[0])  # the same useful work, in another form


def test_relu_backward_becomes_a_blocked_mask(tmp_path):
    """Where(y <= 0, 0, g) after a Relu → g · Clip(2^100 · y, 0, 1): exactly the ReLU mask for every activation
    that is 0 or at least 2^-100, including a tiny positive one, with no Where, Greater or Cast left."""
    rng = np.random.default_rng(0)
    nodes = [helper.make_node("Relu", ["x"], ["y"]),
             helper.make_node("LessOrEqual", ["y", "zero"], ["le"]),
             helper.make_node("Where", ["le", "zero", "g"], ["dx"])]
    shape = [1, 5, 6, 7]
    before = _model(nodes, [("x", shape), ("g", shape)], [("dx", shape)], {"zero": np.array(0.0, np.float32)})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()))
    assert not {"Where", "Greater", "Cast", "LessOrEqual"} & set(_ops(after))
    assert {"Conv", "Clip", "Mul"} <= set(_ops(after))
    x = rng.standard_normal(shape).astype(np.float32)
    x[0, 0, 0, :3] = [0.0, 2.0 ** -100, 3e38]  # exactly zero, the smallest exact one, a huge one
    g = rng.standard_normal(shape).astype(np.float32)
    want = np.where(x > 0, g, 0.0)
    np.testing.assert_array_equal(_run(after, {"x": x, "g": g})[0], want)
    _same(tmp_path, before, after, {"x": x, "g": g})


def test_conv_of_a_concat_becomes_a_sum_of_convs(tmp_path):
    """Conv(Concat(a, b), W, bias) → Conv(a, W[:, :ca], bias) + Conv(b, W[:, ca:]); a weight another node also
    reads (a gradient graph's input-gradient conv) is sliced in the graph, so the file still holds it once."""
    rng = np.random.default_rng(1)
    w = rng.standard_normal((6, 5, 3, 3)).astype(np.float32)
    bias = rng.standard_normal(6).astype(np.float32)
    nodes = [helper.make_node("Concat", ["a", "b"], ["ab"], axis=1),
             helper.make_node("Conv", ["ab", "w", "bias"], ["y"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
             helper.make_node("ConvTranspose", ["gy", "w"], ["gx"], kernel_shape=[3, 3], pads=[1, 1, 1, 1])]
    before = _model(nodes, [("a", [1, 2, 8, 9]), ("b", [1, 3, 8, 9]), ("gy", [1, 6, 8, 9])],
                    [("y", [1, 6, 8, 9]), ("gx", [1, 5, 8, 9])], {"w": w, "bias": bias})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()))
    assert "Concat" not in _ops(after) and _ops(after).count("Add") == 1
    assert sum(i.name == "w" for i in after.graph.initializer) == 1
    assert [i.name for i in after.graph.initializer if np.prod(i.dims) >= 6 * 2 * 9] == ["w"]  # no stored slices
    feeds = {k: rng.standard_normal(s).astype(np.float32) for k, s in
             (("a", (1, 2, 8, 9)), ("b", (1, 3, 8, 9)), ("gy", (1, 6, 8, 9)))}
    _same(tmp_path, before, after, feeds)


@pytest.mark.parametrize("s,k,cout", [(2, 3, 1), (2, 5, 4), (3, 3, 1)])
def test_small_conv_after_depth_to_space_runs_on_the_phases(tmp_path, s, k, cout):
    """Conv(DepthToSpace(P)) with s²·Cout ≤ 16 (the depth head) → DepthToSpace(Conv(P, W')): same result, same
    multiply-adds (W' has s² times the entries, of which the non-zero ones meet s² times fewer positions)."""
    rng = np.random.default_rng(2)
    cin, h, wd = 3, 5, 6
    w = rng.standard_normal((cout, cin, k, k)).astype(np.float32)
    bias = rng.standard_normal(cout).astype(np.float32)
    p = k // 2
    nodes = [helper.make_node("DepthToSpace", ["phases"], ["up"], blocksize=s, mode="DCR"),
             helper.make_node("Conv", ["up", "w", "bias"], ["y"], kernel_shape=[k, k], pads=[p] * 4)]
    before = _model(nodes, [("phases", [1, s * s * cin, h, wd])], [("y", [1, cout, s * h, s * wd])],
                    {"w": w, "bias": bias})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()), passes=3)
    convs = [n for n in after.graph.node if n.op_type == "Conv"]
    assert len(convs) == 1 and convs[0].input[0] == "phases" and _ops(after)[-1] == "DepthToSpace"
    feeds = {"phases": rng.standard_normal((1, s * s * cin, h, wd)).astype(np.float32)}
    _same(tmp_path, before, after, feeds)
    big, pads = phase_conv_weight(w, s, p)
    assert np.count_nonzero(big) == s * s * np.count_nonzero(w)


def test_a_wide_conv_after_depth_to_space_is_left_alone():
    """s²·Cout > 16 would cost s² times the work on the phases: the rewrite does not apply."""
    rng = np.random.default_rng(3)
    w = rng.standard_normal((8, 3, 3, 3)).astype(np.float32)
    nodes = [helper.make_node("DepthToSpace", ["phases"], ["up"], blocksize=2, mode="DCR"),
             helper.make_node("Conv", ["up", "w"], ["y"], kernel_shape=[3, 3], pads=[1, 1, 1, 1])]
    before = _model(nodes, [("phases", [1, 12, 4, 4])], [("y", [1, 8, 8, 8])], {"w": w})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()), passes=3)
    assert _ops(after) == ["DepthToSpace", "Conv"]


@pytest.mark.parametrize("s,shared", [(2, False), (2, True), (3, False)])
def test_depth_to_space_after_a_conv_becomes_a_grouped_conv_transpose(tmp_path, s, shared):
    """Conv → DepthToSpace(DCR) → the conv's output channels permuted to CRD order → grouped one-hot ConvTranspose:
    no DepthToSpace left, the same values (a move: each output is one input × 1), the same useful work; a weight
    the graph also reads elsewhere is permuted in the graph (Gather), so the file holds it once."""
    rng = np.random.default_rng(4)
    cout, cin, h, wd = 3, 5, 4, 6
    w = rng.standard_normal((s * s * cout, cin, 3, 3)).astype(np.float32)
    bias = rng.standard_normal(s * s * cout).astype(np.float32)
    nodes = [helper.make_node("Conv", ["x", "w", "bias"], ["phases"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
             helper.make_node("DepthToSpace", ["phases"], ["y"], blocksize=s, mode="DCR")]
    outputs = [("y", [1, cout, s * h, s * wd])]
    if shared:
        nodes.append(helper.make_node("Conv", ["x", "w"], ["y2"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]))
        outputs.append(("y2", [1, s * s * cout, h, wd]))
    before = _model(nodes, [("x", [1, cin, h, wd])], outputs, {"w": w, "bias": bias})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()))
    assert "DepthToSpace" not in _ops(after)
    shuffle = [n for n in after.graph.node if n.op_type == "ConvTranspose"]
    group = {a.name: helper.get_attribute_value(a) for a in shuffle[0].attribute}["group"]
    assert len(shuffle) == 1 and group == cout  # one group per output channel
    assert ("Gather" in _ops(after)) == shared
    assert sum(int(np.prod(i.dims)) == w.size for i in after.graph.initializer) == 1
    _same(tmp_path, before, after, {"x": rng.standard_normal((1, cin, h, wd)).astype(np.float32)}, tol=1e-6)


def test_depth_to_space_of_an_input_becomes_a_dense_one_hot_conv_transpose(tmp_path):
    """Without a conv to permute, DepthToSpace(DCR) → ConvTranspose with the dense one-hot weight: bit-exact."""
    rng = np.random.default_rng(5)
    nodes = [helper.make_node("DepthToSpace", ["x"], ["y"], blocksize=2, mode="DCR")]
    before = _model(nodes, [("x", [1, 12, 5, 7])], [("y", [1, 3, 10, 14])], {})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()))
    assert _ops(after) == ["ConvTranspose"]
    x = rng.standard_normal((1, 12, 5, 7)).astype(np.float32)
    np.testing.assert_array_equal(_run(after, {"x": x})[0], _run(before, {"x": x})[0])
    _same(tmp_path, before, after, {"x": x})
    dense = pixel_shuffle_weight(3, 2, grouped=False)
    assert dense.shape == (12, 3, 2, 2) and dense.sum() == 12 and np.count_nonzero(dense.reshape(12, -1), 1).max() == 1


@pytest.mark.parametrize("shared", [False, True])
def test_a_constant_channel_scale_before_a_conv_moves_into_its_weight(tmp_path, shared):
    """Conv(x · s, W) with s [1, C, 1, 1] constant (a frozen BatchNorm's backward) → Conv(x, W · s): no Mul on the
    activations any more, the same result and work; a weight the graph reads elsewhere is scaled in the graph."""
    rng = np.random.default_rng(6)
    c, h, wd = 4, 6, 7
    w = rng.standard_normal((5, c, 3, 3)).astype(np.float32)
    scale = rng.uniform(0.5, 2.0, (1, c, 1, 1)).astype(np.float32)
    nodes = [helper.make_node("Mul", ["x", "scale"], ["xs"]),
             helper.make_node("Conv", ["xs", "w"], ["y"], kernel_shape=[3, 3], pads=[1, 1, 1, 1])]
    outputs = [("y", [1, 5, h, wd])]
    if shared:
        nodes.append(helper.make_node("Conv", ["x", "w"], ["y2"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]))
        outputs.append(("y2", [1, 5, h, wd]))
    before = _model(nodes, [("x", [1, c, h, wd])], outputs, {"w": w, "scale": scale})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()))
    activation_muls = [n for n in after.graph.node if n.op_type == "Mul" and "x" in n.input]
    assert activation_muls == []
    assert ("Mul" in _ops(after)) == shared  # the shared weight's scaling, folded by onnxruntime at load
    _same(tmp_path, before, after, {"x": rng.standard_normal((1, c, h, wd)).astype(np.float32)})


def test_a_scale_that_is_not_per_channel_stays_before_the_conv():
    """A full-tensor (per-pixel) constant is not a channel scale: the Mul stays where it is."""
    rng = np.random.default_rng(7)
    nodes = [helper.make_node("Mul", ["x", "scale"], ["xs"]),
             helper.make_node("Conv", ["xs", "w"], ["y"], kernel_shape=[1, 1])]
    before = _model(nodes, [("x", [1, 2, 3, 3])], [("y", [1, 2, 3, 3])],
                    {"w": rng.standard_normal((2, 2, 1, 1)).astype(np.float32),
                     "scale": rng.standard_normal((1, 2, 3, 3)).astype(np.float32)})
    after = ort_friendly(onnx.ModelProto.FromString(before.SerializeToString()))
    assert _ops(after) == ["Mul", "Conv"]
