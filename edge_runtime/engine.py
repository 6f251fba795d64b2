"""The edge engine: the frozen network forward and backward in onnxruntime, only the adaptation layer
(and, for the full variant, the decoder BatchNorm affine tensors and statistics) in torch.

Per frame: `encode` once; then `inner_iter` steps of: the proxy target p_t (the stored null-image feature through
the current layer, recomputed every step because the layer changes between steps, as in the reference and the
official code) → layer forward (torch) → `adapt_step` (onnxruntime: loss and ∂loss/∂a) → `a.backward(grad)` →
Adam; then `predict` with the updated layer (adapt-then-predict), or the last step's depth (`low-latency`: no
extra pass). Everything constant per bundle (sessions, null feature, the layer's graph) is built once; everything
constant per frame (encoder features, loss masks, edge weights) once a frame.

Safety at batch 1 (guard.py, monitor.py): a frame with fewer than `min_sparse_points` sparse points is predicted
with the current weights and not adapted on ("sparse-skip"); a frame whose updated weights fit it worse than the
weights it started from (judged on the delivered prediction, so at one inner step too; in low-latency mode the last
update is judged on the next frame, its weights and the ones before it on that frame's constants) is undone; any
exception inside a frame restores the frame's start (weights, BN statistics, Adam's moments and step, the monitor,
the guard, a pending low-latency update), or the source weights when the monitor had already acted on it; a
divergence or collapse rolls back to the last good snapshot (taken while the loss is stable), or resets to the
source when that fails too; on probe frames the accuracy monitor tests what adaptation carried in (the frame's
first forward) against the source weights on held-out tiles, and pauses adaptation, or resets it, when it is
significantly worse (docs/SAFETY.md).

Full variant BatchNorm (methods.py): the decoder BNs normalise with (1−α_t)·running + α_t·frame statistics; the
engine feeds the running statistics and α_t and, for methods that track them, carries the predict pass's mixture
over to the next frame (DUA), exactly as export/reference.py does.

The torch side runs its few small ops on one thread (`layer_threads`), and Adam and the layer's backward avoid
torch.optim's and torch.autograd.backward's imports (optimizer.py); why: docs/PERFORMANCE.md.
"""
from __future__ import annotations

import copy
import hashlib
import json
import time
from typing import Any

import numpy as np
import torch

from .bundle import (BN_ALPHA, BN_BATCH_PREFIX, BN_PREFIX, BN_STAT_SUFFIXES, FEATURES, HOISTED_PREFIX,
                     LOSS_CONSTANTS, Bundle, rgb_to_input, sparse_to_input)
from .guard import DivergenceGuard, Event, GuardConfig, fit_loss
from .layer import make_adaptation_layer
from .methods import MethodSpec
from .monitor import PAUSE, RESET, AccuracyMonitor, MonitorConfig
from .optimizer import Adam, backward, backward_function, torch_threads
from .results import EngineStats, Frame, FrameResult
from .statefile import StateError, load_engine_state, save_engine_state

