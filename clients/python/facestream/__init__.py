"""facestream: live speech in, 3D face animation out, from Python.

```python
import facestream

async with facestream.connect("grpc://127.0.0.1:50051", sample_rate=16000, rig="arkit_52") as s:
    await s.send(pcm)          # 16-bit little-endian PCM, any chunk size
    await s.end()
    async for frame in s:      # one per video frame, index 0, 1, 2, ...
        print(frame.index, frame.named()["jawOpen"], frame.head_angles)
```

`facestream.sync.connect` is the same without asyncio. Errors are `FacestreamError`
subclasses, one per gRPC status / WebSocket close code, each with the server's `reason`.
"""

from .errors import (Cancelled, ConnectionLost, DeadlineExceeded, FacestreamError, Internal, InvalidArgument,
                     ResourceExhausted, Unauthenticated, Unavailable)
from .session import Session, connect, list_models
from .types import Ended, Frame, Snapshot, Started

__all__ = ["connect", "list_models", "Session", "Started", "Frame", "Ended", "Snapshot", "FacestreamError",
           "InvalidArgument", "Unauthenticated", "ResourceExhausted", "Unavailable", "DeadlineExceeded", "Internal",
           "Cancelled", "ConnectionLost"]
