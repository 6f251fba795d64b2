"""The device-side view of a bundle (docs/BUNDLE.md): load, check, open sessions.

`load_bundle(path)` refuses, with one line naming the file, a folder whose manifest is missing or of another
schema, or any listed file that is missing or whose sha256 differs. The names below (graph files, tensor names,
roles) are the bundle contract; the exporter imports them from here so both sides agree by construction.
Imports onnxruntime, numpy and safetensors only (never torch.onnx, onnxscript or `export`)."""
from __future__ import annotations

import base64
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from proxytta_edge.adapters.errors import KitError

SCHEMA = "proxytta-bundle/1"
VARIANTS = ("fast", "full")
MANIFEST = "manifest.json"
NULL_FEATURE_FILE = "null_feature.safetensors"
ADAPTER_FILE = "adapter.safetensors"
PARITY_FILE = "parity.safetensors"

# tensor names of the graphs
FEATURES = ("d2", "d4", "d8", "z_in")
LOSS_CONSTANTS = ("z", "z_valid", "edge_wx", "edge_wy")
LOSS_WEIGHTS = ("w_z", "w_sm", "w_proxy", "proxy_cutoff")
LOSS_TERMS = ("loss_z", "loss_sm", "loss_proxy")
ENCODE_INPUTS = ("rgb", "sparse")
ENCODE_OUTPUTS = ("image_feature", *FEATURES, *LOSS_CONSTANTS)
PROXY_INPUTS = ("adapted_null_feature", "d4", "d8")  # + the BN inputs the proxy path uses (full)
PROXY_OUTPUTS = ("p_t",)
ADAPT_INPUTS = ("adapted_feature", *FEATURES, *LOSS_CONSTANTS, "p_t", *LOSS_WEIGHTS)  # + bn.* (full)
ADAPT_OUTPUTS = ("loss", *LOSS_TERMS, "depth", "grad_adapted_feature")  # + grad_bn.* (full)
PREDICT_INPUTS = ("adapted_feature", *FEATURES)  # + bn.* (full)
PREDICT_OUTPUTS = ("depth",)
BN_PREFIX, GRAD_BN_PREFIX = "bn.", "grad_bn."
# full variant (stream BatchNorm): running statistics and the frame-statistics weight in, frame statistics out
BN_STAT_SUFFIXES = (".running_mean", ".running_var")
BN_ALPHA, BN_BATCH_PREFIX = "bn.alpha", "bn_batch."
# frame-invariant work of the per-step graphs, computed once per frame by encode (export/hoist.py)
HOISTED_PREFIX = "hoisted."

_ROLES = {
    "rgb": "frame_rgb", "sparse": "frame_sparse", "image_feature": "image_feature",
    **{n: "feature" for n in FEATURES}, **{n: "loss_constant" for n in LOSS_CONSTANTS},
    "adapted_feature": "adapted_feature", "adapted_null_feature": "adapted_null_feature", "p_t": "proxy_target",
    **{n: "loss_weight" for n in LOSS_WEIGHTS}, "loss": "loss", **{n: "loss_term" for n in LOSS_TERMS},
    "depth": "depth", "grad_adapted_feature": "grad_adapted_feature",
}
ROLE_HELP = {
    "frame_rgb": "float32 1x3xHxW in [0,1], RGB", "frame_sparse": "float32 1x1xHxW metres, 0 = none",
    "image_feature": "image branch output, enters the adaptation layer", "feature": "encoder features (Encoded)",
    "loss_constant": "per-frame loss constants from encode", "adapted_feature": "adaptation layer output a",
    "adapted_null_feature": "adaptation layer applied to null_feature", "proxy_target": "p_t (fixed target)",
    "loss_weight": "scalar loss weight / proxy cutoff (losses.combine)", "loss": "total loss",
    "loss_term": "one loss term", "depth": "dense depth, metres", "grad_adapted_feature": "dL/da",
    "bn_affine": "decoder BatchNorm affine parameter", "grad_bn_affine": "dL/d(BN affine)",
    "bn_statistics": "decoder BatchNorm running mean/var (carried over the stream)",
    "bn_alpha": "weight of the frame's statistics in every decoder BN (0 = running, 1 = the frame's)",
    "bn_batch_statistics": "a decoder BN's statistics on this frame",
    "hoisted": "frame-invariant part of a per-step graph, computed once per frame by encode",
}


