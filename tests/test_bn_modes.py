"""BatchNorm at batch 1: the stream statistics module, its schedule, and the presets that choose it."""
import pytest
import torch
import torch.nn as nn

from proxytta_edge.edge_runtime.methods import DUA, MethodSpec, method_table, methods_from_manifest
from proxytta_edge.export.reference import make_adaptation
from proxytta_edge.export.stream_bn import StreamBatchNorm
from tests.conftest import random_inputs


def _bn(seed: int = 0) -> nn.BatchNorm2d:
    g = torch.Generator().manual_seed(seed)
    bn = nn.BatchNorm2d(4)
    with torch.no_grad():
        bn.weight.copy_(1 + torch.rand(4, generator=g))
        bn.bias.copy_(torch.rand(4, generator=g))
        bn.running_mean.copy_(torch.rand(4, generator=g))
        bn.running_var.copy_(0.5 + torch.rand(4, generator=g))
    return bn.eval()


def test_alpha_one_is_one_frames_batch_statistics_and_zero_the_source_statistics():
    bn = _bn()
    x = 3 * torch.randn(1, 4, 6, 8, generator=torch.Generator().manual_seed(1)) + 2
    s = StreamBatchNorm.like(bn)
    with torch.no_grad():
        assert torch.allclose(s(x), bn(x), atol=1e-5)  # α = 0: eval mode
        s.alpha.fill_(1.0)
        train = _bn().train()
        assert torch.allclose(s(x), train(x), atol=1e-5)  # α = 1: train mode on this frame
        s.alpha.fill_(0.25)
        mu = 0.75 * bn.running_mean + 0.25 * x.mean((0, 2, 3))
        var = 0.75 * bn.running_var + 0.25 * x.var((0, 2, 3), unbiased=False)
        want = (x - mu.view(1, -1, 1, 1)) / torch.sqrt(var.view(1, -1, 1, 1) + bn.eps) * bn.weight.view(1, -1, 1, 1) \
            + bn.bias.view(1, -1, 1, 1)
        assert torch.allclose(s(x), want, atol=1e-5)
        s.commit()  # the running statistics become the mixture the frame was normalised with
        assert torch.allclose(s.running_mean, mu, atol=1e-6) and torch.allclose(s.running_var, var, atol=1e-6)


def test_dua_schedule_decays_to_its_floor():
    spec = method_table()["bn-adapt"]
    assert spec.bn == "stream-all" and spec.bn_track
    assert spec.bn_alpha(0) == pytest.approx(0.1) and spec.bn_alpha(1) == pytest.approx(0.094)
    assert spec.bn_alpha(200) == pytest.approx(0.005)
    assert method_table()["proxytta-fast"].bn_alpha(5) == 0.0  # running statistics: no frame statistics


def test_stream_statistics_follow_the_stream_and_reset_restores_them(tiny):
    model, heads = tiny
    spec = method_table()["proxytta"].with_overrides(bn="stream-decoder", lr=1e-2, **DUA)
    ad = make_adaptation(model, heads, spec)
    bn = next(iter(ad.model.decoder_batchnorms().values()))
    source = bn.running_mean.clone()
    x, z = random_inputs()
    for _ in range(3):
        ad(x, z)
    assert ad.frames_seen == 3 and not torch.allclose(bn.running_mean, source)
    assert bn.alpha.item() == pytest.approx(spec.bn_alpha(3))
    ad.reset()
    assert torch.equal(bn.running_mean, source) and ad.frames_seen == 0 and bn.alpha.item() == pytest.approx(0.1)


def test_old_manifest_presets_are_read_tolerantly():
    old = {"name": "proxytta", "updates": "adapter+decoder-bn", "bn": "batch-decoder", "w_z": 1.0, "w_sm": 0.8,
           "w_proxy": 0.4, "lr": 2e-4, "inner_iter": 3, "proxy_cutoff": 0.0, "variant": "full",
           "description": "old", "from_the_future": 7}
    spec = methods_from_manifest({"proxytta": old})["proxytta"]
    # what it meant then: one frame's batch statistics, nothing carried over; unknown fields ignored
    assert spec.bn == "stream-decoder" and spec.bn_alpha(10) == 1.0 and not spec.bn_track
    assert spec.variant == "full" and spec.algorithm == "gradient"
    cotta = {k: v for k, v in method_table()["cotta"].to_dict().items() if k not in ("algorithm", "variant")}
    assert methods_from_manifest({"cotta": cotta})["cotta"].algorithm == "cotta"  # a new field: the kit's default
    # a preset of a name the kit does not know takes the field defaults
    mine = methods_from_manifest({"mine": {"name": "mine", "updates": "adapter", "bn": "running"}})["mine"]
    assert mine.variant == "fast" and mine.algorithm == "gradient"
    assert MethodSpec.from_dict(method_table()["lz"].to_dict()) == method_table()["lz"]  # round trip


def test_variant_follows_from_what_a_method_updates():
    t = method_table()
    assert {n: s.variant for n, s in t.items()} == {
        "none": "fast", "bn-adapt": None, "bn-adapt-loss": "full", "cotta": None, "lz": "fast", "lz-lsm": "fast",
        "proxytta-fast": "fast", "proxytta": "full"}
    assert t["lz"].with_overrides(bn="stream-decoder").variant == "full"  # statistics are graph inputs there
