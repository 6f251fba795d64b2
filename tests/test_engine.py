"""The edge engine against the torch reference, its caching, guards and state files."""
import numpy as np
import pytest
import torch

from proxytta_edge.edge_runtime.engine import Engine
from proxytta_edge.edge_runtime.guard import GuardConfig
from proxytta_edge.edge_runtime.methods import DUA, methods_from_manifest
from proxytta_edge.edge_runtime.monitor import MonitorConfig
from proxytta_edge.export.torch_backend import TorchBackend
from tests.conftest import TINY_STREAM, tiny_model



def spec(bundle, name, **kw):
    return methods_from_manifest(bundle.presets)[name].with_overrides(**kw)


class CountingSession:
    """A real onnxruntime session that counts its runs."""

    def __init__(self, session):
        self.session, self.calls = session, 0

    def run(self, *a, **kw):
        self.calls += 1
        return self.session.run(*a, **kw)

    def __getattr__(self, name):
        return getattr(self.session, name)


# every method the engine runs, and the stream BatchNorm schedules of the full variant
ENGINE_METHODS = {
    "lz": {}, "lz-lsm": {}, "proxytta-fast": {}, "proxytta": {}, "bn-adapt-loss": {},
    "proxytta/dua": dict(bn="stream-decoder", **DUA),
    "bn-adapt-loss/frame": dict(bn="stream-decoder", bn_momentum=1.0),
    "proxytta/schneider": dict(bn="stream-decoder", bn_momentum=1 / 17),
}


def _ref_state(ref):
    m = ref.adaptation.model
    out = {f"adapter.{k}": v for k, v in m.adapter.state_dict().items()}
    for path, bn in m.decoder_batchnorms().items():
        for attr in ("weight", "bias", "running_mean", "running_var"):
            out[f"bn.{path}.{attr}"] = getattr(bn, attr).detach()
    return out


@pytest.mark.parametrize("name", list(ENGINE_METHODS))
def test_engine_equals_the_torch_reference_on_the_weights(bundle, frames, name):
    """3 frames × 3 inner steps at lr 1e-2 (the shipped step count at a large lr): the loop is the same algorithm,
    the proxy target recomputed at every step, BN statistics carried the same way."""
    model, heads = tiny_model()
    s = spec(bundle, name.split("/")[0], inner_iter=3, lr=1e-2, **ENGINE_METHODS[name])
    eng = Engine(bundle, s, monitor=MonitorConfig(every=0))
    ref = TorchBackend(model, heads, s)
    for f in frames[:3]:
        e, r = eng.process(f.rgb, f.sparse), ref.process(f.rgb, f.sparse)
        assert e.steps == r.steps == 3
    for k in r.losses:
        assert e.losses[k] == pytest.approx(r.losses[k], rel=1e-3, abs=1e-5)
    theirs, ours = _ref_state(ref), eng.weights_state()
    moved = 0
    for k, v in ours.items():
        src = eng._source[k]
        scale = float((theirs[k] - src).abs().max()) + 1e-6  # how far adaptation moved the tensor
        assert float((v - theirs[k]).abs().max()) <= 0.02 * scale + 1e-5, k
        moved += not torch.equal(v, src)
    assert moved >= (2 if s.updates_adapter else 0) + (2 if s.updates_decoder_bn else 0)
    if s.bn_track:
        assert any(not torch.equal(ours[k], eng._source[k]) for k in ours if k.endswith("running_mean"))
    assert np.abs(e.depth - r.depth).max() < 1e-3


def test_encode_runs_once_per_frame_whatever_the_inner_steps(bundle, frames):
    eng = Engine(bundle, spec(bundle, "proxytta-fast", inner_iter=3))
    counters = {n: CountingSession(getattr(eng, n)) for n in ("encode", "proxy", "adapt", "predict")}
    for n, c in counters.items():
        setattr(eng, n, c)
    for f in frames[:2]:
        res = eng.process(f.rgb, f.sparse)
        assert res.steps == 3
    assert counters["encode"].calls == 2
    assert counters["proxy"].calls == 6  # the proxy target at every step: the layer changes between steps
    assert counters["adapt"].calls == 6
    assert counters["predict"].calls == 2
    low = Engine(bundle, spec(bundle, "proxytta-fast", inner_iter=2), mode="low-latency")
    low.predict = CountingSession(low.predict)
    low.process(frames[0].rgb, frames[0].sparse)
    assert low.predict.calls == 0  # the last step's forward pass is the prediction


