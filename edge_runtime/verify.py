"""`proxytta verify` and `proxytta info`, runnable on a device (onnx, onnxruntime, numpy; no torch).

Checks (each a row: check, value, threshold, pass/fail):
- every graph passes onnx.checker; no BatchNormalization runs in training mode anywhere (the full variant's batch
  statistics are computed by explicit ops); in forward-only and fast graphs every BN normalises with constant
  running statistics;
- parity with the torch outputs stored in parity.safetensors (the model as trained, BatchNorms not folded), at
  two optimisation levels (PARITY_LEVELS): "basic", the graph's own arithmetic, held to the tight tolerances, and
  "all", the level the device runs, chained as on the device: encode on the stored
  frame (sampled outputs), proxy_target on the stored adapted null feature, adapt_step and predict on the stored
  adapted feature with the ORT features: max relative error of depth, absolute error of each loss term,
  cosine and relative L2 of dL/da and (full) of the BN affine gradients;
- a central finite-difference check of the exported gradient computed in onnxruntime alone: for direction v,
  (L(x + hv) − L(x − hv)) / 2h against ⟨g, v⟩, with v = ĝ + r (r a random unit vector: along a purely random
  direction of a 10⁵-dimensional feature the derivative drowns in float32 noise, while v still probes directions
  other than the gradient's). The step is set by the loss, h·|⟨g, v⟩| = δ·|L| for δ in FD_STEPS, and each
  direction keeps its best δ: ReLU and |·| kinks (the smoothness term has one wherever neighbouring depths cross)
  make large steps err in proportion to δ, float32 rounding of L makes small ones err as 1e-7/δ, while a wrong
  gradient is wrong at every step. The median over directions is tested. Measured medians: 1e-3 to 1.2e-2 (tiny
  and width-32 random networks, whose gradients are small against the loss); a gradient off by 10 % gives 9e-2.
  It is a sanity check independent of torch; the parity rows are the precise ones.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .bundle import (ENCODE_OUTPUTS, GRAD_BN_PREFIX, LOSS_TERMS, PARITY_FILE, ROLE_HELP, Bundle, feeds_for,
                     load_bundle, rgb_to_input)

ENCODE_MAX_REL = 1e-4
DEPTH_MAX_REL = 1e-4
LOSS_ABS = 1e-4
P_T_REL_L2 = 1e-4
GRAD_COSINE = 0.9999
GRAD_REL_L2 = 1e-3
# At "all" onnxruntime rewrites convolutions into blocked layouts whose kernels depend on the CPU's instruction set
# and round differently; where a ReLU mask flips on that noise the gradient moves a little more. Measured on the
# shipped bundle's full variant, the same files and onnxruntime: dL/da rel L2 2.5e-4 at "basic" and "extended",
# 1.27e-3 at "all" on an AVX-512 machine (cosine 0.99999, finite differences agreeing). A wrong graph is caught at
# "basic"; at "all" the cosine (GRAD_COSINE) and GRAD_REL_L2_DEVICE bound what the device's kernels add.
GRAD_REL_L2_DEVICE = 1e-2
FD_MEDIAN_REL = 5e-2
FD_DIRECTIONS = 6
# The level the device runs (Bundle.session's default, "all": fusions and blocked-layout conv kernels on the
# rewritten graphs), against torch's eager outputs of the model as trained (BatchNorms not folded, export/
# bundle_writer.py), so that a wrong fold, a wrong rewrite (export/ort_forms.py, hoist.py) or an "all"-level
# rewrite that changes results fails here. Tolerances for that level: its kernels round differently from torch's,
# and where a ReLU mask flips on that noise one frame's dL/da can reach 8e-4 relative L2 (measured, full
# variant), hence GRAD_REL_L2 1e-3; everything else measured below 1e-5 relative (the shipped 240×320 bundle:
# depth 1.3e-6, encode 6.1e-7, p_t 3.7e-7, losses 4.5e-8 absolute, dL/da 2.5e-4 and BN gradients 2.4e-5 rel L2).
PARITY_OPT_LEVEL = "all"
PARITY_LEVELS = ("basic", PARITY_OPT_LEVEL)  # the graph's arithmetic, then the device's kernels
FD_STEPS = (1e-4, 3e-5, 1e-5)  # steps h, set so that h·⟨g, v⟩ (the linear change of the loss) is this fraction of |L|


@dataclass
class Check:
    name: str
    graph: str
    metric: str
    value: float | None
    op: str  # "<=", ">=", "==" or "" for a pass/fail check
    threshold: float | None
    ok: bool
    note: str = ""

    def row(self) -> tuple[str, str, str, str]:
        value = "-" if self.value is None else f"{self.value:.3g}"
        thr = "" if self.threshold is None else f"{self.op} {self.threshold:g}"
        return self.name + (f" ({self.note})" if self.note else ""), value, thr, "pass" if self.ok else "FAIL"


def _measure(name: str, graph: str, metric: str, value: float, op: str, threshold: float, note: str = "") -> Check:
    ok = bool(np.isfinite(value)) and (value <= threshold if op == "<=" else value >= threshold)
    return Check(name, graph, metric, float(value), op, threshold, ok, note)


# -- figures -----------------------------------------------------------------------------------------------------
def max_rel(got: np.ndarray, ref: np.ndarray) -> float:
    """max |got − ref| / max |ref| (scale-aware; a 0/1 mask that differs anywhere gives 1)."""
    scale = float(np.abs(ref).max()) if ref.size else 0.0
    return float(np.abs(got.astype(np.float64) - ref).max() / max(scale, 1e-12)) if ref.size else 0.0


def depth_max_rel(got: np.ndarray, ref: np.ndarray) -> float:
    """max over pixels of |got − ref| / ref (depth is positive by construction)."""
    return float((np.abs(got.astype(np.float64) - ref) / np.maximum(np.abs(ref), 1e-6)).max())


def rel_l2(got: np.ndarray, ref: np.ndarray) -> float:
    g, r = got.astype(np.float64).ravel(), ref.astype(np.float64).ravel()
    return float(np.linalg.norm(g - r) / max(np.linalg.norm(r), 1e-30))


def cosine(got: np.ndarray, ref: np.ndarray) -> float:
    g, r = got.astype(np.float64).ravel(), ref.astype(np.float64).ravel()
    return float(g @ r / max(np.linalg.norm(g) * np.linalg.norm(r), 1e-30))


def run(bundle: Bundle, graph: str, pool: dict[str, np.ndarray], outputs: list[str] | None = None,
        level: str = PARITY_OPT_LEVEL) -> dict[str, np.ndarray]:
    """Run a graph at optimisation level `level`, feeding each input by name from `pool`."""
    sess = bundle.session(graph, opt_level=level)
    names = outputs or [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, feeds_for(sess, pool))))


# -- structure -----------------------------------------------------------------------------------------------------
def _graph_files(bundle: Bundle) -> dict[str, set[tuple[str, str]]]:
    """file → {(variant, role)}."""
    out: dict[str, set[tuple[str, str]]] = {}
    for v, spec in bundle.manifest["variants"].items():
        for role, name in spec["graphs"].items():
            out.setdefault(name, set()).add((v, role))
    return out


def structure_checks(bundle: Bundle) -> list[Check]:
    import onnx

    checks = []
    for name, uses in sorted(_graph_files(bundle).items()):
        path = bundle.file(name)
        try:
            onnx.checker.check_model(str(path), full_check=True)
            ok, note = True, ""
        except Exception as exc:  # onnx raises ValidationError / InferenceError; show the first line
            ok, note = False, str(exc).splitlines()[0][:120]
        checks.append(Check(f"{name} onnx.checker", name, "checker", None, "", None, ok, note))
        model = onnx.load(str(path), load_external_data=False)
        constants = {i.name for i in model.graph.initializer}
        constants |= {o for n in model.graph.node if n.op_type == "Constant" for o in n.output}
        bns = [n for n in model.graph.node if n.op_type == "BatchNormalization"]
        training = [n.name for n in bns if any(a.name == "training_mode" and a.i for a in n.attribute)]
        checks.append(Check(f"{name} BatchNormalization training_mode=1", name, "bn_training_nodes",
                            float(len(training)), "==", 0, not training, ", ".join(training[:3])))
        if any(v == "fast" or role == "encode" for v, role in uses):
            # eval mode: mean and variance (inputs 3, 4) are constants of the graph
            live = [n.name for n in bns if not (n.input[3] in constants and n.input[4] in constants)]
            checks.append(Check(f"{name} BN uses running statistics", name, "bn_batch_stat_nodes",
                                float(len(live)), "==", 0, not live, ", ".join(live[:3])))
    return checks


# -- parity --------------------------------------------------------------------------------------------------------
class _Worst:
    """Keeps the worst value of each figure over frames."""

    def __init__(self, suffix: str = "") -> None:
        self.rows: dict[tuple[str, str], tuple[float, str, float, str]] = {}
        self.suffix = suffix  # appended to every metric's name (the optimisation level of non-device rows)

    def add(self, graph: str, metric: str, value: float, op: str, threshold: float, note: str = "") -> None:
        key = (graph, metric + self.suffix)
        worse = key not in self.rows or (value > self.rows[key][0] if op == "<=" else value < self.rows[key][0])
        if worse or not np.isfinite(value):
            self.rows[key] = (value, op, threshold, note)

    def checks(self) -> list[Check]:
        return [_measure(f"{g} {m}", g, m, v, op, thr, note) for (g, m), (v, op, thr, note) in self.rows.items()]


def parity_frames(bundle: Bundle) -> tuple[dict[str, np.ndarray], int]:
    t = bundle.tensors(PARITY_FILE)
    n = 0
    while f"f{n}.rgb" in t:
        n += 1
    return t, n


def base_pool(bundle: Bundle, t: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """Stored frame k's inputs plus the stored adapter outputs, loss weights and BN values (encode runs per
    variant, `variant_pool`)."""
    w = t["weights"]
    rgb = t[f"f{k}.rgb"]
    sparse = np.zeros(rgb.shape[0] * rgb.shape[1], np.float32)
    sparse[t[f"f{k}.sparse_index"]] = t[f"f{k}.sparse_value"]
    pool = {"rgb": rgb_to_input(rgb), "sparse": sparse.reshape(1, 1, *rgb.shape[:2]),
            "adapted_feature": t[f"f{k}.adapted_feature"], "adapted_null_feature": t["adapted_null_feature"],
            **{n: np.asarray(x, np.float32) for n, x in zip(("w_z", "w_sm", "w_proxy", "proxy_cutoff"), w)}}
    pool.update({k2: v for k2, v in bundle.adapter_state().items() if k2.startswith("bn.")})
    return pool


def variant_pool(bundle: Bundle, pool: dict[str, np.ndarray], variant: str,
                 level: str = PARITY_OPT_LEVEL) -> dict[str, np.ndarray]:
    """The pool with the variant's own encode outputs (each variant's encode computes the frame-invariant tensors
    of its graphs; the features are the same)."""
    return {**pool, **run(bundle, bundle.graph("encode", variant), pool, level=level)}


def parity_checks(bundle: Bundle) -> list[Check]:
    """The parity rows at every level of PARITY_LEVELS; the device's level keeps the plain row names, the others
    say their level ("... [basic]")."""
    return [c for level in PARITY_LEVELS for c in _parity_checks(bundle, level)]


def _parity_checks(bundle: Bundle, level: str) -> list[Check]:
    t, n = parity_frames(bundle)
    worst = _Worst(suffix="" if level == PARITY_OPT_LEVEL else f" [{level}]")
    grad_rel_l2 = GRAD_REL_L2_DEVICE if level == PARITY_OPT_LEVEL else GRAD_REL_L2
    for k in range(n):
        base = base_pool(bundle, t, k)
        for v in bundle.variants:
            enc = bundle.graph("encode", v)
            pool = variant_pool(bundle, base, v, level)
            for name in ENCODE_OUTPUTS:
                got = pool[name].reshape(-1)[t[f"index.{name}"]]
                worst.add(enc, "max rel err", max_rel(got, t[f"f{k}.encode.{name}"]), "<=", ENCODE_MAX_REL, name)
            if f"f{k}.{v}.loss" not in t:
                continue
            pt_file, step_file, pred_file = (bundle.graph(r, v) for r in ("proxy_target", "adapt_step", "predict"))
            pv = {**pool, **run(bundle, pt_file, pool, level=level)}
            got = pv["p_t"].reshape(-1)[t["index.p_t"]]
            worst.add(pt_file, "p_t rel L2", rel_l2(got, t[f"f{k}.{v}.p_t"]), "<=", P_T_REL_L2)
            out = run(bundle, step_file, pv, level=level)
            ref = {name: t[f"f{k}.{v}.{name}"] for name in out}
            worst.add(step_file, "depth max rel err", depth_max_rel(out["depth"], ref["depth"]), "<=", DEPTH_MAX_REL)
            for term in ("loss", *LOSS_TERMS):
                worst.add(step_file, f"{term} abs err", abs(float(out[term]) - float(ref[term])), "<=", LOSS_ABS)
            grads = [("grad_adapted_feature", [n for n in out if n == "grad_adapted_feature"]),
                     ("grad_bn (all)", [n for n in out if n.startswith(GRAD_BN_PREFIX)])]
            for label, names in grads:
                if names:
                    g = np.concatenate([out[n].ravel() for n in names])
                    r = np.concatenate([ref[n].ravel() for n in names])
                    worst.add(step_file, f"{label} cosine", cosine(g, r), ">=", GRAD_COSINE)
                    worst.add(step_file, f"{label} rel L2", rel_l2(g, r), "<=", grad_rel_l2)
            depth = run(bundle, pred_file, pv, ["depth"], level=level)["depth"]
            worst.add(pred_file, "depth max rel err", depth_max_rel(depth, ref["depth"]), "<=", DEPTH_MAX_REL)
    return worst.checks()


# -- finite differences ----------------------------------------------------------------------------------------------
def fd_checks(bundle: Bundle, directions: int = FD_DIRECTIONS, seed: int = 0) -> list[Check]:
    """Central differences of the loss along v = ĝ + r (unit r), per gradient group, entirely in ORT."""
    if bundle.has_parity():
        t, _ = parity_frames(bundle)
        pool = base_pool(bundle, t, 0)
    else:  # no stored frame: a random one, with the image feature standing in for the adapter output
        rng0 = np.random.default_rng(seed)
        h, w = bundle.height, bundle.width
        sparse = np.where(rng0.random((1, 1, h, w)) < 0.01, rng0.uniform(0.5, 4.0, (1, 1, h, w)), 0).astype(np.float32)
        pool = {"rgb": rng0.random((1, 3, h, w), dtype=np.float32), "sparse": sparse,
                "adapted_null_feature": bundle.null_feature,
                **{n: np.asarray(x, np.float32) for n, x in zip(("w_z", "w_sm", "w_proxy", "proxy_cutoff"),
                                                                 (1.0, 1.0, 0.5, 0.0))}}
        pool.update({k: v for k, v in bundle.adapter_state().items() if k.startswith("bn.")})
    checks = []
    for v in bundle.variants:
        step_file = bundle.graph("adapt_step", v)
        pv = variant_pool(bundle, pool, v)
        pv.setdefault("adapted_feature", pv["image_feature"])  # no stored frame: the image feature stands in
        pv.update(run(bundle, bundle.graph("proxy_target", v), pv))
        base = run(bundle, step_file, pv)
        groups = [("grad_adapted_feature", ["adapted_feature"])]
        if bundle.bn_params(v):
            groups.append(("grad_bn (all)", bundle.bn_params(v)))
        for label, names in groups:
            rel = _fd_group(bundle, step_file, pv, base, names, directions, seed)
            checks.append(_measure(f"{step_file} {label} finite-diff median rel err", step_file,
                                   f"{label} fd median rel err", float(np.median(rel)), "<=", FD_MEDIAN_REL,
                                   f"{directions} dirs, max {max(rel):.2g}"))
    return checks


def _fd_group(bundle: Bundle, step_file: str, pool: dict[str, np.ndarray], base: dict[str, np.ndarray],
              names: list[str], directions: int, seed: int) -> list[float]:
    """Per direction, the smallest relative error over FD_STEPS (kinks spoil large steps, float32 noise small ones;
    a wrong gradient is wrong at every step)."""
    rng = np.random.default_rng(seed)
    grad_name = {n: "grad_adapted_feature" if n == "adapted_feature" else GRAD_BN_PREFIX + n[len("bn."):]
                 for n in names}
    x = np.concatenate([pool[n].astype(np.float64).ravel() for n in names])
    g = np.concatenate([base[grad_name[n]].astype(np.float64).ravel() for n in names])
    loss0 = abs(float(base["loss"]))
    g_hat = g / max(np.linalg.norm(g), 1e-30)

    def loss_at(xs: np.ndarray) -> float:
        p, off = dict(pool), 0
        for n in names:
            p[n] = xs[off:off + pool[n].size].reshape(pool[n].shape).astype(np.float32)
            off += pool[n].size
        return float(run(bundle, step_file, p, ["loss"])["loss"])

    rel = []
    for _ in range(directions):
        r = rng.standard_normal(x.size)
        d = g_hat + r / np.linalg.norm(r)
        d /= np.linalg.norm(d)
        dot = float(g @ d)
        errs = []
        for step in FD_STEPS:
            h = step * max(loss0, 1e-6) / max(abs(dot), 1e-30)  # the linear change of the loss is step·|L|
            fd = (loss_at(x + h * d) - loss_at(x - h * d)) / (2.0 * h)
            errs.append(abs(fd - dot) / max(abs(fd), abs(dot), 1e-12))
        rel.append(min(errs))
    return rel


# -- the whole verification --------------------------------------------------------------------------------------------
def run_checks(bundle: Bundle, finite_differences: bool = True, directions: int = FD_DIRECTIONS) -> list[Check]:
    checks = structure_checks(bundle)
    if bundle.has_parity():
        checks += parity_checks(bundle)
    else:
        checks.append(Check("parity.safetensors present", PARITY_FILE, "parity", None, "", None, True,
                            "absent: parity not re-checked"))
    if finite_differences:
        checks += fd_checks(bundle, directions)
    return checks


def verify(path: str | Path | Bundle, finite_differences: bool = True, directions: int = FD_DIRECTIONS) -> list[Check]:
    bundle = path if isinstance(path, Bundle) else load_bundle(path)
    return run_checks(bundle, finite_differences, directions)


def parity_figures(checks: list[Check]) -> dict[str, Any]:
    """{graph file: {metric: value}} of the measured checks, plus the overall pass flag (manifest `parity`)."""
    out: dict[str, Any] = {}
    for c in checks:
        if c.value is not None and c.op in ("<=", ">="):
            out.setdefault(c.graph, {})[c.metric] = c.value
    out["ok"] = all(c.ok for c in checks)
    out["failed"] = [c.name for c in checks if not c.ok]
    return out


def format_table(checks: list[Check]) -> str:
    rows = [("check", "value", "threshold", "result")] + [c.row() for c in checks]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(cell.ljust(wd) for cell, wd in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * wd for wd in widths))
    return "\n".join(lines)


# -- info ------------------------------------------------------------------------------------------------------------
def _size(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def info_text(bundle: Bundle) -> str:
    m = bundle.manifest
    lines = [f"bundle {bundle.path}  ({m['schema']}, created {m.get('created', '?')})",
             f"input {bundle.height}x{bundle.width}, profile {m['profile'].get('name')}, "
             f"opset {m.get('opset')}, model width {m['model']['config'].get('width')}, "
             f"adapter {m['adapter']['kind']} ({m['model']['parameters'].get('adapter')} params)"]
    total = sum(bundle.file(f).stat().st_size for f in m["files"])
    lines.append(f"variants: {', '.join(bundle.variants)}; files: {len(m['files'])}, {_size(total)} in all")
    uses = _graph_files(bundle)
    for name, io in m["graphs"].items():
        where = ", ".join(sorted(f"{v}:{r}" for v, r in uses.get(name, ())))
        lines.append(f"\n{name}  {_size(io['size_bytes'])}  [{where}]")
        for kind in ("inputs", "outputs"):
            by_role: dict[str, list[str]] = {}
            for e in io[kind]:
                by_role.setdefault(e["role"], []).append(f"{e['name']}{e['shape']}")
            for role, names in by_role.items():
                shown = names if len(names) <= 4 else names[:2] + [f"... {len(names) - 2} more"]
                lines.append(f"  {kind[:-1]:6} {role:22} {', '.join(shown)}")
    lines.append("\npresets (method: updates, bn, w_z/w_sm/w_proxy, lr, inner_iter, variant)")
    for name, p in m["presets"].items():
        lines.append(f"  {name:14} {p['updates']:19} {p['bn']:14} {p['w_z']:g}/{p['w_sm']:g}/{p['w_proxy']:g}  "
                     f"lr {p['lr']:g}  iter {p['inner_iter']}  {p.get('variant') or 'torch only'}")
    chosen = m.get("presets_chosen") or {}
    if chosen:  # written by `proxytta tune`: which streams and figure chose each setting
        lines.append("presets chosen by a sweep (proxytta tune)")
        for name, c in chosen.items():
            setting = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in c["setting"].items())
            lines.append(f"  {name:14} {setting or 'presets'}: {c['metric']} {c['value']:.2f} on "
                         f"{', '.join(c['streams'])} ({c['trials']} trial(s))")
    parity = m.get("parity", {})
    lines.append(f"\nparity at export ({parity.get('data', 'no data')}): "
                 f"{'all checks passed' if parity.get('ok') else 'FAILED: ' + ', '.join(parity.get('failed', []))}")
    for graph, figs in parity.items():
        if isinstance(figs, dict):
            lines.append(f"  {graph}: " + ", ".join(f"{k} {v:.3g}" for k, v in figs.items()))
    rp = m.get("reduced_precision") or {}
    if rp:
        lines.append("\nreduced precision (predict, MAE mm on ground truth)")
        for kind, f in rp.items():
            rel = "n/a" if f.get("rel_change") is None else f"{100 * f['rel_change']:+.2f} %"
            mae = lambda x: "n/a" if x is None else f"{x:.1f}"  # noqa: E731
            lines.append(f"  {kind}: {mae(f.get('mae_mm'))} vs fp32 {mae(f.get('mae_mm_fp32'))} ({rel}), "
                         f"{f.get('frames')} frames of {f.get('data')}")
    lines.append("\nroles: " + "; ".join(f"{r} = {h}" for r, h in ROLE_HELP.items()))
    return "\n".join(lines)


def info_json(bundle: Bundle) -> str:
    return json.dumps({k: v for k, v in bundle.manifest.items() if k != "files"}, indent=2)

