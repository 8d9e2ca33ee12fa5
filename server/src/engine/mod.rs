//! The inference engine: dedicated worker threads (never tokio's) that run the model on
//! batches of frames from all sessions, and a cloneable [`EngineHandle`] that sessions
//! submit their frames to.
//!
//! A session moves its [`Step`] (new columns, column ring, recurrent state, output
//! buffers) into the engine and gets it back filled in: the engine holds no per-session
//! state, so nothing needs resetting or locking per session, and a closed session's
//! state is simply dropped. A worker takes a batch as [`policy::BatchPolicy`] decides,
//! runs Conv1-5 once over every new column of the batch, assembles each session's window
//! from its ring, runs the frame graph once for the whole batch, and replies.
//!
//! The queue is bounded: when it is full, [`EngineHandle::step`] fails with
//! [`EngineError::Overloaded`] at once rather than waiting without bound.

pub mod policy;

use std::collections::VecDeque;
use std::sync::atomic::Ordering::SeqCst;
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use tokio::sync::oneshot;

use crate::dsp::{clock, BINS, WINDOW_COLUMNS};
use crate::metrics as m;
use crate::model::{Backend, Layout, Model, ModelError, ROTATION_PARAMS};
pub use policy::{BatchPolicy, Decision, WatchPolicy};

#[derive(Debug, Clone, thiserror::Error)]
pub enum EngineError {
    #[error("the inference queue is full ({0} frames waiting); try again later")]
    Overloaded(usize),
    #[error("the engine is shutting down")]
    ShuttingDown,
    #[error("{0}")]
    Inference(String),
}

/// What a session's client is told: overload is RESOURCE_EXHAUSTED (retry later), a
/// stopping engine UNAVAILABLE (another replica), a failed inference INTERNAL. Here, not
/// in `error`, so that `error` stays below every layer that reports through it.
impl From<EngineError> for crate::error::Error {
    fn from(e: EngineError) -> Self {
        use crate::error::Error;
        match e {
            EngineError::Overloaded(_) => {
                Error::exhausted(e.to_string()).because(crate::error::Reason::Overloaded)
            }
            EngineError::ShuttingDown => Error::unavailable(e.to_string()),
            EngineError::Inference(_) => Error::internal(e.to_string()),
        }
    }
}

/// The columns of one session that its next window can still need: spectrogram columns
/// for a window model, Conv1-5 features for a split model. Every frame brings at least
/// [`clock::min_new_columns`] new ones, so the next window needs at most
/// `32 - min_new_columns` old ones (21 at 30 fps).
/// Columns before the stream began are silence and not stored.
#[derive(Debug, Clone)]
pub struct ColumnRing {
    /// `keep` slots of `width` floats; the newest column sits just before `head`.
    data: Vec<f32>,
    width: usize,
    keep: usize,
    head: usize,
    /// Slots holding real columns (the rest are silence that was never written).
    len: usize,
    /// Real columns ever pushed (to tell pre-stream silence from a column dropped).
    seen: usize,
}

impl ColumnRing {
    /// An empty history for a stream at `fps`, of columns `width` floats wide.
    pub fn new(width: usize, fps: f64) -> Self {
        let keep = WINDOW_COLUMNS.saturating_sub(clock::min_new_columns(fps));
        Self {
            data: vec![0.0; keep * width],
            width,
            keep,
            head: 0,
            len: 0,
            seen: 0,
        }
    }

    /// Columns kept between frames.
    pub fn keep(&self) -> usize {
        self.keep
    }

    /// The ring's state: its slots, the slot after the newest column, how many slots
    /// hold real columns, and how many columns were ever pushed.
    pub fn parts(&self) -> (&[f32], usize, usize, usize) {
        (&self.data, self.head, self.len, self.seen)
    }

