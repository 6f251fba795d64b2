"""The accuracy monitor: held-out tiles on probe frames, what adaptation carried in (the first forward) scored
against the source weights, a paired test of the mean difference over tiles, pause (adapted weights kept) or reset past a
margin, a bounded recovering back-off, ranges for every setting."""
from pathlib import Path

import numpy as np
import pytest
import torch

from proxytta_edge.adapters.errors import KitError
from proxytta_edge.edge_runtime.engine import Engine
from proxytta_edge.edge_runtime.guard import GuardConfig
from proxytta_edge.edge_runtime.methods import methods_from_manifest
from proxytta_edge.edge_runtime.monitor import AccuracyMonitor, MonitorConfig, mean_difference_worse
from tests.test_engine import CountingSession, FailingAt

# the tiny stream's 48×64 frames hold about 60 sparse points: 8 px tiles, one point is enough
TINY_TILES = dict(tile_px=8, min_points=1, min_tiles=1)


class Recording:
    """A real onnxruntime session that keeps a copy of the feeds and outputs of every run."""

    def __init__(self, session):
        self.session, self.feeds, self.outputs = session, [], []

    def run(self, names, feeds):
        self.feeds.append({k: np.array(v) for k, v in feeds.items()})
        out = self.session.run(names, feeds)
        self.outputs.append([np.array(o) for o in out])
        return out

    def __getattr__(self, name):
        return getattr(self.session, name)


def _spec(bundle, name, **kw):
    return methods_from_manifest(bundle.presets)[name].with_overrides(**kw)


