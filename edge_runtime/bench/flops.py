"""The work per frame, counted from the ONNX graphs (conv and matmul FLOPs), the machine's measured float32 matmul
peak, a graph's share of it paired with peak samples, and the inputs a graph gets in the engine."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

# ops that only move, reinterpret or scale a weight on its way to a Conv (`export.ort_forms.ort_friendly` writes
# them; a per-channel scale keeps its non-zero entries)
_LAYOUT_OPS = ("Reshape", "Transpose", "Gather", "Pad", "Identity", "Cast", "DequantizeLinear", "Mul")


def graph_macs(path: str | Path) -> int:
    """Useful multiply-accumulates of Conv, ConvTranspose, MatMul and Gemm nodes, from inferred static shapes.

    A convolution counts its positions × the weight's non-zero entries: for plain weights that is the dense count
    (out H·W × Cout·Cin/g·k² for Conv, in H·W × Cin·Cout/g·k² for ConvTranspose), while the sub-pixel form
    of a transposed conv (zero taps, weight rearranged by layout ops) counts the same work as the ConvTranspose
    it replaces. MatMul/Gemm count m·k·n, broadcast batch included."""
    import onnx
    from onnx import numpy_helper, shape_inference

    model = shape_inference.infer_shapes(onnx.load(str(path)))
    g = model.graph
    shapes: dict[str, list[int]] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        shapes[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    inits = {i.name: i for i in g.initializer}
    for name, init in inits.items():
        shapes[name] = list(init.dims)
    producer = {o: n for n in g.node for o in n.output}

    def weight_nonzeros(name: str) -> int | None:
        seen = 0
        while name not in inits and name in producer and producer[name].op_type in _LAYOUT_OPS and seen < 16:
            name, seen = producer[name].input[0], seen + 1
        if name not in inits:
            return None
        return int(np.count_nonzero(numpy_helper.to_array(inits[name])))

    def moves_only(node: Any) -> bool:
        w = inits.get(node.input[1])
        return w is not None and is_pixel_shuffle(numpy_helper.to_array(w))

    total = 0
    for node in g.node:
        if node.op_type in ("Conv", "ConvTranspose"):
            w = shapes.get(node.input[1])
            x = shapes.get(node.input[0])
            y = shapes.get(node.output[0])
            positions = x if node.op_type == "ConvTranspose" else y  # where each weight entry is applied
            if not (w and positions and len(positions) >= 3) or 0 in w or 0 in positions:
                continue
            if node.op_type == "Conv" and w[1:] == [1, 1, 1] and _attr(node, "group") == w[0]:
                continue  # a depthwise 1×1 conv is a per-channel scale (ort_forms' ReLU masks), not MAC work
            if moves_only(node):
                continue  # a one-hot weight (ort_forms' DepthToSpace as a ConvTranspose): a data move
            n_pos = positions[0] * int(np.prod(positions[2:]))
            nnz = weight_nonzeros(node.input[1])
            if nnz is None:  # a weight computed at run time: the dense count
                nnz = int(np.prod(w))
            # Conv weight [Cout, Cin/g, k…]: every entry meets each output position once; ConvTranspose weight
            # [Cin, Cout/g, k…]: each input position once (groups are already in the weight's shape)
            total += n_pos * nnz
        elif node.op_type in ("MatMul", "Gemm"):
            a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
            if not a or not b or 0 in a or 0 in b:
                continue
            ta, tb = node.op_type == "Gemm" and _attr(node, "transA"), node.op_type == "Gemm" and _attr(node, "transB")
            if node.op_type == "Gemm":
                m, k = (a[1], a[0]) if ta else (a[0], a[1])
                n = b[0] if tb else b[1]
                total += m * k * n
            else:
                batch = np.broadcast_shapes(tuple(a[:-2]), tuple(b[:-2])) if len(a) > 2 or len(b) > 2 else ()
                m = a[-2] if len(a) > 1 else 1
                n = b[-1] if len(b) > 1 else 1
                total += int(np.prod(batch)) * m * a[-1] * n
    return total


def is_pixel_shuffle(w: np.ndarray) -> bool:
    """A Conv / ConvTranspose weight that only moves values (each row of axis 0: a single 1, else zeros)."""
    flat = w.reshape(w.shape[0], -1)
    return bool(np.all((flat == 0) | (flat == 1)) and np.all(np.count_nonzero(flat, axis=1) == 1))


def _attr(node: Any, name: str) -> int:
    return next((a.i for a in node.attribute if a.name == name), 0)


def frame_flops(bundle: Any, variant: str, inner_iter: int, uses_proxy: bool, adapts: bool,
                predict_role: str = "predict", predicts: bool = True) -> dict[str, float]:
    """GFLOPs (2 × MACs) of one frame's graphs: encode + inner × (proxy target + adapt_step) + predict (the engine
    recomputes the proxy target every inner step: the layer it goes through changes between steps).
    `predicts`: whether the frame runs the predict graph (not in low-latency mode after a successful step)."""
    graphs = bundle.manifest["variants"][variant]["graphs"]
    per = {role: 2.0 * graph_macs(bundle.path / graphs[role]) / 1e9
           for role in ("encode", "proxy_target", "adapt_step", predict_role) if role in graphs}
    per["predict"] = per.pop(predict_role)
    total = per["encode"] + (per["predict"] if predicts or not adapts else 0.0)
    if adapts:
        total += inner_iter * (per["adapt_step"] + (per["proxy_target"] if uses_proxy else 0.0))
    return {**{f"{k}_gflop": v for k, v in per.items()}, "frame_gflop": total}


def matmul_peak_gflops(threads: int | None, n: int = 2048, repeats: int = 7) -> float:
    """The machine's float32 matmul throughput with the given threads: the best of `repeats` (a peak)."""
    import torch

    prev = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        a, b = torch.rand(n, n), torch.rand(n, n)
        a @ b
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - t)
    finally:
        torch.set_num_threads(prev)
    return 2 * n**3 / best / 1e9


