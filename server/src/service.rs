//! What both transports share: the engine handle, the model registry, the limits, the
//! session permits and the drain signal. Transports hold an `Arc<Service>` and nothing else.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;

use crate::dsp::resample::ResamplerBank;
use crate::engine::EngineHandle;
use crate::error::Error;
use crate::model::Model;

/// Per-session limits, from the config.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Sessions open at once; one more is refused with RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Largest audio chunk accepted, in bytes.
    pub max_chunk_bytes: usize,
    /// How long a new stream may take to send its config.
    pub config_timeout: Duration,
    /// How long a session may go without a message before it is ended.
    pub idle_timeout: Duration,
}

pub struct Service {
    engine: EngineHandle,
    default_model: usize,
    pub limits: Limits,
    permits: Arc<Semaphore>,
    ready: AtomicBool,
    /// Fired at shutdown: new sessions are refused, live ones flush and end.
    drain: CancellationToken,
    /// Sessions at the same input rate share resampler instances (a channel each).
    resamplers: ResamplerBank,
}

impl std::fmt::Debug for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Service")
            .field("limits", &self.limits)
            .finish()
    }
}

impl Service {
    pub fn new(engine: EngineHandle, default_model: usize, limits: Limits) -> Arc<Self> {
        Arc::new(Self {
            permits: Arc::new(Semaphore::new(limits.max_sessions)),
            engine,
            default_model,
            limits,
            ready: AtomicBool::new(true),
            drain: CancellationToken::new(),
            resamplers: ResamplerBank::new(),
        })
    }

    pub fn resamplers(&self) -> &ResamplerBank {
        &self.resamplers
    }

    pub fn engine(&self) -> &EngineHandle {
        &self.engine
    }

    pub fn models(&self) -> &[Arc<Model>] {
        self.engine.models()
    }

    pub fn default_model(&self) -> &Arc<Model> {
        &self.models()[self.default_model]
    }

    /// The model a config names ("" is the default), by index.
    pub fn find_model(&self, name: &str) -> Result<usize, Error> {
        if name.is_empty() {
            return Ok(self.default_model);
        }
        self.models()
            .iter()
            .position(|m| m.name == name)
            .ok_or_else(|| {
                let names: Vec<&str> = self.models().iter().map(|m| m.name.as_str()).collect();
                Error::invalid(format!(
                    "unknown model {name:?}; this server serves: {}",
                    names.join(", ")
                ))
            })
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::SeqCst) && !self.drain.is_cancelled()
    }

    /// A place for one more session, or why there is none.
    pub fn admit(&self) -> Result<OwnedSemaphorePermit, Error> {
        if self.drain.is_cancelled() {
            return Err(Error::unavailable(
                "the server is shutting down; connect to another instance",
            ));
        }
        Arc::clone(&self.permits).try_acquire_owned().map_err(|_| {
            Error::exhausted(format!(
                "the server is full ({} sessions); try again later",
                self.limits.max_sessions
            ))
        })
    }

    pub fn draining(&self) -> &CancellationToken {
        &self.drain
    }

    /// Readiness goes false and sessions start to flush.
    pub fn start_drain(&self) {
        self.ready.store(false, Ordering::SeqCst);
        self.drain.cancel();
    }
}
