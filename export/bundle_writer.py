"""`export_bundle`: the whole bundle folder of docs/BUNDLE.md from a model, its proxy heads and an input size.

Steps: read the parity frames; evaluate every graph's function in torch on them (the reference the files are
checked against); trace and export the graphs; write graphs (with metadata_props), null feature, adapter
state and parity data into a staging folder; optionally the fp16/int8 predict graphs with their measured
accuracy; the manifest with every file's sha256; then the checks of `proxytta verify`, run on the staged
bundle, give the parity figures of the manifest. The staging folder replaces the output folder last, so an
interrupted export never leaves a half bundle under the real name, and only if the checks passed: a bundle that
failed them is kept beside it as OUT.failed (`--force` puts it in place all the same)."""
from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from proxytta_edge.adapters.atomic import atomic_path, atomic_write_text
from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.bundle import (ADAPTER_FILE, BN_PREFIX, ENCODE_OUTPUTS, MANIFEST, NULL_FEATURE_FILE,
                                               PARITY_FILE, SCHEMA, VARIANTS, check_input_size, graph_file,
                                               load_bundle, ort_session, role_of, sha256_file)
from proxytta_edge.edge_runtime.methods import method_table

from .hoist import hoist_into_encode, hoist_reusing
from .model import EdgeDC, count_parameters, to_tensors
from .onnx_export import (GraphSpec, adapt_step_spec, bn_param_names, bn_stat_values, bn_values, encode_spec,
                          export_graph, null_feature, predict_spec, proxy_target_spec, run_spec, variant_model)
from .ort_forms import INT8_ORT_PASSES, ort_friendly
from .proxy import ProxyHeads
from .reduced_precision import (DEFAULT_MAX_REL_CHANGE, adapter_outputs, predict_mae_mm, refusal,
                                to_fp16, to_int8)
from .shipped_paths import portable_uri

PARITY_FORMAT = "proxytta-parity/1"
PARITY_FRAMES_STORED = 2  # frames kept in parity.safetensors (all parity frames count for reduced precision)
SAMPLE = 4096  # elements kept of large reference tensors that verify only compares (encode outputs, p_t)
PARITY_CUTOFF = 0.0  # parity runs the proxy term ungated, so its gradient path is always checked
# ONNX opset when none is asked for. 18, not the exporter's 20: onnxruntime (1.32) runs AveragePool-19 (the version
# with dilations) through a generic loop, 2 ms per 5×5 pool at 240×320 against 0.07 ms for AveragePool-11, and the
# encoder's densified prior has 16 of them (encode 43 → 12 ms, width 32, 2 cores); every other graph times the same.
# Opset 18 also loads on older runtimes (onnxruntime ≥ 1.14).
DEFAULT_OPSET = 18


@dataclass
class ExportResult:
    path: Path
    manifest: dict[str, Any]
    checks: list  # edge_runtime.verify.Check
    seconds: float
    presets_note: str | None = None  # where the presets came from, when not the kit's built-in ones (or why not)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)


def default_parity_uri(height: int, width: int) -> str:
    """Real frames (TUM fr1/desk) when the shared real-data folder exists, else synthetic ones."""
    from .train import REAL_DATA

    tum = REAL_DATA / "tum_fr1_desk"
    if tum.is_dir():
        return f"tum:{tum}?size={height}x{width}&frames=0:2"
    return f"synthetic:indoor?frames=4&seed=7&size={height}x{width}"


def read_frames(uri: str, height: int, width: int, limit: int | None = None) -> list:
    from proxytta_edge.adapters.source import open_source

    frames = []
    with open_source(uri, size=f"{height}x{width}") as src:
        for f in src:
            if f.rgb.shape[:2] != (height, width):
                raise KitError(f"{uri}: frame {f.index} is {f.rgb.shape[1]}x{f.rgb.shape[0]}, expected "
                               f"{width}x{height} after size={height}x{width}")
            frames.append(f)
            if limit is not None and len(frames) >= limit:
                break
    if not frames:
        raise KitError(f"{uri}: no frames")
    return frames


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