def role_of(name: str) -> str:
    if name.startswith(HOISTED_PREFIX):
        return "hoisted"
    if name.startswith(GRAD_BN_PREFIX):
        return "grad_bn_affine"
    if name.startswith(BN_BATCH_PREFIX):
        return "bn_batch_statistics"
    if name == BN_ALPHA:
        return "bn_alpha"
    if name.startswith(BN_PREFIX):
        return "bn_statistics" if name.endswith(BN_STAT_SUFFIXES) else "bn_affine"
    return _ROLES.get(name, "other")


def graph_file(role: str, variant: str) -> str:
    """File name of a graph: the full variant's graphs end in `_full` (encode too: each variant's encode also
    computes the frame-invariant work of that variant's per-step graphs, export/hoist.py)."""
    return f"{role}.onnx" if variant == "fast" else f"{role}_full.onnx"


class BundleError(KitError):
    """A bundle that cannot be used as it is; the message names the file."""


def feeds_for(session: Any, pool: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The tensors of `pool` that a session takes, by input name (onnxruntime refuses a feed it has no input for;
    which encode outputs a graph reads depends on what export/hoist.py moved)."""
    return {i.name: pool[i.name] for i in session.get_inputs()}


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def rgb_to_input(rgb_u8: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 → 1×3×H×W float32 in [0,1] (the same rounding as export.model.to_tensors)."""
    return (np.ascontiguousarray(rgb_u8.transpose(2, 0, 1)[None]).astype(np.float32) / np.float32(255.0))


def sparse_to_input(sparse_m: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(sparse_m, np.float32).reshape(1, 1, *sparse_m.shape[-2:])


_OPT_LEVELS = {"disable": "ORT_DISABLE_ALL", "basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED",
               "all": "ORT_ENABLE_ALL"}


_ARENA: dict[str, bool] = {}
_POOL: dict[str, Any] = {}  # {"threads": n} once the process-wide onnxruntime thread pool is on
POOL_ENV = "PROXYTTA_ORT_POOL"  # "own": keep a sleeping pool per session (boards where idle spinning costs power)


def _shared_cpu_arena(ort: Any) -> bool:
    """Register one process-wide CPU arena (grown by what is asked, not by powers of two) for the sessions to
    share; False where onnxruntime refuses (an older build, or the host registered its own)."""
    if "ok" not in _ARENA:
        try:
            info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
            ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, 1, -1, -1))  # max, kSameAsRequested, defaults
            _ARENA["ok"] = True
        except Exception:  # onnxruntime raises its own error types (e.g. an allocator already registered)
            _ARENA["ok"] = False
    return _ARENA["ok"]


# y = x + x on float[2], opset 13 (written with onnx.helper; onnx is no device dependency, so its bytes live here):
# the start-up self-tests of onnxruntime's private parts run it through the public API
_PROBE_ONNX = base64.b64decode("CAgSCHByb3h5dHRhOjkKDgoBeAoBeBIBeSIDQWRkEgVwcm9iZVoPCgF4EgoKCAgBEgQKAggCYg8KAXkS"
                               "CgoICAESBAoCCAJCBAoAEA0=")


def _probe(session: Any) -> None:
    x = np.array([1.5, -2.0], np.float32)
    (y,) = session.run(["y"], {"x": x})
    if not np.array_equal(y, x + x):
        raise RuntimeError(f"the probe graph computed {y!r}, not {x + x!r}")


