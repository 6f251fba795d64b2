"""The edge engine: the frozen network forward and backward in onnxruntime, only the adaptation layer
(and, for the full variant, the decoder BatchNorm affine tensors and statistics) in torch.

Per frame: `encode` once; then `inner_iter` steps of: the proxy target p_t (the stored null-image feature through
the current layer, recomputed every step because the layer changes between steps, as in the reference and the
official code) → layer forward (torch) → `adapt_step` (onnxruntime: loss and ∂loss/∂a) → `a.backward(grad)` →
Adam; then `predict` with the updated layer (adapt-then-predict), or the last step's depth (`low-latency`: no
extra pass). Everything constant per bundle (sessions, null feature, the layer's graph) is built once; everything
constant per frame (encoder features, loss masks, edge weights) once a frame.

Safety at batch 1 (guard.py, monitor.py): a frame with fewer than `min_sparse_points` sparse points is predicted
with the current weights and not adapted on ("sparse-skip"); a divergence or collapse rolls back to the last good
snapshot (weights, BN statistics and Adam state, taken while the loss is stable), or resets to the source when that
fails too; on probe frames the accuracy monitor scores adapted against source on held-out sparse points, and resets
and pauses adaptation when it is measurably worse.

Full variant BatchNorm (methods.py): the decoder BNs normalise with (1−α_t)·running + α_t·frame statistics; the
engine feeds the running statistics and α_t and, for methods that track them, carries the predict pass's mixture
over to the next frame (DUA), exactly as export/reference.py does.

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
import copy
import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
import torch

from .bundle import (BN_ALPHA, BN_BATCH_PREFIX, BN_PREFIX, BN_STAT_SUFFIXES, FEATURES, HOISTED_PREFIX,
                     LOSS_CONSTANTS, Bundle, rgb_to_input, sparse_to_input)
from .guard import DivergenceGuard, Event, GuardConfig
from .layer import make_adaptation_layer
from .methods import MethodSpec
from .monitor import AccuracyMonitor, MonitorConfig
from .statefile import (StateError, check_identity, load_optimizer_tensors, load_state, optimizer_tensors,
                        save_state)

MODES = ("adapt-then-predict", "low-latency")
STAGES = ("encode", "proxy_target", "adapt_step", "backward_optimizer", "predict", "monitor")


@dataclass
class FrameResult:
    depth: np.ndarray  # H×W metres
    losses: dict[str, float]  # of the last inner step
    timings_ms: dict[str, float]  # per stage, and "total"
    steps: int  # inner steps actually applied
    events: list[Event] = field(default_factory=list)
    # probe frames only: heldout_err_adapted_mm, heldout_err_source_mm, heldout_points (monitor.py)
    monitor: dict[str, float] | None = None


@dataclass
class EngineStats:
    frames: int = 0
    steps: int = 0
    nan_steps: int = 0
    budget_skipped: int = 0
    budget_shortened: int = 0
    restores: int = 0  # rollbacks + resets to source, by the guard or the monitor
    rollbacks: int = 0  # to the last good snapshot
    sparse_skipped: int = 0
    frames_undone: int = 0  # steps undone because the loss rose within the frame
    snapshots: int = 0
    monitor_probes: int = 0
    monitor_actions: int = 0
    paused_frames: int = 0
    events: list[Event] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        counters = ("frames", "steps", "nan_steps", "budget_skipped", "budget_shortened", "restores", "rollbacks",
                    "sparse_skipped", "frames_undone", "snapshots", "monitor_probes", "monitor_actions", "paused_frames")
        return {**{k: getattr(self, k) for k in counters}, "events": [e.to_dict() for e in self.events]}


def _kit_error(msg: str) -> Exception:
    from proxytta_edge.adapters.errors import KitError

    return KitError(msg)


class Engine:
    def __init__(self, bundle: Bundle, method: MethodSpec, *, mode: str = "adapt-then-predict",
                 providers: list[str] | None = None, threads: int | None = None, budget_ms: float | None = None,
                 guard: GuardConfig | None = None, predict_precision: str = "fp32", layer_threads: int | None = 1,
                 monitor: MonitorConfig | None = None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        variant = method.variant
        if variant is None:
            raise _kit_error(f"method '{method.name}' runs only on the torch backend (--backend torch)")
        if variant not in bundle.variants:
            raise _kit_error(f"method '{method.name}' needs the '{variant}' variant; {bundle.path} has "
                             f"{', '.join(bundle.variants)} (export with --variant {variant} or both)")
        self.bundle, self.method, self.mode, self.budget_ms = bundle, method, mode, budget_ms
        self.layer_threads = layer_threads  # torch threads for the layer's ops (None: leave torch's setting)
        self.variant = variant
        graphs = bundle.manifest["variants"][variant]["graphs"]
        opts = dict(providers=providers, threads=threads)
        self.encode = bundle.session(graphs["encode"], **opts)
        predict_key = "predict" if predict_precision == "fp32" else f"predict_{predict_precision}"
        if predict_key not in graphs:
            raise _kit_error(f"{bundle.path}: no {predict_precision} predict graph (export with --{predict_precision})")
        self.predict = bundle.session(graphs[predict_key], **opts)
        self.adapt = bundle.session(graphs["adapt_step"], **opts) if method.inner_iter > 0 else None
        self._encode_outputs = [o.name for o in self.encode.get_outputs()]
        self._adapt_outputs = [o.name for o in self.adapt.get_outputs()] if self.adapt is not None else []
        self._predict_outputs = [o.name for o in self.predict.get_outputs()]
        self._loss_terms = ("loss", "loss_z", "loss_sm") + (("loss_proxy",) if method.uses_proxy else ())
        if self.adapt is not None:
            shape = next(i.shape for i in self.adapt.get_inputs() if i.name == "p_t")
            self._no_proxy_target = np.zeros(shape, np.float32)
        self.proxy = bundle.session(graphs["proxy_target"], **opts) if method.uses_proxy else None
        # the inputs each graph takes (the BN inputs of the full variant; the hoisted encode outputs each reads),
        # looked up once, not per frame
        self._inputs = {name: {i.name for i in sess.get_inputs()} for name, sess in
                        (("proxy", self.proxy), ("predict", self.predict), ("adapt", self.adapt)) if sess is not None}
        self._feature_names = [n for n in self._encode_outputs if n in FEATURES or n.startswith(HOISTED_PREFIX)]
        self.null_feature = torch.from_numpy(np.ascontiguousarray(bundle.null_feature))
        m = bundle.manifest
        self.profile = m["profile"]
        self.height, self.width = m["input"]["height"], m["input"]["width"]

        # the torch side: the adaptation layer and, for the full variant, the decoder BN affine tensors
        state = bundle.adapter_state()
        self.layer = make_adaptation_layer(m["adapter"]["kind"], m["adapter"]["channels"]).eval()
        self.layer.load_state_dict({k[len("adapter."):]: torch.from_numpy(v.copy()) for k, v in state.items()
                                    if k.startswith("adapter.")})
        self.source_layer = copy.deepcopy(self.layer).requires_grad_(False)  # the monitor's source prediction
        self.bn_names: list[str] = list(m["variants"][variant].get("bn_params", []))
        self.bn = {n: torch.nn.Parameter(torch.from_numpy(state[n].copy())) for n in self.bn_names}
        self.layer.requires_grad_(method.updates_adapter)
        for p in self.bn.values():
            p.requires_grad_(method.updates_decoder_bn)
        # stream BatchNorm (full variant of a bundle exported with it): running statistics fed to the graphs
        self.stream_bn = variant == "full" and BN_ALPHA in self._inputs["predict"]
        self.bn_stats = {n: v.copy() for n, v in state.items() if n.startswith(BN_PREFIX) and
                         n.endswith(BN_STAT_SUFFIXES)} if self.stream_bn else {}
        if variant == "full" and not self.stream_bn and (method.bn_alpha(0) != 1.0 or method.bn_track):
            raise _kit_error(f"{bundle.path}: its full variant normalises with one frame's batch statistics only; "
                             f"method '{method.name}' (bn {method.bn}, momentum {method.bn_momentum:g}) needs a bundle "
                             "exported by this kit version (re-export it)")
        self.frames_adapted = 0  # the BN momentum schedule's t
        self.params = [p for p in list(self.layer.parameters()) + list(self.bn.values()) if p.requires_grad]
        self.weights = {k: np.array(v, np.float32) for k, v in
                        (("w_z", method.w_z), ("w_sm", method.w_sm), ("w_proxy", method.w_proxy),
                         ("proxy_cutoff", method.proxy_cutoff))}
        self._source = self._snapshot()
        self.monitor = AccuracyMonitor(monitor)
        self.optimizer = self._make_optimizer()
        self.guard = DivergenceGuard(guard or GuardConfig())
        self.stats = EngineStats()
        self._step_ms: float | None = None  # running estimate of one inner step, for the frame budget
        self._predict_ms: float | None = None

    # -- state -------------------------------------------------------------------------------------------
    def _make_optimizer(self) -> "Adam | None":
        if not self.params or self.method.inner_iter == 0:
            return None
        # the monitor scales the learning rate down each time it had to stop a harmful adaptation
        return Adam(self.params, lr=self.method.lr * self.monitor.lr_scale, betas=(0.9, 0.999))

    def _snapshot(self) -> dict[str, torch.Tensor]:
        snap = {f"adapter.{k}": v.detach().clone() for k, v in self.layer.state_dict().items()}
        snap.update({n: p.detach().clone() for n, p in self.bn.items()})
        snap.update({n: torch.from_numpy(v.copy()) for n, v in self.bn_stats.items()})
        return snap

    def weights_state(self) -> dict[str, torch.Tensor]:
        return self._snapshot()

    def _load_weights(self, tensors: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            self.layer.load_state_dict({k[len("adapter."):]: v for k, v in tensors.items() if k.startswith("adapter.")})
            for n, p in self.bn.items():
                p.copy_(tensors[n])
        for n in self.bn_stats:
            if n in tensors:  # a state file from before stream statistics keeps the current ones
                self.bn_stats[n] = tensors[n].numpy().astype(np.float32).copy()

    def reset(self, frame: int | None = None, why: str = "episodic reset") -> None:
        """Restore the source weights and statistics bit-exactly and start a fresh optimiser."""
        self._load_weights(self._source)
        self.optimizer = self._make_optimizer()
        self.frames_adapted = 0
        self.guard.reset()
        self.monitor.reset()
        if frame is not None:
            self._event(frame, "reset", why)

    def _full_snapshot(self) -> dict[str, Any]:
        """Weights, statistics, Adam's state and the schedule position: what a rollback restores."""
        opt = copy.deepcopy(self.optimizer.state) if self.optimizer is not None else None
        return {"weights": self._snapshot(), "optimizer": opt, "frames_adapted": self.frames_adapted}

    def _restore_snapshot(self, snap: dict[str, Any]) -> None:
        self._load_weights(snap["weights"])
        if self.optimizer is not None:
            self.optimizer.state = copy.deepcopy(snap["optimizer"])
        self.frames_adapted = snap["frames_adapted"]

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
    def _bn_feeds(self, graph: str, source: bool = False) -> dict[str, np.ndarray]:
        """The BN inputs `graph` takes: affine, running statistics and α_t (source: the source values, α = 0)."""
        names = self._inputs[graph]
        if source:
            feeds = {n: v.numpy() for n, v in self._source.items() if n in names}
            return {**feeds, **({BN_ALPHA: np.asarray(0.0, np.float32)} if BN_ALPHA in names else {})}
        feeds = {n: p.detach().numpy() for n, p in self.bn.items() if n in names}
        feeds.update({n: v for n, v in self.bn_stats.items() if n in names})
        if BN_ALPHA in names:
            feeds[BN_ALPHA] = np.asarray(self.method.bn_alpha(self.frames_adapted), np.float32)
        return feeds

    def process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None = None) -> FrameResult:
        """rgb uint8 H×W×3, sparse float32 H×W metres, at the bundle's input size."""
        with _torch_threads(self.layer_threads):
            return self._process(rgb, sparse, index)

    def _process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None) -> FrameResult:
        t_frame = time.perf_counter()
        index = self.stats.frames if index is None else index
        timings = dict.fromkeys(STAGES, 0.0)
        events: list[Event] = []
        adapts = self.method.adapts
        probe = adapts and self.monitor.is_probe(index)
        held = None
        if probe:  # the held-out points leave the input, so the loss constants never see them either
            sparse_in, held = self.monitor.split(np.asarray(sparse, np.float32))
        else:
            sparse_in = sparse

        t = time.perf_counter()
        enc = dict(zip(self._encode_outputs, self.encode.run(None, {"rgb": rgb_to_input(rgb),
                                                                     "sparse": sparse_to_input(sparse_in)})))
        feats = {k: enc[k] for k in self._feature_names}
        image_feature = torch.from_numpy(enc["image_feature"])  # a view: ORT's output buffer, no copy
        timings["encode"] = _ms(t)

        # frames not adapted on: too few sparse points, or the monitor paused adaptation
        skip = None
        if adapts and int(np.count_nonzero(sparse_in > 0)) < self.guard.config.min_sparse_points:
            skip = "sparse-skip"
            self.stats.sparse_skipped += 1
            events.append(self._event(index, "sparse-skip", f"{int(np.count_nonzero(sparse_in > 0))} sparse points "
                                      f"< {self.guard.config.min_sparse_points}: predicted, not adapted on"))
        elif adapts and self.monitor.paused(index):
            skip = "paused"
            self.stats.paused_frames += 1

        steps, losses, depth, last_out = 0, {}, None, None
        n_steps = self._planned_steps(index, t_frame, events) if skip is None else 0
        if n_steps:
            constants = self._feeds("adapt", {**feats, **{k: enc[k] for k in LOSS_CONSTANTS}, **self.weights})
            start = self._full_snapshot() if self.guard.config.enabled else None  # undone if the loss runs away
            first_loss = None
            for k in range(n_steps):
                t = time.perf_counter()
                p_t = self._proxy_target(feats)  # every step: the layer (and BN affine) changed since the last one
                timings["proxy_target"] += _ms(t)
                t = time.perf_counter()
                a = self.layer(image_feature)
                out = self.adapt.run(None, {"adapted_feature": a.detach().numpy(), **constants, "p_t": p_t,
                                            **self._bn_feeds("adapt")})
                out = dict(zip(self._adapt_outputs, out))
                timings["adapt_step"] += _ms(t)
                t = time.perf_counter()
                ok = self._apply_gradients(a, out, index, events)
                timings["backward_optimizer"] += _ms(t)
                losses = {name: float(out[name]) for name in self._loss_terms}
                first_loss = losses["loss"] if first_loss is None else first_loss
                if ok:
                    steps += 1
                    depth, last_out = out["depth"], out
                self._step_ms = _ema(self._step_ms, (timings["proxy_target"] + timings["adapt_step"] +
                                                     timings["backward_optimizer"]) / (k + 1))
            why = self.guard.check_frame(first_loss, losses.get("loss"))
            if why and start is not None:
                self._restore_snapshot(start)  # weights, statistics and Adam state as the frame found them
                self.stats.frames_undone += 1
                events.append(self._event(index, "frame-undone", f"{why}; its {steps} steps undone"))
                steps, depth = 0, None
            elif why := self.guard.check_loss(losses.get("loss", float("nan"))):
                events.append(self._recover(index, "divergence", why))
                depth = None

        if self.mode == "adapt-then-predict" or depth is None or steps == 0:
            t = time.perf_counter()
            depth, last_out = self._predict(image_feature, feats)
            timings["predict"] = _ms(t)
            self._predict_ms = _ema(self._predict_ms, timings["predict"])
        if adapts and skip is None:
            self._carry_bn_statistics(last_out)
            self.frames_adapted += 1
        depth = depth[0, 0]
        if adapts and skip != "sparse-skip":  # a frame without points predicts the prior: not the weights' fault
            why = self.guard.check_prediction(depth, self.profile["min_depth"], self.profile["max_depth"])
            if why:
                events.append(self._recover(index, "collapse", why))
                depth = self._predict(image_feature, feats)[0][0, 0]
            elif skip is None and steps and self.guard.snapshot_due():
                self.guard.keep(self._full_snapshot())
                self.stats.snapshots += 1
        monitor = None
        if probe:
            t = time.perf_counter()
            monitor = self._probe(depth, image_feature, feats, sparse, held, index, skip, events)
            # what the frame delivers sees every sparse point: the held-out ones only had to stay out of the loss
            # and of the scored pass (predicting from 80 % of the points made every probe frame worse: +2.8 % MAE
            # on tum_fr1_rpy_late for every adapting method, whatever its lr)
            enc = dict(zip(self._encode_outputs, self.encode.run(None, {"rgb": rgb_to_input(rgb),
                                                                         "sparse": sparse_to_input(sparse)})))
            feats = {k: enc[k] for k in self._feature_names}
            depth = self._predict(torch.from_numpy(enc["image_feature"]), feats)[0][0, 0]
            timings["monitor"] = _ms(t)
        self.stats.frames += 1
        self.stats.steps += steps
        timings["total"] = _ms(t_frame)
        return FrameResult(depth, losses, timings, steps, events, monitor)

    # -- helpers -----------------------------------------------------------------------------------------
    def _proxy_target(self, feats: dict[str, np.ndarray]) -> np.ndarray:
        if self.proxy is None:
            return self._no_proxy_target  # ignored by the graph when w_proxy = 0
        with torch.no_grad():
            a_null = self.layer(self.null_feature).numpy()
        return self.proxy.run(None, {"adapted_null_feature": a_null, **self._feeds("proxy", feats),
                                     **self._bn_feeds("proxy")})[0]

    def _feeds(self, graph: str, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The tensors a graph takes (a frame's features and hoisted tensors go to the graphs that read them)."""
        names = self._inputs[graph]
        return {k: v for k, v in tensors.items() if k in names}

    def _predict(self, image_feature: torch.Tensor, feats: dict[str, np.ndarray], source: bool = False
                 ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        layer = self.source_layer if source else self.layer
        with torch.no_grad():
            a = layer(image_feature).numpy()
        out = self.predict.run(None, {"adapted_feature": a, **self._feeds("predict", feats),
                                      **self._bn_feeds("predict", source)})
        out = dict(zip(self._predict_outputs, out))
        return out["depth"], out

    def _carry_bn_statistics(self, out: dict[str, np.ndarray] | None) -> None:
        """DUA: the running statistics become the mixture this frame's prediction normalised with."""
        if not (self.stream_bn and self.method.bn_track and out is not None):
            return
        alpha = np.float32(self.method.bn_alpha(self.frames_adapted))
        for n, v in self.bn_stats.items():
            path, stat = n[len(BN_PREFIX):].rsplit(".", 1)
            frame = out[f"{BN_BATCH_PREFIX}{path}.{'mean' if stat == 'running_mean' else 'var'}"]
            self.bn_stats[n] = ((1 - alpha) * v + alpha * frame).astype(np.float32)

    def _probe(self, depth: np.ndarray, image_feature: torch.Tensor, feats: dict[str, np.ndarray],
               sparse: np.ndarray, held: np.ndarray, index: int, skip: str | None,
               events: list[Event]) -> dict[str, float]:
        """Score adapted and source predictions on the held-out points; reset and pause when adapted is worse."""
        source_depth = self._predict(image_feature, feats, source=True)[0][0, 0]
        h = held.reshape(depth.shape)
        figures = {"heldout_err_adapted_mm": self.monitor.error_mm(depth, sparse, h),
                   "heldout_err_source_mm": self.monitor.error_mm(source_depth, sparse, h),
                   "heldout_points": float(h.sum())}
        self.stats.monitor_probes += 1
        if skip is None:  # while paused the weights are the source's: nothing to learn from the comparison
            why = self.monitor.record(figures["heldout_err_adapted_mm"], figures["heldout_err_source_mm"],
                                      int(h.sum()), index)
            if why:
                self.stats.monitor_actions += 1
                self.stats.restores += 1
                self._load_weights(self._source)
                self.optimizer = self._make_optimizer()
                self.frames_adapted = 0
                self.guard.reset()
                events.append(self._event(index, "monitor-reset", f"{why}; source weights restored"))
        return figures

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

    def _recover(self, index: int, kind: str, why: str) -> Event:
        """Roll back to the last good snapshot; reset to source when there is none or it failed already."""
        self.stats.restores += 1
        snap = self.guard.fallback()
        if snap is not None:
            self._restore_snapshot(snap)
            self.stats.rollbacks += 1
            return self._event(index, kind, f"{why}; rolled back to the last good snapshot")
        self.reset()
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
