"""Is a model's proxy fit for adaptation? The figures `proxytta proxy-check` prints (docs/METHOD.md, "proxy check"):

- ℓproxy of the learned proxy h(g(e(I0, z))) and of the trivial proxy g'(e(I0, z)) against q = g'(e(I, z)):
  heads that learned the mapping from null-image to real-image features predict q better than the trivial proxy;
- how ℓproxy and the MAE move when the image is shifted (corruptions and sensor shifts): the term is meant to
  see the shift it undoes, so it must rise on every shifted stream;
- the gradient of the weighted proxy term on φ against that of ℓz + ℓsm at a method's weights, at φ as trained
  (the first step of adaptation), and the w_proxy that makes the two the same size."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .losses import frame_constants, loss_proxy, loss_smooth, loss_z
from .model import ContractNet, to_tensors
from .proxy import ProxyHeads
from .proxy_train import proxy_figures


def with_query(uri: str, query: str) -> str:
    return f"{uri}{'&' if '?' in uri else '?'}{query}"


def gradient_ratio(model: ContractNet, heads: ProxyHeads, frames: list[tuple[np.ndarray, np.ndarray]],
                   w_z: float, w_sm: float, w_proxy: float, proxy_cutoff: float = 0.0) -> dict[str, Any]:
    """Per frame, at φ as trained: |∇φ w_proxy·ℓproxy| / |∇φ (w_z·ℓz + w_sm·ℓsm)| and the cosine between the two
    gradients (φ = the adaptation layer's parameters; BatchNorm with the source statistics, as `proxytta-fast`
    adapts). The medians over the frames, the share of frames the gate (ℓproxy ≥ cutoff) lets through, and
    `w_proxy_equal` = w_proxy / ratio: the weight at which the two gradients have the same norm."""
    model.eval()
    heads.eval()
    params = list(model.adapter.parameters())
    was = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    ratios, cosines, lps, sups = [], [], [], []
    try:
        for rgb, sp in frames:
            x, z = to_tensors(rgb, sp)
            with torch.no_grad():
                f0 = model.encode(model.null_image(x), z)
                p_t = heads.online(model.proxy_feature(model.adapt(f0.image), f0))
                feats = model.encode(x, z)
            depth, pf = model.decode(model.adapt(feats.image), feats)
            c = frame_constants(x, z, model.profile.max_input_depth)
            sup = w_z * loss_z(depth, c.z, c.z_valid) + w_sm * loss_smooth(depth, c.edge_wx, c.edge_wy)
            lp = loss_proxy(p_t, heads.target(pf))
            g_sup = torch.autograd.grad(sup, params, retain_graph=True)
            g_px = torch.autograd.grad(w_proxy * lp, params)
            a = torch.cat([g.flatten() for g in g_px])
            b = torch.cat([g.flatten() for g in g_sup])
            ratios.append(float(a.norm() / b.norm().clamp_min(1e-12)))
            cosines.append(float(torch.nn.functional.cosine_similarity(a, b, dim=0)))
            lps.append(float(lp.detach()))
            sups.append(float(sup.detach()))
    finally:
        for p, r in zip(params, was):
            p.requires_grad_(r)
    ratio = float(np.median(ratios))
    return {"w_z": w_z, "w_sm": w_sm, "w_proxy": w_proxy, "proxy_cutoff": proxy_cutoff, "frames": len(ratios),
            "ratio": ratio, "cosine": float(np.median(cosines)), "loss_proxy": float(np.mean(lps)),
            "loss_z_sm": float(np.mean(sups)),
            "gate_open": float(np.mean([lp >= proxy_cutoff for lp in lps])),
            "w_proxy_equal": w_proxy / ratio if ratio > 0 else float("inf")}


def shift_table(model: ContractNet, heads: ProxyHeads, uri: str, shifts: list[str],
                progress: bool = False) -> list[dict[str, Any]]:
    """One row per stream (the clean one first, then each `NAME:SEV` shift of its image): MAE with the image and
    with the null image, learned and trivial ℓproxy, and the rise of ℓproxy and MAE over the clean stream."""
    from .train import FrameBank, evaluate

    rows = []
    for shift in [None, *shifts]:
        bank = FrameBank([uri if shift is None else with_query(uri, f"corrupt={shift}")], progress=progress)
        fig = proxy_figures(model, heads, list(zip(bank.rgb, bank.sparse)))
        row = {"stream": shift or "clean", "mae_mm": evaluate(model, bank)["mae_mm"],
               "mae_null_mm": evaluate(model, bank, image="null")["mae_mm"], **fig}
        rows.append(row)
    clean = rows[0]
    for r in rows:
        r["proxy_rise"] = r["learned"] - clean["learned"]
        r["mae_rise_mm"] = r["mae_mm"] - clean["mae_mm"]
    return rows


def verdict(rows: list[dict[str, Any]], ratio: dict[str, Any] | None, min_gain: float = 0.2) -> list[str]:
    """The check's findings, one line each; a line starting with "NOT FIT" says the heads are not fit."""
    lines = []
    clean = rows[0]
    if clean["gain"] < min_gain:
        lines.append(f"NOT FIT: the learned proxy is only {100 * clean['gain']:.0f} % below the trivial one on the "
                     f"clean stream (stage b did not learn the mapping; want >= {100 * min_gain:.0f} %)")
    flat = [r["stream"] for r in rows[1:] if r["proxy_rise"] <= 0]
    if flat:
        lines.append(f"NOT FIT: ℓproxy does not rise when the image is shifted ({', '.join(flat)}): the heads are "
                     "not fit for adaptation on these shifts")
    if len(rows) > 2:
        rise = np.array([r["proxy_rise"] for r in rows[1:]])
        mae = np.array([r["mae_rise_mm"] for r in rows[1:]])
        if np.ptp(rise) > 0 and np.ptp(mae) > 0:
            lines.append(f"ℓproxy rise vs MAE rise across the shifts: Pearson r = {np.corrcoef(rise, mae)[0, 1]:.2f}")
    if ratio is not None:
        lines.append(f"gradient on φ at w_proxy {ratio['w_proxy']:g}: |∇ w_proxy·ℓproxy| / |∇ (ℓz + ℓsm)| = "
                     f"{ratio['ratio']:.2f} (cosine {ratio['cosine']:.2f}); w_proxy {ratio['w_proxy_equal']:.3g} "
                     "makes them the same size")
        if ratio["ratio"] > 2:
            lines.append("the proxy term dominates ℓz + ℓsm at this w_proxy: Adam will follow the proxy")
    if not any(line.startswith("NOT FIT") for line in lines):
        lines.insert(0, "fit: the learned proxy beats the trivial one and ℓproxy rises on every shift")
    return lines