def use_shared_thread_pool(threads: int | None, report: Callable[[str], None] | None = None) -> bool:
    """Run every onnxruntime session of this process on one thread pool of `threads` intra-op threads (None:
    onnxruntime's default, one per physical core) instead of a sleeping pool per session: a frame ~7 % faster
    (`proxytta bench`, 2 cores), because the engine runs four graphs in turn and each graph's work then lands on a
    worker that is still awake. Its workers spin for up to ~60 ms after a run before they sleep (onnxruntime's
    default), which is why the device-side commands turn it on (`proxytta run / replay / bench / sweep`, each once
    all its options are known) and a library caller decides for itself. Irreversible for the process: from then
    on every session must join the pool (`ort_session` sees to it for the kit's own).

    The pool is set through onnxruntime's private `_pybind_state.set_global_thread_pool_sizes`; a probe session
    on the pool checks that the call did what it is for. On any failure (the function gone, its signature
    changed, a pool that does not take sessions) the process keeps a pool per session, the public default, and
    `shared_pool_note()` (and `report`, once) says why. False then, or where PROXYTTA_ORT_POOL is "own"."""
    if "threads" in _POOL:  # already on: its size is the first caller's
        return True
    if os.environ.get(POOL_ENV, "shared") == "own" or "failed" in _POOL:
        return False
    try:
        from onnxruntime.capi import _pybind_state

        _pybind_state.set_global_thread_pool_sizes(int(threads or 0), 1)
        _POOL["threads"] = threads
        _probe(ort_session(_PROBE_ONNX))
    except Exception as exc:  # any failure of a private API: the public per-session pools
        _POOL.clear()
        _POOL["failed"] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"
        if report is not None:
            report(f"onnxruntime: no shared thread pool ({_POOL['failed']}); each session keeps its own")
        return False
    return True


def shared_thread_pool() -> bool:
    """Whether this process runs its onnxruntime sessions on the shared pool (`use_shared_thread_pool`)."""
    return "threads" in _POOL


def shared_pool_threads() -> int | None:
    """The intra-op size the shared pool was built with (None: onnxruntime's default, or no shared pool)."""
    return _POOL.get("threads")


def shared_pool_note() -> str | None:
    """Why the shared pool could not be used (its private API failed its self-test), or None."""
    return _POOL.get("failed")


@functools.cache
def ort_error_types() -> tuple[type[Exception], ...]:
    """onnxruntime's own exception classes (Fail, InvalidArgument, RuntimeException, EPFail, ...: they derive from
    Exception alone, so a frame loop must name them). Those its private pybind module lists, and whatever class a
    deliberately wrong feed raises through the public API, so that a renamed or reshaped private module still
    leaves the class a failing frame would raise. Computed once per process."""
    import inspect

    found: set[type[Exception]] = set()
    try:
        from onnxruntime.capi import onnxruntime_pybind11_state as ort_state

        found |= {c for c in vars(ort_state).values() if inspect.isclass(c) and issubclass(c, Exception)}
    except Exception:  # a private module: its absence must not cost the public probe below
        pass
    try:
        ort_session(_PROBE_ONNX).run(["y"], {"x": np.zeros(3, np.float64)})  # wrong dtype and shape
    except Exception as exc:
        found.add(type(exc))
    return tuple(sorted(found - {Exception}, key=lambda c: c.__name__))


def ort_session(model: str | bytes, opts: Any = None, providers: Iterable[str] | None = None) -> Any:
    """An onnxruntime InferenceSession, joining the process-wide pool when it is on (a per-session pool is then
    refused by onnxruntime; the session's own thread counts are ignored)."""
    import onnxruntime as ort

    opts = opts or ort.SessionOptions()
    if shared_thread_pool():
        opts.use_per_session_threads = False
        opts.intra_op_num_threads = opts.inter_op_num_threads = 0  # the pool's, not the session's
    return ort.InferenceSession(model, sess_options=opts, providers=list(providers or ["CPUExecutionProvider"]))


