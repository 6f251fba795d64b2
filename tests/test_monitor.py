"""The accuracy monitor: held-out sparse points on probe frames, a paired sign test of adapted vs source, reset
and pause when significantly worse, recovery after good windows."""
import numpy as np
import pytest
import torch

from proxytta_edge.edge_runtime.engine import Engine
from proxytta_edge.edge_runtime.guard import GuardConfig
from proxytta_edge.edge_runtime.methods import methods_from_manifest
from proxytta_edge.edge_runtime.monitor import AccuracyMonitor, MonitorConfig
from tests.conftest import TINY_STREAM



class Recording:
    """A real onnxruntime session that keeps a copy of the feeds of every run."""

    def __init__(self, session):
        self.session, self.feeds = session, []

    def run(self, names, feeds):
        self.feeds.append({k: np.array(v) for k, v in feeds.items()})
        return self.session.run(names, feeds)

    def __getattr__(self, name):
        return getattr(self.session, name)


def test_held_out_points_never_enter_the_input_or_the_loss(bundle, frames):
    s = methods_from_manifest(bundle.presets)["proxytta-fast"].with_overrides(lr=1e-2)
    eng = Engine(bundle, s, monitor=MonitorConfig(every=2, holdout=0.3, first=0))
    eng.encode, eng.adapt = Recording(eng.encode), Recording(eng.adapt)
    masks = []
    split = eng.monitor.split
    eng.monitor.split = lambda sparse: masks.append(split(sparse)[1]) or (np.where(masks[-1], 0, sparse), masks[-1])
    plain = eng.process(frames[0].rgb, frames[0].sparse, 0)  # index 0: not a probe
    probe = eng.process(frames[1].rgb, frames[1].sparse, 1)  # index 1: a probe (every 2nd frame)
    assert plain.monitor is None and len(masks) == 1
    held = masks[0]
    n = int(np.count_nonzero(frames[1].sparse))
    assert held.sum() == round(0.3 * n) and (frames[1].sparse[held] > 0).all()
    enc = eng.encode.feeds[1]["sparse"].reshape(held.shape)
    assert (enc[held] == 0).all() and np.count_nonzero(enc) == n - held.sum()  # the rest of the input is intact
    for feeds in eng.adapt.feeds[3:]:  # the probe frame's three steps
        for name in ("z", "z_valid"):
            assert (feeds[name].reshape(held.shape)[held] == 0).all(), name
    m = probe.monitor
    assert set(m) == {"heldout_err_adapted_mm", "heldout_err_source_mm", "heldout_points", "heldout_p",
                      "heldout_worse_share", "monitor_action"}
    assert m["heldout_points"] == held.sum() and m["heldout_err_source_mm"] > 0 and eng.stats.monitor_probes == 1
    assert probe.timings_ms["monitor"] > 0
    # what the probe frame delivers is predicted from every point again (only the scored pass lacks the held-out)
    assert len(eng.encode.feeds) == 3 and np.array_equal(eng.encode.feeds[2]["sparse"].reshape(held.shape),
                                                         frames[1].sparse)


def _harm(eng):
    """A harmful adapted state: every decoder BN bias shifted by 2 (the held-out error grows about tenfold)."""
    with torch.no_grad():
        for n, p in eng.bn.items():
            if n.endswith(".bias"):
                p.add_(2.0)


def test_monitor_resets_and_pauses_when_adaptation_is_worse_than_source(bundle, frames):
    s = methods_from_manifest(bundle.presets)["bn-adapt-loss"].with_overrides(lr=1e-9)  # the damage stays
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=2, pause_frames=2, min_points=1, first=0))
    _harm(eng)
    f = frames[0]
    first, second = eng.process(f.rgb, f.sparse, 0), eng.process(f.rgb, f.sparse, 1)
    assert first.monitor["heldout_err_adapted_mm"] > first.monitor["heldout_err_source_mm"]
    assert [e.kind for e in second.events] == ["monitor-reset"] and eng.stats.monitor_actions == 1
    assert all(torch.equal(eng._source[k], v) for k, v in eng.weights_state().items())
    paused = [eng.process(f.rgb, f.sparse, k) for k in (2, 3)]
    assert [r.steps for r in paused] == [0, 0] and eng.stats.paused_frames == 2
    assert eng.process(f.rgb, f.sparse, 4).steps == 3  # adaptation resumes after the pause


def _errors(truth_worse: float, n: int = 60, seed: int = 0):
    """Per-point errors of a source prediction (truth + N(0, 10 mm)) and an adapted one whose noise is
    `truth_worse` × larger (< 1: adaptation helps; > 1: it harms), at n held-out points."""
    rng = np.random.default_rng(seed)
    es = np.abs(rng.normal(0, 10.0, n))
    ea = np.abs(rng.normal(0, 10.0 * truth_worse, n))
    return ea, es


WORSE, BETTER = _errors(1.5), _errors(0.7)