    /// The ring of a stream at `fps` in the state [`Self::parts`] gave, or why those
    /// parts cannot be one.
    pub fn from_parts(
        width: usize,
        fps: f64,
        data: Vec<f32>,
        head: usize,
        len: usize,
        seen: usize,
    ) -> Result<Self, String> {
        let mut ring = Self::new(width, fps);
        if data.len() != ring.data.len()
            || head >= ring.keep.max(1)
            || len > ring.keep
            || len > seen
        {
            return Err(format!(
                "the column ring does not fit this model and frame rate ({} floats, head {head}, {len} of {} slots)",
                data.len(),
                ring.keep
            ));
        }
        ring.data = data;
        ring.head = head;
        ring.len = len;
        ring.seen = seen;
        Ok(ring)
    }

    /// Writes the window of the frame that brings `new` (whole columns, oldest first) as
    /// [`Backend::frames`](crate::model::Backend::frames) takes it: 32 columns of
    /// `width`, oldest first, `silent` where the stream had not begun. Then keeps what
    /// the next window may need.
    pub fn advance(&mut self, new: &[f32], silent: &[f32], out: &mut [f32]) {
        let w = self.width;
        let n = new.len() / w;
        let from_new = n.min(WINDOW_COLUMNS);
        let old = WINDOW_COLUMNS - from_new;
        let stored = old.min(self.len);
        assert!(
            old.min(self.seen) == stored,
            bug!("a frame brought {} columns, fewer than its frame rate allows"),
            n
        );
        let mut at = 0;
        for _ in stored..old {
            out[at..at + w].copy_from_slice(silent);
            at += w;
        }
        // The newest `stored` columns end just before `head`, in at most two runs.
        let first = (self.head + self.keep - stored) % self.keep.max(1);
        let run = stored.min(self.keep - first);
        out[at..at + run * w].copy_from_slice(&self.data[first * w..(first + run) * w]);
        at += run * w;
        out[at..at + (stored - run) * w].copy_from_slice(&self.data[..(stored - run) * w]);
        at += (stored - run) * w;
        out[at..].copy_from_slice(&new[(n - from_new) * w..]);
        for column in new.chunks_exact(w).skip(n.saturating_sub(self.keep)) {
            self.data[self.head * w..(self.head + 1) * w].copy_from_slice(column);
            self.head = (self.head + 1) % self.keep;
            self.len = (self.len + 1).min(self.keep);
        }
        self.seen = self.seen.saturating_add(n);
    }
}

/// One frame's worth of work for one session, moved to the engine and back.
#[derive(Debug)]
pub struct Step {
    /// Index of the model in the engine's list.
    pub model: usize,
    /// Spectrogram columns that became complete since the last frame, oldest first,
    /// `BINS` floats each; at most 32 (older ones cannot reach the window). The buffer is
    /// lent by [`EngineHandle::column_buffer`] and taken back once computed: a step
    /// returns with none.
    pub new_columns: Vec<f32>,
    pub ring: ColumnRing,
    /// Recurrent state, replaced by the state after this frame.
    pub state: Vec<f32>,
    /// Out: the rotation's 3 free parameters.
    pub rotation: [f32; ROTATION_PARAMS],
    /// Out: expression weights in the model's channel order.
    pub expression: Vec<f32>,
    /// Test-only: the worker panics on this step.
    #[cfg(feature = "fault-injection")]
    pub panic_in_worker: bool,
}

impl Step {
    /// A session's first step, for a stream at `fps`: a window of silence, a zero
    /// state, no column buffer.
    pub fn new(index: usize, model: &Model, fps: f64) -> Self {
        Step {
            model: index,
            new_columns: Vec::new(),
            ring: ColumnRing::new(model.layout.column_width(), fps),
            state: vec![0.0; model.state_size],
            rotation: [0.0; ROTATION_PARAMS],
            expression: vec![0.0; model.expression_channels()],
            #[cfg(feature = "fault-injection")]
            panic_in_worker: false,
        }
    }
}

struct Job {
    step: Step,
    enqueued: Instant,
    reply: oneshot::Sender<Result<Step, EngineError>>,
}

struct Queue {
    jobs: VecDeque<Job>,
    closed: bool,
    /// Workers blocked on `available`: a new job wakes one only if some worker sleeps
    /// (a wake is a system call, and on a VM an interrupt to another vCPU).
    sleeping: usize,
}

