"""Per-process runtime: bounded CPU work queue and the LRU cache of prepared estimators."""

from __future__ import annotations

import asyncio
import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from ..estimators import Estimator
from .problems import ApiProblem


class WorkQueue:
    """A thread pool that admits at most `threads + queue_size` jobs; beyond that -> 503.

    A job counts until its thread finishes, even when the client has gone away, so the
    bound holds for the real CPU load.
    """

    def __init__(self, threads: int, queue_size: int, retry_after_s: int) -> None:
        self.threads = threads
        self.capacity = threads + queue_size
        self.retry_after_s = retry_after_s
        self._executor = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="cas6d-work")
        self._lock = threading.Lock()
        self.in_flight = 0
        self.rejected = 0

    def _done(self, _fut) -> None:
        with self._lock:
            self.in_flight -= 1

    async def run(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            if self.in_flight >= self.capacity:
                self.rejected += 1
                raise ApiProblem(
                    503, f"all {self.capacity} work slots are busy; retry later",
                    [("request", "work queue full")],
                    headers={"Retry-After": str(self.retry_after_s)})
            self.in_flight += 1
        try:
            cf = self._executor.submit(partial(fn, *args, **kwargs))
        except BaseException:
            with self._lock:
                self.in_flight -= 1
            raise
        cf.add_done_callback(self._done)
        return await asyncio.wrap_future(cf)

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


@dataclass
class Prepared:
    """A prepared estimator for one object version."""

    estimator: Estimator
    build_ms: float
    lock: threading.Lock = field(default_factory=threading.Lock)


class EstimatorCache:
    """Bounded LRU of prepared estimators keyed by (object id, version).

    `get_or_build` builds each key once even when several queries miss at the same time.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[tuple[str, str], Prepared] = OrderedDict()
        self._lock = threading.Lock()
        self._building: dict[tuple[str, str], threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: tuple[str, str]) -> Prepared | None:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
            return item

    def put(self, key: tuple[str, str], item: Prepared) -> None:
        with self._lock:
            # One version per id: a new version evicts the old one.
            for k in [k for k in self._items if k[0] == key[0] and k != key]:
                del self._items[k]
            self._items[key] = item
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def contains_id(self, object_id: str) -> bool:
        with self._lock:
            return any(k[0] == object_id for k in self._items)

    def evict(self, object_id: str) -> None:
        with self._lock:
            for k in [k for k in self._items if k[0] == object_id]:
                del self._items[k]

    def get_or_build(self, key: tuple[str, str], build: Callable[[], Prepared]
                     ) -> tuple[Prepared, bool]:
        item = self.get(key)
        if item is not None:
            with self._lock:
                self.hits += 1
            return item, False
        with self._lock:
            lock = self._building.setdefault(key, threading.Lock())
        with lock:
            item = self.get(key)
            if item is not None:
                with self._lock:
                    self.hits += 1
                return item, False
            with self._lock:
                self.misses += 1
            try:
                item = build()
                self.put(key, item)
            finally:
                with self._lock:
                    self._building.pop(key, None)
            return item, True