class Bundle:
    """A checked bundle folder. Sessions are cached per (file, providers, threads, opt_level)."""

    def __init__(self, path: Path, manifest: dict[str, Any]):
        self.path = path
        self.manifest = manifest
        self._sessions: dict[tuple, Any] = {}
        self._null: np.ndarray | None = None

    # -- what is in it -------------------------------------------------------------------------------------
    @property
    def variants(self) -> list[str]:
        return list(self.manifest["variants"])

    @property
    def height(self) -> int:
        return int(self.manifest["input"]["height"])

    @property
    def width(self) -> int:
        return int(self.manifest["input"]["width"])

    @property
    def profile(self) -> dict[str, Any]:
        return self.manifest["profile"]

    @property
    def presets(self) -> dict[str, dict[str, Any]]:
        return self.manifest["presets"]

    def graph(self, role: str, variant: str = "fast") -> str:
        """The file name of a graph role (encode, proxy_target, adapt_step, predict, predict_fp16, ...)."""
        if variant not in self.manifest["variants"]:
            raise BundleError(f"{self.path / MANIFEST}: variant '{variant}' not exported "
                              f"(this bundle has: {', '.join(self.variants)}; re-export with --variant {variant})")
        graphs = self.manifest["variants"][variant]["graphs"]
        if role not in graphs:
            raise BundleError(f"{self.path / MANIFEST}: variant '{variant}' has no '{role}' graph "
                              f"(it has: {', '.join(graphs)})")
        return graphs[role]

    def bn_params(self, variant: str) -> list[str]:
        self.graph("encode", variant)  # validates the variant
        return list(self.manifest["variants"][variant].get("bn_params", []))

    def io(self, graph_file: str) -> dict[str, list[dict[str, Any]]]:
        """{"inputs": [{name, role, shape, dtype}], "outputs": [...]} of a graph, from the manifest."""
        return self.manifest["graphs"][graph_file]

    def file(self, name: str) -> Path:
        return self.path / name

    # -- loading -------------------------------------------------------------------------------------------
    def session(self, graph_file: str, providers: Iterable[str] | None = None, threads: int | None = None,
                opt_level: str = "all") -> Any:
        """An onnxruntime InferenceSession of one of the bundle's graphs (cached).

        Settings measured with `proxytta bench` (width 32, 240×320, 2 cores): intra-op threads = `threads` and one
        inter-op thread, on the process-wide pool when it is on (`use_shared_thread_pool`); else a pool per session
        whose threads sleep instead of spinning between runs, since the engine alternates four graphs and torch,
        and one spinning pool per session took the cores the busy one and torch needed (a frame 1.4–1.5× slower);
        every session of the process allocates from one shared CPU arena without per-run memory patterns (they run
        one after another, so the peak is the largest graph's, not the sum: −55 MB, same speed); "all"
        optimisations (blocked-layout convs: "extended" or "basic" are 1.3–1.4× slower)."""
        import onnxruntime as ort

        provs = tuple(providers) if providers else ("CPUExecutionProvider",)
        key = (graph_file, provs, threads, opt_level)
        if key not in self._sessions:
            if graph_file not in self.manifest["files"]:
                raise BundleError(f"{self.path / graph_file}: not part of this bundle")
            opts = ort.SessionOptions()
            if opt_level not in _OPT_LEVELS:
                raise BundleError(f"opt_level '{opt_level}' unknown (choose {', '.join(_OPT_LEVELS)})")
            opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, _OPT_LEVELS[opt_level])
            if threads:
                opts.intra_op_num_threads = int(threads)
                opts.inter_op_num_threads = 1
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
            if _shared_cpu_arena(ort):
                opts.enable_mem_pattern = False
                opts.add_session_config_entry("session.use_env_allocators", "1")
            opts.log_severity_level = 3
            self._sessions[key] = ort_session(str(self.path / graph_file), opts, provs)
        return self._sessions[key]

    def tensors(self, name: str) -> dict[str, np.ndarray]:
        from safetensors.numpy import load_file

        try:
            return load_file(str(self.path / name))
        except Exception as exc:  # safetensors raises its own error types for a damaged header
            raise BundleError(f"{self.path / name}: not a readable safetensors file ({exc})") from None

    def adapter_state(self) -> dict[str, np.ndarray]:
        """`adapter.<param>` (the adaptation layer's source weights) and, for full, `bn.<path>.weight/.bias`."""
        return self.tensors(ADAPTER_FILE)

    @property
    def null_feature(self) -> np.ndarray:
        if self._null is None:
            t = self.tensors(NULL_FEATURE_FILE)
            if "null_feature" not in t:
                raise BundleError(f"{self.path / NULL_FEATURE_FILE}: no tensor 'null_feature'")
            self._null = t["null_feature"]
        return self._null

    def has_parity(self) -> bool:
        return PARITY_FILE in self.manifest["files"]


