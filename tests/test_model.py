"""The model interface: split points compose to the whole network; parameter budget; profiles."""
import torch

from proxytta_edge.export.model import EdgeDC, ModelConfig, count_parameters, load_model, save_model
from tests.conftest import random_inputs


def test_split_interface_composes_to_whole_network(tiny):
    model, _ = tiny
    x, z = random_inputs()
    with torch.no_grad():
        whole = model(x, z)
        feats = model.encode(x, z)
        a = model.adapt(feats.image)
        depth, proxy = model.decode(a, feats)
        assert torch.equal(whole, depth)
        assert torch.equal(model.proxy_feature(a, feats), proxy)
    assert feats.image.shape[1:] == (8, 12, 16)  # C at 1/4 resolution
    assert proxy.shape[1:] == (16, 6, 8)  # the proxy heads read 2C at 1/8


def test_depth_is_bounded_by_profile(tiny):
    model, _ = tiny
    x, z = random_inputs()
    with torch.no_grad():
        d = model(x, 100 * z)
    p = model.profile
    assert d.min() >= p.min_depth and d.max() <= p.max_depth


def test_default_backbone_fits_the_budget():
    model = EdgeDC(ModelConfig())
    n = count_parameters(model)
    assert n <= 1_500_000
    assert count_parameters(model.adapter) == 32 * 32 * 9 + 32  # the paper's single 3×3 conv C→C
    assert len(model.decoder_batchnorms()) >= 10  # BN after the adaptation point for ProxyTTA to adapt


def test_image_reaches_decoder_only_through_adapter(tiny):
    model, _ = tiny
    x, z = random_inputs()
    feats = model.encode(x, z)
    x2 = torch.rand_like(x)
    feats2 = model.encode(x2, z)
    with torch.no_grad():  # same adapted feature, different image → identical output
        a = model.adapt(feats.image)
        assert torch.equal(model.decode(a, feats)[0], model.decode(a, feats2._replace(image=feats.image))[0])
    assert all(torch.equal(u, v) for u, v in zip(feats[1:], feats2[1:]))


def test_save_and_load_round_trip(tiny, tmp_path):
    model, heads = tiny
    save_model(model, heads, tmp_path)
    m2, h2 = load_model(tmp_path)
    x, z = random_inputs()
    with torch.no_grad():
        assert torch.equal(model(x, z), m2(x, z))
    assert h2 is not None and torch.equal(heads.projector[0].weight, h2.projector[0].weight)
    assert not any(p.suffix == ".pt" or p.suffix == ".pkl" for p in tmp_path.iterdir())


def test_two_layer_adapter_option():
    model = EdgeDC(ModelConfig(width=8, adapter="2layers")).eval()
    x, z = random_inputs()
    with torch.no_grad():
        assert model(x, z).shape == (1, 1, 48, 64)


def test_propagation_keeps_measurements_and_uses_only_the_adapted_feature():
    torch.manual_seed(0)
    model = EdgeDC(ModelConfig(width=8, propagation=6)).eval()
    torch.nn.init.normal_(model.affinity[0].weight, std=0.5)  # image-dependent affinities
    x, z = random_inputs()
    with torch.no_grad():
        feats = model.encode(x, z)
        a = model.adapt(feats.image)
        d = model.decode(a, feats)[0]
        measured = z > 0
        assert torch.allclose(d[measured], z[measured])  # measurements are put back after every step
        p = model.profile
        assert d.min() >= p.min_depth and d.max() <= p.max_depth
        # the affinities come from a alone: another adapted feature changes the propagated depth
        d2 = model.decode(a + torch.randn_like(a), feats)[0]
        assert (d2 - d).abs().max() > 1e-3
    assert "guide.0.1" in model.decoder_batchnorms()  # the guidance head's BN is adapted with the decoder


def test_msgchn_in_the_contract():
    from proxytta_edge.export.archs import build_network

    model = build_network(ModelConfig(arch="msgchn", width=8, extra={"channels": 8})).eval()
    x, z = random_inputs()
    with torch.no_grad():
        feats = model.encode(x, z)
        a = model.adapt(feats.image)
        depth, proxy = model.decode(a, feats)
        assert torch.equal(model(x, z), depth)
        assert torch.equal(model.proxy_feature(a, feats), proxy)
        other = model.encode(torch.rand_like(x), z)  # the image enters only through a
        assert torch.equal(model.decode(a, other._replace(image=feats.image))[0], depth)
    assert feats.image.shape[1:] == (8, 12, 16)  # the adaptation layer at 1/4
    assert proxy.shape[1] == model.proxy_channels
    p = model.profile
    assert depth.shape == (1, 1, 48, 64) and depth.min() >= p.min_depth and depth.max() <= p.max_depth
    assert count_parameters(model.adapter) == 8 * 8 * 9 + 8