def test_nan_in_loss_never_reaches_the_weights(bundle, frames):
    eng = Engine(bundle, spec(bundle, "lz", w_z=float("nan"), inner_iter=2, lr=1e-2))
    before = {k: v.clone() for k, v in eng.layer.state_dict().items()}
    res = eng.process(frames[0].rgb, frames[0].sparse)
    assert eng.stats.nan_steps == 2 and res.steps == 0
    assert all(torch.equal(before[k], v) for k, v in eng.layer.state_dict().items())
    assert np.isfinite(res.depth).all()  # predicted with the untouched layer
    assert [e.kind for e in res.events] == ["nan-step", "nan-step"]


def test_guard_fires_on_forced_divergence_and_restores_source_bit_exactly(bundle, frames):
    eng = Engine(bundle, spec(bundle, "lz-lsm", lr=1e-3, inner_iter=1), guard=GuardConfig(warmup=2))
    source = {k: v.clone() for k, v in eng.layer.state_dict().items()}
    for k in range(3):
        assert not eng.process(frames[k].rgb, frames[k].sparse, k).events
    with torch.no_grad():  # a runaway update: the layer's output blows up
        eng.layer.weight.mul_(1e6)
    res = eng.process(frames[3].rgb, frames[3].sparse, 3)
    kinds = [e.kind for e in res.events]
    assert kinds and kinds[0] in ("divergence", "collapse") and res.events[0].frame == 3
    assert eng.stats.restores == 1
    assert all(torch.equal(source[k], v) for k, v in eng.layer.state_dict().items())


def test_episodic_reset_restores_source(bundle, frames):
    eng = Engine(bundle, spec(bundle, "proxytta", lr=1e-2, inner_iter=1))
    src = {k: v.clone() for k, v in eng.weights_state().items()}
    eng.process(frames[0].rgb, frames[0].sparse)
    assert any(not torch.equal(src[k], v) for k, v in eng.weights_state().items())
    eng.reset(frame=1)
    assert all(torch.equal(src[k], v) for k, v in eng.weights_state().items())
    assert eng.stats.events[-1].kind == "reset"


def test_state_round_trip_and_resume(bundle, frames, tmp_path):
    s = spec(bundle, "proxytta-fast", lr=1e-2, inner_iter=1)
    a = Engine(bundle, s)
    for f in frames[:2]:
        a.process(f.rgb, f.sparse)
    path = tmp_path / "state.safetensors"
    a.save_state(str(path))
    b = Engine(bundle, s)
    assert b.load_state(str(path)) is None
    assert all(torch.equal(a.weights_state()[k], v) for k, v in b.weights_state().items())
    # both continue identically: the optimiser moments came back too
    ra, rb = a.process(frames[2].rgb, frames[2].sparse), b.process(frames[2].rgb, frames[2].sparse)
    assert np.array_equal(ra.depth, rb.depth)


def test_corrupt_or_mismatched_state_is_refused_and_source_used(bundle, frames, tmp_path):
    s = spec(bundle, "proxytta-fast", lr=1e-2, inner_iter=1)
    a = Engine(bundle, s)
    a.process(frames[0].rgb, frames[0].sparse)
    path = tmp_path / "state.safetensors"
    a.save_state(str(path))
    # a crash mid-write leaves only a temporary file beside the good one: the good one still loads
    (tmp_path / ".state.safetensors.12345.tmp").write_bytes(path.read_bytes()[:100])
    assert Engine(bundle, s).load_state(str(path)) is None
    # a truncated (corrupt) file is refused with a clear message
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    fresh = Engine(bundle, s)
    msg = fresh.load_state(str(path))
    assert msg and "corrupt" in msg and "source weights" in msg
    assert all(torch.equal(fresh._source[k], v) for k, v in fresh.weights_state().items())
    # a state saved for another method is refused
    other = tmp_path / "other.safetensors"
    a.save_state(str(other))
    msg = Engine(bundle, spec(bundle, "lz")).load_state(str(other))
    assert msg and "method" in msg