struct Shared {
    queue: Mutex<Queue>,
    available: Condvar,
    models: Vec<Arc<Model>>,
    policy: BatchPolicy,
    capacity: usize,
    /// Column buffers of steps the workers are done with. A session needs one only while
    /// its step is queued, so the buffers number the steps in flight, not the sessions.
    spare_columns: Mutex<Vec<Vec<f32>>>,
    /// Most spare column buffers kept: a full batch per worker. A
    /// burst beyond that (every session's step queued at once) frees its buffers again.
    spare_limit: usize,
    /// Workers running: one that cannot restart after a panic leaves; at 0 the server is
    /// not ready and steps fail at once.
    live_workers: std::sync::atomic::AtomicUsize,
    /// Whether a worker that found the queue empty watches it before it sleeps.
    watch: WatchPolicy,
    /// Batches in a row during whose run no frame arrived: what opens the watch.
    quiet: std::sync::atomic::AtomicU32,
    /// Frames a watching worker caught, so that tests and the bench see the watch work.
    caught: std::sync::atomic::AtomicU64,
    /// Jobs ever queued (incremented under the queue's lock): what a watching worker
    /// polls without the lock, and how a batch tells whether frames arrived as it ran.
    submitted: std::sync::atomic::AtomicU64,
    /// Whether a worker is watching the queue now (at most one does: the others sleep,
    /// so that idle workers do not take the cores the sessions need).
    watching: std::sync::atomic::AtomicBool,
}

/// Engine settings.
#[derive(Debug, Clone)]
pub struct EngineOptions {
    pub workers: usize,
    pub policy: BatchPolicy,
    /// Frames that may wait in the queue before new ones are refused.
    pub queue_capacity: usize,
    /// How long a worker that finds the queue empty keeps watching it before it sleeps,
    /// once [`policy::QUIET_BATCHES_BEFORE_WATCH`] batches in a row saw no frame arrive
    /// as they ran ([`WatchPolicy`]). Waking a sleeping thread costs a system call and,
    /// on a VM, an interrupt to another vCPU, paid on every frame that finds the workers
    /// asleep; a frame that arrives while a worker watches starts at once, but alone,
    /// which is why the watch waits for batches that could not have grown. One worker
    /// watches at a time. Zero: sleep at once.
    pub idle_spin: std::time::Duration,
    /// The OS scheduling policy the workers put themselves under before taking work.
    pub scheduling: Scheduling,
}

/// How the inference threads are scheduled by the OS.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheduling {
    /// As the process was started (SCHED_OTHER, unless it was started under `chrt`).
    Inherit,
    /// Linux's SCHED_BATCH: the same share of the cores and the same nice value as
    /// SCHED_OTHER, but a woken worker does not preempt the thread that woke it. A
    /// runtime thread that queued a frame then goes on queuing the others it has ready
    /// before a worker runs: fewer switches on a busy core, and larger batches.
    Batch,
}

impl Scheduling {
    /// Puts the calling thread under this policy.
    fn apply(self) -> Result<(), ModelError> {
        match self {
            Scheduling::Inherit => Ok(()),
            #[cfg(target_os = "linux")]
            Scheduling::Batch => {
                use preempt_rt::sched::{set_scheduler, Pid, Scheduler, SchedulerParams};
                set_scheduler(
                    Pid::current_thread(),
                    Scheduler::SCHED_BATCH,
                    SchedulerParams { priority: 0 },
                )
                .map_err(|e| {
                    ModelError::Inference(format!(
                        "cannot put an inference thread under SCHED_BATCH: {e}"
                    ))
                })
            }
            #[cfg(not(target_os = "linux"))]
            Scheduling::Batch => Err(ModelError::Inference(
                "SCHED_BATCH is a Linux scheduling policy; this is not Linux".into(),
            )),
        }
    }
}

/// Owns the worker threads; dropping it without [`Engine::shutdown`] leaves them running
/// until every handle is gone.
pub struct Engine {
    handle: EngineHandle,
    workers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("workers", &self.workers.len())
            .finish()
    }
}