class _Reference:
    """The torch side: specs of every graph and their eager outputs on each frame."""

    def __init__(self, model: EdgeDC, heads: ProxyHeads, variants: Iterable[str], frames: list):
        self.model = variant_model(model, "fast")
        self.variants = list(variants)
        h, w = frames[0].rgb.shape[:2]
        p = method_table(model.cfg.profile)["proxytta"]
        self.weights = (p.w_z, p.w_sm, p.w_proxy, PARITY_CUTOFF)
        rgb0, _ = to_tensors(frames[0].rgb, frames[0].sparse)
        with torch.no_grad():
            self.null_feature = null_feature(model, rgb0)
            self.a_null = self.model.adapt(self.null_feature).contiguous()
        self.bn_source = {**bn_values(self.model, bn_param_names(self.model)), **bn_stat_values(self.model)}
        pool0 = self._base_pool(frames[0], encode=None)
        self.encode = encode_spec(model, pool0)
        pool0 = self._base_pool(frames[0], encode=self.encode)
        self.pool0 = pool0
        self.specs: dict[str, list[GraphSpec]] = {}  # what is traced (the fast variant's BNs folded into convs)
        self.reference: dict[str, list[GraphSpec]] = {}  # what the graphs are checked against: the model unfolded
        for v in self.variants:
            pt = proxy_target_spec(model, heads, v, pool0)
            pv = {**pool0, **run_spec(pt, pool0)}
            self.specs[v] = [pt, adapt_step_spec(model, heads, v, pv), predict_spec(model, v, pv)]
            self.reference[v] = [proxy_target_spec(model, heads, v, pool0, fold=False),
                                 adapt_step_spec(model, heads, v, pv, fold=False), predict_spec(model, v, pv, fold=False)]
        self.frames = frames

    def _base_pool(self, frame: Any, encode: GraphSpec | None) -> dict[str, torch.Tensor]:
        rgb, sparse = to_tensors(frame.rgb, frame.sparse)
        pool = {"rgb": rgb, "sparse": sparse, "adapted_null_feature": self.a_null, **self.bn_source}
        pool.update({n: torch.tensor(float(x)) for n, x in zip(("w_z", "w_sm", "w_proxy", "proxy_cutoff"),
                                                                self.weights)})
        if encode is not None:
            pool.update(run_spec(encode, pool))
            with torch.no_grad():
                pool["adapted_feature"] = self.model.adapt(pool["image_feature"]).contiguous()
        return pool

    def outputs(self, frame: Any) -> tuple[dict[str, torch.Tensor], dict[str, dict[str, torch.Tensor]]]:
        """(the frame's pool with encode outputs, {variant: outputs of proxy_target, adapt_step, predict})."""
        pool = self._base_pool(frame, self.encode)
        per_variant = {}
        for v, (pt, step, pred) in self.reference.items():
            pv = {**pool, **run_spec(pt, pool)}
            out = {"p_t": pv["p_t"], **run_spec(step, pv)}
            per_variant[v] = out
            # predict decodes exactly like adapt_step, so its depth is checked against the stored adapt_step depth
            torch.testing.assert_close(run_spec(pred, pv)["depth"], out["depth"], rtol=1e-6, atol=1e-6)
        return pool, per_variant

    @property
    def all_specs(self) -> list[GraphSpec]:
        return [self.encode] + [s for v in self.variants for s in self.specs[v]]


def _sample_index(numel: int, seed: int) -> np.ndarray:
    if numel <= SAMPLE:
        return np.arange(numel, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(numel, SAMPLE, replace=False)).astype(np.int64)


