"""Running a sweep on Ray: the cells the store lacks become Ray tasks, each pinned to a thread budget
(`num_cpus` = the intra-op threads it runs with), so a local instance runs cores/threads cells at once without
oversubscribing the CPU. A failed cell is retried once and then recorded with its error; the sweep goes on."""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from proxytta_edge.adapters.errors import KitError

from .cell import bundle_files, run_cell
from .grid import Cell, Grid, bundle_hash, expand
from .store import Store

ATTEMPTS = 2  # a failed cell is tried once more, then reported


@dataclass
class Outcome:
    total: int
    cached: int
    computed: int = 0
    failed: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    ray_init_s: float = 0.0
    cell_s: list[float] = field(default_factory=list)  # in-task wall time of each computed cell
    slots: int = 0


def base_methods(bundle: Any, names: list[str], presets: dict[str, Any] | None = None) -> dict[str, Any]:
    """The methods as `replay` resolves them (the bundle's presets, a preset file over them), no overrides."""
    from proxytta_edge.defaults import resolve_methods

    ns = argparse.Namespace(lr=None, inner_iter=None, w_z=None, w_sm=None, w_proxy=None)
    specs = resolve_methods(bundle, ",".join(names), ns, presets=presets)
    return {s.name: s for s in specs}


def connect(address: str | None, num_cpus: int | None) -> bool:
    """Start a local Ray instance (address None) or join a cluster; False when Ray was already initialised by
    the caller (then it is left running)."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        try:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            hint = " (ray:// needs `pip install \"ray[client]\"`)" if address.startswith("ray://") else ""
            raise KitError(f"--address {address}: cannot connect to a Ray cluster: {str(exc).splitlines()[0]}{hint}") from None
    else:
        for attempt in (1, 2, 3):  # Ray gives its raylet a fixed 30 s to register, which a loaded machine can miss
            try:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                         logging_level=logging.WARNING)
                break
            except Exception as exc:  # Ray raises a bare Exception for a node that timed out during start-up
                ray.shutdown()
                if attempt == 3:
                    raise KitError(f"cannot start a local Ray instance: {str(exc).splitlines()[0]}") from None
    return True


def _one_line(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc  # RayTaskError carries the exception the task raised
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[0] if text else ''}"[:300]


def run_sweep(grid: Grid, out: str | Path, *, address: str | None = None, num_cpus: int | None = None,
              presets: dict[str, Any] | None = None, ship_bundle: bool | None = None, progress: bool = True,
              log: Callable[[str], None] | None = None) -> Outcome:
    """Compute every cell of `grid` that `out` does not hold yet; returns what was done."""
    from proxytta_edge.edge_runtime.bundle import load_bundle

    log = log or (lambda s: print(s, file=sys.stderr))
    t_start = time.perf_counter()
    bundle = load_bundle(grid.bundle)
    bhash = bundle_hash(bundle.manifest)
    cells, index = expand(grid, base_methods(bundle, grid.methods, presets), bhash)
    store = Store(out)
    store.write_grid({"format": 1, "grid": grid.to_dict(), "bundle": str(Path(grid.bundle).resolve()),
                      "bundle_hash": bhash, "profile": bundle.profile, "index": index})
    todo = [c for c in cells if not store.has(c.key)]
    outcome = Outcome(total=len(cells), cached=len(cells) - len(todo))
    if not todo:
        outcome.wall_s = time.perf_counter() - t_start
        return outcome

    import ray

    t_init = time.perf_counter()
    started = connect(address, num_cpus)
    outcome.ray_init_s = time.perf_counter() - t_init
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if grid.threads > cpus:
            raise KitError(f"--threads {grid.threads} per task is more than the {cpus} CPU(s) of the Ray cluster")
        outcome.slots = max(1, cpus // grid.threads)
        ship = address is not None if ship_bundle is None else ship_bundle
        src: dict[str, Any] = {"hash": bhash}
        if ship:  # nodes of a cluster get the bundle from the object store, not from the driver's disk
            src["ref"] = [ray.put(bundle_files(grid.bundle, bundle.manifest))]
        else:
            src["path"] = str(Path(grid.bundle).resolve())
        _drive(ray, todo, src, grid.threads, store, outcome, progress, log)
    finally:
        if started:
            ray.shutdown()
    outcome.wall_s = time.perf_counter() - t_start
    return outcome


def _drive(ray: Any, todo: list[Cell], src: dict[str, Any], threads: int, store: Store, outcome: Outcome,
           progress: bool, log: Callable[[str], None]) -> None:
    from tqdm import tqdm

    # retries are submitted here rather than by Ray's retry_exceptions, so the first error can be shown and counted
    task = ray.remote(run_cell).options(num_cpus=threads, max_retries=0, name="proxytta-sweep-cell")
    pending: dict[Any, tuple[Cell, int]] = {}

    def submit(cell: Cell, attempt: int) -> None:
        pending[task.remote(cell.to_dict(), src, threads)] = (cell, attempt)

    for cell in todo:
        submit(cell, 1)
    bar = tqdm(total=outcome.total, initial=outcome.cached, desc="sweep cells", unit="cell", disable=not progress,
               dynamic_ncols=True)

    def show() -> None:
        running = min(len(pending), outcome.slots)
        bar.set_postfix_str(f"done {outcome.cached + outcome.computed}/{outcome.total} running {running} "
                            f"queued {len(pending) - running} failed {len(outcome.failed)}")

    show()
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                cell, attempt = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # RayTaskError wraps whatever the cell raised; a crashed worker likewise
                    err = _one_line(exc)
                    if attempt < ATTEMPTS:
                        bar.write(f"cell {cell.key} ({cell.method['name']} trial {cell.trial} on {cell.data}) "
                                  f"failed, retrying: {err}")
                        submit(cell, attempt + 1)
                    else:
                        store.save_failure(cell.key, cell.to_dict(), err, attempt, str(exc))
                        outcome.failed.append({"key": cell.key, "data": cell.data, "method": cell.method["name"],
                                               "trial": cell.trial, "error": err})
                        bar.write(f"cell {cell.key} failed after {attempt} attempts: {err}")
                        bar.update(1)
                    continue
                store.save(cell.key, cell.to_dict(), result)
                outcome.computed += 1
                outcome.cell_s.append(float(result["wall_s"]))
                bar.update(1)
            show()
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        bar.close()
    log(f"sweep: {outcome.computed} cell(s) computed, {outcome.cached} from the store, {len(outcome.failed)} failed")