def test_split_removes_whole_tiles_from_the_input(frames):
    """The real split: a `holdout` share of the eligible tiles, every sparse point of a chosen tile removed from
    the input, every other point intact (a split that returned its input unchanged fails here)."""
    mon = AccuracyMonitor(MonitorConfig(holdout=0.3, **TINY_TILES))
    sparse = frames[1].sparse
    out, labels = mon.split(sparse)
    held = labels >= 0
    tiles = np.unique(labels[held])
    eligible = {(y // 8) * 8 + x // 8 for y, x in zip(*np.nonzero(sparse > 0))}
    assert len(tiles) == round(0.3 * len(eligible)) >= 3
    assert (out[held] == 0).all() and (sparse[held] > 0).all()
    assert np.array_equal(out[~held], sparse[~held])  # nothing else changes
    for t in tiles:  # whole tiles: no measured point of a held tile stays in the input
        ys, xs = np.nonzero(sparse > 0)
        inside = ((ys // 8) * 8 + xs // 8) == t
        assert (out[ys[inside], xs[inside]] == 0).all() and held[ys[inside], xs[inside]].all()


def test_the_probe_scores_what_adaptation_carried_in_on_tiles_the_steps_never_saw(bundle, frames):
    """A probe frame scores its first forward pass (the weights the frame starts from) against the source on the
    same input, at held-out tiles absent from the input and the loss of all its steps; what it delivers is
    predicted from every point. The split is the engine's own (recorded, not replaced)."""
    eng = Engine(bundle, _spec(bundle, "proxytta-fast", lr=1e-1),
                 monitor=MonitorConfig(every=2, holdout=0.3, first=0, **TINY_TILES))
    eng.encode, eng.adapt = Recording(eng.encode), Recording(eng.adapt)
    labels = []
    split = eng.monitor.split

    def recorded(sparse):
        out = split(sparse)
        labels.append(out[1])
        return out

    eng.monitor.split = recorded
    eng.process(frames[0].rgb, frames[0].sparse, 0)  # index 0: not a probe
    probe = eng.process(frames[1].rgb, frames[1].sparse, 1)  # index 1: a probe (every 2nd frame)
    assert len(labels) == 1
    held = labels[0] >= 0
    assert held.sum() > 0 and (frames[1].sparse[held] > 0).all()
    enc = eng.encode.feeds[1]["sparse"].reshape(held.shape)
    assert (enc[held] == 0).all() and np.count_nonzero(enc) == np.count_nonzero(frames[1].sparse) - held.sum()
    for feeds in eng.adapt.feeds[3:]:  # the probe frame's three steps never see a held-out point
        for name in ("z", "z_valid"):
            assert (feeds[name].reshape(held.shape)[held] == 0).all(), name
    # the adapted figure is the first step's depth (weights carried in), not the prediction after the steps
    depth_out = [o.name for o in eng.adapt.get_outputs()].index("depth")
    first = eng.adapt.outputs[3][depth_out].reshape(held.shape)
    z = frames[1].sparse
    tiles = labels[0][held]
    carried = np.mean([np.abs(first[held][tiles == t] - z[held][tiles == t]).mean() for t in np.unique(tiles)]) * 1e3
    m = probe.monitor
    assert m["heldout_err_adapted_mm"] == pytest.approx(carried, rel=1e-5)
    assert not np.allclose(first, probe.depth, atol=1e-4)  # the steps moved the prediction: a different figure
    assert m["heldout_tiles"] == len(np.unique(tiles)) and eng.stats.monitor_probes == 1
    assert len(eng.encode.feeds) == 3 and np.array_equal(eng.encode.feeds[2]["sparse"].reshape(held.shape),
                                                         frames[1].sparse)  # delivered from every point


def test_a_probe_frame_costs_at_most_one_encode_and_one_predict_more(bundle, frames):
    """The monitor's extra passes per probe frame (adapt-then-predict): the first forward it scores is the first
    step's; the source prediction is one predict, the delivered prediction from every point one encode."""
    eng = Engine(bundle, _spec(bundle, "proxytta-fast"), monitor=MonitorConfig(every=2, first=0, **TINY_TILES))
    eng.encode, eng.predict = CountingSession(eng.encode), CountingSession(eng.predict)
    calls = []
    for k in range(4):
        before = (eng.encode.calls, eng.predict.calls)
        res = eng.process(frames[k].rgb, frames[k].sparse, k)
        calls.append((eng.encode.calls - before[0], eng.predict.calls - before[1], res.monitor is not None))
    assert calls == [(1, 1, False), (2, 2, True), (1, 1, False), (2, 2, True)]


def _harm(eng, by=2.0):
    """A harmful adapted state: every decoder BN bias shifted (at 2 the held-out error grows about tenfold)."""
    with torch.no_grad():
        for n, p in eng.bn.items():
            if n.endswith(".bias"):
                p.add_(by)


def test_monitor_resets_and_pauses_when_adaptation_is_far_worse_than_source(bundle, frames):
    s = _spec(bundle, "bn-adapt-loss", lr=1e-9)  # the damage stays
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=2, pause_frames=2, first=0, holdout=0.5, **TINY_TILES))
    _harm(eng)
    f = frames[0]
    first, second = eng.process(f.rgb, f.sparse, 0), eng.process(f.rgb, f.sparse, 1)
    assert first.monitor["heldout_err_adapted_mm"] > first.monitor["heldout_err_source_mm"]
    assert [e.kind for e in second.events] == ["monitor-reset"] and second.monitor["monitor_action"] == 2.0
    assert eng.stats.monitor_resets == 1 and eng.stats.monitor_actions == 1
    assert eng.stats.restores == 0  # `restores` counts the guard's recoveries only
    assert all(torch.equal(eng._source[k], v) for k, v in eng.weights_state().items())
    paused = [eng.process(f.rgb, f.sparse, k) for k in (2, 3)]
    assert [r.steps for r in paused] == [0, 0] and eng.stats.paused_frames == 2
    assert eng.process(f.rgb, f.sparse, 4).steps == 3  # adaptation resumes after the pause


def test_a_pause_keeps_the_adapted_weights_and_predicts_with_the_source_meanwhile(bundle, frames):
    """Worse, but not by the margin: the monitor pauses; the adapted weights stay as they were (for when the
    evidence turns), the paused frames are predicted as the source predicts them, with no probe (one encode,
    one predict), and adaptation resumes from the kept weights."""
    s = _spec(bundle, "bn-adapt-loss", lr=1e-9)
    mon = MonitorConfig(every=1, window=1, pause_frames=2, first=0, holdout=0.5, margin=50.0, **TINY_TILES)
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False), monitor=mon)
    plain = Engine(bundle, _spec(bundle, "none"), monitor=MonitorConfig(every=0))
    _harm(eng)
    f = frames[0]
    r = eng.process(f.rgb, f.sparse, 0)
    assert [e.kind for e in r.events] == ["monitor-pause"] and r.monitor["monitor_action"] == 1.0
    assert eng.stats.monitor_pauses == 1 and eng.stats.monitor_resets == 0
    kept = {k: v.clone() for k, v in eng.weights_state().items()}
    assert any(not torch.equal(eng._source[k], v) for k, v in kept.items())
    eng.encode, eng.predict = CountingSession(eng.encode), CountingSession(eng.predict)
    for k in (1, 2):
        res = eng.process(f.rgb, f.sparse, k)
        assert res.skipped == "paused" and res.monitor is None and res.steps == 0  # no probe while paused
        np.testing.assert_allclose(res.depth, plain.process(f.rgb, f.sparse, k).depth, rtol=1e-5, atol=1e-6)
    assert (eng.encode.calls, eng.predict.calls) == (2, 2)
    assert all(torch.equal(kept[k], v) for k, v in eng.weights_state().items())
    after = eng.process(f.rgb, f.sparse, 3)  # the pause is over: a probation probe judges the kept weights
    assert after.skipped is None and after.monitor is not None


