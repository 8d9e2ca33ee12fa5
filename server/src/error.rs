//! One error type for everything a client can be told. Its [`ErrorKind`] maps to a gRPC
//! code, an HTTP status and a WebSocket close code (in `api`), so both transports report
//! the same failure the same way.

/// What kind of failure, as the client should act on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// The client sent something wrong; retrying the same thing will fail again.
    InvalidArgument,
    /// The server is full; retry later or elsewhere.
    ResourceExhausted,
    /// Credentials missing or wrong.
    Unauthenticated,
    /// The server is draining; retry elsewhere.
    Unavailable,
    /// A time limit ran out: no config, no audio, or the session's maximum length.
    DeadlineExceeded,
    /// A bug or a failed model run.
    Internal,
    /// The client went away (a reset connection, a cancelled call): nothing reaches it.
    Cancelled,
}

impl ErrorKind {
    /// Label for `facestream_errors_total{kind}` and logs.
    pub fn label(self) -> &'static str {
        match self {
            ErrorKind::InvalidArgument => "invalid_argument",
            ErrorKind::ResourceExhausted => "resource_exhausted",
            ErrorKind::Unauthenticated => "unauthenticated",
            ErrorKind::Unavailable => "unavailable",
            ErrorKind::DeadlineExceeded => "deadline_exceeded",
            ErrorKind::Internal => "internal",
            ErrorKind::Cancelled => "cancelled",
        }
    }
}

/// Why, in a word a program can match: the WebSocket `error` message's `reason` and the
/// gRPC status's `google.rpc.ErrorInfo` (domain `facestream`) carry it, so a client
/// acts on it without reading the message text (PROTOCOL.md, "Errors"). Most errors have
/// their kind's general reason; the ones a client acts on differently have their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    /// Something the client sent is wrong (the message says what).
    BadRequest,
    /// The server holds its `--max-sessions`: try another replica or later.
    ServerFull,
    /// The key's tenant holds its maximum of sessions: end one first.
    TenantFull,
    /// Frames wait for a worker beyond the queue's capacity: try later.
    Overloaded,
    /// The client took no message for the send timeout: it is not reading.
    ClientNotReading,
    /// No API key, or one that is not valid.
    Unauthenticated,
    /// The server is draining or shutting down: go on on another replica.
    Draining,
    /// A time limit ran out (config, audio, idle, the session's maximum length).
    Timeout,
    /// The resume token is not parked here: resume from the last snapshot, elsewhere.
    ResumeTokenUnknown,
    /// The snapshot cannot be resumed here (another key, model, age or shape).
    ResumeSnapshotRejected,
    /// A bug or a failed model run.
    Internal,
    /// The client went away.
    Cancelled,
}

impl Reason {
    /// UPPER_SNAKE_CASE, as `google.rpc.ErrorInfo.reason` is written.
    pub fn name(self) -> &'static str {
        match self {
            Reason::BadRequest => "BAD_REQUEST",
            Reason::ServerFull => "SERVER_FULL",
            Reason::TenantFull => "TENANT_FULL",
            Reason::Overloaded => "OVERLOADED",
            Reason::ClientNotReading => "CLIENT_NOT_READING",
            Reason::Unauthenticated => "UNAUTHENTICATED",
            Reason::Draining => "DRAINING",
            Reason::Timeout => "TIMEOUT",
            Reason::ResumeTokenUnknown => "RESUME_TOKEN_UNKNOWN",
            Reason::ResumeSnapshotRejected => "RESUME_SNAPSHOT_REJECTED",
            Reason::Internal => "INTERNAL",
            Reason::Cancelled => "CANCELLED",
        }
    }

    /// Every reason, for docs and tests.
    pub const ALL: [Reason; 12] = [
        Reason::BadRequest,
        Reason::ServerFull,
        Reason::TenantFull,
        Reason::Overloaded,
        Reason::ClientNotReading,
        Reason::Unauthenticated,
        Reason::Draining,
        Reason::Timeout,
        Reason::ResumeTokenUnknown,
        Reason::ResumeSnapshotRejected,
        Reason::Internal,
        Reason::Cancelled,
    ];

    /// The kind of error this reason goes with (its gRPC code).
    pub fn kind(self) -> ErrorKind {
        match self {
            Reason::BadRequest | Reason::ResumeTokenUnknown | Reason::ResumeSnapshotRejected => {
                ErrorKind::InvalidArgument
            }
            Reason::ServerFull
            | Reason::TenantFull
            | Reason::Overloaded
            | Reason::ClientNotReading => ErrorKind::ResourceExhausted,
            Reason::Unauthenticated => ErrorKind::Unauthenticated,
            Reason::Draining => ErrorKind::Unavailable,
            Reason::Timeout => ErrorKind::DeadlineExceeded,
            Reason::Internal => ErrorKind::Internal,
            Reason::Cancelled => ErrorKind::Cancelled,
        }
    }

    /// The reason an error of `kind` has unless it is given its own.
    fn general(kind: ErrorKind) -> Self {
        match kind {
            ErrorKind::InvalidArgument => Reason::BadRequest,
            ErrorKind::ResourceExhausted => Reason::ServerFull,
            ErrorKind::Unauthenticated => Reason::Unauthenticated,
            ErrorKind::Unavailable => Reason::Draining,
            ErrorKind::DeadlineExceeded => Reason::Timeout,
            ErrorKind::Internal => Reason::Internal,
            ErrorKind::Cancelled => Reason::Cancelled,
        }
    }
}

#[derive(Debug, Clone, thiserror::Error)]
#[error("{message}")]
pub struct Error {
    pub kind: ErrorKind,
    pub reason: Reason,
    pub message: String,
}

impl Error {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            reason: Reason::general(kind),
            message: message.into(),
        }
    }

    /// The same error with its own reason, one of its kind's.
    pub fn because(mut self, reason: Reason) -> Self {
        debug_assert_eq!(
            reason.kind(),
            self.kind,
            "{reason:?} is not a reason of {:?}",
            self.kind
        );
        self.reason = reason;
        self
    }
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::InvalidArgument, message)
    }
    pub fn exhausted(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::ResourceExhausted, message)
    }
    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unavailable, message)
    }
    pub fn cancelled(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Cancelled, message)
    }
    pub fn deadline(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::DeadlineExceeded, message)
    }
    pub fn unauthenticated(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unauthenticated, message)
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Internal, message)
    }
}

/// A client string cut to a length fit for an error message or a log line (escape it
/// with `{:?}` where it is shown).
pub fn truncate(s: &str) -> String {
    truncate_to(s, 64)
}

/// [`truncate`] to at most `max` bytes (on a character boundary), and an ellipsis.
pub fn truncate_to(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_owned();
    }
    let end = (0..=max)
        .rev()
        .find(|&i| s.is_char_boundary(i))
        .unwrap_or(0);
    format!("{}…", &s[..end])
}
