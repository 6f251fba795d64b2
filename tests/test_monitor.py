"""The accuracy monitor: held-out sparse points on probe frames, adapted vs source, reset and pause when worse."""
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
    assert set(m) == {"heldout_err_adapted_mm", "heldout_err_source_mm", "heldout_points"}
    assert m["heldout_points"] == held.sum() and m["heldout_err_source_mm"] > 0 and eng.stats.monitor_probes == 1
    assert probe.timings_ms["monitor"] > 0
    # what the probe frame delivers is predicted from every point again (only the scored pass lacks the held-out)
    assert len(eng.encode.feeds) == 3 and np.array_equal(eng.encode.feeds[2]["sparse"].reshape(held.shape),
                                                         frames[1].sparse)


def test_monitor_resets_and_pauses_when_adaptation_is_worse_than_source(bundle, frames):
    s = methods_from_manifest(bundle.presets)["lz"].with_overrides(lr=1e-9)  # no real learning: the damage stays
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=2, pause_frames=2, min_points=1, first=0, margin=0.0))
    with torch.no_grad():  # a harmful adapted state
        eng.layer.weight.mul_(10.0)
    f = frames[0]
    first, second = eng.process(f.rgb, f.sparse, 0), eng.process(f.rgb, f.sparse, 1)
    assert first.monitor["heldout_err_adapted_mm"] > first.monitor["heldout_err_source_mm"]
    assert [e.kind for e in second.events] == ["monitor-reset"] and eng.stats.monitor_actions == 1
    assert all(torch.equal(eng._source[k], v) for k, v in eng.weights_state().items())
    paused = [eng.process(f.rgb, f.sparse, k) for k in (2, 3)]
    assert [r.steps for r in paused] == [0, 0] and eng.stats.paused_frames == 2
    assert eng.process(f.rgb, f.sparse, 4).steps == 3  # adaptation resumes after the pause


def test_pause_doubles_while_the_monitor_keeps_acting():
    mon = AccuracyMonitor(MonitorConfig(every=1, window=1, pause_frames=4, min_points=10))
    assert mon.record(10.0, 9.0, 50, index=0) and mon.paused(4) and not mon.paused(5)
    assert mon.record(10.0, 9.0, 50, index=5) and mon.paused(13) and not mon.paused(14)
    assert mon.record(9.0, 9.0, 50, index=14) is None  # a good window: the next pause is short again
    assert mon.record(10.0, 9.0, 50, index=15) and not mon.paused(20)
    assert mon.record(20.0, 9.0, 5, index=30) is None  # too few held-out points: not counted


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
        probe_at = next((i for i in range(50) if eng.monitor.is_probe(i)), 9)  # 9: the default's first probe
        res = eng.process(f.rgb, f.sparse, probe_at)
        assert (res.monitor is not None) == probed and eng.monitor.config.enabled == probed


def test_after_a_pause_each_probation_frame_is_probed_and_judged_alone():
    """The first `probation` frames after a pause are probes whatever `every` says, one worse probe there acts at
    once (no window), and every action halves the learning rate the adaptation resumes with."""
    mon = AccuracyMonitor(MonitorConfig(every=5, first=0, window=2, pause_frames=3, probation=2, min_points=1))
    assert [k for k in range(10) if mon.is_probe(k)] == [4, 9]
    assert mon.record(10.0, 9.0, 50, index=4) is None  # one probe of a window of 2: not yet
    why = mon.record(10.0, 9.0, 50, index=9)
    assert why and "over 2 probes" in why and mon.lr_scale == 0.5 and mon.paused_until == 13
    assert [k for k in range(10, 20) if mon.is_probe(k)] == [13, 14, 19]  # probation 13, 14; then every 5th
    assert mon.record(9.0, 9.0, 50, index=13) is None  # a good probation probe: adaptation goes on
    why = mon.record(10.0, 9.0, 50, index=14)  # a bad one acts alone
    assert why and "on a probation frame" in why and "0.25× the learning rate" in why and mon.lr_scale == 0.25


def test_the_engine_resumes_at_the_backed_off_learning_rate(bundle, frames):
    s = methods_from_manifest(bundle.presets)["lz"].with_overrides(lr=1e-9)  # no real learning: the damage stays
    eng = Engine(bundle, s, guard=GuardConfig(enabled=False),
                 monitor=MonitorConfig(every=1, window=1, pause_frames=1, min_points=1, first=0, margin=0.0))
    assert eng.optimizer.param_groups[0]["lr"] == 1e-9
    with torch.no_grad():
        eng.layer.weight.mul_(10.0)
    f = frames[0]
    r = eng.process(f.rgb, f.sparse, 0)
    assert [e.kind for e in r.events] == ["monitor-reset"] and eng.optimizer.param_groups[0]["lr"] == 0.5e-9
    assert eng.monitor.is_probe(2) and eng.monitor.on_probation(2)  # paused at 1, probation from 2
