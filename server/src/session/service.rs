//! What both transports share: the engine handle, the model registry, the limits, the
//! session permits and the drain signal. Transports hold an `Arc<Service>` and nothing else.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;

use super::parked::ParkedSession;
use crate::auth::KeyRing;
use crate::dsp::resample::ResamplerBank;
use crate::engine::EngineHandle;
use crate::error::{Error, Reason};
use crate::model::Model;
use crate::resume::{Parked, ResumeKey};

/// What readiness reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readiness {
    Ready,
    /// Shutting down: new sessions are refused.
    Draining,
    /// No inference thread is left.
    NoWorkers,
    /// At `--ready-max-sessions`: new sessions are still taken, but should go elsewhere.
    Full,
}

impl Readiness {
    /// What `/readyz` says.
    pub fn name(self) -> &'static str {
        match self {
            Readiness::Ready => "ready",
            Readiness::Draining => "draining",
            Readiness::NoWorkers => "no inference thread",
            Readiness::Full => "full",
        }
    }
}

/// Per-session limits, from the config.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Sessions open at once; one more is refused with RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Readiness is false while this many sessions are open (None: sessions do not
    /// count): a balancer stops sending new ones before the pod is past its cores.
    pub ready_max_sessions: Option<usize>,
    /// Largest audio chunk accepted, in bytes.
    pub max_chunk_bytes: usize,
    /// How long a new stream may take to send its config.
    pub config_timeout: Duration,
    /// How long a session may go without audio before it is ended (other messages, and
    /// empty chunks, do not keep it).
    pub idle_timeout: Duration,
    /// How long the driver waits for the client to take a message.
    pub send_timeout: Duration,
    /// Longest a session may last.
    pub max_session: Option<Duration>,
    /// How long a session whose connection failed waits for its client to resume it,
    /// and how old a snapshot may be; zero turns resuming off.
    pub resume_window: Duration,
}

impl Limits {
    /// One session fed a whole file as fast as it goes (`animate`): none of a live
    /// client's limits apply (no clock to time out on, chunks as large as the file's),
    /// and nothing to resume.
    pub fn one_file() -> Self {
        let forever = Duration::from_secs(3600);
        Limits {
            max_sessions: 1,
            ready_max_sessions: None,
            max_chunk_bytes: usize::MAX,
            config_timeout: forever,
            idle_timeout: forever,
            send_timeout: forever,
            max_session: None,
            resume_window: Duration::ZERO,
        }
    }

    /// Largest message a transport reads: room above the chunk limit so an oversized
    /// chunk gets the session's own clear error, and room for a config carrying a
    /// snapshot (base64 on WebSocket).
    pub fn max_message_bytes(&self) -> usize {
        let snapshot = crate::resume::MAX_SNAPSHOT_BYTES / 3 * 4 + 4;
        self.max_chunk_bytes.max(snapshot) + (64 << 10)
    }
}

pub struct Service {
    engine: EngineHandle,
    default_model: usize,
    pub limits: Limits,
    permits: Arc<Semaphore>,
    ready: AtomicBool,
    /// Fired when shutdown begins: readiness goes false and new sessions are refused;
    /// live ones go on.
    stopping: CancellationToken,
    /// Fired when live sessions must end (the shutdown timeout): each sends what it
    /// owes, a snapshot when it can resume elsewhere, and `ended` (draining).
    drain: CancellationToken,
    /// Sessions whose connection failed, waiting to be resumed by token.
    parked: Parked<ParkedSession>,
    /// Seals drained sessions' snapshots and opens presented ones; `None`: no snapshots.
    resume_key: Option<ResumeKey>,
    /// `--replica-id`: written at the front of this replica's resume tokens, so that a
    /// balancer can route a resume back here.
    replica: Option<String>,
    /// Sessions at the same input rate share resampler instances (a channel each).
    resamplers: ResamplerBank,
    /// The API keys sessions need; `None`: the server is open. Swapped whole on reload.
    keys: RwLock<Option<Arc<KeyRing>>>,
    /// Where the keys are read from, for reloads.
    keys_file: Option<PathBuf>,
    /// Open sessions per tenant, for the key file's per-tenant caps.
    tenants: Arc<Mutex<HashMap<String, usize>>>,
}

/// A tenant's place among its capped sessions, given back on drop.
pub struct TenantSlot {
    tenant: String,
    tenants: Arc<Mutex<HashMap<String, usize>>>,
}