/// What sessions hold: submit a step, await it.
#[derive(Clone)]
pub struct EngineHandle {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for EngineHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EngineHandle")
            .field("models", &self.shared.models)
            .finish()
    }
}

impl Engine {
    /// Starts the workers; each builds its own backends before taking work, and start-up
    /// fails if any cannot.
    pub fn start(models: Vec<Arc<Model>>, options: EngineOptions) -> Result<Self, ModelError> {
        assert!(
            options.workers > 0 && options.policy.max_batch > 0,
            bug!("engine options are validated by the config")
        );
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue {
                jobs: VecDeque::new(),
                closed: false,
                sleeping: 0,
            }),
            available: Condvar::new(),
            models,
            policy: options.policy,
            capacity: options.queue_capacity,
            spare_columns: Mutex::new(Vec::new()),
            spare_limit: options.policy.max_batch * options.workers,
            live_workers: std::sync::atomic::AtomicUsize::new(options.workers),
            watch: WatchPolicy {
                spin: options.idle_spin,
                quiet_batches: policy::QUIET_BATCHES_BEFORE_WATCH,
            },
            quiet: std::sync::atomic::AtomicU32::new(0),
            caught: std::sync::atomic::AtomicU64::new(0),
            submitted: std::sync::atomic::AtomicU64::new(0),
            watching: std::sync::atomic::AtomicBool::new(false),
        });
        let mut workers: Vec<JoinHandle<()>> = Vec::new();
        let scheduling = options.scheduling;
        for i in 0..options.workers {
            // tract states stay on the thread that made them: each worker builds its own
            // backends and reports whether it could before taking work.
            let (ready_tx, ready_rx) = std::sync::mpsc::channel();
            let shared_w = Arc::clone(&shared);
            let worker = std::thread::Builder::new()
                .name(format!("facestream-infer-{i}"))
                .spawn(move || {
                    let backends: Result<Vec<Box<dyn Backend>>, ModelError> =
                        scheduling.apply().and_then(|()| {
                            shared_w
                                .models
                                .iter()
                                .map(|m| m.runtime.backend())
                                .collect()
                        });
                    match backends {
                        Ok(b) => {
                            let _ = ready_tx.send(Ok(()));
                            run_restarting(shared_w, b);
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                        }
                    }
                })
                .expect("cannot spawn an inference thread");
            let ready = ready_rx.recv().unwrap_or_else(|_| {
                Err(ModelError::Inference(
                    "an inference thread died while starting".into(),
                ))
            });
            if let Err(e) = ready {
                shared
                    .queue
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .closed = true;
                shared.available.notify_all();
                for w in workers {
                    let _ = w.join();
                }
                let _ = worker.join();
                return Err(e);
            }
            workers.push(worker);
        }
        Ok(Self {
            handle: EngineHandle { shared },
            workers,
        })
    }

    pub fn handle(&self) -> EngineHandle {
        self.handle.clone()
    }

    /// Runs what is queued, then stops the workers and waits for them.
    pub fn shutdown(self) {
        self.handle
            .shared
            .queue
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .closed = true;
        self.handle.shared.available.notify_all();
        for w in self.workers {
            let _ = w.join();
        }
    }
}

impl EngineHandle {
    pub fn models(&self) -> &[Arc<Model>] {
        &self.shared.models
    }

    /// A fresh step for a session of model `model` at `fps`: silent ring, zero state.
    pub fn new_step(&self, model: usize, fps: f64) -> Step {
        Step::new(model, &self.shared.models[model], fps)
    }

    /// An empty buffer for a step's `new_columns`: one the engine took back from an
    /// earlier step (with its room) when there is one, else a new one. The engine takes
    /// it back once it has used the columns.
    pub fn column_buffer(&self) -> Vec<f32> {
        let spare = self
            .shared
            .spare_columns
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop();
        spare.unwrap_or_default()
    }