def parity_tensors(ref: _Reference, uri: str, stored: int = PARITY_FRAMES_STORED
                   ) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Inputs and torch outputs on the first `stored` frames (layout: docs/BUNDLE.md)."""
    t: dict[str, np.ndarray] = {"weights": np.asarray(ref.weights, np.float32),
                                "adapted_null_feature": ref.a_null.numpy()}
    frames = ref.frames[:stored]
    for k, frame in enumerate(frames):
        pool, per_variant = ref.outputs(frame)
        t[f"f{k}.rgb"] = np.ascontiguousarray(frame.rgb, np.uint8)
        sparse = pool["sparse"].numpy().reshape(-1)
        t[f"f{k}.sparse_index"] = np.flatnonzero(sparse).astype(np.int64)  # sparse as (index, value): ~1 % of a map
        t[f"f{k}.sparse_value"] = sparse[t[f"f{k}.sparse_index"]]
        t[f"f{k}.adapted_feature"] = pool["adapted_feature"].numpy()
        for i, name in enumerate(ENCODE_OUTPUTS):
            idx = t.setdefault(f"index.{name}", _sample_index(pool[name].numel(), i))
            t[f"f{k}.encode.{name}"] = pool[name].numpy().reshape(-1)[idx]
        for v, out in per_variant.items():
            idx = t.setdefault("index.p_t", _sample_index(out["p_t"].numel(), 100))
            t[f"f{k}.{v}.p_t"] = out["p_t"].numpy().reshape(-1)[idx]
            for name, val in out.items():
                if name != "p_t":
                    t[f"f{k}.{v}.{name}"] = val.numpy()
    meta = {"format": PARITY_FORMAT, "frames": str(len(frames)), "variants": ",".join(ref.variants),
            "data": portable_uri(uri)}
    return {k: np.array(v, order="C") for k, v in t.items()}, meta  # (ascontiguousarray makes 0-d arrays 1-d)


def graph_io(proto: Any) -> dict[str, list[dict[str, Any]]]:
    import onnx

    def entry(vi: Any) -> dict[str, Any]:
        tt = vi.type.tensor_type
        return {"name": vi.name, "role": role_of(vi.name), "shape": [d.dim_value for d in tt.shape.dim],
                "dtype": onnx.helper.tensor_dtype_to_np_dtype(tt.elem_type).name}

    return {"inputs": [entry(i) for i in proto.graph.input], "outputs": [entry(o) for o in proto.graph.output]}


def stamp(proto: Any, props: dict[str, str]) -> None:
    """metadata_props of an ONNX file (docs/BUNDLE.md)."""
    del proto.metadata_props[:]
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, str(value)


BUILD_TRACE_KEYS = ("pkg.torch.onnx.stack_trace",)  # node metadata naming the build machine's files and lines


def strip_build_traces(proto: Any) -> int:
    """Drop the exporter's per-node stack traces (absolute paths of the machine that exported): a shipped graph
    names nothing outside the bundle. Returns how many entries went."""
    gone = 0
    for node in proto.graph.node:
        keep = [p for p in node.metadata_props if p.key not in BUILD_TRACE_KEYS]
        gone += len(node.metadata_props) - len(keep)
        if len(keep) != len(node.metadata_props):
            kept = [(p.key, p.value) for p in keep]
            del node.metadata_props[:]
            for key, value in kept:
                entry = node.metadata_props.add()
                entry.key, entry.value = key, value
    return gone


def _save_onnx(proto: Any, path: Path) -> None:
    import onnx

    strip_build_traces(proto)
    with atomic_path(path) as tmp:
        onnx.save_model(proto, str(tmp))


def _save_tensors(tensors: dict[str, np.ndarray], path: Path, meta: dict[str, str] | None = None) -> None:
    from safetensors.numpy import save_file

    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def _versions() -> dict[str, str]:
    out = {}
    for dist in ("torch", "onnx", "onnxruntime", "onnxscript", "proxytta-edge"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "unknown"
    return out


def _model_section(model: EdgeDC, heads: ProxyHeads) -> dict[str, Any]:
    from .archs import weights_sha256

    return {"arch": getattr(model.cfg, "arch", "edgedc"), "weights_sha256": weights_sha256(model),
            "config": asdict(model.cfg), "parameters": {
        "total": count_parameters(model), "adapter": count_parameters(model.adapter),
        "decoder": sum(count_parameters(m) for m in model.decoder_modules()), "proxy_heads": count_parameters(heads)}}


def _reduced_precision(staging: Path, ref: _Reference, model: EdgeDC, frames: list, calib: list | None,
                       opset: int | None, fp16: bool, int8: bool, data: dict[str, str],
                       stamp_props: dict[str, str], max_rel_change: float = DEFAULT_MAX_REL_CHANGE
                       ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Writes predict_fp16/int8.onnx when its MAE change is within `max_rel_change` (reduced_precision.refusal);
    returns ({file: proto}, manifest 'reduced_precision', which records a refused graph's figures too)."""
    import onnx

    encode = onnx.load(str(staging / graph_file("encode", "fast")))
    enc = ort_session(encode.SerializeToString())
    names = [o.name for o in enc.get_outputs()]

    def feeds(fs: list) -> list[dict[str, np.ndarray]]:
        """Every tensor a predict graph may read on these frames (each session takes its own, feeds_for)."""
        encoded = [dict(zip(names, enc.run(None, {"rgb": to_tensors(f.rgb, f.sparse)[0].numpy(),
                                                  "sparse": f.sparse[None, None].astype(np.float32)})))
                   for f in fs]
        adapted = adapter_outputs(model, [e["image_feature"] for e in encoded])
        return [{"adapted_feature": a, **{n: e[n] for n in names if n != "image_feature"}}
                for a, e in zip(adapted, encoded)]

    eval_feeds, gts = feeds(frames), [f.gt for f in frames]
    profile = model.profile.to_dict()
    fp32 = ort_session(str(staging / graph_file("predict", "fast")))
    mae32 = predict_mae_mm(fp32, eval_feeds, gts, profile)
    raw = export_graph(predict_spec(model, "fast", ref.pool0), opset, ort_forms=False)
    protos, figures = {}, {}
    for kind, wanted in (("fp16", fp16), ("int8", int8)):
        if not wanted:
            continue
        # int8 gets ort_forms' first pass only: the later ones split a conv into a sum of convs, and each part
        # would be rounded to uint8 on its own
        folded = ort_friendly(onnx.ModelProto.FromString(raw.SerializeToString()),
                              None if kind == "fp16" else INT8_ORT_PASSES)
        folded = onnx.shape_inference.infer_shapes(folded, strict_mode=True)
        hoist_reusing(encode, folded, ENCODE_OUTPUTS)  # what encode computes anyway is not done twice
        inputs = [i.name for i in folded.graph.input]
        proto = (to_fp16(folded) if kind == "fp16" else
                 to_int8(folded, [{n: f[n] for n in inputs} for f in feeds(calib)]))
        stamp(proto, {**stamp_props, "graph_role": f"predict_{kind}", "variant": "fast"})
        name = graph_file(f"predict_{kind}", "fast")
        _save_onnx(proto, staging / name)
        sess = ort_session(str(staging / name))
        mae = predict_mae_mm(sess, eval_feeds, gts, profile)
        rel = None if mae is None or not mae32 else (mae - mae32) / mae32
        why = refusal(kind, rel, max_rel_change)
        figures[kind] = {"mae_mm_fp32": mae32, "mae_mm": mae, "rel_change": rel, "frames": len(frames),
                         "data": data["eval"], "threshold": max_rel_change, "written": why is None,
                         **({"refused": why} if why else {}),
                         **({"calib": data["calib"], "calib_frames": len(calib)} if kind == "int8" else {})}
        if why:
            del sess
            (staging / name).unlink()
            continue
        protos[name] = proto
    return protos, figures


