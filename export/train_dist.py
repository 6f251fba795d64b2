"""Where training runs: the device, mixed precision, and the process group torchrun starts (gloo on the CPU,
nccl on GPUs). One process without torchrun is a world of one and touches none of torch.distributed."""
from __future__ import annotations

import contextlib
import datetime
import os
from dataclasses import dataclass
from typing import Iterator

import torch

from proxytta_edge.adapters.errors import KitError


@dataclass
class Place:
    device: torch.device
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    precision: str = "fp32"  # fp32 | bf16 | fp16 (autocast on CUDA; fp16 with a gradient scaler)

    @property
    def main(self) -> bool:
        """Rank 0 writes checkpoints, logs and the model folder."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def describe(self) -> dict:
        name = torch.cuda.get_device_name(self.device) if self.device.type == "cuda" else "cpu"
        return {"device": self.device.type, "device_name": name, "world_size": self.world,
                "precision": self.precision}


def pick_device(device: str, local_rank: int = 0) -> torch.device:
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise KitError("--device cuda: no CUDA device is visible to torch (torch.cuda.is_available() is False)")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    if device != "cpu":
        raise KitError(f"--device '{device}': expected cpu, cuda or auto")
    return torch.device("cpu")


def pick_precision(precision: str, device: torch.device) -> str:
    if device.type != "cuda":
        if precision in ("bf16", "fp16"):
            raise KitError(f"--precision {precision} runs on CUDA only; the CPU trains in fp32")
        return "fp32"
    if precision == "auto":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return precision


def start(device: str = "auto", precision: str = "auto") -> Place:
    """The process's place: under torchrun (WORLD_SIZE > 1) joins the process group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = pick_device(device, local_rank)
    place = Place(dev, rank, world, local_rank, pick_precision(precision, dev))
    if world > 1:
        import torch.distributed as dist

        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo",
                                    timeout=datetime.timedelta(minutes=60))  # rank 0 validates while others wait
    return place


def stop(place: Place) -> None:
    if place.distributed:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def barrier(place: Place) -> None:
    if place.distributed:
        import torch.distributed as dist

        if place.device.type == "cuda":
            dist.barrier(device_ids=[place.device.index])
        else:
            dist.barrier()


def mean_over_ranks(place: Place, value: float) -> float:
    if not place.distributed:
        return value
    import torch.distributed as dist

    t = torch.tensor([value], dtype=torch.float64, device=place.device)
    dist.all_reduce(t)
    return float(t.item()) / place.world


def average_gradients(place: Place, params: list[torch.nn.Parameter]) -> None:
    """What DistributedDataParallel does after backward, for modules trained through methods other than their
    forward (the proxy heads): every gradient averaged over the ranks."""
    if not place.distributed:
        return
    import torch.distributed as dist

    for p in params:
        if p.grad is not None:
            dist.all_reduce(p.grad)
            p.grad.div_(place.world)


def wrap(place: Place, module: torch.nn.Module) -> torch.nn.Module:
    """The module as the step calls it: itself in a world of one, DistributedDataParallel otherwise."""
    if not place.distributed:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [place.device.index] if place.device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=ids)


def autocast(place: Place) -> contextlib.AbstractContextManager:
    if place.precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if place.precision == "bf16" else torch.float16
    return torch.autocast(device_type="cuda", dtype=dtype)


def grad_scaler(place: Place) -> "torch.amp.GradScaler | None":
    """fp16 needs its loss scaled (small gradients underflow); bf16 and fp32 do not."""
    return torch.amp.GradScaler("cuda") if place.precision == "fp16" else None


@contextlib.contextmanager
def on_cpu(place: Place, *modules: torch.nn.Module) -> Iterator[None]:
    """Run CPU-only code (the proxy-loss validation) on modules trained elsewhere, and move them back."""
    if place.device.type == "cpu":
        yield
        return
    for m in modules:
        m.cpu()
    try:
        yield
    finally:
        for m in modules:
            m.to(place.device)
