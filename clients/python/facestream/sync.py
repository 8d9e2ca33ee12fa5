"""The same sessions without asyncio: an event loop on a thread of its own.

```python
from facestream import sync

with sync.connect("ws://127.0.0.1:8080", sample_rate=16000) as s:
    s.send(pcm)
    s.end()
    for frame in s:
        ...
```
"""

from __future__ import annotations

import asyncio
import threading
from typing import Iterator, List, Optional

from . import session as _session
from .types import Ended, Frame, Started


class _Loop:
    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="facestream", daemon=True)
        self.thread.start()

    def run(self, coro, timeout: Optional[float] = None):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)
        self.loop.close()


class SyncSession:
    """A `Session` driven from blocking code; the same methods, without `await`."""

    def __init__(self, loop: _Loop, inner: _session.Session) -> None:
        self._loop, self._inner = loop, inner
        self._iter = inner.__aiter__()

    @property
    def started(self) -> Started:
        return self._inner.started

    @property
    def ended(self) -> Optional[Ended]:
        return self._inner.ended

    @property
    def reconnects(self) -> int:
        return self._inner.reconnects

    def send(self, pcm: bytes) -> None:
        self._loop.run(self._inner.send(pcm))

    def update(self, **controls) -> None:
        self._loop.run(self._inner.update(**controls))

    def end(self) -> None:
        self._loop.run(self._inner.end())

    def __iter__(self) -> Iterator[Frame]:
        while True:
            try:
                yield self._loop.run(self._iter.__anext__())
            except StopAsyncIteration:
                return

    def frames(self) -> List[Frame]:
        return list(self)

    def close(self) -> None:
        try:
            self._loop.run(self._inner.close(), timeout=30)
        finally:
            self._loop.stop()

    def __enter__(self) -> "SyncSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


async def _open(target: str, options: dict) -> _session.Session:
    return await _session.connect(target, **options)


def connect(target: str, **options) -> SyncSession:
    """`facestream.connect`'s options; the session is open (its `started` read) on return."""
    loop = _Loop()
    try:
        inner = loop.run(_open(target, options))
    except BaseException:
        loop.stop()
        raise
    return SyncSession(loop, inner)


def list_models(target: str, **options) -> dict:
    loop = _Loop()
    try:
        return loop.run(_session.list_models(target, **options))
    finally:
        loop.stop()