def graph_feeds(bundle: Any, variant: str, role: str, rgb: np.ndarray, sparse: np.ndarray) -> dict[str, np.ndarray]:
    """The inputs `role` gets in the engine on this frame, with the source adaptation layer and BN affine."""
    import torch

    from ..bundle import feeds_for, rgb_to_input, sparse_to_input
    from ..layer import make_adaptation_layer

    m = bundle.manifest
    graphs = m["variants"][variant]["graphs"]
    enc_sess = bundle.session(graphs["encode"])
    enc = dict(zip([o.name for o in enc_sess.get_outputs()],
                   enc_sess.run(None, {"rgb": rgb_to_input(rgb), "sparse": sparse_to_input(sparse)})))
    state = bundle.adapter_state()
    layer = make_adaptation_layer(m["adapter"]["kind"], m["adapter"]["channels"]).eval()
    layer.load_state_dict({k[len("adapter."):]: torch.from_numpy(v.copy()) for k, v in state.items()
                           if k.startswith("adapter.")})
    with torch.no_grad():
        a = layer(torch.from_numpy(enc["image_feature"])).numpy()
        a_null = layer(torch.from_numpy(np.ascontiguousarray(bundle.null_feature))).numpy()
    features = {k: v for k, v in enc.items() if k != "image_feature"}  # hoisted tensors too
    pool = {"adapted_feature": a, "adapted_null_feature": a_null, **features,
            "rgb": rgb_to_input(rgb), "sparse": sparse_to_input(sparse),
            "w_z": np.array(1.0, np.float32), "w_sm": np.array(0.8, np.float32),
            "w_proxy": np.array(0.4, np.float32), "proxy_cutoff": np.array(0.0, np.float32)}
    pool.update({k: v for k, v in state.items() if k.startswith("bn.")})  # full: BN affine, statistics, alpha
    if role == "adapt_step":
        pt = bundle.session(graphs["proxy_target"])
        pool["p_t"] = pt.run(None, feeds_for(pt, pool))[0]
    return feeds_for(bundle.session(graphs[role]), pool)


def paired_share_of_peak(session: Any, feeds: dict[str, np.ndarray], gflop: float, threads: int,
                         rounds: int = 15, runs: int = 3, settle_s: float = 0.1) -> dict[str, float]:
    """A graph's achieved GFLOP/s as a share of the matmul peak measured right beside it: each round takes a peak
    sample (best of 3 matmuls) and the graph's best of `runs`, in turn, with a settle gap between them (neither
    starts while the other's threads still spin); the share is that of the two medians, with the rounds' range.
    On a machine whose peak moves by 2× within minutes (a shared VM) a ratio of neighbours is the figure; one peak
    taken minutes away from the graph is not."""
    shares, graph_ms, peaks = [], [], []
    session.run(None, feeds)  # warm
    for _ in range(rounds):
        peaks.append(matmul_peak_gflops(threads, repeats=3))
        time.sleep(settle_s)
        best = float("inf")
        for _ in range(runs):
            t = time.perf_counter()
            session.run(None, feeds)
            best = min(best, time.perf_counter() - t)
        time.sleep(settle_s)
        graph_ms.append(1000.0 * best)
        shares.append(gflop / best / peaks[-1])
    # the share of the medians (the median of the rounds' ratios moved more between runs: 43–55 %)
    share = gflop / (np.median(graph_ms) / 1000.0) / np.median(peaks)
    return {"share": float(share), "share_min": float(min(shares)), "share_max": float(max(shares)),
            "graph_ms_median": float(np.median(graph_ms)), "peak_gflops_median": float(np.median(peaks)),
            "rounds": rounds}