def _errors(truth_worse: float, n: int = 60, seed: int = 0):
    """Per-tile errors of a source prediction (truth + N(0, 10 mm)) and an adapted one whose noise is
    `truth_worse` × larger (< 1: adaptation helps; > 1: it harms), at n held-out tiles."""
    rng = np.random.default_rng(seed)
    es = np.abs(rng.normal(0, 10.0, n))
    ea = np.abs(rng.normal(0, 10.0 * truth_worse, n))
    return ea, es


WORSE, BETTER = _errors(3.0, 30), _errors(0.7, 30)


@pytest.mark.parametrize("truth,acts", [(0.7, False), (1.0, False), (1.5, True), (2.0, True)])
def test_the_decision_follows_the_known_truth(truth, acts):
    """Synthetic tile errors where the truth is known: help or a tie never makes the monitor act; harm (1.5×, 2×
    the source's error) does, within its window of 2 probes."""
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=2))
    decisions = [mon.record(*_errors(truth, seed=k), index=k) for k in range(2)]
    assert decisions[0]["act"] is None and np.isnan(decisions[0]["heldout_p"])  # one probe of a window of 2
    assert (decisions[1]["act"] is not None) == acts
    assert (decisions[1]["heldout_p"] < 0.01) == acts
    if truth != 1.0:
        assert (decisions[1]["heldout_worse_share"] > 0.5) == (truth > 1)


def test_the_test_weighs_magnitudes_not_signs():
    """40 % of the tiles ruined by +300 mm and the rest 0.2 mm better is harm (a sign test gives p = 1); 62 %
    of the tiles 0.2 mm worse and the rest 30 mm better is help (a sign test over 200 tiles fires)."""
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=1))
    es = np.full(30, 50.0)
    ruined = es + np.where(np.arange(30) < 12, 300.0, -0.2)
    assert mon.record(ruined, es, index=0)["act"] is not None
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=1))
    es = np.full(200, 50.0)
    mostly_tiny_worse = es + np.where(np.arange(200) < 124, 0.2, -30.0)
    d = mon.record(mostly_tiny_worse, es, index=0)
    assert d["act"] is None and d["heldout_p"] > 0.5