def parity_failure(bundle: Bundle) -> str | None:
    """The checks the bundle failed at export (its manifest's `parity.ok` is false), or None: it passed them, or
    it was exported without them."""
    parity = bundle.manifest.get("parity") or {}
    if parity.get("ok", True):
        return None
    return "; ".join(parity.get("failed") or []) or "checks not named"


def require_verified(bundle: Bundle, allow: bool = False, report: Callable[[str], None] | None = None) -> Bundle:
    """The bundle, if it passed its checks at export. One that failed them is refused (BundleError) unless
    `allow`; then `report` hears a one-line warning. `proxytta run` refuses (--allow-unverified), replay warns,
    bench refuses a temporary bundle it exported."""
    why = parity_failure(bundle)
    if why is None:
        return bundle
    text = f"{bundle.path}: this bundle failed its checks at export ({why})"
    if not allow:
        raise BundleError(f"{text}; re-export it (proxytta export), or pass --allow-unverified to use it anyway")
    if report is not None:
        report(f"warning: {text}; its results are not verified")
    return bundle


INPUT_MULTIPLE = 16  # a bundle's input height and width: the network downsamples to 1/16


def check_input_size(height: int, width: int, where: str) -> None:
    """KitError naming `where` (the flag) unless both are positive multiples of INPUT_MULTIPLE."""
    if height <= 0 or width <= 0 or height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
        def near(v: int) -> int:
            return max(INPUT_MULTIPLE, INPUT_MULTIPLE * round(v / INPUT_MULTIPLE))

        raise KitError(f"{where}: height {height} and width {width} must both be positive multiples of "
                       f"{INPUT_MULTIPLE} (the network downsamples to 1/{INPUT_MULTIPLE}), e.g. "
                       f"{near(height)}x{near(width)}")