def test_budget_skips_adaptation_to_hold_the_deadline(bundle, frames):
    eng = Engine(bundle, spec(bundle, "proxytta-fast", inner_iter=3), budget_ms=1e-3)
    for k, f in enumerate(frames[:3]):
        eng.process(f.rgb, f.sparse, k)
    assert eng.stats.budget_skipped == 2  # the first frame measures a step; the next ones cannot afford one
    assert eng.stats.steps == 3


def test_torch_only_method_is_refused_on_the_engine(bundle):
    from proxytta_edge.adapters.errors import KitError

    with pytest.raises(KitError, match="torch backend"):
        Engine(bundle, methods_from_manifest(bundle.presets)["cotta"])


def _adam_state(eng):
    return {i: {k: v.clone() for k, v in st.items()} for i, st in eng.optimizer.state.items()}


def _same_adam(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[i][k], b[i][k]) for i in a for k in a[i])


@pytest.mark.parametrize("points", [0, 5])
def test_frames_without_enough_sparse_points_leave_weights_and_adam_untouched(bundle, frames, points):
    eng = Engine(bundle, spec(bundle, "proxytta", lr=1e-2, inner_iter=3), guard=GuardConfig(min_sparse_points=20))
    eng.process(frames[0].rgb, frames[0].sparse, 0)  # an adapted frame first: Adam has moments to lose
    weights, adam = {k: v.clone() for k, v in eng.weights_state().items()}, _adam_state(eng)
    sparse = frames[1].sparse.copy()
    keep = np.flatnonzero(sparse)[:points]
    thinned = np.zeros_like(sparse)
    thinned.flat[keep] = sparse.flat[keep]
    res = eng.process(frames[1].rgb, thinned, 1)
    assert [e.kind for e in res.events] == ["sparse-skip"] and res.steps == 0
    assert eng.stats.sparse_skipped == 1 and eng.stats.restores == 0  # no guard reset throws the learning away
    assert all(torch.equal(weights[k], v) for k, v in eng.weights_state().items())
    assert _same_adam(adam, _adam_state(eng))
    assert np.isfinite(res.depth).all() and res.depth.shape == thinned.shape  # predicted with the current weights
    assert eng.process(frames[2].rgb, frames[2].sparse, 2).steps == 3  # and adaptation goes on afterwards


def test_guard_rolls_back_to_the_last_good_snapshot_then_to_source(bundle, frames):
    eng = Engine(bundle, spec(bundle, "lz-lsm", lr=1e-3, inner_iter=3),
                 guard=GuardConfig(warmup=2, snapshot_every=2), monitor=MonitorConfig(every=0))
    f = frames[0]
    for k in range(6):  # one frame repeated: the loss is stable, so snapshots are taken
        assert not eng.process(f.rgb, f.sparse, k).events
    assert eng.stats.snapshots >= 1
    snap = eng.guard.last_good
    assert any(not torch.equal(snap["weights"][k], eng._source[k]) for k in snap["weights"])  # not the source
    with torch.no_grad():  # a runaway update: the layer's output blows up
        eng.layer.weight.mul_(1e6)
    res = eng.process(f.rgb, f.sparse, 6)
    fired = [e for e in res.events if e.kind in ("divergence", "collapse")]
    assert len(fired) == 1 and "last good" in fired[0].detail
    assert eng.stats.rollbacks == 1 and eng.stats.restores == 1
    assert all(torch.equal(snap["weights"][k], v) for k, v in eng.weights_state().items())
    assert eng.optimizer.state.keys() == snap["optimizer"].keys()
    assert all(torch.equal(eng.optimizer.state[i][k], snap["optimizer"][i][k]) for i in snap["optimizer"]
               for k in snap["optimizer"][i])
    assert np.isfinite(res.depth).all() and res.depth.std() > 1e-3  # re-predicted with the restored weights
    with torch.no_grad():  # it fails again before a newer snapshot: back to source
        eng.layer.weight.mul_(1e6)
    res = eng.process(f.rgb, f.sparse, 7)
    fired = [e for e in res.events if e.kind in ("divergence", "collapse")]
    assert len(fired) == 1 and "source weights restored" in fired[0].detail and eng.stats.rollbacks == 1
    assert all(torch.equal(eng._source[k], v) for k, v in eng.weights_state().items())