    /// Queues one frame and waits for it to be computed.
    pub async fn step(&self, step: Step) -> Result<Step, EngineError> {
        debug_assert!(
            step.new_columns.len().is_multiple_of(BINS)
                && step.new_columns.len() <= WINDOW_COLUMNS * BINS
        );
        if self.live_workers() == 0 {
            return Err(EngineError::Inference(
                "no inference worker is left (they failed and could not restart)".into(),
            ));
        }
        let (reply, rx) = oneshot::channel();
        let someone_sleeps = {
            let mut q = self.shared.queue.lock().unwrap_or_else(|p| p.into_inner());
            if q.closed {
                return Err(EngineError::ShuttingDown);
            }
            if q.jobs.len() >= self.shared.capacity {
                return Err(EngineError::Overloaded(q.jobs.len()));
            }
            q.jobs.push_back(Job {
                step,
                enqueued: Instant::now(),
                reply,
            });
            ::metrics::gauge!(m::QUEUE_DEPTH).set(q.jobs.len() as f64);
            self.shared.submitted.fetch_add(1, SeqCst);
            q.sleeping > 0
        };
        // A watching worker sees the job without a wake: it takes the lock after it stops
        // watching, and the job was queued under that lock before `watching` was read.
        if someone_sleeps && !self.shared.watching.load(SeqCst) {
            self.shared.available.notify_one();
        }
        // A reply dropped unsent: the engine stopped, or the worker running this batch
        // panicked (and restarts).
        rx.await.map_err(|_| {
            if self
                .shared
                .queue
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .closed
            {
                EngineError::ShuttingDown
            } else {
                EngineError::Inference(
                    concat!(
                        bug!("the inference worker failed on this frame"),
                        " (counted in facestream_panics_total)"
                    )
                    .into(),
                )
            }
        })?
    }

    /// Frames that a worker watching the queue caught since the engine started (each of
    /// them skipped a wake).
    pub fn frames_caught_watching(&self) -> u64 {
        self.shared.caught.load(SeqCst)
    }

    /// Inference workers running now.
    pub fn live_workers(&self) -> usize {
        self.shared
            .live_workers
            .load(std::sync::atomic::Ordering::SeqCst)
    }
}

/// Runs a worker until the engine stops, starting it afresh (new backends) after a
/// panic: the batch it held fails (its sessions get INTERNAL, since their reply senders
/// are dropped in the unwind), the panic is counted, and the other sessions keep their
/// worker. If new backends cannot be made the thread ends, and readiness follows the
/// count of live workers.
fn run_restarting(shared: Arc<Shared>, backends: Vec<Box<dyn Backend>>) {
    let mut backends = Some(backends);
    loop {
        let b = match backends.take() {
            Some(b) => b,
            None => match shared.models.iter().map(|m| m.runtime.backend()).collect() {
                Ok(b) => b,
                Err(e) => {
                    tracing::error!(error = %e, "an inference worker could not restart");
                    shared
                        .live_workers
                        .fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                    return;
                }
            },
        };
        let worker = Worker::new(Arc::clone(&shared), b);
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| worker.run())) {
            Ok(()) => return,
            Err(_) => {
                ::metrics::counter!(m::PANICS_TOTAL, "where" => "inference").increment(1);
                tracing::error!("an inference worker panicked; its batch failed and it restarts");
            }
        }
    }
}

/// Reused buffers of one worker, so the hot path does not allocate per frame.
#[derive(Default)]
struct Scratch {
    columns: Vec<f32>,
    features: Vec<f32>,
    windows: Vec<f32>,
    state: Vec<f32>,
    rotation: Vec<f32>,
    expression: Vec<f32>,
}

struct Worker {
    shared: Arc<Shared>,
    backends: Vec<Box<dyn Backend>>,
    scratch: Scratch,
}

impl Worker {
    fn new(shared: Arc<Shared>, backends: Vec<Box<dyn Backend>>) -> Self {
        Self {
            shared,
            backends,
            scratch: Scratch::default(),
        }
    }

    fn run(mut self) {
        while let Some((batch, submitted)) = self.next_batch() {
            self.execute(batch, submitted);
        }
    }

