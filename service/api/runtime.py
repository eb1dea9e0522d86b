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
from .sizing import deep_nbytes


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
    nbytes: int | None = None  # memory it holds (`sizing.deep_nbytes`), measured when cached


class EstimatorCache:
    """Bounded LRU of prepared estimators keyed by (object id, version): at most `size`
    entries and, when `max_bytes` > 0, at most `max_bytes` of memory held by them (an entry
    larger than `max_bytes` alone is used once and not kept).

    `get_or_build` builds each key once even when several queries miss at the same time.
    """

    def __init__(self, size: int, max_bytes: int = 0) -> None:
        self.size = size
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[str, str], Prepared] = OrderedDict()
        self._lock = threading.Lock()
        self._building: dict[tuple[str, str], threading.Lock] = {}
        self.hits = 0
        self.misses = 0
        self.evictions = 0
        self.nbytes = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: tuple[str, str]) -> Prepared | None:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
            return item

    def _drop(self, key: tuple[str, str]) -> None:
        item = self._items.pop(key)
        self.nbytes -= item.nbytes or 0

    def put(self, key: tuple[str, str], item: Prepared) -> None:
        if item.nbytes is None:
            item.nbytes = deep_nbytes(item.estimator)
        with self._lock:
            # One version per id: a new version evicts the old one.
            for k in [k for k in self._items if k[0] == key[0]]:
                self._drop(k)
            if self.max_bytes and item.nbytes > self.max_bytes:
                self.evictions += 1
                return
            self._items[key] = item
            self.nbytes += item.nbytes
            while len(self._items) > self.size or (self.max_bytes
                                                   and self.nbytes > self.max_bytes):
                self._drop(next(iter(self._items)))
                self.evictions += 1

    def contains(self, key: tuple[str, str]) -> bool:
        with self._lock:
            return key in self._items

    def contains_id(self, object_id: str) -> bool:
        with self._lock:
            return any(k[0] == object_id for k in self._items)

    def evict(self, object_id: str) -> None:
        with self._lock:
            for k in [k for k in self._items if k[0] == object_id]:
                self._drop(k)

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
