"""Reduced precision: what stays float in int8, and `export` refusing a graph whose accuracy change is too large."""
import json

import onnx
import pytest

from proxytta_edge.edge_runtime.bundle import load_bundle
from proxytta_edge.export.reduced_precision import full_resolution_nodes, is_phase_move, refusal
from tests.conftest import TINY_SIZE, TINY_STREAM


def test_refusal_rule():
    assert refusal("int8", 0.0199, 0.02) is None
    assert refusal("fp16", -0.05, 0.02) is None  # better than float32 is fine
    why = refusal("int8", 0.13, 0.02)
    assert "+13.00 %" in why and "2.00 %" in why and "predict_int8.onnx not written" in why
    assert "not measurable" in refusal("fp16", None, 0.02)


def test_full_resolution_nodes_are_the_head(tiny_bundle):
    """The nodes at the input resolution (the last upsampling, the output conv, the logit-space residual), and a
    conv that only a full-resolution DepthToSpace reads (the head on sub-pixel phases, ort_forms; in the shipped form
    the one-hot ConvTranspose of pass 4 does the move), nothing else."""
    proto = onnx.shape_inference.infer_shapes(onnx.load(str(tiny_bundle / "predict.onnx")))
    names = set(full_resolution_nodes(proto))
    shapes = {vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim]
              for vi in list(proto.graph.value_info) + list(proto.graph.output)}
    producer = {o: n.name for n in proto.graph.node for o in n.output}
    assert producer["depth"] in names
    convs = [n for n in proto.graph.node if n.op_type in ("Conv", "ConvTranspose")]
    head = [n for n in convs if n.name in names]
    assert head and len(head) < len(convs)
    readers = {}
    for n in proto.graph.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    for n in convs:
        full = shapes[n.output[0]][-2:] == list(TINY_SIZE)
        to_full = all(is_phase_move(r, proto.graph) and shapes[r.output[0]][-2:] == list(TINY_SIZE)
                      for r in readers[n.output[0]])
        assert (full or to_full) == (n.name in names), n.name
    moves = [n for n in proto.graph.node if n.name in names and is_phase_move(n, proto.graph)]
    assert [n.op_type for n in moves] == ["ConvTranspose"]  # the head's phases, moved to full resolution


def test_export_refuses_a_graph_over_the_threshold(tiny_model_dir, tmp_path, capsys):
    """A threshold no reduced-precision graph can meet (-100 %: it would have to halve the error): export prints
    the figures and the refusal, exits 1, and the bundle holds neither graph, only their figures."""
    from proxytta_edge.cli import main

    out = tmp_path / "b"
    h, w = TINY_SIZE
    code = main(["export", "--model", str(tiny_model_dir), "--height", str(h), "--width", str(w), "--out", str(out),
                 "--variant", "fast", "--fp16", "--int8", "--calib", TINY_STREAM, "--parity", TINY_STREAM,
                 "--max-accuracy-loss", "-100", "--quiet"])
    cap = capsys.readouterr()
    assert code == 1
    assert "threshold -100.00 %" in cap.out and "refused int8: MAE" in cap.err and "refused fp16: MAE" in cap.err
    b = load_bundle(out)
    assert not (out / "predict_int8.onnx").exists() and not (out / "predict_fp16.onnx").exists()
    assert "predict_int8" not in b.manifest["variants"]["fast"]["graphs"]
    rp = b.manifest["reduced_precision"]
    assert rp["int8"]["written"] is False and rp["int8"]["threshold"] == pytest.approx(-1.0)
    assert json.dumps(rp)  # figures kept for the record


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory):
    from proxytta_edge.export.model import save_model
    from tests.conftest import tiny_model

    out = tmp_path_factory.mktemp("model")
    save_model(*tiny_model(), out)
    return out
