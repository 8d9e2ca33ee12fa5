"""One exception per gRPC status and WebSocket close code (PROTOCOL.md, "Errors and
close codes"), each carrying the server's `reason` (PROTOCOL.md, "Reasons"): match the
class or `reason`, never the message text."""

from __future__ import annotations

from typing import Optional


class FacestreamError(Exception):
    """A session or call that failed. `code` is the gRPC status name, `reason` the
    server's one-word reason (None when the server gave none, as for a lost connection),
    `message` the server's words."""

    code = "UNKNOWN"

    def __init__(self, message: str, reason: Optional[str] = None, code: Optional[str] = None) -> None:
        super().__init__(f"{code or self.code}{f' ({reason})' if reason else ''}: {message}")
        self.message = message
        self.reason = reason
        if code is not None:
            self.code = code


class InvalidArgument(FacestreamError):
    """A bad config, audio or update (close 4400, 1002, 1007); `reason` BAD_REQUEST,
    RESUME_TOKEN_UNKNOWN or RESUME_SNAPSHOT_REJECTED."""
    code = "INVALID_ARGUMENT"


class Unauthenticated(FacestreamError):
    """Credentials missing or wrong (close 4401)."""
    code = "UNAUTHENTICATED"


class ResourceExhausted(FacestreamError):
    """The server or the key's tenant is full, the server is overloaded, or this client
    did not read (close 4429); `reason` SERVER_FULL, TENANT_FULL, OVERLOADED or
    CLIENT_NOT_READING."""
    code = "RESOURCE_EXHAUSTED"


class Unavailable(FacestreamError):
    """The server is draining (close 4503, or 1001 for a live session it ended)."""
    code = "UNAVAILABLE"


class DeadlineExceeded(FacestreamError):
    """No config in time, no audio for the idle timeout, or the session's maximum length
    (close 4408)."""
    code = "DEADLINE_EXCEEDED"


class Internal(FacestreamError):
    """A failure inside the server (close 1011)."""
    code = "INTERNAL"


class Cancelled(FacestreamError):
    code = "CANCELLED"


class ConnectionLost(FacestreamError):
    """The connection failed and the session could not be resumed (no token, no
    snapshot, or every try refused)."""
    code = "UNAVAILABLE"


BY_CODE = {c.code: c for c in (InvalidArgument, Unauthenticated, ResourceExhausted, Unavailable, DeadlineExceeded,
                               Internal, Cancelled)}
BY_CLOSE = {4400: InvalidArgument, 1002: InvalidArgument, 1007: InvalidArgument, 4401: Unauthenticated,
            4429: ResourceExhausted, 4503: Unavailable, 1001: Unavailable, 4408: DeadlineExceeded, 1011: Internal}


def from_code(code: str, message: str, reason: Optional[str] = None) -> FacestreamError:
    """The exception for a gRPC status name (as the WebSocket `error` message gives it)."""
    cls = BY_CODE.get(code)
    return cls(message, reason) if cls is not None else FacestreamError(message, reason, code)


def from_close(close_code: int, message: str, reason: Optional[str] = None) -> FacestreamError:
    """The exception for a WebSocket close code without an `error` message."""
    cls = BY_CLOSE.get(close_code)
    return cls(message, reason) if cls is not None else ConnectionLost(message, reason)
