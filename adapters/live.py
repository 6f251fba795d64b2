"""Shared plumbing for live sensors: capped exponential backoff, a reconnecting reader thread, and two
thread-safe mailboxes whose waits always end (a live source must never hang the runtime)."""
from __future__ import annotations

import bisect
import logging
import threading
import time
from collections import deque
from typing import Any, Callable, Generic, TypeVar

T = TypeVar("T")

STOP_POLL_S = 0.1  # a wait that may be stopped wakes at least this often to look at its stop event


def _wait(cond: threading.Condition, deadline: float, stop: threading.Event | None) -> bool:
    """One wait on `cond` (held) until the deadline; False when the deadline passed or `stop` is set."""
    left = deadline - time.monotonic()
    if left <= 0 or (stop is not None and stop.is_set()):
        return False
    cond.wait(min(left, STOP_POLL_S) if stop is not None else left)
    return True


class Backoff:
    """Delays initial, initial·factor, … capped at `cap` seconds; `reset()` after a success."""

    def __init__(self, initial: float = 0.2, factor: float = 2.0, cap: float = 5.0):
        self.initial, self.factor, self.cap = initial, factor, cap
        self._next = initial

    def next(self) -> float:
        delay = self._next
        self._next = min(self._next * self.factor, self.cap)
        return delay

    def reset(self) -> None:
        self._next = self.initial


class ReaderThread(threading.Thread):
    """Runs `open_fn()` once, then `step_fn(handle)` in a loop until stopped.

    Any exception from either is logged, the handle closed with `close_fn`, and the device reopened after a
    backoff delay: a sensor that is unplugged and plugged back in resumes without a restart. `step_fn` must
    return within a bounded time (use read timeouts) so `stop()` is honoured promptly."""

    def __init__(self, name: str, open_fn: Callable[[], Any], step_fn: Callable[[Any], None],
                 close_fn: Callable[[Any], None], log: logging.Logger, backoff: Backoff | None = None,
                 first_handle: Any = None):
        super().__init__(name=name, daemon=True)
        self._first = first_handle  # a handle the caller already opened (so it could hand it out at once)
        self._open, self._step, self._close, self._log = open_fn, step_fn, close_fn, log
        self.backoff = backoff or Backoff()
        self._stop_event = threading.Event()
        self.connected = threading.Event()
        self.last_error: str | None = None
        self.failures = 0  # failed opens plus lost connections

    def stop(self, join_timeout: float = 2.0) -> None:
        self._stop_event.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(join_timeout)

    @property
    def stopping(self) -> bool:
        return self._stop_event.is_set()

    def run(self) -> None:
        while not self._stop_event.is_set():
            handle, self._first = self._first, None
            try:
                if handle is None:
                    handle = self._open()
                self.connected.set()
                self.backoff.reset()
                if self.failures:
                    self._log.info("%s: connected again after %d failure(s)", self.name, self.failures)
                while not self._stop_event.is_set():
                    self._step(handle)
            except Exception as exc:  # any device error means: close, wait, reopen
                self.connected.clear()
                self.failures += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                delay = self.backoff.next()
                self._log.warning("%s: %s; retrying in %.1f s", self.name, self.last_error, delay)
                self._safe_close(handle)
                self._stop_event.wait(delay)
                continue
            self._safe_close(handle)
        self.connected.clear()

    def _safe_close(self, handle: Any) -> None:
        if handle is None:
            return
        try:
            self._close(handle)
        except Exception as exc:  # closing a vanished device may fail too; nothing left to do
            self._log.debug("%s: close failed: %s", self.name, exc)


class LatestSlot(Generic[T]):
    """A one-item mailbox: `put` replaces the item (a slow consumer gets the newest frame, never a backlog)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._seq = 0

    def put(self, item: T) -> None:
        with self._cond:
            self._item = item
            self._seq += 1
            self._cond.notify_all()

    def get_newer(self, seq: int, timeout: float, stop: threading.Event | None = None) -> tuple[int, T] | None:
        """The item if it is newer than `seq`, waiting at most `timeout` seconds (less once `stop` is set);
        None when none came."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._seq <= seq:
                if not _wait(self._cond, deadline, stop):
                    return None
            return self._seq, self._item  # type: ignore[return-value]


class TimedBuffer(Generic[T]):
    """The last `maxlen` items with their time stamps (seconds, appended in time order); thread-safe."""

    def __init__(self, maxlen: int = 128):
        self._cond = threading.Condition()
        self._items: deque[tuple[float, T]] = deque(maxlen=maxlen)
        self.total = 0

    def append(self, t: float, item: T) -> None:
        with self._cond:
            self._items.append((t, item))
            self.total += 1
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def latest(self) -> tuple[float, T] | None:
        with self._cond:
            return self._items[-1] if self._items else None

    def recent(self, n: int) -> list[tuple[float, T]]:
        """The last n items, oldest first."""
        with self._cond:
            return list(self._items)[-n:]

    def since(self, t: float) -> list[tuple[float, T]]:
        """Items stamped strictly after `t`, oldest first."""
        with self._cond:
            return [(ti, x) for ti, x in self._items if ti > t]

    def nearest(self, t: float) -> tuple[float, T] | None:
        with self._cond:
            if not self._items:
                return None
            times = [ti for ti, _ in self._items]
            k = bisect.bisect_left(times, t)
            cands = [j for j in (k - 1, k) if 0 <= j < len(times)]
            best = min(cands, key=lambda j: abs(times[j] - t))
            return self._items[best]

    def wait_for(self, count: int, timeout: float, stop: threading.Event | None = None) -> bool:
        """Wait until at least `count` items were ever appended; False if the timeout passed (or `stop` was
        set) first."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.total < count:
                if not _wait(self._cond, deadline, stop):
                    return False
            return True
