"""A stage run on its own thread behind a bounded queue."""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

# How often a caller blocked on the queue looks whether the thread has failed.
_POLL_S = 0.05


class QueuedWorker:
    """Calls `work(item)` on a thread for each item `put`, in order, and keeps what it returns
    until `take()`.

    The queue holds at most `max_items`: `put` blocks while it is full (back-pressure: no item is
    dropped). An exception raised by `work` stops the thread; the next `put`, `wait` or `take`
    raises that same exception in the caller's thread, its traceback running through `work`.
    `close()` stops the thread after the item at hand and drops the ones still queued.

    max_length: the most items the queue held just after a `put` (the item being worked on is no
    longer in it); blocked_puts: how many `put` calls found it full; cpu_s: the thread's CPU time
    in `work`.
    """

    def __init__(self, work: Callable[[Any], Any], max_items: int, name: str):
        if max_items < 1:
            raise ValueError(f"max_items {max_items}: a queue needs room for at least one item")
        self._work = work
        self._items: queue.Queue = queue.Queue(max_items)
        self._results: deque = deque()
        self._error: BaseException | None = None
        self._closing = threading.Event()
        self.max_length = 0
        self.blocked_puts = 0
        self.cpu_s = 0.0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: Any) -> None:
        self._raise_failure()
        if self._items.full():
            self.blocked_puts += 1
        while True:
            try:
                self._items.put(item, timeout=_POLL_S)
                self.max_length = max(self.max_length, self._items.qsize())
                return
            except queue.Full:
                self._raise_failure()

    def wait(self) -> None:
        """Block until every item put so far has been worked on."""
        done = self._items.all_tasks_done
        while True:
            self._raise_failure()
            with done:
                if not self._items.unfinished_tasks:
                    return
                done.wait(_POLL_S)

    def take(self) -> list:
        """What `work` returned for the items finished since the last call, in order."""
        self._raise_failure()
        out = []
        while self._results:
            out.append(self._results.popleft())
        return out

    def close(self, timeout_s: float | None = None) -> None:
        """Stop the thread once the item at hand is done; queued items are dropped."""
        self._closing.set()
        self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def capacity(self) -> int:
        return self._items.maxsize

    @property
    def complete(self) -> bool:
        """Every item put was worked on without an exception."""
        return self._error is None and not self._items.unfinished_tasks

    def _raise_failure(self) -> None:
        if self._error is not None:
            raise self._error
        if self._closing.is_set():
            raise RuntimeError(f"{self._thread.name}: the worker was closed")
        if not self._thread.is_alive():
            raise RuntimeError(f"{self._thread.name}: the worker's thread ended")

    def _run(self) -> None:
        while not self._closing.is_set():
            try:
                item = self._items.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            started = time.thread_time()
            try:
                if not self._closing.is_set():
                    self._results.append(self._work(item))
            except BaseException as exc:  # handed to the caller's thread, which raises it
                self._error = exc
                return
            finally:
                self.cpu_s += time.thread_time() - started
                self._items.task_done()
