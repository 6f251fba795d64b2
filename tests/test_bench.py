"""`proxytta bench` (a short smoke run on the tiny bundle) and the FLOP counter against hand-computed graphs."""
import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from proxytta_edge.edge_runtime.bench.flops import graph_macs
from proxytta_edge.edge_runtime.engine import STAGES
from proxytta_edge.export.model import save_model
from proxytta_edge.cli import main
from tests.conftest import TINY_STREAM, tiny_model


def _save(tmp_path, nodes, inputs, outputs, inits, name="g.onnx"):
    vi = lambda n, s: helper.make_tensor_value_info(n, TensorProto.FLOAT, s)  # noqa: E731
    graph = helper.make_graph(nodes, "g", [vi(*i) for i in inputs], [vi(*o) for o in outputs],
                              [numpy_helper.from_array(v, k) for k, v in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(model, full_check=True)
    path = tmp_path / name
    onnx.save(model, str(path))
    return path


def test_flop_counter_against_a_hand_computed_graph(tmp_path):
    rng = np.random.default_rng(0)
    w_conv = rng.standard_normal((4, 3, 3, 3)).astype(np.float32)  # Cout 4, Cin 3, 3×3, stride 2
    w_up = rng.standard_normal((4, 2, 4, 4)).astype(np.float32)  # ConvTranspose Cin 4 → Cout 2, 4×4, stride 2
    w_up[0, 0] = 0.0  # 16 zero entries: no work
    b_mm = rng.standard_normal((6, 5)).astype(np.float32)
    b_gemm = rng.standard_normal((7, 5)).astype(np.float32)  # used transposed
    nodes = [helper.make_node("Conv", ["x", "w_conv"], ["c"], kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[2, 2]),
             helper.make_node("ConvTranspose", ["c", "w_up"], ["u"], kernel_shape=[4, 4], pads=[1, 1, 1, 1],
                              strides=[2, 2]),
             helper.make_node("MatMul", ["m", "b_mm"], ["mm"]),
             helper.make_node("Gemm", ["q", "b_gemm"], ["gm"], transB=1)]
    path = _save(tmp_path, nodes, [("x", [1, 3, 8, 10]), ("m", [2, 3, 6]), ("q", [6, 5])],
                 [("u", [1, 2, 8, 10]), ("mm", [2, 3, 5]), ("gm", [6, 7])],
                 {"w_conv": w_conv, "w_up": w_up, "b_mm": b_mm, "b_gemm": b_gemm})
    conv = (4 * 5) * 4 * 3 * 9  # output positions 4×5 × Cout × Cin × k²
    up = (4 * 5) * (4 * 2 * 16 - 16)  # input positions × non-zero weight entries
    mm = 2 * 3 * 6 * 5  # batch 2 × m 3 × k 6 × n 5
    gemm = 6 * 5 * 7
    assert graph_macs(path) == conv + up + mm + gemm


def test_flop_counter_counts_the_subpixel_rewrite_as_the_transposed_conv(tmp_path):
    """proxytta_edge.export.ort_forms.ort_friendly turns a ConvTranspose into a Conv over sub-pixel phases (zero taps, weight
    rearranged in the graph when shared): the useful work, and the result, stay the same."""
    import onnxruntime as ort

    from proxytta_edge.export.ort_forms import ort_friendly

    rng = np.random.default_rng(1)
    w = rng.standard_normal((6, 3, 3, 3)).astype(np.float32)  # a stride-2 conv's input gradient: k3 s2 p1 op1
    nodes = [helper.make_node("ConvTranspose", ["g", "w"], ["dx"], kernel_shape=[3, 3], pads=[1, 1, 1, 1],
                              strides=[2, 2], output_padding=[1, 1]),
             helper.make_node("Conv", ["x", "w"], ["y"], kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[2, 2])]
    path = _save(tmp_path, nodes, [("g", [1, 6, 5, 7]), ("x", [1, 3, 10, 14])], [("dx", [1, 3, 10, 14]),
                                                                                    ("y", [1, 6, 5, 7])], {"w": w})
    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)), strict_mode=True)
    rewritten = ort_friendly(model, passes=3)
    assert [n.op_type for n in rewritten.graph.node].count("ConvTranspose") == 0
    assert "DepthToSpace" in [n.op_type for n in rewritten.graph.node]
    # pass 4 moves the phases with a one-hot ConvTranspose: a data move, no MAC work counted
    moved = tmp_path / "moved.onnx"
    onnx.save(ort_friendly(onnx.ModelProto.FromString(model.SerializeToString())), str(moved))
    assert [n.op_type for n in onnx.load(str(moved)).graph.node].count("ConvTranspose") == 1
    assert graph_macs(moved) == graph_macs(path)
    assert sum(i.name == "w" for i in rewritten.graph.initializer) == 1  # shared: rearranged in the graph
    new_path = tmp_path / "rewritten.onnx"
    onnx.save(rewritten, str(new_path))
    assert graph_macs(new_path) == graph_macs(path) == 2 * (5 * 7) * w.size
    feeds = {"g": rng.standard_normal((1, 6, 5, 7)).astype(np.float32),
             "x": rng.standard_normal((1, 3, 10, 14)).astype(np.float32)}
    a = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)
    b = ort.InferenceSession(str(new_path), providers=["CPUExecutionProvider"]).run(None, feeds)
    for x, y in zip(a, b):
        np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    save_model(*tiny_model(), out)
    return out