def _mae(depth, gt):
    valid = gt > 0
    return float(np.abs(depth[valid] - gt[valid]).mean())


@pytest.mark.parametrize("name", ["lz", "bn-adapt-loss"])
def test_a_frame_whose_update_fits_worse_is_undone(bundle, frames, name):
    """A learning rate that ruins the weights within one frame (here 1e3) after a frame that adapted normally:
    the weights the frame delivers fit it far worse than those it started from, so its steps are undone (weights,
    statistics and Adam's moments and step count bit-exactly as the frame found them) and it is predicted with
    them. With the guard off the same setting delivers a far worse prediction."""
    off = MonitorConfig(every=0)
    eng = Engine(bundle, spec(bundle, name, lr=1e-3), monitor=off)
    unguarded = Engine(bundle, spec(bundle, name, lr=1e-3), guard=GuardConfig(enabled=False), monitor=off)
    for e in (eng, unguarded):
        assert e.process(frames[0].rgb, frames[0].sparse, 0).steps == 3  # Adam now has moments and a step count
        e.optimizer.param_groups[0]["lr"] = 1e3
    before, adam = {k: v.clone() for k, v in eng.weights_state().items()}, _adam_state(eng)
    assert adam and all(int(st["step"]) == 3 for st in adam.values())
    f = frames[1]
    r = eng.process(f.rgb, f.sparse, 1)
    kinds = [e.kind for e in r.events]  # a step that went non-finite is dropped first ("nan-step")
    assert kinds[-1] == "frame-undone" and set(kinds) <= {"nan-step", "frame-undone"}
    assert r.steps == 0 and eng.stats.frames_undone == 1 and eng.stats.frames_adapted == 1
    assert all(torch.equal(before[k], v) for k, v in eng.weights_state().items())
    assert _same_adam(adam, _adam_state(eng))
    bad = unguarded.process(f.rgb, f.sparse, 1).depth
    assert not np.isfinite(_mae(bad, f.gt)) or _mae(bad, f.gt) > 1.5 * _mae(r.depth, f.gt)  # NaN: the worst


def _ruinous_stream(bundle, frames, engine, before_frame=lambda e: None):
    """MAE per frame of `engine` (lz at lr 1e3) and of `none` over the tiny stream."""
    plain = Engine(bundle, spec(bundle, "none"), monitor=MonitorConfig(every=0))
    ours, ref = [], []
    for k, f in enumerate(frames):
        before_frame(engine)
        ours.append(_mae(engine.process(f.rgb, f.sparse, k).depth, f.gt))
        ref.append(_mae(plain.process(f.rgb, f.sparse, k).depth, f.gt))
    return np.array(ours), np.array(ref)


def test_the_undo_works_at_one_inner_step(bundle, frames):
    """One inner step: no second loss within the frame; the delivered prediction is what is judged."""
    eng = Engine(bundle, spec(bundle, "lz", lr=1e3, inner_iter=1), monitor=MonitorConfig(every=0))
    ours, ref = _ruinous_stream(bundle, frames, eng)
    assert eng.stats.frames_undone == len(frames) and eng.stats.frames_adapted == 0
    np.testing.assert_allclose(ours, ref, rtol=1e-4)
    unguarded = Engine(bundle, spec(bundle, "lz", lr=1e3, inner_iter=1), guard=GuardConfig(enabled=False),
                       monitor=MonitorConfig(every=0))
    bad, _ = _ruinous_stream(bundle, frames, unguarded)
    assert not np.isfinite(bad).all() or bad.mean() > 1.5 * ref.mean()


