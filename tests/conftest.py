from pathlib import Path

import numpy as np
import pytest
import torch

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def tiny_model(width: int = 8, seed: int = 0):
    """A small random EdgeDC with non-trivial BN running statistics, and its proxy heads."""
    from proxytta_edge.export.model import EdgeDC, ModelConfig
    from proxytta_edge.export.proxy import ProxyHeads

    torch.manual_seed(seed)
    model = EdgeDC(ModelConfig(width=width, proxy_hidden=32, proxy_out=32))
    heads = ProxyHeads(2 * width, 32, 32)
    model.train()
    heads.train()
    with torch.no_grad():
        for _ in range(3):
            x, z = random_inputs(48, 64, seed=_)
            f = model.encode(x, z)
            heads.online(model.proxy_feature(model.adapt(f.image), f))
            heads.target(model.proxy_feature(model.adapt(f.image), f))
            model(x, z)
    return model.eval(), heads.eval()


def random_inputs(h: int = 48, w: int = 64, seed: int = 0, density: float = 0.05):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(1, 3, h, w, generator=g)
    depth = 1.0 + 3.0 * torch.rand(1, 1, h, w, generator=g)
    mask = torch.rand(1, 1, h, w, generator=g) < density
    return rgb, depth * mask


@pytest.fixture
def tiny():
    return tiny_model()


@pytest.fixture
def real_data() -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real samples absent: {REAL}")
    return REAL


@pytest.fixture
def rng():
    return np.random.default_rng(0)


TINY_SIZE = (48, 64)
TINY_STREAM = "synthetic:indoor?frames=6&size=48x64&sparse=uniform:0.02&seed=5"


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    """The tiny model exported once per test session, both variants (about half a minute)."""
    from proxytta_edge.export.bundle_writer import export_bundle

    model, heads = tiny_model()
    out = tmp_path_factory.mktemp("bundle") / "tiny"
    export_bundle(model, heads, *TINY_SIZE, out, parity_uri=TINY_STREAM, progress=False)
    # the very weights the bundle was exported from, beside it (`--model` of the torch backend): a model rebuilt later
    # can differ in the last bit of its BN statistics when another test changed torch's thread count
    from proxytta_edge.export.model import save_model

    save_model(model, heads, out.parent / "model")
    return out


@pytest.fixture(scope="module")
def bundle(tiny_bundle):
    """The tiny bundle, loaded (engine tests)."""
    from proxytta_edge.edge_runtime.bundle import load_bundle

    return load_bundle(tiny_bundle)


@pytest.fixture(scope="module")
def frames():
    """The frames of TINY_STREAM, read once per module."""
    from proxytta_edge.adapters import open_source

    src = open_source(TINY_STREAM)
    return [src[i] for i in range(len(src))]