def test_reset_only_when_worse_by_the_margin():
    """3 % worse on every tile: a pause (the adapted weights are kept); 50 % worse: a reset."""
    es = np.linspace(40.0, 80.0, 24)
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=1, margin=0.05))
    assert mon.record(es * 1.03, es, index=0)["act"] == "pause"
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=1, margin=0.05))
    assert mon.record(es * 1.5, es, index=0)["act"] == "reset"


def test_the_sign_flip_test_by_hand():
    """n = 3, d = (3, 2, −1): of the 8 sign patterns, the sums ≥ 4 are (3+2+1) and (3+2−1): p = 2/8; beyond the
    exact range the seeded random flips agree with the normal approximation of the randomisation distribution."""
    p, share = mean_difference_worse(np.array([3.0, 2.0, -1.0]), np.zeros(3))
    assert p == pytest.approx(2 / 8) and share == pytest.approx(2 / 3)
    assert mean_difference_worse(np.array([3.0, 2.0, 1.0]), np.zeros(3))[0] == pytest.approx(1 / 8)
    assert mean_difference_worse(np.array([1.1, 2.2]), np.array([1.0, 2.0]), margin=0.1)[0] == 1.0  # all tied
    from scipy.special import ndtr

    d = np.random.default_rng(1).normal(0.3, 1.0, 40)
    z = d.sum() / np.sqrt((d ** 2).sum())
    assert mean_difference_worse(d, np.zeros(40))[0] == pytest.approx(float(ndtr(-z)), abs=0.02)


def _smooth_field(rng, shape, sigma):
    from scipy.ndimage import gaussian_filter

    f = gaussian_filter(rng.normal(size=shape), sigma)
    return f / f.std()


def test_the_level_holds_on_spatially_correlated_errors():
    """Adapted and source equally good, errors spatially correlated (Gaussian fields, 15 px, shared and own parts,
    a real 240×320 frame's size and density): over 300 windows the tile test acts in about `level` of them
    (at most 2×), where a per-point sign test acted in about a fifth."""
    from scipy.special import bdtrc

    rng = np.random.default_rng(0)
    shape, acted, per_point, n = (240, 320), 0, 0, 300
    for k in range(n):
        mon = AccuracyMonitor(MonitorConfig(act=False, seed=k))
        ea_pts, es_pts = [], []
        for j in range(2):
            z = np.full(shape, 2.0, np.float32)
            sparse = np.where(rng.random(shape) < 0.02, z, 0).astype(np.float32)
            common = 0.05 * _smooth_field(rng, shape, 15)
            adapted = z + common + 0.03 * _smooth_field(rng, shape, 15)
            source = z + common + 0.03 * _smooth_field(rng, shape, 15)
            _, labels = mon.split(sparse)
            decision = mon.record(*mon.score(adapted, source, sparse, labels), index=9 + 5 * j)
            held = labels >= 0
            ea_pts.append(np.abs(adapted - z)[held])
            es_pts.append(np.abs(source - z)[held])
        acted += decision["heldout_p"] < 0.01
        a, s = np.concatenate(ea_pts), np.concatenate(es_pts)
        per_point += bdtrc(int((a > s).sum()) - 1, a.size, 0.5) < 0.01
    assert acted <= 2 * 0.01 * n and per_point > 0.1 * n


def test_pause_doubles_while_the_monitor_keeps_acting_and_recovers_after_good_windows():
    mon = AccuracyMonitor(MonitorConfig(every=1, window=1, pause_frames=4, max_pause_frames=8, recover_after=2))
    assert mon.record(*WORSE, index=0)["act"] and mon.paused(4) and not mon.paused(5) and mon.lr_scale == 0.5
    assert mon.record(*WORSE, index=5)["act"] and mon.paused(13) and not mon.paused(14) and mon.lr_scale == 0.25
    assert mon.pause == 8
    assert mon.record(*WORSE, index=14)["act"] and mon.pause == 8  # never beyond max_pause_frames
    assert mon.record(*BETTER, index=23)["act"] is None and mon.lr_scale == 0.125  # one good window: not yet
    assert mon.record(*BETTER, index=24)["act"] is None and mon.lr_scale == 0.25 and mon.pause == 4
    for k in range(25, 29):
        assert mon.record(*BETTER, index=k)["act"] is None
    assert mon.lr_scale == 1.0 and mon.pause == 4  # back where it started, never above the method's lr


