"""The edge engine: the frozen network forward and backward in onnxruntime, only the adaptation layer
(and, for the full variant, the decoder BatchNorm affine tensors) in torch.

Per frame: `encode` once; the proxy target once (the stored null-image feature through the current layer);
`inner_iter` steps of layer forward (torch) → `adapt_step` (onnxruntime: loss and ∂loss/∂a) →
`a.backward(grad)` → Adam; then `predict` with the updated layer (adapt-then-predict), or the last step's
depth (`low-latency`: no extra pass). Everything constant per bundle (sessions, null feature, the layer's
graph) is built once; everything constant per frame (encoder features, loss masks, edge weights) once a frame.

Performance notes (measured with `proxytta bench`): the torch side runs its few small ops (a 3×3 conv and its
weight gradient, ~1 ms) on one thread, because torch's OpenMP team on a busy small CPU stalls at every barrier
(the layer's conv took 30 ms with 2 threads, 1.2 ms with 1, while another process held the cores); Adam is a
re-implementation of torch.optim.Adam's CPU update (same ops, bit-identical weights, same state_dict) and the
layer's backward calls autograd's engine directly (`_backward`), because a torch.optim optimiser imports
torch._dynamo and torch.autograd.backward imports sympy on first use: together 62 MB of the runtime's resident
memory and most of its first-frame time.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
import torch

from .bundle import FEATURES, LOSS_CONSTANTS, Bundle, rgb_to_input, sparse_to_input
from .guard import DivergenceGuard, Event, GuardConfig
from .layer import make_adaptation_layer
from .methods import ADAPTER, ADAPTER_AND_BN, DECODER_BN, MethodSpec
from .statefile import (StateError, check_identity, load_optimizer_tensors, load_state, optimizer_tensors,
                        save_state)

MODES = ("adapt-then-predict", "low-latency")
STAGES = ("encode", "proxy_target", "adapt_step", "backward_optimizer", "predict")


@dataclass
class FrameResult:
    depth: np.ndarray  # H×W metres
    losses: dict[str, float]  # of the last inner step
    timings_ms: dict[str, float]  # per stage, and "total"
    steps: int  # inner steps actually applied
    events: list[Event] = field(default_factory=list)


@dataclass
class EngineStats:
    frames: int = 0
    steps: int = 0
    nan_steps: int = 0
    budget_skipped: int = 0
    budget_shortened: int = 0
    restores: int = 0
    events: list[Event] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "steps": self.steps, "nan_steps": self.nan_steps,
                "budget_skipped": self.budget_skipped, "budget_shortened": self.budget_shortened,
                "restores": self.restores, "events": [e.to_dict() for e in self.events]}


class Engine:
    def __init__(self, bundle: Bundle, method: MethodSpec, *, mode: str = "adapt-then-predict",
                 providers: list[str] | None = None, threads: int | None = None, budget_ms: float | None = None,
                 guard: GuardConfig | None = None, predict_precision: str = "fp32", layer_threads: int | None = 1):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        variant = method.variant or "fast"
        if method.variant is None:
            from adapters.errors import KitError

            raise KitError(f"method '{method.name}' runs only on the torch backend (--backend torch)")
        if variant not in bundle.variants:
            from adapters.errors import KitError

            raise KitError(f"method '{method.name}' needs the '{variant}' variant; {bundle.path} has "
                           f"{', '.join(bundle.variants)} (export with --variant {variant} or both)")
        self.bundle, self.method, self.mode, self.budget_ms = bundle, method, mode, budget_ms
        self.layer_threads = layer_threads  # torch threads for the layer's ops (None: leave torch's setting)
        self.variant = variant
        graphs = bundle.manifest["variants"][variant]["graphs"]
        opts = dict(providers=providers, threads=threads)
        self.encode = bundle.session(graphs["encode"], **opts)
        predict_key = "predict" if predict_precision == "fp32" else f"predict_{predict_precision}"
        if predict_key not in graphs:
            from adapters.errors import KitError

            raise KitError(f"{bundle.path}: no {predict_precision} predict graph (export with --{predict_precision})")
        self.predict = bundle.session(graphs[predict_key], **opts)
        self.adapt = bundle.session(graphs["adapt_step"], **opts) if method.adapts else None
        self._encode_outputs = [o.name for o in self.encode.get_outputs()]
        self._adapt_outputs = [o.name for o in self.adapt.get_outputs()] if self.adapt is not None else []
        self._loss_terms = ("loss", "loss_z", "loss_sm") + (("loss_proxy",) if method.uses_proxy else ())
        if self.adapt is not None:
            shape = next(i.shape for i in self.adapt.get_inputs() if i.name == "p_t")
            self._no_proxy_target = np.zeros(shape, np.float32)
        self.proxy = bundle.session(graphs["proxy_target"], **opts) if method.uses_proxy else None
        # the BN affine inputs each forward-only graph takes (full variant), looked up once, not per frame
        self._bn_inputs = {name: {i.name for i in sess.get_inputs()} for name, sess in
                           (("proxy", self.proxy), ("predict", self.predict)) if sess is not None}
        self.null_feature = torch.from_numpy(np.ascontiguousarray(bundle.null_feature))
        m = bundle.manifest
        self.profile = m["profile"]
        self.height, self.width = m["input"]["height"], m["input"]["width"]

        # the torch side: the adaptation layer and, for the full variant, the decoder BN affine tensors
        state = bundle.adapter_state()
        self.layer = make_adaptation_layer(m["adapter"]["kind"], m["adapter"]["channels"]).eval()
        self.layer.load_state_dict({k[len("adapter."):]: torch.from_numpy(v.copy()) for k, v in state.items()
                                    if k.startswith("adapter.")})
        self.bn_names: list[str] = list(m["variants"][variant].get("bn_params", []))
        self.bn = {n: torch.nn.Parameter(torch.from_numpy(state[n].copy())) for n in self.bn_names}
        self.layer.requires_grad_(method.updates in (ADAPTER, ADAPTER_AND_BN))
        for p in self.bn.values():
            p.requires_grad_(method.updates in (DECODER_BN, ADAPTER_AND_BN))
        self.params = [p for p in list(self.layer.parameters()) + list(self.bn.values()) if p.requires_grad]
        self.weights = {k: np.array(v, np.float32) for k, v in
                        (("w_z", method.w_z), ("w_sm", method.w_sm), ("w_proxy", method.w_proxy),
                         ("proxy_cutoff", method.proxy_cutoff))}
        self._source = self._snapshot()
        self.optimizer = self._make_optimizer()
        self.guard = DivergenceGuard(guard or GuardConfig())
        self.stats = EngineStats()
        self._step_ms: float | None = None  # running estimate of one inner step, for the frame budget
        self._predict_ms: float | None = None

    # -- state -------------------------------------------------------------------------------------------
    def _make_optimizer(self) -> "Adam | None":
        if not self.params or self.method.inner_iter == 0:
            return None
        return Adam(self.params, lr=self.method.lr, betas=(0.9, 0.999))

    def _snapshot(self) -> dict[str, torch.Tensor]:
        snap = {f"adapter.{k}": v.detach().clone() for k, v in self.layer.state_dict().items()}
        snap.update({n: p.detach().clone() for n, p in self.bn.items()})
        return snap

    def weights_state(self) -> dict[str, torch.Tensor]:
        return self._snapshot()

    def _load_weights(self, tensors: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            self.layer.load_state_dict({k[len("adapter."):]: v for k, v in tensors.items() if k.startswith("adapter.")})
            for n, p in self.bn.items():
                p.copy_(tensors[n])

    def reset(self, frame: int | None = None, why: str = "episodic reset") -> None:
        """Restore the source weights bit-exactly and start a fresh optimiser."""
        self._load_weights(self._source)
        self.optimizer = self._make_optimizer()
        self.guard.reset()
        if frame is not None:
            self._event(frame, "reset", why)

    def _event(self, frame: int, kind: str, detail: str) -> Event:
        ev = Event(frame, kind, detail)
        self.stats.events.append(ev)
        return ev

    def state_identity(self) -> dict[str, Any]:
        """What a state file must match: the bundle's files (by their hashes), the method and the variant."""
        files = json.dumps(self.bundle.manifest["files"], sort_keys=True).encode()
        return {"bundle": hashlib.sha256(files).hexdigest()[:16], "method": self.method.name, "variant": self.variant}

    def save_state(self, path: str) -> None:
        tensors = self.weights_state()
        meta = {**self.state_identity(), "frames": self.stats.frames}
        if self.optimizer is not None:
            opt_t, opt_meta = optimizer_tensors(self.optimizer)
            tensors.update(opt_t)
            meta["optimizer"] = opt_meta
        save_state(path, tensors, meta)

    def load_state(self, path: str) -> str | None:
        """Resume from a state file; on a corrupt or mismatched file keep the source weights and say why.

        Resuming restores the adapted weights and the optimiser's moments and step; the hyperparameters (lr,
        betas, eps) stay the ones this run was configured with (`resume_note` says when the file had others).
        A state saved by another method is refused: its moments belong to other parameters and losses."""
        self.resume_note = None
        try:
            tensors, meta = load_state(path)
            if meta.get("method") != self.method.name:
                raise StateError(f"{path}: state was saved by method '{meta.get('method')}', this run uses "
                                 f"'{self.method.name}': a state resumes only the method that saved it")
            check_identity(path, meta, self.state_identity())
            self._load_weights(tensors)
            if self.optimizer is not None and "optimizer" in meta:
                load_optimizer_tensors(self.optimizer, tensors, meta["optimizer"])
                saved = (meta["optimizer"].get("param_groups") or [{}])[0]
                g = self.optimizer.param_groups[0]
                changed = [f"{k} {g[k]!r} (the state had {saved[k]!r})" for k in ("lr", "betas", "eps")
                           if k in saved and list(np.atleast_1d(saved[k])) != list(np.atleast_1d(g[k]))]
                if changed:
                    self.resume_note = "keeping the configured " + ", ".join(changed)
        except (StateError, KeyError, RuntimeError, ValueError) as exc:
            self.reset()
            msg = f"{exc}; using the source weights" if isinstance(exc, StateError) else \
                f"{path}: state does not fit this bundle ({type(exc).__name__}: {exc}); using the source weights"
            self._event(self.stats.frames, "state-load-failed", msg)
            return msg
        return None

    # -- one frame ---------------------------------------------------------------------------------------
    def _bn_feeds(self) -> dict[str, np.ndarray]:
        return {n: p.detach().numpy() for n, p in self.bn.items()}

    def process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None = None) -> FrameResult:
        """rgb uint8 H×W×3, sparse float32 H×W metres, at the bundle's input size."""
        with _torch_threads(self.layer_threads):
            return self._process(rgb, sparse, index)

    def _process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None) -> FrameResult:
        t_frame = time.perf_counter()
        index = self.stats.frames if index is None else index
        timings = dict.fromkeys(STAGES, 0.0)
        events: list[Event] = []

        t = time.perf_counter()
        enc = dict(zip(self._encode_outputs, self.encode.run(None, {"rgb": rgb_to_input(rgb),
                                                                     "sparse": sparse_to_input(sparse)})))
        feats = {k: enc[k] for k in FEATURES}
        image_feature = torch.from_numpy(enc["image_feature"])  # a view: ORT's output buffer, no copy
        timings["encode"] = _ms(t)

        steps, losses, depth = 0, {}, None
        n_steps = self._planned_steps(index, t_frame, events)
        if n_steps:
            t = time.perf_counter()
            p_t = self._no_proxy_target  # ignored by the graph when w_proxy = 0
            if self.proxy is not None:
                with torch.no_grad():
                    a_null = self.layer(self.null_feature).numpy()
                p_t = self.proxy.run(None, {"adapted_null_feature": a_null, "d4": feats["d4"], "d8": feats["d8"],
                                            **self._bn_feeds_for("proxy")})[0]
            timings["proxy_target"] = _ms(t)
            constants = {**feats, **{k: enc[k] for k in LOSS_CONSTANTS}, "p_t": p_t, **self.weights}
            for _ in range(n_steps):
                t = time.perf_counter()
                a = self.layer(image_feature)
                out = self.adapt.run(None, {"adapted_feature": a.detach().numpy(), **constants, **self._bn_feeds()})
                out = dict(zip(self._adapt_outputs, out))
                timings["adapt_step"] += _ms(t)
                t = time.perf_counter()
                ok = self._apply_gradients(a, out, index, events)
                timings["backward_optimizer"] += _ms(t)
                losses = {k: float(out[k]) for k in self._loss_terms}
                if ok:
                    steps += 1
                    depth = out["depth"]
                self._step_ms = _ema(self._step_ms, (timings["adapt_step"] + timings["backward_optimizer"]) / (_ + 1))
            why = self.guard.check_loss(losses.get("loss", float("nan")))
            if why:
                events.append(self._restore(index, "divergence", why))
                depth = None

        if self.mode == "adapt-then-predict" or depth is None or steps == 0:
            t = time.perf_counter()
            with torch.no_grad():
                a = self.layer(image_feature).numpy()
            depth = self.predict.run(None, {"adapted_feature": a, **feats, **self._bn_feeds_for("predict")})[0]
            timings["predict"] = _ms(t)
            self._predict_ms = _ema(self._predict_ms, timings["predict"])
        depth = depth[0, 0]
        if self.method.adapts:
            why = self.guard.check_prediction(depth, self.profile["min_depth"], self.profile["max_depth"])
            if why:
                events.append(self._restore(index, "collapse", why))
        self.stats.frames += 1
        self.stats.steps += steps
        timings["total"] = _ms(t_frame)
        return FrameResult(depth, losses, timings, steps, events)

    # -- helpers -----------------------------------------------------------------------------------------
    def _bn_feeds_for(self, graph: str) -> dict[str, np.ndarray]:
        names = self._bn_inputs[graph]
        return {n: p.detach().numpy() for n, p in self.bn.items() if n in names}

    def _planned_steps(self, index: int, t_frame: float, events: list[Event]) -> int:
        n = self.method.inner_iter if self.optimizer is not None else 0
        if not n or self.budget_ms is None or self._step_ms is None:
            return n
        left = self.budget_ms - _ms(t_frame) - (self._predict_ms or 0.0)
        fits = max(0, int(left // self._step_ms))
        if fits < n:
            if fits == 0:
                self.stats.budget_skipped += 1
                events.append(self._event(index, "budget-skip", f"{left:.1f} ms left, a step takes {self._step_ms:.1f}"))
            else:
                self.stats.budget_shortened += 1
                events.append(self._event(index, "budget-short", f"{fits} of {n} steps fit"))
            return fits
        return n

    def _apply_gradients(self, a: torch.Tensor, out: dict[str, np.ndarray], index: int, events: list[Event]) -> bool:
        """Backpropagate the ONNX gradient into the layer and step Adam, unless anything is non-finite."""
        grads = [out["grad_adapted_feature"]] + [out[f"grad_{n}"] for n in self.bn_names if f"grad_{n}" in out]
        if not (np.isfinite(out["loss"]) and all(np.isfinite(g).all() for g in grads)):
            self.stats.nan_steps += 1
            events.append(self._event(index, "nan-step", "non-finite loss or gradient; step dropped"))
            return False
        self.optimizer.zero_grad(set_to_none=True)
        if any(p.requires_grad for p in self.layer.parameters()):
            _backward(a, torch.from_numpy(out["grad_adapted_feature"]))
        for n, p in self.bn.items():
            if p.requires_grad:
                p.grad = torch.from_numpy(out[f"grad_{n}"]).reshape(p.shape)
        self.optimizer.step()
        return True

    def _restore(self, index: int, kind: str, why: str) -> Event:
        self.reset()
        self.stats.restores += 1
        return self._event(index, kind, f"{why}; source weights restored")


class Adam:
    """torch.optim.Adam (no weight decay, amsgrad, maximize) as torch runs it on CPU: `_single_tensor_adam`'s ops
    in its order, so the weights match it bit for bit; `state_dict()` / `load_state_dict()` use torch's layout
    (statefile.py stores either). Without torch.optim: building one of its optimisers imports torch._dynamo."""

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        self.param_groups = [{"lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": 0, "amsgrad": False,
                              "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
                              "fused": None, "decoupled_weight_decay": False, "params": self.params}]
        self.state: dict[int, dict[str, torch.Tensor]] = {}  # by parameter index

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        g = self.param_groups[0]
        lr, (beta1, beta2), eps = g["lr"], g["betas"], g["eps"]
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            st = self.state.get(i)
            if st is None:
                st = self.state[i] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p),
                                      "exp_avg_sq": torch.zeros_like(p)}
            grad, exp_avg, exp_avg_sq = p.grad, st["exp_avg"], st["exp_avg_sq"]
            st["step"] += 1
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            step = st["step"].item()
            bias_correction1 = 1 - beta1 ** step
            bias_correction2_sqrt = (1 - beta2 ** step) ** 0.5
            denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
            p.addcdiv_(exp_avg, denom, value=-(lr / bias_correction1))

    def state_dict(self) -> dict[str, Any]:
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        return {"state": {i: dict(st) for i, st in self.state.items()},
                "param_groups": [{**group, "params": list(range(len(self.params)))}]}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        groups = sd["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimizer state has {sum(len(x['params']) for x in groups)} parameters in "
                             f"{len(groups)} groups, expected {len(self.params)} in 1")
        ids = list(groups[0]["params"])
        state = {}
        for pid, st in sd["state"].items():
            i = ids.index(int(pid))
            p = self.params[i]
            state[i] = {k: (v.clone() if k == "step" else v.to(p.dtype).clone().reshape(p.shape))
                        for k, v in st.items()}
        # only the moments and the step: lr, betas and eps stay as configured (a resumed run must not silently
        # take the hyperparameters of the run that saved the state)
        self.state = state


def _backward(a: torch.Tensor, grad: torch.Tensor) -> None:
    """`a.backward(grad)` without torch.autograd.backward's argument checks, which import
    torch.fx.experimental.symbolic_shapes (sympy, mpmath: 31 MB resident, measured) on first use; the C++ engine
    call is the one torch.autograd.backward makes after them."""
    if grad.shape != a.shape or grad.dtype != a.dtype:
        raise ValueError(f"gradient {tuple(grad.shape)} {grad.dtype} does not fit the layer output "
                         f"{tuple(a.shape)} {a.dtype}")
    try:
        from torch.autograd.graph import _engine_run_backward
    except ImportError:  # another torch version: the public call (same result)
        a.backward(grad)
        return
    _engine_run_backward((a,), (grad,), False, False, (), allow_unreachable=True, accumulate_grad=True)


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    prev = torch.get_num_threads()
    if n is None or n == prev:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def _ema(prev: float | None, value: float, alpha: float = 0.2) -> float:
    return value if prev is None else (1 - alpha) * prev + alpha * value
