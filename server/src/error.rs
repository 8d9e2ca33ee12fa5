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

#[derive(Debug, Clone, thiserror::Error)]
#[error("{message}")]
pub struct Error {
    pub kind: ErrorKind,
    pub message: String,
}

impl Error {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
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