impl Drop for TenantSlot {
    fn drop(&mut self) {
        let mut t = self.tenants.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(n) = t.get_mut(&self.tenant) {
            *n -= 1;
            if *n == 0 {
                t.remove(&self.tenant);
            }
        }
    }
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
            parked: Parked::new(limits.resume_window, limits.max_sessions),
            permits: Arc::new(Semaphore::new(limits.max_sessions)),
            engine,
            default_model,
            limits,
            ready: AtomicBool::new(true),
            stopping: CancellationToken::new(),
            drain: CancellationToken::new(),
            resume_key: None,
            replica: None,
            resamplers: ResamplerBank::new(),
            keys: RwLock::new(None),
            keys_file: None,
            tenants: Arc::default(),
        })
    }

    /// The same, with sessions needing a key of `keys`, read from `file` (reloaded by
    /// [`Self::reload_keys`]).
    pub fn with_keys(
        engine: EngineHandle,
        default_model: usize,
        limits: Limits,
        keys: KeyRing,
        file: PathBuf,
    ) -> Arc<Self> {
        let s = Self::new(engine, default_model, limits);
        let mut s = Arc::into_inner(s).expect("just made");
        s.keys = RwLock::new(Some(Arc::new(keys)));
        s.keys_file = Some(file);
        Arc::new(s)
    }

    /// The same, sealing snapshots with `key` (`--resume-key`).
    pub fn with_resume_key(service: Arc<Self>, key: ResumeKey) -> Arc<Self> {
        let mut s = Arc::into_inner(service).expect("set before the service is shared");
        s.resume_key = Some(key);
        Arc::new(s)
    }

    /// The same, naming its resume tokens after `replica` (`--replica-id`).
    pub fn with_replica(service: Arc<Self>, replica: String) -> Arc<Self> {
        let mut s = Arc::into_inner(service).expect("set before the service is shared");
        s.replica = Some(replica);
        Arc::new(s)
    }

    /// This replica's name, when it has one: the front of its resume tokens.
    pub fn replica(&self) -> Option<&str> {
        self.replica.as_deref()
    }

    /// The replicas' snapshot key, when snapshots are on.
    pub fn resume_key(&self) -> Option<&ResumeKey> {
        self.resume_key.as_ref()
    }

    /// Sessions waiting to be resumed by token.
    pub fn parked(&self) -> &Parked<ParkedSession> {
        &self.parked
    }

    /// Whether sessions need a key.
    pub fn needs_keys(&self) -> bool {
        self.keys_file.is_some()
    }

    /// Reads the key file again and swaps it in; live sessions keep going. On error the
    /// keys in force stay. Returns how many keys are now in force.
    pub fn reload_keys(&self) -> Result<usize, String> {
        let Some(path) = &self.keys_file else {
            return Ok(0);
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let ring = KeyRing::parse(&text, &path.display().to_string())?;
        let n = ring.len();
        *self.keys.write().unwrap_or_else(|p| p.into_inner()) = Some(Arc::new(ring));
        Ok(n)
    }

    /// The tenant a presented key belongs to (`None` on an open server), or why the
    /// caller may not in.
    pub fn authenticate(&self, key: Option<&str>) -> Result<Option<String>, Error> {
        let keys = self.keys.read().unwrap_or_else(|p| p.into_inner()).clone();
        let Some(keys) = keys else {
            return Ok(None);
        };
        let Some(key) = key else {
            return Err(Error::unauthenticated(
                "this server needs an API key: send `authorization: Bearer KEY` (WebSocket: or ?access_token=KEY)",
            ));
        };
        keys.tenant(key)
            .map(|t| Some(t.to_owned()))
            .ok_or_else(|| Error::unauthenticated("the API key is not valid"))
    }

    /// `tenant`'s cap of open sessions, where the key file gives one.
    pub fn tenant_cap(&self, tenant: &str) -> Option<usize> {
        self.keys
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .and_then(|k| k.cap(tenant))
    }

    /// A place for one more session of `tenant` under its cap, if the key file gives one.
    pub fn admit_tenant(&self, tenant: Option<&str>) -> Result<Option<TenantSlot>, Error> {
        let Some(tenant) = tenant else {
            return Ok(None);
        };
        let cap = self
            .keys
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .and_then(|k| k.cap(tenant));
        let mut t = self.tenants.lock().unwrap_or_else(|p| p.into_inner());
        let n = t.entry(tenant.to_owned()).or_insert(0);
        if let Some(cap) = cap {
            if *n >= cap {
                return Err(Error::exhausted(format!(
                    "tenant {tenant} holds its maximum of {cap} sessions; end one or try later"
                ))
                .because(Reason::TenantFull));
            }
        }
        *n += 1;
        Ok(Some(TenantSlot {
            tenant: tenant.to_owned(),
            tenants: Arc::clone(&self.tenants),
        }))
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
                    "unknown model {:?}; this server serves: {}",
                    crate::error::truncate(name),
                    names.join(", ")
                ))
            })
    }

    pub fn is_ready(&self) -> bool {
        self.readiness() == Readiness::Ready
    }

    /// Whether the server takes new sessions gladly now, and if not, why.
    pub fn readiness(&self) -> Readiness {
        if !self.ready.load(Ordering::SeqCst) || self.stopping.is_cancelled() {
            Readiness::Draining
        } else if self.engine.live_workers() == 0 {
            Readiness::NoWorkers
        } else if self
            .limits
            .ready_max_sessions
            .is_some_and(|mark| self.sessions_open() >= mark)
        {
            Readiness::Full
        } else {
            Readiness::Ready
        }
    }

    /// Sessions holding a place under `--max-sessions` now.
    pub fn sessions_open(&self) -> usize {
        self.limits.max_sessions - self.permits.available_permits()
    }

    /// A place for one more session, or why there is none.
    pub fn admit(&self) -> Result<OwnedSemaphorePermit, Error> {
        if self.stopping.is_cancelled() {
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

    /// Fires when live sessions must end.
    pub fn draining(&self) -> &CancellationToken {
        &self.drain
    }

    /// Fires when shutdown begins.
    pub fn stopping(&self) -> &CancellationToken {
        &self.stopping
    }

    /// Readiness goes false and new sessions are refused; live ones go on.
    pub fn stop_admitting(&self) {
        self.ready.store(false, Ordering::SeqCst);
        self.stopping.cancel();
    }

    /// Live sessions end now (with the refusal of new ones, if that had not begun).
    pub fn start_drain(&self) {
        self.stop_admitting();
        self.drain.cancel();
    }
}