def test_bench_command_smoke(tiny_bundle, tiny_model_dir, capsys):
    """10 frames (1 warm-up) so the monitored runtime meets its probe frames (the first at MonitorConfig.first); no
    settle gap."""
    assert main(["bench", "--bundle", str(tiny_bundle), "--model", str(tiny_model_dir), "--data", TINY_STREAM,
                 "--frames", "9", "--warmup", "1", "--threads", "1", "--worker-frames", "2", "--compiled",
                 "--compile-backend", "eager", "--settle-s", "0", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    result = json.loads(out[-1])
    text = "\n".join(out[:-1])
    assert "speed-up" in text and "peak RSS" in text and "% of peak" in text
    for key in ("reference_ms", "runtime_ms", "speedup", "peak_rss_mb", "startup_ms", "peak_gflops",
                "adapt_step_share_of_peak", "mae_rel_diff", "methods", "runtime_only", "compiled_reference_ms",
                "speedup_compiled", "frame_share_of_peak", "compile_s", "proxy_target_ms", "reference_ms_mean",
                "runtime_ms_mean", "monitor", "parity"):
        assert key in result, key
    assert "compiled ms" in text and "compilation" in text and "proxy target" in text
    assert result["speedup_compiled"] == pytest.approx(result["compiled_reference_ms"] / result["runtime_ms"])
    assert 0 < result["frame_share_of_peak"] < 1 and result["compile_s"] > 0 and result["proxy_target_ms"] > 0
    assert set(result["methods"]) == {"none/adapt-then-predict", "proxytta-fast/adapt-then-predict",
                                      "proxytta-fast/low-latency", "proxytta/adapt-then-predict",
                                      "proxytta/low-latency"}
    assert result["speedup"] == pytest.approx(result["reference_ms"] / result["runtime_ms"])
    assert result["reference_ms"] > 0 and result["runtime_ms"] > 0
    assert 20 < result["peak_rss_mb"] < 2000 and result["startup_ms"] > 0 and result["peak_gflops"] > 0.1
    # sampled before and after the timed rows, the best kept (one short sample can catch a slow moment)
    assert len(result["peak_gflops_samples"]) == 2 and result["peak_gflops"] == max(result["peak_gflops_samples"])
    fast = result["methods"]["proxytta-fast/adapt-then-predict"]
    # mean beside median, over the same 9 timed frames
    for side in ("reference", "compiled", "runtime"):
        t = fast[side]["total_ms"]
        assert t["mean"] > 0 and t["median"] > 0 and t["p95"] >= t["median"]
    assert result["runtime_ms_mean"] == fast["runtime"]["total_ms"]["mean"] and "median / mean / p95" in text
    # the like-for-like runtime runs with the monitor off: no monitor stage; the monitored runtime is timed beside it
    # and met its probe frame, whose stage is reported apart
    assert fast["runtime"]["stages_ms"]["monitor"] == 0.0
    mon = result["monitor"]
    assert mon is fast["monitor"] or mon == fast["monitor"]
    from proxytta_edge.edge_runtime.monitor import AccuracyMonitor, MonitorConfig

    probes = sum(AccuracyMonitor(MonitorConfig()).is_probe(k) for k in range(10))  # the warm-up frame and 9 timed
    assert probes >= 1 and mon["probes"] == probes and mon["probe_stage_ms_mean"] > 0 and mon["frame_ms"]["mean"] > 0
    assert mon["cost_ms_per_frame"] == pytest.approx(mon["frame_ms"]["mean"] - fast["runtime"]["total_ms"]["mean"])
    assert "accuracy monitor" in text and "probe frame" in text
    assert "monitor" not in result["methods"]["none/adapt-then-predict"]  # nothing to monitor without adaptation
    # parity at a learning rate that moves the weights: the adapted tensors agree, not only the MAE
    par = result["parity"]
    assert par["method"] == "proxytta-fast" and par["lr"] == 1e-2 and par["frames"] == 3
    assert par["tensors_moved"] >= 2 and par["max_move"] > 1e-4  # the layer's weight and bias moved visibly
    assert par["max_diff_share_of_move"] < 0.05 and par["worst_tensor"].startswith("adapter.")
    assert par["mae_rel_diff"] < 0.01 and "parity at lr 0.01" in text
    # and paired: the adapt step graph beside a peak sample, round by round (the headline row only)
    paired = result["adapt_step_paired"]
    assert paired["rounds"] == 15 and 0 < paired["share_min"] <= paired["share_max"] and paired["share"] > 0
    assert paired["share"] == pytest.approx(fast["gflop"]["adapt_step_gflop"] / (paired["graph_ms_median"] / 1000)
                                            / paired["peak_gflops_median"])
    assert paired["graph_ms_median"] > 0 and paired["peak_gflops_median"] > 0.1 and "paired" in text
    assert set(fast["runtime"]["stages_ms"]) == set(STAGES)  # every stage of the engine, proxy target included
    assert fast["runtime"]["stages_ms"]["adapt_step"] > 0 and fast["gflop_per_frame"] > 0
    # the same frames give the same accuracy on every side (the compiled reference runs the same loop: its
    # warm-up frame is undone, so it adapts on exactly the frames the others see)
    assert all(e["mae_rel_diff"] is not None and e["mae_rel_diff"] < 0.01 for e in result["methods"].values())
    assert all(e["compiled_mae_rel_diff"] < 1e-4 for e in result["methods"].values())
    # the runtime-only worker never loaded the exporter, torch.onnx or sympy (what torch.optim / autograd pull in)
    for w in result["runtime_only"].values():
        assert not w["export_imported"] and not w["torch_onnx_imported"] and not w["sympy_imported"]


def test_bench_and_replay_find_the_bundles_source_model_by_its_weights(tiny_bundle, tmp_path):
    """Without --model: the model folder whose weights the manifest names (one function for bench and replay),
    in the bundle's checkout (BUNDLE/../../models) before the shipped default."""
    import shutil
    from pathlib import Path

    from proxytta_edge.defaults import DEFAULT_MODEL, REPO, source_model
    from proxytta_edge.edge_runtime.bundle import load_bundle

    assert source_model(load_bundle(REPO / "bundles" / "mobilenet-dc")) == REPO / "models" / "mobilenet-dc"
    assert source_model(load_bundle(REPO / "bundles" / "default")) == REPO / "models" / "default"
    shutil.copytree(tiny_bundle, tmp_path / "bundles" / "tiny")
    save_model(*tiny_model(seed=1), tmp_path / "models" / "other")  # other weights: not it
    shutil.copytree(tiny_bundle.parent / "model", tmp_path / "models" / "exported-from")
    bundle = load_bundle(tmp_path / "bundles" / "tiny")
    assert source_model(bundle) == tmp_path / "models" / "exported-from"
    assert source_model(bundle, "given/by/--model") == Path("given/by/--model")
    shutil.rmtree(tmp_path / "models" / "exported-from")
    assert source_model(bundle) == DEFAULT_MODEL  # nothing matches: the default, whose mismatch bench names


def test_new_user_mistakes_are_one_line_that_says_what_fits(tiny_bundle, capsys):
    """An unknown method names every method replay takes (the no-network fills included); a size that is not a
    multiple of 16 says the rule and a size that fits, for export and bench alike."""
    assert main(["replay", "--bundle", str(tiny_bundle), "--methods", "none,nearset", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown method 'nearset'" in err and err.endswith("lz-lsm, proxytta-fast, proxytta, "
                                                                                    "nearest, linear)"), err
    assert main(["bench", "--bundle", str(tiny_bundle), "--size", "100x130"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "must both be positive multiples of 16" in err and "e.g. 96x128" in err, err
    assert main(["export", "--model", str(tiny_bundle.parent / "model"), "--height", "50", "--width", "64", "--out",
                 str(tiny_bundle.parent / "never"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "height 50 and width 64 must both be positive multiples of 16" in err and "e.g. 48x64" in err, err


def test_bench_compiles_the_torch_reference_only_when_asked():
    """The compiled reference's compilation takes minutes on a small CPU: `bench` leaves it out unless --compiled."""
    from proxytta_edge.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["bench"]).compiled is False
    assert parse(["bench", "--compiled"]).compiled is True and parse(["bench", "--no-compiled"]).compiled is False
