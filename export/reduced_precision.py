"""fp16 and int8 variants of the fast predict graph, and their accuracy against ground truth.

Both start from a predict graph of a copy of the model whose Conv/ConvTranspose + BatchNorm pairs are folded
in torch (exact up to rounding, portable ONNX): the int8 quantiser then sees plain convolutions, and the fp16
graph carries no BatchNormalization to run in half precision. fp16: onnxconverter-common with float32 inputs and
outputs kept. int8: onnxruntime static QDQ quantisation (per-channel int8 weights, uint8 activations) calibrated on
encode outputs of real frames; see `to_int8` for what stays float and why."""
from __future__ import annotations

import copy
import logging
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from proxytta_edge.edge_runtime.bundle import feeds_for
from proxytta_edge.edge_runtime.metrics import depth_metrics, mean_metrics

from .model import EdgeDC


def to_fp16(proto: Any) -> Any:
    from onnxconverter_common import float16

    with warnings.catch_warnings():  # it warns once per weight below fp16's smallest normal (clamped, harmless)
        warnings.simplefilter("ignore")
        return float16.convert_float_to_float16(proto, keep_io_types=True)


class _Feeds:
    """onnxruntime's CalibrationDataReader protocol over a list of input dicts."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self._it = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:  # some onnxruntime versions call it between calibration passes
        pass


INT8_METHODS = ("minmax", "entropy", "percentile")


def is_phase_move(node: Any, graph: Any) -> bool:
    """A DepthToSpace, or a ConvTranspose with a one-hot weight (ort_forms' form of it): values moved, not mixed."""
    from onnx import numpy_helper

    from proxytta_edge.edge_runtime.bench.flops import is_pixel_shuffle

    if node.op_type == "DepthToSpace":
        return True
    if node.op_type != "ConvTranspose":
        return False
    w = next((i for i in graph.initializer if i.name == node.input[1]), None)
    return w is not None and is_pixel_shuffle(numpy_helper.to_array(w))


def full_resolution_nodes(proto: Any) -> list[str]:
    """Names of the nodes that produce a tensor at the graph's full input resolution (the output head: the last
    upsampling, the 1-channel output conv, the logit-space residual on the prior) and everything after them. These
    set the output directly: a uint8 step there is a depth step (z_in's prior in 1/255 of 10 m is 39 mm)."""
    import onnx

    model = onnx.shape_inference.infer_shapes(proto)
    g = model.graph
    shapes = {vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim]
              for vi in list(g.input) + list(g.value_info) + list(g.output)}
    full = max((s[-2:] for s in shapes.values() if len(s) == 4), key=lambda hw: hw[0] * hw[1])
    at_full = {n.name for n in g.node if any(shapes.get(o, [])[-2:] == full for o in n.output)}
    # a head that ort_forms moved onto sub-pixel phases (a conv whose output only a full-resolution
    # DepthToSpace reads, or the one-hot ConvTranspose that pass 4 writes for it) is still the head
    readers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    moves = {n.name for n in g.node if is_phase_move(n, g)}
    phases = {n.name for n in g.node for o in n.output
              if readers.get(o) and all(r.name in moves and r.name in at_full for r in readers[o])}
    return [n.name for n in g.node if n.name in at_full | phases]


def to_int8(proto: Any, feeds: list[dict[str, np.ndarray]], method: str = "percentile", keep_head: bool = True,
            op_types: tuple[str, ...] | None = ("Conv", "ConvTranspose"), percentile: float = 99.999,
            weight_type: str = "int8", reduce_range: bool = False) -> Any:
    """Static QDQ quantisation of a float predict graph, calibrated on `feeds` (its inputs on real frames).

    Per-channel int8 weights, uint8 activations. `method`: the activation-range calibration (min/max, entropy, or a
    percentile of |x|). `keep_head`: the full-resolution layers stay float (`full_resolution_nodes`). `op_types`:
    which ops get quantised (None: onnxruntime's default set, element-wise ops included). `weight_type` "uint8"
    (U8U8) avoids the u8s8 saturation of x86 CPUs without VNNI, as `reduce_range` (7-bit weights) does."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    if method not in INT8_METHODS:
        raise ValueError(f"int8 calibration method '{method}' unknown (choose {', '.join(INT8_METHODS)})")
    calib = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
             "percentile": CalibrationMethod.Percentile}[method]
    extra = {"CalibPercentile": percentile} if method == "percentile" else {}
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # quantize_static logs a pre-processing advice on the root logger
    try:
        with tempfile.TemporaryDirectory(prefix="proxytta-int8-") as tmp:
            src, dst = Path(tmp) / "predict.onnx", Path(tmp) / "predict_int8.onnx"
            onnx.save_model(proto, str(src))
            quantize_static(str(src), str(dst), _Feeds(feeds), quant_format=QuantFormat.QDQ, per_channel=True,
                            reduce_range=reduce_range,
                            weight_type=QuantType.QUInt8 if weight_type == "uint8" else QuantType.QInt8,
                            activation_type=QuantType.QUInt8, calibrate_method=calib,
                            op_types_to_quantize=list(op_types) if op_types else None,
                            nodes_to_exclude=full_resolution_nodes(proto) if keep_head else None,
                            extra_options=extra)
            return onnx.load_model(str(dst))
    finally:
        root.setLevel(level)


DEFAULT_MAX_REL_CHANGE = 0.02  # a reduced-precision graph is written only within +2 % MAE of float32


def refusal(kind: str, rel_change: float | None, limit: float) -> str | None:
    """Why a reduced-precision graph must not be written (None: it may). Its MAE change against float32 on the
    ground truth of the parity frames must be measured and at most `limit` (a relative change; better is fine)."""
    if rel_change is None:
        return f"{kind}: accuracy not measurable (no ground truth in the parity frames): not written"
    if rel_change > limit:
        return (f"{kind}: MAE {100 * rel_change:+.2f} % against float32 exceeds the {100 * limit:.2f} % threshold "
                f"(--max-accuracy-loss): predict_{kind}.onnx not written")
    return None


def predict_mae_mm(session: Any, feeds: Iterable[dict[str, np.ndarray]], gts: Iterable[np.ndarray | None],
                   profile: dict[str, Any]) -> float | None:
    """Mean per-frame MAE (mm) of a predict session on frames with ground truth; None when none has any."""
    rows = []
    for feed, gt in zip(feeds, gts):
        if gt is None:
            continue
        depth = session.run(["depth"], feeds_for(session, feed))[0]
        rows.append(depth_metrics(depth[0, 0], gt, profile["eval_min"], profile["eval_max"], profile["bottom_crop"]))
    if not any(r is not None for r in rows):
        return None
    return float(mean_metrics(rows)["mae_mm"])


def adapter_outputs(model: EdgeDC, image_features: Iterable[np.ndarray]) -> list[np.ndarray]:
    """The source adaptation layer on encode outputs (what the device's torch layer feeds predict)."""
    m = copy.deepcopy(model).eval()
    with torch.no_grad():
        return [m.adapt(torch.from_numpy(f)).numpy() for f in image_features]