@pytest.mark.parametrize("truth,acts", [(0.7, False), (1.0, False), (1.5, True), (2.0, True)])
def test_the_decision_follows_the_known_truth(truth, acts):
    """Synthetic held-out errors where the truth is known: adaptation that helps (0.7× the source's error) or is
    neutral never makes the monitor act; adaptation that harms (1.5×, 2×) does, within its window of 2 probes."""
    mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=2))
    decisions = [mon.record(*_errors(truth, seed=k), index=k) for k in range(2)]
    assert decisions[0]["act"] is None and np.isnan(decisions[0]["heldout_p"])  # one probe of a window of 2
    assert (decisions[1]["act"] is not None) == acts
    assert (decisions[1]["heldout_p"] < 0.01) == acts
    if truth != 1.0:  # the share of points adapted is worse on says which way the truth goes
        assert (decisions[1]["heldout_worse_share"] > 0.5) == (truth > 1)


def test_the_false_alarm_rate_of_the_test_is_at_most_its_level():
    """Adapted and source equally good (the null): over 400 windows the sign test acts in at most `level` of them
    (binomial tails are conservative), where the former rule (2 % worse on the mean) acted in about a third."""
    level = 0.05
    acted, old_rule = 0, 0
    for k in range(400):
        mon = AccuracyMonitor(MonitorConfig(every=1, first=0, window=2, level=level, act=False))
        pair = [_errors(1.0, seed=1000 + 2 * k + i) for i in range(2)]
        mon.record(*pair[0], index=0)
        acted += mon.record(*pair[1], index=1)["heldout_p"] < level
        ea, es = np.concatenate([p[0] for p in pair]), np.concatenate([p[1] for p in pair])
        old_rule += ea.mean() > 1.02 * es.mean()
    assert acted <= level * 400 and old_rule > 0.3 * 400


def test_pause_doubles_while_the_monitor_keeps_acting_and_recovers_after_good_windows():
    mon = AccuracyMonitor(MonitorConfig(every=1, window=1, pause_frames=4, min_points=10, recover_after=2))
    assert mon.record(*WORSE, index=0)["act"] and mon.paused(4) and not mon.paused(5) and mon.lr_scale == 0.5
    assert mon.record(*WORSE, index=5)["act"] and mon.paused(13) and not mon.paused(14) and mon.lr_scale == 0.25
    assert mon.record(*BETTER, index=14)["act"] is None and mon.lr_scale == 0.25  # one good window: not yet
    assert mon.record(*BETTER, index=15)["act"] is None and mon.lr_scale == 0.5 and mon.pause == 8  # two: a step back
    for k in (16, 17):
        assert mon.record(*BETTER, index=k)["act"] is None
    assert mon.lr_scale == 1.0 and mon.pause == 4  # back where it started, not compounding for good
    for k in (18, 19):
        mon.record(*BETTER, index=k)
    assert mon.lr_scale == 1.0  # never above the method's learning rate
    few = _errors(2.0, n=5)
    assert mon.record(*few, index=30)["act"] is None  # too few held-out points: not counted


@pytest.mark.parametrize("name", ["proxytta", "bn-adapt-loss"])
def test_probe_frames_run_on_the_full_variant(bundle, frames, name):
    """The source prediction of a probe feeds the full graphs' BN inputs (source statistics, α = 0) as arrays."""
    s = methods_from_manifest(bundle.presets)[name]
    eng = Engine(bundle, s, monitor=MonitorConfig(every=1, holdout=0.3, first=0, min_points=1))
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
        eng.clock = next((i for i in range(50) if eng.monitor.is_probe(i)), 9)  # 9: the default's first probe
        res = eng.process(f.rgb, f.sparse)
        assert (res.monitor is not None) == probed and eng.monitor.config.enabled == probed


def test_after_a_pause_each_probation_frame_is_probed_and_judged_alone():
    """The first `probation` frames after a pause are probes whatever `every` says, one worse probe there acts at
    once (no window), and every action halves the learning rate the adaptation resumes with."""
    mon = AccuracyMonitor(MonitorConfig(every=5, first=0, window=2, pause_frames=3, probation=2, min_points=1))
    assert [k for k in range(10) if mon.is_probe(k)] == [4, 9]
    assert mon.record(*WORSE, index=4)["act"] is None  # one probe of a window of 2: not yet
    why = mon.record(*WORSE, index=9)["act"]
    assert why and "over 2 probes" in why and mon.lr_scale == 0.5 and mon.paused_until == 13
    assert [k for k in range(10, 20) if mon.is_probe(k)] == [13, 14, 19]  # probation 13, 14; then every 5th
    assert mon.record(*BETTER, index=13)["act"] is None  # a good probation probe: adaptation goes on
    why = mon.record(*WORSE, index=14)["act"]  # a bad one acts alone
    assert why and "on a probation frame" in why and "0.25× the learning rate" in why and mon.lr_scale == 0.25


def test_the_engine_resumes_at_the_backed_off_learning_rate(bundle, frames):
    s = methods_from_manifest(bundle.presets)["bn-adapt-loss"].with_overrides(lr=1e-9)  # the damage stays
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=1, pause_frames=1, min_points=1, first=0, holdout=0.5))
    assert eng.optimizer.param_groups[0]["lr"] == 1e-9
    _harm(eng)
    f = frames[0]
    r = eng.process(f.rgb, f.sparse, 0)
    assert [e.kind for e in r.events] == ["monitor-reset"] and eng.optimizer.param_groups[0]["lr"] == 0.5e-9
    assert eng.monitor.is_probe(2) and eng.monitor.on_probation(2)  # paused at 1, probation from 2