def test_the_undo_works_on_budget_shortened_frames(bundle, frames):
    """A budget that leaves room for one of three steps on every frame (the step estimate pinned so that it
    does on any machine): each shortened frame is judged on what it delivers and undone."""
    eng = Engine(bundle, spec(bundle, "lz", lr=1e3, inner_iter=3), budget_ms=1e5, monitor=MonitorConfig(every=0))

    def pin(e):
        e._step_ms, e._predict_ms = 0.6e5, 0.0

    ours, ref = _ruinous_stream(bundle, frames, eng, pin)
    assert eng.stats.budget_shortened == len(frames) and eng.stats.steps == 0
    assert eng.stats.frames_undone == len(frames)
    kinds = [e.kind for e in eng.stats.events]
    assert kinds == ["budget-short", "frame-undone"] * len(frames)
    np.testing.assert_allclose(ours, ref, rtol=1e-4)


def test_low_latency_judges_the_last_update_on_the_next_frame(bundle, frames):
    """Low-latency mode predicts with the last step's forward, before its update: the next frame's first
    forward sees that update, and undoes it when it fits worse than the weights its frame started from."""
    eng = Engine(bundle, spec(bundle, "lz", lr=1e3, inner_iter=1), mode="low-latency", monitor=MonitorConfig(every=0))
    ours, ref = _ruinous_stream(bundle, frames, eng)
    undone = [e for e in eng.stats.events if e.kind == "frame-undone"]
    assert [e.frame for e in undone] == list(range(1, len(frames)))
    assert all(f"frame {e.frame - 1}'s update" in e.detail for e in undone)
    np.testing.assert_allclose(ours, ref, rtol=1e-4)


class FailingAt:
    """A real onnxruntime session whose run number `at` is fed an input of the wrong shape, so onnxruntime
    itself fails there (as a corrupt graph or an exhausted arena would)."""

    def __init__(self, session, at):
        self.session, self.at, self.calls = session, at, 0

    def run(self, names, feeds):
        self.calls += 1
        if self.calls == self.at:
            feeds = {**feeds, "adapted_feature": feeds["adapted_feature"][..., :-1]}
        return self.session.run(names, feeds)

    def __getattr__(self, name):
        return getattr(self.session, name)


@pytest.mark.parametrize("name", ["proxytta-fast", "proxytta"])
def test_a_failure_mid_frame_restores_the_frames_start(bundle, frames, name):
    """onnxruntime fails at the second inner step: the exception propagates, and the weights, BN tensors and
    Adam's moments and step count are bit-equal to the frame's start (not one step in)."""
    eng = Engine(bundle, spec(bundle, name, lr=1e-2, inner_iter=3), monitor=MonitorConfig(every=0))
    eng.process(frames[0].rgb, frames[0].sparse, 0)
    before, adam = {k: v.clone() for k, v in eng.weights_state().items()}, _adam_state(eng)
    clock, adapted = eng.clock, eng.bn_schedule_t
    eng.adapt = FailingAt(eng.adapt, at=2)
    from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument

    with pytest.raises((InvalidArgument, Fail)):
        eng.process(frames[1].rgb, frames[1].sparse, 1)
    assert eng.adapt.calls == 2  # the first step had been applied
    assert all(torch.equal(before[k], v) for k, v in eng.weights_state().items())
    assert _same_adam(adam, _adam_state(eng)) and all(int(st["step"]) == 3 for st in adam.values())
    assert (eng.clock, eng.bn_schedule_t) == (clock, adapted)
    assert eng.process(frames[1].rgb, frames[1].sparse, 1).steps == 3  # and the next try goes through


def test_the_private_backward_falls_back_to_the_public_one_on_any_failure(monkeypatch):
    """The start-up self-test of autograd's private engine call: a changed signature (or anything else that
    fails) selects torch.autograd.backward, which gives the same gradient."""
    import torch.autograd.graph as graph

    from proxytta_edge.edge_runtime import optimizer

    assert optimizer.backward_function(recheck=True)[0] is optimizer._engine_backward
    monkeypatch.setattr(graph, "_engine_run_backward", lambda tensors, grads: None)  # a changed signature
    fn, why = optimizer.backward_function(recheck=True)
    assert fn is optimizer._public_backward and "TypeError" in why
    x = torch.tensor([1.0, 2.0], requires_grad=True)
    optimizer.backward(x * 3, torch.ones(2))
    assert torch.equal(x.grad, torch.tensor([3.0, 3.0]))
    monkeypatch.setattr(graph, "_engine_run_backward", lambda *a, **kw: None)  # runs, but computes nothing
    assert optimizer.backward_function(recheck=True)[0] is optimizer._public_backward
    monkeypatch.undo()
    assert optimizer.backward_function(recheck=True)[0] is optimizer._engine_backward