    /// Blocks until the policy says run, then takes that many jobs of the head job's model;
    /// with them, the count of jobs ever queued at that moment.
    fn next_batch(&self) -> Option<(Vec<Job>, u64)> {
        let shared = &self.shared;
        let mut q = shared.queue.lock().unwrap_or_else(|p| p.into_inner());
        let mut watched = false;
        loop {
            let Some(head) = q.jobs.front() else {
                if q.closed {
                    return None;
                }
                let spin = match shared.watch.watch(shared.quiet.load(SeqCst)) {
                    Some(spin) if !watched && !shared.watching.swap(true, SeqCst) => Some(spin),
                    _ => None,
                };
                if let Some(spin) = spin {
                    watched = true;
                    let seen = shared.submitted.load(SeqCst);
                    drop(q);
                    let until = Instant::now() + spin;
                    // Yielding, not spinning: a thread that has work on this core (a
                    // session's, a client's on a shared host) runs first, so watching
                    // costs only cycles nobody else wants.
                    while shared.submitted.load(SeqCst) == seen && Instant::now() < until {
                        std::thread::yield_now();
                    }
                    shared.watching.store(false, SeqCst);
                    let caught = shared.submitted.load(SeqCst) != seen;
                    if caught {
                        shared.caught.fetch_add(1, SeqCst);
                    }
                    ::metrics::counter!(m::IDLE_WATCHES_TOTAL, "outcome" => if caught { "frame" } else { "timeout" })
                        .increment(1);
                    q = shared.queue.lock().unwrap_or_else(|p| p.into_inner());
                    continue;
                }
                q.sleeping += 1;
                q = shared.available.wait(q).unwrap_or_else(|p| p.into_inner());
                q.sleeping -= 1;
                continue;
            };
            let model = head.step.model;
            let wait = head.enqueued.elapsed();
            let same = q.jobs.iter().filter(|j| j.step.model == model).count();
            let decision = if q.closed {
                Decision::Run(same.min(self.shared.policy.max_batch))
            } else {
                self.shared.policy.decide(same, wait)
            };
            match decision {
                Decision::Run(n) => {
                    let batch: Vec<Job> = if same == q.jobs.len() {
                        // One model queued (the usual case): the batch is the head.
                        q.jobs.drain(..n).collect()
                    } else {
                        let mut batch = Vec::with_capacity(n);
                        let mut rest = VecDeque::with_capacity(q.jobs.len());
                        for job in q.jobs.drain(..) {
                            if batch.len() < n && job.step.model == model {
                                batch.push(job);
                            } else {
                                rest.push_back(job);
                            }
                        }
                        q.jobs = rest;
                        batch
                    };
                    ::metrics::gauge!(m::QUEUE_DEPTH).set(q.jobs.len() as f64);
                    if !q.jobs.is_empty() && q.sleeping > 0 {
                        // Another worker may take the rest while this one computes.
                        shared.available.notify_one();
                    }
                    return Some((batch, shared.submitted.load(SeqCst)));
                }
                Decision::Wait(d) => {
                    q.sleeping += 1;
                    q = shared
                        .available
                        .wait_timeout(q, d)
                        .unwrap_or_else(|p| p.into_inner())
                        .0;
                    q.sleeping -= 1;
                }
                Decision::Idle => unreachable!("the queue is not empty"),
            }
        }
    }

    /// Runs a batch taken when `submitted` jobs had ever been queued, and replies.
    fn execute(&mut self, mut jobs: Vec<Job>, submitted: u64) {
        #[cfg(feature = "fault-injection")]
        if jobs.iter().any(|j| j.step.panic_in_worker) {
            panic!("fault injection: a panic in an inference worker");
        }
        let model_ix = jobs[0].step.model;
        let model = Arc::clone(&self.shared.models[model_ix]);
        let now = Instant::now();
        for job in &jobs {
            ::metrics::histogram!(m::QUEUE_WAIT_SECONDS)
                .record(now.duration_since(job.enqueued).as_secs_f64());
        }
        ::metrics::histogram!(m::BATCH_SIZE, "model" => model.name.clone())
            .record(jobs.len() as f64);
        let result = self.compute(&model, model_ix, &mut jobs);
        // Before the replies: a client's next frame, sent once it has this one, did not
        // arrive while the batch ran.
        let arrived = self.shared.submitted.load(SeqCst) != submitted;
        let _ = self.shared.quiet.fetch_update(SeqCst, SeqCst, |quiet| {
            Some(WatchPolicy::after_batch(quiet, arrived))
        });
        match result {
            Ok(()) => {
                for job in jobs {
                    let _ = job.reply.send(Ok(job.step));
                }
            }
            Err(e) => {
                tracing::error!(model = %model.name, error = %e, "inference failed");
                ::metrics::counter!(m::ERRORS_TOTAL, "kind" => "inference").increment(1);
                for job in jobs {
                    let _ = job.reply.send(Err(EngineError::Inference(e.to_string())));
                }
            }
        }
    }

