"""The pure-torch reference: each method updates exactly what it says, BN modes, EMA, reset."""
import pytest
import torch
import torch.nn as nn

from proxytta_edge.edge_runtime.methods import method_table
from proxytta_edge.export.reference import make_adaptation
from tests.conftest import random_inputs

METHODS = method_table("indoor")


def _changed(before: dict, after: dict) -> set[str]:
    return {k for k in before if not torch.equal(before[k], after[k])}


@pytest.mark.parametrize("name", ["lz", "lz-lsm", "proxytta-fast", "proxytta", "bn-adapt-loss", "cotta"])
def test_gradients_reach_only_what_the_method_updates(tiny, name):
    model, heads = tiny
    spec = METHODS[name].with_overrides(lr=1e-2, inner_iter=1)
    ad = make_adaptation(model, heads, spec)
    before = {k: v.clone() for k, v in ad.model.state_dict().items()}
    heads_before = {k: v.clone() for k, v in ad.heads.state_dict().items()}
    x, z = random_inputs()
    ad(x, z)
    changed = _changed(before, ad.model.state_dict())
    decoder_bn = {f"{n}.{p}" for n in ad.model.decoder_batchnorms() for p in ("weight", "bias")}
    if name in ("lz", "lz-lsm", "proxytta-fast"):
        assert changed == {"adapter.weight", "adapter.bias"}
    elif name == "proxytta":
        assert changed == {"adapter.weight", "adapter.bias"} | decoder_bn
    elif name == "bn-adapt-loss":
        assert changed == decoder_bn
    else:  # cotta updates the whole model (stochastic restore keeps most of each tensor)
        assert {"adapter.weight", "img.0.0.weight", "out.weight"} <= changed
    assert not _changed(heads_before, ad.heads.state_dict())  # the proxy heads stay frozen


def test_none_changes_nothing_and_matches_the_model(tiny):
    model, heads = tiny
    ad = make_adaptation(model, heads, METHODS["none"])
    x, z = random_inputs()
    depth, log = ad(x, z)
    assert log == [] and ad.optimizer is None
    with torch.no_grad():
        assert torch.equal(depth, model(x, z))


def test_bn_modes_per_method(tiny):
    from proxytta_edge.export.stream_bn import StreamBatchNorm

    model, heads = tiny
    bn_all = lambda m: [b for b in m.modules() if isinstance(b, nn.BatchNorm2d)]  # noqa: E731
    for name in ("proxytta-fast", "proxytta", "bn-adapt-loss"):  # source running statistics, plain eval BNs
        m = make_adaptation(model, heads, METHODS[name]).model
        assert all(not b.training and not isinstance(b, StreamBatchNorm) for b in bn_all(m)), name
    stream = make_adaptation(model, heads, METHODS["proxytta"].with_overrides(bn="stream-decoder")).model
    dec = set(map(id, stream.decoder_batchnorms().values()))
    for b in bn_all(stream):
        assert isinstance(b, StreamBatchNorm) == (id(b) in dec)  # stream statistics after the adaptation point only
    bn = make_adaptation(model, heads, METHODS["bn-adapt"])
    assert all(isinstance(b, StreamBatchNorm) for b in bn_all(bn.model))
    # bn-adapt changes the prediction (stream statistics) without any weight update, and carries them over
    x, z = random_inputs()
    before = {k: v.clone() for k, v in bn.model.state_dict().items()}
    depth, _ = bn(x, z)
    with torch.no_grad():
        assert not torch.allclose(depth, model(x, z))
    changed = _changed(before, bn.model.state_dict())
    assert changed and all(k.endswith(("running_mean", "running_var", "alpha")) for k in changed)


def test_registry_dispatches_on_the_algorithm_not_the_name(tiny):
    from proxytta_edge.adapters.errors import KitError
    from proxytta_edge.export.reference import CoTTA

    model, heads = tiny
    renamed = METHODS["cotta"].with_overrides(name="my-teacher")
    assert type(make_adaptation(model, heads, renamed)) is CoTTA
    assert type(make_adaptation(model, heads, METHODS["lz"].with_overrides(name="cotta"))) is not CoTTA
    with pytest.raises(KitError, match="unknown algorithm 'tent'"):
        make_adaptation(model, heads, METHODS["lz"].with_overrides(algorithm="tent"))


def test_cotta_reset_restores_student_and_teacher(tiny):
    model, heads = tiny
    ad = make_adaptation(model, heads, METHODS["cotta"].with_overrides(lr=1e-2, inner_iter=1))
    ad.n_aug = 1
    source = {k: v.clone() for k, v in ad.state_dict().items()}
    assert any(k.startswith("teacher.") for k in source)  # the snapshot covers the teacher built in setup
    x, z = random_inputs()
    for _ in range(2):
        ad(x, z)
    assert any(k.startswith("teacher.") for k in _changed(source, ad.state_dict()))
    ad.reset()
    assert not _changed(source, ad.state_dict())


def test_reset_restores_source_weights_exactly(tiny):
    model, heads = tiny
    ad = make_adaptation(model, heads, METHODS["proxytta"].with_overrides(lr=1e-2))
    source = {k: v.clone() for k, v in ad.state_dict().items()}
    x, z = random_inputs()
    for _ in range(2):
        ad(x, z)
    assert _changed(source, ad.state_dict())
    ad.reset()
    assert not _changed(source, ad.state_dict())
    assert all(not s for s in ad.optimizer.state.values())  # a fresh optimiser


def test_proxy_heads_ema_update():
    from proxytta_edge.export.proxy import ProxyHeads

    h = ProxyHeads(4, 8, 8, tau=0.9)
    with torch.no_grad():
        for p in h.projector.parameters():
            p.add_(1.0)
    target_before = [p.clone() for p in h.target_projector.parameters()]
    h.update_target()
    for pt, p0, p in zip(h.target_projector.parameters(), target_before, h.projector.parameters()):
        assert torch.allclose(pt, 0.9 * p0 + 0.1 * p)


def test_adaptation_lowers_sparse_loss_on_a_frame(tiny):
    model, heads = tiny
    ad = make_adaptation(model, heads, METHODS["lz"].with_overrides(lr=5e-3, inner_iter=1))
    x, z = random_inputs()
    first = ad.loss(x, z)[1]["loss_z"]
    for _ in range(15):
        ad(x, z)
    assert ad.loss(x, z)[1]["loss_z"] < first