def _prepare_out(out: Path) -> Path:
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST).is_file())):
        raise KitError(f"{out}: exists and is not a bundle folder; choose another --out or remove it")
    staging = out.parent / f".{out.name}.staging-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    return staging


def _swap_in(staging: Path, out: Path) -> None:
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.exists():
        os.replace(out, old)
    os.replace(staging, out)
    if old.exists():
        shutil.rmtree(old)


def export_bundle(model: EdgeDC, heads: ProxyHeads | None, height: int, width: int, out: str | Path,
                  variants: Iterable[str] = VARIANTS, fp16: bool = False, int8_calib: str | None = None,
                  opset: int | None = None, parity_uri: str | None = None, parity_frames: int = PARITY_FRAMES_STORED,
                  progress: bool = True, max_rel_change: float = DEFAULT_MAX_REL_CHANGE,
                  presets_from: str | Path | None = None, force: bool = False) -> "ExportResult":
    """Export a bundle folder; returns its path, manifest and the verify checks run on it. A bundle that fails
    the checks is kept beside `out` (OUT.failed, `ExportResult.path`) and `out` is left as it was, unless
    `force`.
    `presets_from`: a bundle exported from the same weights, or a preset file (`proxytta tune --presets`), whose
    presets (and the record of what chose them) the new bundle keeps; without it, those of the bundle at `out` when
    it was exported from the same weights (carried_presets), e.g. when a kit version re-exports a model in faster
    graph forms."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    opset = DEFAULT_OPSET if opset is None else opset
    variants = [v for v in VARIANTS if v in set(variants)]
    if not variants:
        raise KitError(f"no variant to export (choose from {', '.join(VARIANTS)})")
    if heads is None:
        raise KitError("the model folder has no proxy_heads.safetensors: proxy_target needs the proxy heads "
                       "(train stage b first)")
    check_input_size(height, width, f"--height {height} --width {width}")
    if (fp16 or int8_calib) and "fast" not in variants:
        raise KitError("--fp16 / --int8 make reduced-precision copies of the fast variant's predict graph: "
                       "export with --variant fast or both")
    out = Path(out)
    carried, presets_note = carried_presets(presets_from, out, model)
    parity_uri = parity_uri or default_parity_uri(height, width)
    steps = 3 + 3 * len(variants) + int(fp16) + int(bool(int8_calib)) + 2
    bar = tqdm(total=steps, desc="export", unit="step", disable=not progress, leave=True)

    def step(name: str) -> None:
        bar.set_postfix_str(name)

    try:
        step("frames")
        frames = read_frames(parity_uri, height, width)
        calib = read_frames(int8_calib, height, width) if int8_calib else None
        ref = _Reference(model, heads, variants, frames)
        bar.update()
        created = _now()
        props = {"schema": SCHEMA, "input_size": f"{height}x{width}", "profile": model.cfg.profile, "created": created}
        staging = _prepare_out(out)
        protos: dict[str, Any] = {}
        for spec in ref.all_specs:
            step(spec.file)
            protos[spec.file] = export_graph(spec, opset)
            bar.update()
        step("hoist")
        base_encode = protos.pop(ref.encode.file)
        roles = {s.file: (s.role, v) for v in variants for s in ref.specs[v]}
        for v in variants:  # each variant's encode also does its per-step graphs' frame-invariant work
            name = graph_file("encode", v)
            protos[name] = hoist_into_encode(base_encode, [protos[s.file] for s in ref.specs[v]], ENCODE_OUTPUTS)
            roles[name] = ("encode", v)
        for name, proto in protos.items():
            stamp(proto, {**props, "graph_role": roles[name][0], "variant": roles[name][1]})
            _save_onnx(proto, staging / name)
        step("tensors")
        _save_tensors({"null_feature": ref.null_feature.numpy()}, staging / NULL_FEATURE_FILE)
        adapter = {f"adapter.{k}": v.detach().contiguous().numpy() for k, v in model.adapter.state_dict().items()}
        if "full" in variants:
            adapter.update({k: v.numpy() for k, v in ref.bn_source.items()})
        _save_tensors(adapter, staging / ADAPTER_FILE)
        tensors, meta = parity_tensors(ref, parity_uri, max(1, parity_frames))
        _save_tensors(tensors, staging / PARITY_FILE, meta)
        bar.update()
        reduced: dict[str, Any] = {}
        if fp16 or int8_calib:
            step("reduced precision")
            extra, reduced = _reduced_precision(staging, ref, model, frames, calib, opset, fp16, bool(int8_calib),
                                                {"eval": portable_uri(parity_uri),
                                                 "calib": portable_uri(int8_calib) if int8_calib else ""}, props,
                                                max_rel_change)
            protos.update(extra)
            bar.update(len(extra))
        step("manifest")
        manifest = _manifest(model, heads, height, width, variants, ref, protos, staging, created, reduced)
        if carried is not None:
            manifest["presets"].update(carried["presets"])
            if carried["presets_chosen"]:
                manifest["presets_chosen"] = carried["presets_chosen"]
        atomic_write_text(staging / MANIFEST, json.dumps(manifest, indent=2))
        bar.update()
        step("verify")
        path, checks = finish_bundle(staging, out, manifest, parity_uri, force)
        bar.update()
    finally:
        bar.close()
        for leftover in out.parent.glob(f".{out.name}.staging-{os.getpid()}"):
            shutil.rmtree(leftover, ignore_errors=True)
    return ExportResult(path, manifest, checks, time.perf_counter() - t0, presets_note)


def failed_path(out: str | Path) -> Path:
    """Where an export whose checks failed is kept: beside `out`, as OUT.failed."""
    out = Path(out)
    return out.parent / f"{out.name}.failed"


def finish_bundle(staging: Path, out: Path, manifest: dict[str, Any], parity_uri: str,
                  force: bool = False) -> tuple[Path, list]:
    """Run verify's checks on the staged bundle, write their figures into its manifest, and move it in place: to
    `out` when every check passed (or `force`), else beside it (`failed_path`), so that a good bundle at `out`
    stays as it was. (the bundle's final folder, the checks)."""
    from proxytta_edge.edge_runtime.verify import parity_figures, run_checks

    checks = run_checks(load_bundle(staging))
    manifest["parity"] = parity_figures(checks)
    manifest["parity"]["data"] = portable_uri(parity_uri)
    atomic_write_text(staging / MANIFEST, json.dumps(manifest, indent=2))
    for f in staging.iterdir():  # atomic_path's temporary files are private (0600); a bundle is shared
        f.chmod(0o644)
    staging.chmod(0o755)
    target = out if manifest["parity"]["ok"] or force else failed_path(out)
    _swap_in(staging, target)
    return target, checks


def carried_presets(presets_from: str | Path | None, out: Path, model: EdgeDC
                    ) -> tuple[dict[str, Any] | None, str | None]:
    """The presets (and the record of what chose them) a new export keeps, and a line saying so: those of
    `presets_from` (a bundle exported from these very weights, or a preset file of `proxytta tune --presets`);
    without it, those of the bundle at `out` that the export replaces, when it was exported from these weights.
    (None, why) when nothing is carried: the kit's built-in presets."""
    if presets_from is not None:
        source = Path(presets_from)
        if source.is_file():
            return _file_presets(source), f"presets from {source}"
        return _tuned_presets(source, model), f"presets from {source}"
    if not (out / MANIFEST).is_file():
        return None, None
    try:
        return _tuned_presets(out, model, flag=""), f"presets kept from {out}, the bundle this export replaces"
    except KitError as exc:  # another model's bundle, or a damaged one: its presets do not apply
        return None, f"the presets of {out} are not carried over ({exc})"


def _file_presets(path: Path) -> dict[str, Any]:
    """A preset file's presets and its `chosen` record (edge_runtime.presets: the file is checked field by field)."""
    from proxytta_edge.edge_runtime.presets import load_presets

    presets = {name: spec.to_dict() for name, spec in load_presets(path).items()}
    chosen = json.loads(path.read_text()).get("chosen") or {}
    return {"presets": presets,
            "presets_chosen": {n: {**rec, "carried_from": str(path)} for n, rec in chosen.items() if n in presets}}


def _tuned_presets(source: str | Path, model: EdgeDC, flag: str = "--presets-from ") -> dict[str, Any]:
    """The presets and presets_chosen of a bundle made from these very weights (presets are chosen on a model's
    predictions; graph forms that differ only by float rounding do not change them)."""
    from .archs import weights_sha256

    src = load_bundle(source)
    want, got = weights_sha256(model), src.manifest.get("model", {}).get("weights_sha256")
    if got != want:
        raise KitError(f"{flag}{source}: exported from other weights (weights_sha256 {str(got)[:12]}…, this "
                       f"model {want[:12]}…); presets chosen on one model do not carry over to another")
    chosen = {name: {**rec, "carried_from": str(source)} for name, rec in src.manifest.get("presets_chosen", {}).items()}
    return {"presets": src.manifest["presets"], "presets_chosen": chosen}


def _manifest(model: EdgeDC, heads: ProxyHeads, height: int, width: int, variants: list[str], ref: _Reference,
              protos: dict[str, Any], staging: Path, created: str, reduced: dict[str, Any]) -> dict[str, Any]:
    adapter_params = {f"adapter.{k}": list(v.shape) for k, v in model.adapter.state_dict().items()}
    var_section = {}
    for v in variants:
        graphs = {"encode": graph_file("encode", v)}
        graphs.update({s.role: s.file for s in ref.specs[v]})
        if v == "fast":
            graphs.update({f"predict_{k}": graph_file(f"predict_{k}", "fast") for k, f in reduced.items()
                           if f.get("written", True)})
        var_section[v] = {"graphs": graphs, "bn_params": [BN_PREFIX + n for n in bn_param_names(ref.model)]
                          if v == "full" else []}
    files = sorted(p.name for p in staging.iterdir() if p.is_file() and p.name != MANIFEST)
    opsets = {o.domain or "ai.onnx": o.version for p in protos.values() for o in p.opset_import}
    return {
        "schema": SCHEMA,
        "created": created,
        "input": {"height": height, "width": width, "rgb": "float32 NCHW [0,1] RGB",
                  "sparse": "float32 N1HW metres, 0 = none"},
        "model": _model_section(model, heads),
        "profile": model.profile.to_dict(),
        "adapter": {"kind": model.cfg.adapter, "channels": model.cfg.width, "params": adapter_params},
        "variants": var_section,
        "graphs": {name: {**graph_io(p), "size_bytes": (staging / name).stat().st_size} for name, p in protos.items()},
        "presets": {k: s.to_dict() for k, s in method_table(model.cfg.profile).items()},
        "files": {name: sha256_file(staging / name) for name in files},
        "opset": opsets.get("ai.onnx"),
        "opsets": opsets,
        "versions": _versions(),
        "parity": {},
        "reduced_precision": reduced,
    }
