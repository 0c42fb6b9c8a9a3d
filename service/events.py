"""In-process publish/subscribe of job events, from worker threads to the SSE streams on the event loop."""

from __future__ import annotations

import asyncio
import itertools
import threading
from collections import defaultdict
from typing import Callable


class EventBus:
    """Worker threads :meth:`publish`; each SSE connection holds a :class:`Subscription` for one job.

    Events are dicts (the data of :class:`api_schemas.JobEvent`) and get an ``id`` increasing over the bus's life,
    which the SSE stream sends as the event id.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: dict[str, set[Subscription]] = defaultdict(set)
        self._ids = itertools.count(1)
        self._listeners: list[Callable[[dict], None]] = []

    def publish(self, job_id: str, event: dict) -> None:
        with self._lock:
            event = {**event, "id": next(self._ids)}
            subscribers = list(self._subscribers.get(job_id, ()))
            listeners = list(self._listeners)
        for subscription in subscribers:
            subscription._deliver(event)
        for listener in listeners:
            listener(event)

    def listen(self, callback: Callable[[dict], None]) -> Callable[[], None]:
        """Call ``callback`` with every job's events, in the publishing thread (so it must hand them on, not
        block: the OPC UA server's does); returns the function that stops it."""
        with self._lock:
            self._listeners.append(callback)

        def stop() -> None:
            with self._lock:
                self._listeners.remove(callback)
        return stop

    def subscribe(self, job_id: str) -> "Subscription":
        """Call on the event loop; events published from then on are delivered in order."""
        subscription = Subscription(self, job_id, asyncio.get_running_loop())
        with self._lock:
            self._subscribers[job_id].add(subscription)
        return subscription

    def _unsubscribe(self, subscription: "Subscription") -> None:
        with self._lock:
            subscribers = self._subscribers.get(subscription.job_id)
            if subscribers is not None:
                subscribers.discard(subscription)
                if not subscribers:
                    del self._subscribers[subscription.job_id]


class Subscription:
    def __init__(self, bus: EventBus, job_id: str, loop: asyncio.AbstractEventLoop) -> None:
        self.job_id = job_id
        self._bus = bus
        self._loop = loop
        self._queue: asyncio.Queue[dict] = asyncio.Queue()

    def _deliver(self, event: dict) -> None:
        try:
            self._loop.call_soon_threadsafe(self._queue.put_nowait, event)
        except RuntimeError:
            # The loop is closed: the server is shutting down and nobody is listening any more.
            pass

    async def get(self, timeout_s: float) -> dict | None:
        """The next event, or ``None`` after ``timeout_s`` without one (time for a keep-alive)."""
        try:
            return await asyncio.wait_for(self._queue.get(), timeout_s)
        except asyncio.TimeoutError:
            return None

    def close(self) -> None:
        self._bus._unsubscribe(self)

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