def weights_sha256(tensors: dict[str, np.ndarray]) -> str:
    """sha256 over named tensors (names, dtypes as torch names them, shapes and bytes, in name order): the identity
    of the weights a bundle was exported from (its manifest's model.weights_sha256), however the file was written."""
    h = hashlib.sha256()
    for name, t in sorted(tensors.items()):
        t = np.asarray(t, order="C")  # (ascontiguousarray would make a 0-d tensor 1-d)
        h.update(f"{name}|torch.{t.dtype.name}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(np.uint8).tobytes())
    return h.hexdigest()


def untuned_presets(bundle: Bundle, names: Iterable[str] | None = None) -> list[str]:
    """The adapting methods this bundle runs (of `names`, default all) whose presets no sweep chose: no
    `presets_chosen` record in the manifest (written by `proxytta tune` and carried by `export --presets-from`), so
    they are the kit's built-in settings for the profile, not tuned on this model."""
    from .methods import methods_from_manifest

    m = bundle.manifest
    chosen = m.get("presets_chosen") or {}
    table = methods_from_manifest(m["presets"])
    wanted = table if names is None else [n for n in names if n in table]
    return [n for n in wanted if table[n].adapts and table[n].variant in m["variants"] and n not in chosen]


def untuned_note(bundle: Bundle, names: Iterable[str] | None = None) -> str | None:
    """One line for `info`, `export` and `replay` when some of the bundle's presets were never chosen by a sweep."""
    untuned = untuned_presets(bundle, names)
    if not untuned:
        return None
    lrs = sorted({bundle.manifest["presets"][n]["lr"] for n in untuned})
    return (f"presets NOT TUNED: {', '.join(untuned)} on {bundle.path} {'was' if len(untuned) == 1 else 'were'} "
            "never chosen by a sweep (the kit's "
            f"built-in settings, lr {'/'.join(f'{v:g}' for v in lrs)}); choose them with `proxytta sweep` and "
            "`proxytta tune --presets FILE`, then `proxytta export ... --presets-from FILE` (docs/SWEEPS.md)")


MODEL_WEIGHTS = "model.safetensors"  # a model folder's weights (export/model.py writes it)


def find_source_model(bundle: Bundle, given: str | Path | None = None,
                      model_folders: Iterable[str | Path] = ()) -> Path | None:
    """The model folder `bundle` was exported from, for the commands that need the torch model (bench's
    reference, replay's torch backend and report): `given` (--model) as it is; else the first model folder in the
    bundle's checkout (BUNDLE/../../models/*) or in `model_folders` (folders of model folders) whose weights hash
    to the manifest's model.weights_sha256; None when none does (or the manifest records no hash)."""
    if given is not None:
        return Path(given)
    want = bundle.manifest.get("model", {}).get("weights_sha256")
    if not want:
        return None
    from safetensors.numpy import load_file

    roots = [bundle.path.resolve().parent.parent / "models", *(Path(f) for f in model_folders)]
    seen: set[Path] = set()
    for root in roots:
        if not root.is_dir():
            continue
        # the folder named as the bundle first: bundles/NAME is usually exported from models/NAME
        for folder in sorted(root.iterdir(), key=lambda p: (p.name != bundle.path.name, p.name)):
            weights = folder / MODEL_WEIGHTS
            if folder.resolve() in seen or not weights.is_file():
                continue
            seen.add(folder.resolve())
            try:
                if weights_sha256(load_file(str(weights))) == want:
                    return folder
            except Exception:  # noqa: BLE001 - an unreadable file is not the source model; the next may be
                continue
    return None


def load_bundle(path: str | Path, check_hashes: bool = True) -> Bundle:
    """Open a bundle folder, refusing a wrong schema or any missing/altered file (BundleError, one line)."""
    folder = Path(path)
    mpath = folder / MANIFEST
    if not folder.is_dir():
        raise BundleError(f"{folder}: not a bundle folder (make one with `proxytta export`)")
    if not mpath.is_file():
        raise BundleError(f"{mpath}: missing (a bundle folder holds manifest.json and its graphs)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{mpath}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        found = manifest.get("schema") if isinstance(manifest, dict) else type(manifest).__name__
        raise BundleError(f"{mpath}: schema is '{found}', expected '{SCHEMA}' (re-export the bundle with this kit)")
    for key in ("input", "variants", "graphs", "files", "presets", "profile"):
        if key not in manifest:
            raise BundleError(f"{mpath}: field '{key}' missing")
    files = manifest["files"]
    for variant, spec in manifest["variants"].items():
        if variant not in VARIANTS:
            raise BundleError(f"{mpath}: unknown variant '{variant}' (expected one of {', '.join(VARIANTS)})")
        for role, name in spec.get("graphs", {}).items():
            if name not in files:
                raise BundleError(f"{mpath}: graph '{name}' ({variant} {role}) has no sha256 under 'files'")
    for name in (NULL_FEATURE_FILE, ADAPTER_FILE):
        if name not in files:
            raise BundleError(f"{mpath}: '{name}' is not listed under 'files'")
    for name, digest in files.items():
        fpath = folder / name
        if not fpath.is_file():
            raise BundleError(f"{fpath}: missing (listed in manifest.json)")
        if check_hashes and sha256_file(fpath) != digest:
            raise BundleError(f"{fpath}: sha256 differs from manifest.json (file altered or damaged; re-export)")
    return Bundle(folder, manifest)