def test_a_normal_setting_is_never_undone(bundle, frames):
    """The shipped preset learns without its loss rising within a frame: nothing is undone."""
    eng = Engine(bundle, methods_from_manifest(bundle.presets)["proxytta-fast"], monitor=MonitorConfig(every=0))
    for k, f in enumerate(frames):
        eng.process(f.rgb, f.sparse, k)
    assert eng.stats.frames_undone == 0 and eng.stats.steps == 3 * len(frames)


def test_a_resumed_engine_goes_on_as_if_uninterrupted(bundle, frames, tmp_path):
    """Saved after a monitor action and its pause, on probation, with a stream-BN schedule running again: the
    resumed engine's next frames (probes, adapting) equal the uninterrupted one's, and so do the schedule, the back-off and
    the counters. The caller's frame index restarts at 0, as a restarted service's does."""
    from proxytta_edge.edge_runtime.statefile import load_state

    s = spec(bundle, "proxytta", lr=1e-3, inner_iter=2, bn="stream-decoder", **DUA)
    mon = MonitorConfig(every=1, window=1, first=0, holdout=0.5, min_points=1, pause_frames=2, probation=2,
                        tile_px=8, min_tiles=1)
    a = Engine(bundle, s, monitor=mon)
    with torch.no_grad():  # a harmful adapted state: the monitor acts on frame 0
        for n, p in a.bn.items():
            if n.endswith(".bias"):
                p.add_(2.0)
    stream = [frames[k % len(frames)] for k in range(9)]
    for k, f in enumerate(stream[:4]):  # acts on 0, paused 1-2, adapts again on 3 (a probation probe)
        a.process(f.rgb, f.sparse, k)
    assert a.stats.monitor_actions >= 1 and a.monitor.lr_scale <= 0.5 and a.stats.paused_frames >= 2
    path = tmp_path / "state.safetensors"
    a.save_state(str(path))
    b = Engine(bundle, s, monitor=mon)
    assert b.load_state(str(path)) is None
    assert (b.clock, b.bn_schedule_t, b.monitor.paused_until, b.monitor.lr_scale) == \
        (a.clock, a.bn_schedule_t, a.monitor.paused_until, a.monitor.lr_scale)
    assert b.optimizer.param_groups[0]["lr"] == a.optimizer.param_groups[0]["lr"] == 1e-3 * a.monitor.lr_scale
    for k, f in enumerate(stream[4:]):
        ra, rb = a.process(f.rgb, f.sparse, 4 + k), b.process(f.rgb, f.sparse, k)
        assert (ra.steps, ra.skipped, ra.monitor is None) == (rb.steps, rb.skipped, rb.monitor is None), k
        assert [e.kind for e in ra.events] == [e.kind for e in rb.events]
        np.testing.assert_allclose(ra.depth, rb.depth, rtol=1e-5, atol=1e-6)
    assert a.stats.frames_adapted >= 2 and a.stats.monitor_probes == 9 - a.stats.paused_frames  # no probe while paused
    wa, wb = a.weights_state(), b.weights_state()
    assert all(torch.allclose(wa[k], wb[k], rtol=1e-5, atol=1e-7) for k in wa)
    assert a.bn_schedule_t == b.bn_schedule_t and a.stats.to_dict()["frames"] == b.stats.to_dict()["frames"]
    assert {k: v for k, v in a.stats.to_dict().items() if k != "events"} == \
        {k: v for k, v in b.stats.to_dict().items() if k != "events"}
    # a state file from before the engine's schedule was stored still resumes the weights, and says what it lacks
    from proxytta_edge.edge_runtime.statefile import save_state

    tensors, meta = load_state(path)
    meta.pop("engine")
    old = tmp_path / "old.safetensors"
    save_state(old, {k: v for k, v in tensors.items() if not k.startswith(("last_good.", "pending."))}, meta)
    c = Engine(bundle, s, monitor=mon)
    assert c.load_state(str(old)) is None and "start afresh" in c.resume_note
    assert all(torch.equal(tensors[k], v) for k, v in c.weights_state().items())
    # one from a newer engine-state format is refused with a clear reason
    meta["engine"] = {"format": 99}
    save_state(old, tensors, meta)
    msg = Engine(bundle, s, monitor=mon).load_state(str(old))
    assert msg and "engine state format 99" in msg