def test_the_back_off_is_bounded():
    """However often it acts, the learning rate the adaptation resumes with stays at or above min_lr_scale."""
    mon = AccuracyMonitor(MonitorConfig(every=1, window=1, pause_frames=1))
    for k in range(8):
        assert mon.record(*WORSE, index=100 * k)["act"]
    assert mon.lr_scale == MonitorConfig().min_lr_scale == 0.125


@pytest.mark.parametrize("setting", [dict(backoff=0), dict(backoff=1.5), dict(level=0), dict(level=1),
                                     dict(holdout=1), dict(holdout=0), dict(every=-1), dict(window=0),
                                     dict(margin=-0.1), dict(pause_frames=0), dict(min_lr_scale=0),
                                     dict(recover_after=0), dict(tile_px=1), dict(max_pause_frames=10),
                                     dict(level=float("nan")), dict(window=2.5), dict(act="yes")])
def test_every_monitor_setting_has_a_range(setting):
    """backoff 0 once divided by zero on a recovery, holdout 1 switched the monitor off silently, a level of 1
    acted on everything: each is refused, naming the setting."""
    name = next(iter(setting))
    with pytest.raises(KitError, match=f"monitor setting {name}"):
        MonitorConfig(**setting)


def test_the_service_config_refuses_a_monitor_setting_out_of_range():
    from proxytta_edge.edge_runtime.run_options import RunOptions

    opts = RunOptions.defaults()
    opts.monitor.update(holdout=1.0)
    with pytest.raises(KitError, match="holdout"):
        opts.monitor_config()


@pytest.mark.parametrize("name", ["proxytta", "bn-adapt-loss"])
def test_probe_frames_run_on_the_full_variant(bundle, frames, name):
    """The source prediction of a probe feeds the full graphs' BN inputs (source statistics, α = 0) as arrays."""
    eng = Engine(bundle, _spec(bundle, name), monitor=MonitorConfig(every=1, holdout=0.3, first=0, **TINY_TILES))
    res = [eng.process(f.rgb, f.sparse, k) for k, f in enumerate(frames[:2])]
    assert all(r.monitor is not None and r.monitor["heldout_err_source_mm"] > 0 for r in res)
    assert all(np.isfinite(r.depth).all() for r in res) and eng.stats.monitor_probes == 2


def test_replay_no_monitor_switches_the_probes_off(bundle, frames):
    """`replay --no-monitor` gives engines without probe frames (to measure what the monitor saves); by default
    a frame at a probe index carries the monitor's figures."""
    from proxytta_edge.cli import build_parser
    from proxytta_edge.defaults import engine_factory, resolve_methods

    f = frames[0]
    for flags, probed in (([], True), (["--no-monitor"], False)):
        args = build_parser().parse_args(["replay", "--bundle", str(bundle.path), *flags])
        spec = resolve_methods(bundle, "lz", args)[0]
        eng = engine_factory(bundle, args)(spec, 0)
        eng.clock = 9 if probed else 0
        assert eng.monitor.is_probe(eng.clock) == probed
        res = eng.process(f.rgb, f.sparse)
        assert (res.monitor is not None) == probed and eng.monitor.config.enabled == probed