    fn compute(
        &mut self,
        model: &Model,
        model_ix: usize,
        jobs: &mut [Job],
    ) -> Result<(), ModelError> {
        let backend = &mut self.backends[model_ix];
        let s = &mut self.scratch;
        let b = jobs.len();
        let width = model.layout.column_width();
        if model.layout == Layout::Split {
            s.columns.clear();
            for job in jobs.iter() {
                s.columns.extend_from_slice(&job.step.new_columns);
            }
            let k = s.columns.len() / BINS;
            if k > 0 {
                s.features.resize(k * width, 0.0);
                let t = Instant::now();
                backend.columns(&s.columns, k, &mut s.features)?;
                ::metrics::histogram!(m::INFERENCE_SECONDS, "stage" => "column")
                    .record(t.elapsed().as_secs_f64());
                ::metrics::histogram!(m::COLUMN_BATCH_SIZE).record(k as f64);
            }
        }
        let w = width * WINDOW_COLUMNS;
        let st = model.state_size;
        let e = model.expression_channels();
        s.windows.resize(b * w, 0.0);
        s.state.resize(b * st, 0.0);
        s.rotation.resize(b * ROTATION_PARAMS, 0.0);
        s.expression.resize(b * e, 0.0);
        let mut offset = 0;
        for (i, job) in jobs.iter_mut().enumerate() {
            let step = &mut job.step;
            let window = &mut s.windows[i * w..(i + 1) * w];
            if model.layout == Layout::Split {
                let n = step.new_columns.len() / BINS;
                let new = &s.features[offset * width..(offset + n) * width];
                step.ring.advance(new, &model.silent_column, window);
                offset += n;
            } else {
                step.ring
                    .advance(&step.new_columns, &model.silent_column, window);
            }
            s.state[i * st..(i + 1) * st].copy_from_slice(&step.state);
        }
        let t = Instant::now();
        backend.frames(
            &s.windows,
            &mut s.state,
            b,
            &mut s.rotation,
            &mut s.expression,
        )?;
        ::metrics::histogram!(m::INFERENCE_SECONDS, "stage" => "frame")
            .record(t.elapsed().as_secs_f64());
        let mut spare = self
            .shared
            .spare_columns
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        for (i, job) in jobs.iter_mut().enumerate() {
            let step = &mut job.step;
            let mut columns = std::mem::take(&mut step.new_columns);
            if columns.capacity() > 0 && spare.len() < self.shared.spare_limit {
                columns.clear();
                spare.push(columns);
            }
            step.state.copy_from_slice(&s.state[i * st..(i + 1) * st]);
            step.rotation
                .copy_from_slice(&s.rotation[i * ROTATION_PARAMS..(i + 1) * ROTATION_PARAMS]);
            step.expression
                .copy_from_slice(&s.expression[i * e..(i + 1) * e]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::PlanOptions;
    use std::time::Duration;

    fn engine(workers: usize, idle_spin: Duration) -> Engine {
        let folder =
            std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default"));
        let model = Model::load(folder, &PlanOptions::default()).expect("the shipped model loads");
        Engine::start(
            vec![Arc::new(model)],
            EngineOptions {
                workers,
                policy: BatchPolicy {
                    max_batch: 8,
                    max_wait: Duration::ZERO,
                },
                queue_capacity: 64,
                idle_spin,
                scheduling: Scheduling::Inherit,
            },
        )
        .expect("the engine starts")
    }

    /// `n` frames of one session (11 new columns each) sent back to back, each once the
    /// last is back; their expression weights.
    async fn frames(handle: &EngineHandle, n: usize) -> Vec<Vec<f32>> {
        let mut step = handle.new_step(0, 30.0);
        let mut out = Vec::new();
        for frame in 0..n {
            step.new_columns = (0..11 * BINS)
                .map(|i| ((i * 7 + frame * 13) % 101) as f32 / 101.0)
                .collect();
            step = tokio::time::timeout(Duration::from_secs(20), handle.step(step))
                .await
                .expect("the frame is computed")
                .expect("the step succeeds");
            out.push(step.expression.clone());
        }
        out
    }

    /// Waits (bounded) until `n` workers sleep on the queue: the watching worker has given up.
    async fn until_sleeping(handle: &EngineHandle, n: usize) {
        let deadline = Instant::now() + Duration::from_secs(20);
        while handle.shared.queue.lock().unwrap().sleeping < n {
            assert!(Instant::now() < deadline, "the workers never went to sleep");
            tokio::task::yield_now().await;
        }
    }

    /// A frame queued while a worker watches the queue, and one queued after every worker
    /// fell asleep (the wake a watching worker makes unnecessary must still come), are
    /// computed, and give the frames an engine whose workers sleep at once gives. The
    /// watch opens only after the quiet batches its policy asks for.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn frames_are_computed_whether_a_worker_watches_or_sleeps() {
        let quiet = policy::QUIET_BATCHES_BEFORE_WATCH as usize;
        let n = quiet + 8;
        let sleeper = engine(2, Duration::ZERO);
        let want = frames(&sleeper.handle(), n).await;
        assert_eq!(sleeper.handle().frames_caught_watching(), 0);
        sleeper.shutdown();
        // Long enough that a frame sent at once always arrives within it.
        let watch = Duration::from_millis(200);
        let watcher = engine(2, watch);
        let handle = watcher.handle();
        // Back to back, so no frame arrives while a batch runs: the first `quiet` frames
        // each find the workers asleep; after them the next frames arrive while a worker
        // watches (each within `watch`, being sent at once).
        assert_eq!(frames(&handle, quiet).await, want[..quiet]);
        assert_eq!(handle.frames_caught_watching(), 0);
        let more = frames(&handle, n).await;
        assert_eq!(more, want);
        assert!(
            handle.frames_caught_watching() > 0,
            "no frame was caught by a watching worker"
        );
        // Every worker asleep: the next frame must wake one.
        until_sleeping(&handle, 2).await;
        assert_eq!(frames(&handle, 3).await, want[..3]);
        watcher.shutdown();
    }

    /// The ring gives every frame the window a full history would: the 32 columns that
    /// end at the frame's newest, silence before the stream began.
    #[test]
    fn ring_windows_match_a_full_history() {
        let width = 3;
        let silent = [-1.0f32; 3];
        let column = |c: i64| [c as f32, c as f32 + 0.25, c as f32 + 0.5];
        for fps in [1.0, 12.0, 24.0, 30.0, 60.0, 120.0] {
            let mut ring = ColumnRing::new(width, fps);
            assert_eq!(
                ring.keep(),
                32 - clock::min_new_columns(fps).min(32),
                "fps {fps}"
            );
            let mut next = 1i64;
            let mut out = vec![0.0; WINDOW_COLUMNS * width];
            for t in 0..400u64 {
                let last = clock::newest_column(t, fps, 0);
                let first = next.max(last - WINDOW_COLUMNS as i64 + 1);
                let new: Vec<f32> = (first..=last).flat_map(column).collect();
                next = next.max(last + 1);
                ring.advance(&new, &silent, &mut out);
                let want: Vec<f32> = (last - WINDOW_COLUMNS as i64 + 1..=last)
                    .flat_map(|c| if c <= 0 { silent } else { column(c) })
                    .collect();
                assert_eq!(out, want, "fps {fps}, frame {t}");
            }
        }
    }
}