def test_low_latency_judges_an_update_on_one_frame(bundle, frames):
    """A no-op update (lr 1e-9) followed by a frame that every weight fits far worse (its sparse depth four times
    farther): judged on that one frame, the pending weights and the ones before them fit it alike, so nothing is
    undone (compared across the two frames, the farther frame undid the no-op update)."""
    eng = Engine(bundle, spec(bundle, "lz", lr=1e-9, inner_iter=1), mode="low-latency",
                 monitor=MonitorConfig(every=0))
    eng.process(frames[0].rgb, frames[0].sparse, 0)
    far = eng.process(frames[1].rgb, frames[1].sparse * 4.0, 1)
    assert not [e for e in far.events if e.kind == "frame-undone"] and eng.stats.frames_undone == 0


def test_a_failure_mid_frame_restores_the_pending_low_latency_update(bundle, frames):
    """Low-latency: frame 0's last update waits for frame 1; frame 1 fails at its second step; the update is
    still pending (to be judged by the retry), not dropped unjudged."""
    eng = Engine(bundle, spec(bundle, "lz", lr=1e-2, inner_iter=2), mode="low-latency", monitor=MonitorConfig(every=0))
    eng.process(frames[0].rgb, frames[0].sparse, 0)
    pending = eng._pending
    assert pending is not None
    eng.adapt = FailingAt(eng.adapt, at=2)
    from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument

    with pytest.raises((InvalidArgument, Fail)):
        eng.process(frames[1].rgb, frames[1].sparse, 1)
    assert eng._pending is pending


def test_a_state_load_that_fails_half_way_leaves_a_fresh_engine(bundle, frames, tmp_path):
    """A state file whose guard entry is malformed (the clock, the monitor and the weights before it are
    readable): the load is refused and the engine is exactly as a fresh one, not the file's clock and monitor
    with the source weights."""
    from proxytta_edge.edge_runtime.statefile import load_state, save_state

    s = spec(bundle, "proxytta-fast", lr=1e-2, inner_iter=1)
    mon = MonitorConfig(every=1, window=1, first=0, holdout=0.5, min_points=1, pause_frames=5)
    a = Engine(bundle, s, monitor=mon)
    for k, f in enumerate(frames[:3]):
        a.process(f.rgb, f.sparse, k)
    a.monitor.paused_until, a.monitor.lr_scale = 40, 0.25  # a monitor state a fresh engine does not have
    path = tmp_path / "state.safetensors"
    a.save_state(str(path))
    tensors, meta = load_state(path)
    meta["engine"]["guard"]["history"] = ["not a number"]
    save_state(path, tensors, meta)
    b, fresh = Engine(bundle, s, monitor=mon), Engine(bundle, s, monitor=mon)
    msg = b.load_state(str(path))
    assert msg and "source weights" in msg and b.stats.events[-1].kind == "state-load-failed"
    assert (b.clock, b.monitor.paused_until, b.monitor.lr_scale) == (0, -1, 1.0)
    assert b.bn_schedule_t == 0
    assert list(b.guard.history) == [] and b._pending is None and b.stats.frames == 0
    assert all(torch.equal(fresh._source[k], v) for k, v in b.weights_state().items())
    f = frames[3]
    rb, rf = b.process(f.rgb, f.sparse), fresh.process(f.rgb, f.sparse)
    assert (rb.steps, rb.monitor is None) == (rf.steps, rf.monitor is None)
    np.testing.assert_allclose(rb.depth, rf.depth, rtol=1e-6, atol=1e-7)
