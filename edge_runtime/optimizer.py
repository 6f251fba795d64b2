"""The torch side's optimiser and backward, without the imports torch.optim and torch.autograd.backward make.

Adam is torch.optim.Adam's CPU update re-implemented (same ops in the same order, bit-identical weights, the same
state_dict layout), and the layer's backward calls autograd's C++ engine directly, because a torch.optim
optimiser imports torch._dynamo and torch.autograd.backward imports sympy on first use: together 62 MB of the
runtime's resident memory and most of its first-frame time (measured with `proxytta bench`).

The direct engine call is a private torch API: `backward_function()` checks it once per process on a tiny graph
against the known gradient and falls back to the public torch.autograd.backward on any failure (missing, changed
signature, wrong result), so a torch upgrade costs memory, never a frame."""
from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator

import torch

BackwardFn = Callable[[torch.Tensor, torch.Tensor], None]


class Adam:
    """torch.optim.Adam (no weight decay, amsgrad, maximize) as torch runs it on CPU: `_single_tensor_adam`'s ops
    in its order, so the weights match it bit for bit; `state_dict()` / `load_state_dict()` use torch's layout
    (statefile.py stores either)."""

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        self.param_groups = [{"lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": 0, "amsgrad": False,
                              "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
                              "fused": None, "decoupled_weight_decay": False, "params": self.params}]
        self.state: dict[int, dict[str, torch.Tensor]] = {}  # by parameter index

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        g = self.param_groups[0]
        lr, (beta1, beta2), eps = g["lr"], g["betas"], g["eps"]
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            st = self.state.get(i)
            if st is None:
                st = self.state[i] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p),
                                      "exp_avg_sq": torch.zeros_like(p)}
            grad, exp_avg, exp_avg_sq = p.grad, st["exp_avg"], st["exp_avg_sq"]
            st["step"] += 1
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            step = st["step"].item()
            bias_correction1 = 1 - beta1 ** step
            bias_correction2_sqrt = (1 - beta2 ** step) ** 0.5
            denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
            p.addcdiv_(exp_avg, denom, value=-(lr / bias_correction1))

    def state_dict(self) -> dict[str, Any]:
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        return {"state": {i: dict(st) for i, st in self.state.items()},
                "param_groups": [{**group, "params": list(range(len(self.params)))}]}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        groups = sd["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimizer state has {sum(len(x['params']) for x in groups)} parameters in "
                             f"{len(groups)} groups, expected {len(self.params)} in 1")
        ids = list(groups[0]["params"])
        state = {}
        for pid, st in sd["state"].items():
            i = ids.index(int(pid))
            p = self.params[i]
            state[i] = {k: (v.clone() if k == "step" else v.to(p.dtype).clone().reshape(p.shape))
                        for k, v in st.items()}
        # only the moments and the step: lr, betas and eps stay as configured (a resumed run must not silently
        # take the hyperparameters of the run that saved the state)
        self.state = state


def _public_backward(a: torch.Tensor, grad: torch.Tensor) -> None:
    torch.autograd.backward((a,), (grad,))


def _engine_backward(a: torch.Tensor, grad: torch.Tensor) -> None:
    """The C++ engine call torch.autograd.backward makes after its argument checks (which import
    torch.fx.experimental.symbolic_shapes: sympy, mpmath, 31 MB resident, measured)."""
    from torch.autograd.graph import _engine_run_backward

    _engine_run_backward((a,), (grad,), False, False, (), allow_unreachable=True, accumulate_grad=True)


_chosen: tuple[BackwardFn, str] | None = None


def backward_function(recheck: bool = False) -> tuple[BackwardFn, str]:
    """(the backward to use, why): the private engine call when it gives the known gradient of a tiny graph,
    else the public one. Checked once per process (`recheck` repeats it)."""
    global _chosen
    if _chosen is not None and not recheck:
        return _chosen
    try:
        x = torch.tensor([1.0, -2.0, 3.0], requires_grad=True)
        _engine_backward(x * x, torch.tensor([1.0, 1.0, 0.5]))
        if x.grad is None or not torch.equal(x.grad, torch.tensor([2.0, -4.0, 3.0])):
            raise RuntimeError(f"gradient {x.grad} instead of [2, -4, 3]")
        _chosen = (_engine_backward, "torch.autograd.graph._engine_run_backward")
    except Exception as exc:  # any failure of a private API: the public call gives the same gradients
        _chosen = (_public_backward, f"torch.autograd.backward (the private engine call failed its self-test: "
                                     f"{type(exc).__name__}: {str(exc)[:120]})")
    return _chosen


def backward(a: torch.Tensor, grad: torch.Tensor) -> None:
    """`a.backward(grad)` through the self-tested engine call."""
    if grad.shape != a.shape or grad.dtype != a.dtype:
        raise ValueError(f"gradient {tuple(grad.shape)} {grad.dtype} does not fit the layer output "
                         f"{tuple(a.shape)} {a.dtype}")
    backward_function()[0](a, grad)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads set to `n` for the block (None: leave them)."""
    prev = torch.get_num_threads()
    if n is None or n == prev:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)
