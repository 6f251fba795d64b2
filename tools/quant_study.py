"""Reduced-precision predict graphs of a model, side by side: accuracy change on real target frames and speed.

    python tools/quant_study.py [--model models/default] [--bundle bundles/default] [--configs all|NAME,...]
        [--calib URI] [--threads 2] [--runs 10] [--json]

The float graph is what `proxytta export` quantises (BatchNorms folded in torch). Calibration frames default to
7-Scenes redkitchen (real Kinect frames of the target kind, part of the source-domain data; never the target
streams); accuracy is the MAE change against the float32 graph on TUM fr1/desk, TUM fr1/rpy (every 7th frame) and
NYU v2, with the source adaptation layer (no adaptation). Speed: each graph alternated with float32, median ms."""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
EVAL = {"tum_fr1_desk": f"tum:{REAL}/tum_fr1_desk", "tum_fr1_rpy": f"tum:{REAL}/tum_fr1_rpy_late?frames=0:147:7",
        "nyu_v2": f"nyu:{REAL}/nyu_v2/metric3d_nyu_demo"}
CALIB = f"7scenes:{REAL}/sevenscenes_redkitchen?frames=0:500:25"

CONFIGS = {  # name: to_int8 keyword arguments ("fp16": the fp16 graph)
    "int8-minmax-all": dict(method="minmax", keep_head=False, op_types=None),  # the exporter's former settings
    "int8-minmax": dict(method="minmax", keep_head=False),
    "int8-minmax-head": dict(method="minmax", keep_head=True),
    "int8-entropy-head": dict(method="entropy", keep_head=True),
    "int8-pct-head": dict(method="percentile", keep_head=True),
    "int8-pct-head-u8u8": dict(method="percentile", keep_head=True, weight_type="uint8"),
    "int8-pct-head-rr": dict(method="percentile", keep_head=True, reduce_range=True),
    "int8-pct-head-allops": dict(method="percentile", keep_head=True, op_types=None),
    "fp16": None,
}


def feeds_of(bundle, model, uri: str) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray | None]]:
    from proxytta_edge.adapters import open_source
    from proxytta_edge.edge_runtime.bundle import FEATURES, rgb_to_input, sparse_to_input
    from proxytta_edge.export.reduced_precision import adapter_outputs

    enc = bundle.session(bundle.graph("encode", "fast"))
    names = [o.name for o in enc.get_outputs()]
    feeds, gts = [], []
    with open_source(uri, size=f"{bundle.height}x{bundle.width}") as src:
        for i in range(len(src)):
            f = src[i]
            e = dict(zip(names, enc.run(None, {"rgb": rgb_to_input(f.rgb), "sparse": sparse_to_input(f.sparse)})))
            a = adapter_outputs(model, [e["image_feature"]])[0]
            feeds.append({"adapted_feature": a, **{k: e[k] for k in FEATURES}})
            gts.append(f.gt)
    return feeds, gts


def main(argv: list[str] | None = None) -> int:
    import onnx
    import onnxruntime as ort
    import torch

    from proxytta_edge.edge_runtime.bundle import load_bundle
    from proxytta_edge.export.model import load_model
    from proxytta_edge.export.onnx_export import export_graph, predict_spec
    from proxytta_edge.export.reduced_precision import predict_mae_mm, to_fp16, to_int8

    p = argparse.ArgumentParser(prog="python tools/quant_study.py")
    p.add_argument("--model", default="models/default")
    p.add_argument("--bundle", default="bundles/default")
    p.add_argument("--configs", default="all")
    p.add_argument("--calib", default=CALIB)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.model)
    bundle = load_bundle(args.bundle)
    profile = model.profile.to_dict()
    calib, _ = feeds_of(bundle, model, args.calib)
    evals = {k: feeds_of(bundle, model, uri) for k, uri in EVAL.items()}
    pool = {k: torch.from_numpy(v) for k, v in calib[0].items()}
    folded = export_graph(predict_spec(model, "fast", pool))

    def session(proto):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = args.threads, 1
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.log_severity_level = 3
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "g.onnx"
            onnx.save_model(proto, str(path))
            return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])

    fp32 = session(folded)
    base = {k: predict_mae_mm(fp32, f, g, profile) for k, (f, g) in evals.items()}
    wanted = list(CONFIGS) if args.configs == "all" else args.configs.split(",")
    rows = {}
    for name in wanted:
        t = time.perf_counter()
        proto = to_fp16(folded) if CONFIGS[name] is None else to_int8(folded, calib, **CONFIGS[name])
        build_s = time.perf_counter() - t
        sess = session(proto)
        mae = {k: predict_mae_mm(sess, f, g, profile) for k, (f, g) in evals.items()}
        rel = {k: (mae[k] - base[k]) / base[k] for k in mae}
        feed = evals["tum_fr1_desk"][0][0]
        times: dict[str, list[float]] = {"fp32": [], name: []}
        for k in range(args.runs):
            for tag, s in ([("fp32", fp32), (name, sess)] if k % 2 == 0 else [(name, sess), ("fp32", fp32)]):
                t = time.perf_counter()
                s.run(None, feed)
                times[tag].append((time.perf_counter() - t) * 1000)
        speed = statistics.median(times["fp32"]) / statistics.median(times[name])
        rows[name] = {"mae_mm": mae, "rel_change": rel, "speedup_vs_fp32": speed, "build_s": build_s,
                      "ms": statistics.median(times[name]), "fp32_ms": statistics.median(times["fp32"])}
        print(f"{name:<22} " + "  ".join(f"{k} {mae[k]:.1f} ({100 * rel[k]:+.2f} %)" for k in mae)
              + f"  speed ×{speed:.2f} vs fp32", flush=True)
    print("fp32:                  " + "  ".join(f"{k} {v:.1f}" for k, v in base.items()))
    if args.json:
        print(json.dumps({"fp32_mae_mm": base, "configs": rows, "calib": args.calib}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