MODES = ("adapt-then-predict", "low-latency")
STAGES = ("encode", "proxy_target", "adapt_step", "backward_optimizer", "predict", "monitor")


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
        self._scratch_layer = copy.deepcopy(self.layer).requires_grad_(False)  # a snapshot's prediction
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
        self.bn_schedule_t = 0  # the BN momentum schedule's t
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
        self.clock = 0  # frames processed since the source weights (a resumed engine continues it): the schedule
        self._pending: dict[str, Any] | None = None  # low-latency: the update the next frame judges (its start)
        self._action: str | None = None  # what the monitor did on the frame being processed (monitor.PAUSE / RESET)
        self.resume_note: str | None = None
        self.backward_api = backward_function()[1]  # the private autograd call self-tested once, or the public one

    # -- state -------------------------------------------------------------------------------------------
    def _make_optimizer(self) -> Adam | None:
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

    def reset(self, frame: int | None = None, why: str = "episodic reset", kind: str = "reset") -> Event | None:
        """Back to the source: weights and statistics bit-exactly, a fresh optimiser (at the monitor's current
        learning-rate scale), the BN schedule at t = 0, no loss history or snapshot. The one way the engine
        returns to the source (episodic reset, the guard's last resort, the monitor's action, a refused state);
        the monitor's pause and back-off are kept. With `frame`, the event it records."""
        self._load_weights(self._source)
        self.optimizer = self._make_optimizer()
        self.bn_schedule_t = 0
        self.guard.clear()
        self.monitor.forget_window()
        self._pending = None
        return self._event(frame, kind, why) if frame is not None else None

    def _full_snapshot(self) -> dict[str, Any]:
        """Weights, statistics, Adam's state (moments and step) and the schedule position."""
        opt = copy.deepcopy(self.optimizer.state) if self.optimizer is not None else None
        return {"weights": self._snapshot(), "optimizer": opt, "bn_schedule_t": self.bn_schedule_t}

    def _restore_snapshot(self, snap: dict[str, Any]) -> None:
        self._load_weights(snap["weights"])
        if self.optimizer is not None:
            self.optimizer.state = copy.deepcopy(snap["optimizer"])
        self.bn_schedule_t = snap["bn_schedule_t"]

    def _frame_snapshot(self) -> dict[str, Any]:
        """All a frame may change but its counters: the weights with Adam and the schedule, the monitor, the guard
        and a pending low-latency update; what an exception inside the frame restores."""
        return {"state": self._full_snapshot(), "monitor": self.monitor.snapshot(), "guard": self.guard.snapshot(),
                "pending": self._pending}

    def _undo_frame(self, snap: dict[str, Any]) -> None:
        """A frame failed: back to its start; when the monitor had acted on it, the action stands and the source
        weights predict (never the weights it rejected)."""
        acted, monitor = self._action, self.monitor.snapshot()
        self._restore_snapshot(snap["state"])
        self.guard.restore(snap["guard"])
        self._pending = snap["pending"]
        if acted:
            self.monitor.restore(monitor)
            self.reset()
        else:
            self.monitor.restore(snap["monitor"])
        if self.optimizer is not None:
            self.optimizer.param_groups[0]["lr"] = self.method.lr * self.monitor.lr_scale

    def _start_afresh(self) -> None:
        """Exactly as a newly built engine: source weights, a new optimiser, monitor, guard and counters, the
        clock and the budget estimates at zero."""
        self.monitor = AccuracyMonitor(self.monitor.config)
        self.guard = DivergenceGuard(self.guard.config)
        self.stats = EngineStats()
        self.clock, self._step_ms, self._predict_ms = 0, None, None
        self.reset()

    def _event(self, frame: int, kind: str, detail: str) -> Event:
        ev = Event(frame, kind, detail)
        self.stats.events.append(ev)
        return ev

    def state_identity(self) -> dict[str, Any]:
        """What a state file must match: the bundle's files (by their hashes), the method and the variant."""
        files = json.dumps(self.bundle.manifest["files"], sort_keys=True).encode()
        return {"bundle": hashlib.sha256(files).hexdigest()[:16], "method": self.method.name, "variant": self.variant}

    def save_state(self, path: str) -> None:
        """Weights, Adam state, and what a resumed engine needs to go on as if uninterrupted (statefile.py)."""
        save_engine_state(self, path)

    def load_state(self, path: str) -> str | None:
        """Resume from a state file; on a corrupt or mismatched file keep the source weights and say why
        (statefile.load_engine_state: what is restored, what stays as configured)."""
        try:
            self.resume_note = load_engine_state(self, path)
        except (StateError, KeyError, RuntimeError, ValueError, TypeError) as exc:
            self.resume_note = None
            self._start_afresh()  # a load that failed half-way leaves nothing of the file behind
            msg = f"{exc}; using the source weights" if isinstance(exc, StateError) else \
                f"{path}: state does not fit this bundle ({type(exc).__name__}: {exc}); using the source weights"
            self._event(self.stats.frames, "state-load-failed", msg)
            return msg
        return None

    # -- one frame ---------------------------------------------------------------------------------------
    def process(self, rgb: np.ndarray, sparse: np.ndarray, index: int | None = None) -> FrameResult:
        """rgb uint8 H×W×3, sparse float32 H×W metres, at the bundle's input size. `index` labels the frame's
        events; the monitor's schedule runs on the engine's own clock (it continues across a resume)."""
        with torch_threads(self.layer_threads):
            return self._process(rgb, sparse, self.clock if index is None else index)

    def _process(self, rgb: np.ndarray, sparse: np.ndarray, index: int) -> FrameResult:
        t_frame, clock = time.perf_counter(), self.clock
        timings, events = dict.fromkeys(STAGES, 0.0), []
        sparse = np.asarray(sparse, np.float32)
        start = self._frame_snapshot() if self.method.adapts else None
        self._action = None
        try:  # any exception inside the frame leaves the engine as the frame found it
            skip = self._skip_reason(sparse, clock, index, events)
            probe = skip is None and self.monitor.is_probe(clock)
            # the held-out tiles leave the input, so the loss constants never see them either
            sparse_in, held = self.monitor.split(sparse) if probe else (sparse, None)
            probe = probe and bool((held >= 0).any())
            frame = deliver = self._encode(rgb, sparse_in, timings)
            if probe and self.mode == "adapt-then-predict":  # what the frame delivers sees every sparse point
                t = time.perf_counter()
                deliver = self._encode(rgb, sparse, {})
                timings["monitor"] += _ms(t)
            steps, losses, depth, out, carried = self._adapt_and_predict(frame, deliver, skip, index, t_frame,
                                                                         timings, events)
            depth = self._checked(depth, deliver, skip, steps, index, events)
            monitor = None
            if probe:
                t = time.perf_counter()
                monitor = self._probe(carried, frame, sparse, held, index, events)
                if self._action:  # the weights that predicted this frame were just rejected
                    depth = self._predict(deliver, source=True)[0][0, 0]
                timings["monitor"] += _ms(t)
        except BaseException:
            if start is not None:
                self._undo_frame(start)
            raise
        self.clock += 1
        self.stats.frames += 1
        self.stats.steps += steps
        self.stats.frames_adapted += bool(steps)
        self.stats.lr_scale = self.monitor.lr_scale
        timings["total"] = _ms(t_frame)
        return FrameResult(depth, losses, timings, steps, events, monitor,
                           skip if skip in ("paused", "sparse-skip") else None, self.monitor.lr_scale)

    def _encode(self, rgb: np.ndarray, sparse: np.ndarray, timings: dict[str, float]) -> Frame:
        t = time.perf_counter()
        enc = dict(zip(self._encode_outputs, self.encode.run(None, {"rgb": rgb_to_input(rgb),
                                                                     "sparse": sparse_to_input(sparse)})))
        # image_feature: a view of ORT's output buffer, no copy
        frame = Frame(torch.from_numpy(enc["image_feature"]), {k: enc[k] for k in self._feature_names},
                      {k: enc[k] for k in LOSS_CONSTANTS if k in enc})
        timings["encode"] = _ms(t)
        return frame

    def _skip_reason(self, sparse: np.ndarray, clock: int, index: int, events: list[Event]) -> str | None:
        """Why this frame is not adapted on (too few sparse points, the monitor paused adaptation), or None."""
        if not self.method.adapts:
            return "not adapting"
        points, need = int(np.count_nonzero(sparse > 0)), self.guard.config.min_sparse_points
        if points < need:
            self.stats.sparse_skipped += 1
            events.append(self._event(index, "sparse-skip", f"{points} sparse points < {need}: predicted, not "
                                                            "adapted on"))
            return "sparse-skip"
        if self.monitor.paused(clock):
            self.stats.paused_frames += 1
            return "paused"
        return None

    def _adapt_and_predict(self, frame: Frame, deliver: Frame, skip: str | None, index: int, t_frame: float,
                           timings: dict[str, float], events: list[Event]
                           ) -> tuple[int, dict[str, float], np.ndarray, dict[str, np.ndarray] | None, np.ndarray | None]:
        """The inner steps (on `frame`), the undo and the delivered prediction (from `deliver`'s encoding): (steps
        kept, losses of the last step, depth 1×1×H×W, the outputs of the pass that predicted it, the first step's
        depth: what the weights carried into the frame predict, None without steps)."""
        if skip == "paused":  # adaptation paused: the source weights predict, the adapted ones wait unchanged
            depth, out = self._timed_predict(deliver, timings, source=True)
            return 0, {}, depth, out, None
        n_steps = self._planned_steps(index, t_frame, events) if skip is None else 0
        steps, losses, first_fit, depth, out, carried = 0, {}, None, None, None, None
        if n_steps:
            start, steps, losses, first_out, last_out = self._steps(frame, n_steps, index, timings, events)
            first_fit, carried = self._fit(first_out["depth"], frame), first_out["depth"]
            if self.mode == "low-latency" and steps:
                # the last step's forward is the prediction (weights after steps 1..n-1, judged below); the
                # last update itself is first seen, and judged, by the next frame
                self._pending = start
                depth, out = last_out["depth"], last_out
        if depth is None:
            depth, out = self._timed_predict(deliver, timings)
        why = self.guard.check_delivered(first_fit, self._fit(depth, frame)) if steps else None
        if why:
            self._restore_snapshot(start)  # weights, statistics and Adam state as the frame found them
            self._pending = None
            self.stats.frames_undone += 1
            events.append(self._event(index, "frame-undone", f"{why}; its {steps} steps undone"))
            steps = 0
            depth, out = self._timed_predict(deliver, timings)
        elif steps and (why := self.guard.check_loss(losses.get("loss", float("nan")))):
            events.append(self._recover(index, "divergence", why))
            steps = 0
            depth, out = self._timed_predict(deliver, timings)
        if skip is None:
            self._carry_bn_statistics(out)
            self.bn_schedule_t += 1
        return steps, losses, depth, out, carried

    def _steps(self, frame: Frame, n_steps: int, index: int, timings: dict[str, float], events: list[Event]
               ) -> tuple[dict[str, Any], int, dict[str, float], dict[str, np.ndarray], dict[str, np.ndarray]]:
        """`n_steps` inner steps: (the state they started from, steps applied, losses of the last step, the first
        and the last step's outputs)."""
        constants = self._feeds("adapt", {**frame.feats, **frame.constants, **self.weights})
        steps, losses, first, start = 0, {}, None, None
        for k in range(n_steps):
            a, out = self._forward(frame, constants, timings)
            if k == 0:
                if self._judge_pending(out, frame, index, events):  # the previous frame's update was undone
                    a, out = self._forward(frame, constants, timings)
                first, start = out, self._full_snapshot()
            t = time.perf_counter()
            steps += self._apply_gradients(a, out, index, events)
            timings["backward_optimizer"] += _ms(t)
            losses = {name: float(out[name]) for name in self._loss_terms}
            self._step_ms = _ema(self._step_ms, (timings["proxy_target"] + timings["adapt_step"] +
                                                 timings["backward_optimizer"]) / (k + 1))
        return start, steps, losses, first, out

    def _forward(self, frame: Frame, constants: dict[str, np.ndarray], timings: dict[str, float]
                 ) -> tuple[torch.Tensor, dict[str, np.ndarray]]:
        """One step's forward: the proxy target, the layer (torch), adapt_step (loss, gradients, depth)."""
        t = time.perf_counter()
        p_t = self._proxy_target(frame.feats)  # every step: the layer (and BN affine) changed since the last one
        timings["proxy_target"] += _ms(t)
        t = time.perf_counter()
        a = self.layer(frame.image_feature)
        out = self.adapt.run(None, {"adapted_feature": a.detach().numpy(), **constants, "p_t": p_t,
                                    **self._bn_feeds("adapt")})
        timings["adapt_step"] += _ms(t)
        return a, dict(zip(self._adapt_outputs, out))

    def _judge_pending(self, out: dict[str, np.ndarray], frame: Frame, index: int, events: list[Event]) -> bool:
        """Low-latency mode: the previous frame's last update is first seen here (this frame's first forward).
        Undo that frame when its weights fit this frame worse than the weights that frame started from, both on
        this frame's constants (one predict pass with the start weights). True when undone."""
        pending, self._pending = self._pending, None
        if pending is None:
            return False
        fit_before = self._fit(self._predict_with(frame, pending), frame)
        why = self.guard.check_delivered(fit_before, self._fit(out["depth"], frame))
        if not why:
            return False
        self._restore_snapshot(pending)
        self.stats.frames_undone += 1
        self.stats.frames_adapted -= 1
        events.append(self._event(index, "frame-undone", f"frame {index - 1}'s update, seen by frame {index}: {why}"))
        return True

    def _checked(self, depth: np.ndarray, frame: Frame, skip: str | None, steps: int, index: int,
                 events: list[Event]) -> np.ndarray:
        """The collapse check on what the frame delivers (H×W), and the last-good snapshot when due."""
        depth = depth[0, 0]
        if skip is None:  # a frame without points predicts the prior, a paused one the source: not the weights' fault
            why = self.guard.check_prediction(depth, self.profile["min_depth"], self.profile["max_depth"])
            if why:
                events.append(self._recover(index, "collapse", why))
                return self._predict(frame)[0][0, 0]
            if skip is None and steps and self.guard.snapshot_due():
                self.guard.keep(self._full_snapshot())
                self.stats.snapshots += 1
        return depth

    def _probe(self, carried: np.ndarray | None, frame: Frame, sparse: np.ndarray, labels: np.ndarray, index: int,
               events: list[Event]) -> dict[str, float]:
        """Score what adaptation carried in (the first step's prediction, or the current weights' when the frame
        ran no step) against the source weights, on the held-out tiles of the same input (one predict pass);
        monitor.py decides; pause, or reset to the source and pause, when it acts."""
        if carried is None:
            carried = self._predict(frame)[0]
        source_depth = self._predict(frame, source=True)[0][0, 0]
        adapted = carried[0, 0]
        ea, es = self.monitor.score(adapted, source_depth, sparse.reshape(adapted.shape), labels)
        figures = {"heldout_err_adapted_mm": float(ea.mean()), "heldout_err_source_mm": float(es.mean()),
                   "heldout_points": float((labels >= 0).sum()), "heldout_tiles": float(ea.size)}
        self.stats.monitor_probes += 1
        decision = self.monitor.record(ea, es, self.clock)
        figures.update(heldout_p=decision["heldout_p"], heldout_p_margin=decision["heldout_p_margin"],
                       heldout_worse_share=decision["heldout_worse_share"],
                       monitor_action={None: 0.0, PAUSE: 1.0, RESET: 2.0}[decision["act"]])
        self._action = decision["act"]
        if decision["act"] == RESET:
            self.stats.monitor_actions += 1
            self.stats.monitor_resets += 1
            events.append(self.reset(index, f"{decision['why']}; source weights restored", "monitor-reset"))
        elif decision["act"] == PAUSE:
            self.stats.monitor_actions += 1
            self.stats.monitor_pauses += 1
            events.append(self._event(index, "monitor-pause", f"{decision['why']}; the adapted weights are kept, "
                                                              "the source weights predict meanwhile"))
        if self.optimizer is not None:  # an action, or a run of good windows, changed the back-off
            self.optimizer.param_groups[0]["lr"] = self.method.lr * self.monitor.lr_scale
        return figures

    # -- helpers -----------------------------------------------------------------------------------------
    def _bn_feeds(self, graph: str, source: bool = False) -> dict[str, np.ndarray]:
        """The BN inputs `graph` takes: affine, running statistics and α_t (source: the source values, α = 0)."""
        names = self._inputs[graph]
        if source:
            feeds = {n: v.numpy() for n, v in self._source.items() if n in names}
            return {**feeds, **({BN_ALPHA: np.asarray(0.0, np.float32)} if BN_ALPHA in names else {})}
        feeds = {n: p.detach().numpy() for n, p in self.bn.items() if n in names}
        feeds.update({n: v for n, v in self.bn_stats.items() if n in names})
        if BN_ALPHA in names:
            feeds[BN_ALPHA] = np.asarray(self.method.bn_alpha(self.bn_schedule_t), np.float32)
        return feeds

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

    def _predict(self, frame: Frame, source: bool = False) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        layer = self.source_layer if source else self.layer
        with torch.no_grad():
            a = layer(frame.image_feature).numpy()
        out = self.predict.run(None, {"adapted_feature": a, **self._feeds("predict", frame.feats),
                                      **self._bn_feeds("predict", source)})
        out = dict(zip(self._predict_outputs, out))
        return out["depth"], out

    def _predict_with(self, frame: Frame, snap: dict[str, Any]) -> np.ndarray:
        """The depth a snapshot's weights predict (a scratch copy of the layer: the live one keeps its autograd
        graph)."""
        weights = snap["weights"]
        with torch.no_grad():
            self._scratch_layer.load_state_dict({k[len("adapter."):]: v for k, v in weights.items()
                                                 if k.startswith("adapter.")})
            a = self._scratch_layer(frame.image_feature).numpy()
        names = self._inputs["predict"]
        feeds = {n: v.numpy() for n, v in weights.items() if n in names}
        if BN_ALPHA in names:
            feeds[BN_ALPHA] = np.asarray(self.method.bn_alpha(snap["bn_schedule_t"]), np.float32)
        out = self.predict.run(None, {"adapted_feature": a, **self._feeds("predict", frame.feats), **feeds})
        return dict(zip(self._predict_outputs, out))["depth"]

    def _timed_predict(self, frame: Frame, timings: dict[str, float], source: bool = False
                       ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        t = time.perf_counter()
        out = self._predict(frame, source)
        timings["predict"] += _ms(t)
        self._predict_ms = _ema(self._predict_ms, timings["predict"])
        return out

    def _fit(self, depth: np.ndarray, frame: Frame) -> float:
        c = frame.constants
        return fit_loss(depth, c["z"], c["z_valid"], c["edge_wx"], c["edge_wy"], self.method.w_z, self.method.w_sm)

    def _carry_bn_statistics(self, out: dict[str, np.ndarray] | None) -> None:
        """DUA: the running statistics become the mixture this frame's prediction normalised with."""
        if not (self.stream_bn and self.method.bn_track and out is not None):
            return
        alpha = np.float32(self.method.bn_alpha(self.bn_schedule_t))
        for n, v in self.bn_stats.items():
            path, stat = n[len(BN_PREFIX):].rsplit(".", 1)
            frame = out[f"{BN_BATCH_PREFIX}{path}.{'mean' if stat == 'running_mean' else 'var'}"]
            self.bn_stats[n] = ((1 - alpha) * v + alpha * frame).astype(np.float32)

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
            backward(a, torch.from_numpy(out["grad_adapted_feature"]))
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
        self.stats.guard_resets += 1
        return self.reset(index, f"{why}; source weights restored", kind)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def _ema(prev: float | None, value: float, alpha: float = 0.2) -> float:
    return value if prev is None else (1 - alpha) * prev + alpha * value