def test_after_a_pause_each_probation_frame_is_probed_and_judged_alone():
    """No probe while paused; the first `probation` frames after it are probes whatever `every` says, one worse
    probe there acts at once (no window), and every action halves the learning rate the adaptation resumes with."""
    mon = AccuracyMonitor(MonitorConfig(every=5, first=0, window=2, pause_frames=3, probation=2))
    assert [k for k in range(10) if mon.is_probe(k)] == [4, 9]
    assert mon.record(*WORSE, index=4)["act"] is None  # one probe of a window of 2: not yet
    d = mon.record(*WORSE, index=9)
    assert d["act"] and "over 2 probes" in d["why"] and mon.lr_scale == 0.5 and mon.paused_until == 13
    assert [k for k in range(10, 20) if mon.is_probe(k)] == [13, 14, 19]  # paused 10-12 (frame 14 is not skipped)
    assert mon.record(*BETTER, index=13)["act"] is None  # a good probation probe: adaptation goes on
    d = mon.record(*WORSE, index=14)  # a bad one acts alone
    assert d["act"] and "on a probation frame" in d["why"] and "0.25× the learning rate" in d["why"]


def test_no_probe_while_paused_even_on_the_schedule():
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=1, pause_frames=5))
    assert mon.record(*WORSE, index=0)["act"]
    assert [k for k in range(1, 8) if mon.is_probe(k)] == [6, 7]


def test_the_engine_resumes_at_the_backed_off_learning_rate(bundle, frames):
    s = _spec(bundle, "bn-adapt-loss", lr=1e-9)  # the damage stays
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=1, pause_frames=1, first=0, holdout=0.5, **TINY_TILES))
    assert eng.optimizer.param_groups[0]["lr"] == 1e-9
    _harm(eng)
    f = frames[0]
    r = eng.process(f.rgb, f.sparse, 0)
    assert [e.kind for e in r.events] == ["monitor-reset"] and eng.optimizer.param_groups[0]["lr"] == 0.5e-9
    assert eng.monitor.is_probe(2) and eng.monitor.on_probation(2)  # paused at 1, probation from 2


def test_a_frame_failing_after_the_monitor_acted_leaves_the_source_weights(bundle, frames):
    """The monitor resets on frame 0, then the frame's last pass fails: the exception propagates, the source
    weights stay (the rejected ones never come back to predict through the pause) and the monitor stays paused."""
    from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument

    eng = Engine(bundle, _spec(bundle, "bn-adapt-loss", lr=1e-9), guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=1, pause_frames=3, first=0, holdout=0.5, **TINY_TILES))
    _harm(eng)
    # predict runs: 1 the delivered frame, 2 the source on the probe's input, 3 the source again after the reset
    eng.predict = FailingAt(eng.predict, at=3)
    f = frames[0]
    with pytest.raises((InvalidArgument, Fail)):
        eng.process(f.rgb, f.sparse, 0)
    assert eng.stats.monitor_resets == 1
    assert all(torch.equal(eng._source[k], v) for k, v in eng.weights_state().items())
    assert eng.monitor.paused(1) and eng.process(f.rgb, f.sparse, 1).skipped == "paused"


def test_a_failed_frame_restores_the_guard_and_the_monitor(bundle, frames):
    """A failure in the probe's source pass, after the steps and the guard's loss check: the guard's loss
    history and the monitor's sampler are as the frame found them, so the retry is the same frame."""
    eng = Engine(bundle, _spec(bundle, "proxytta-fast", lr=1e-2),
                 monitor=MonitorConfig(every=1, first=0, holdout=0.3, **TINY_TILES))
    f = frames[0]
    eng.process(f.rgb, f.sparse, 0)
    history, rng = list(eng.guard.history), eng.monitor.rng.bit_generator.state
    eng.predict = FailingAt(eng.predict, at=2)  # the source prediction of the probe
    from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument

    with pytest.raises((InvalidArgument, Fail)):
        eng.process(f.rgb, f.sparse, 1)
    assert list(eng.guard.history) == history and eng.monitor.rng.bit_generator.state == rng


def test_readme_says_which_methods_run_behind_the_guard_and_monitor():
    """bn-adapt, cotta and --backend torch run behind neither: the README must not claim every method does."""
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "Every adapting method runs behind a guard" not in text
    para = next(p for p in text.split("\n\n") if "guard" in p and "monitor" in p and "unattended" in p)
    assert all(w in para for w in ("bn-adapt", "cotta", "--backend torch", "neither"))
