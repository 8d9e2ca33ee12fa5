//! The batching policy as plain values: given what is queued, run now or wait; given how
//! the last batches went, watch an empty queue or sleep. The worker only carries out the
//! decisions, so the policies are tested on their own.

use std::time::Duration;

/// When a worker runs a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchPolicy {
    /// Most frames in one batch (the frame graph's largest plan).
    pub max_batch: usize,
    /// Longest a queued frame may wait for companions before its batch runs anyway. Zero
    /// runs whatever is queued the moment a worker is free: batches then form only from
    /// frames that arrived while the workers were busy, which adds no latency.
    pub max_wait: Duration,
}

/// What a free worker does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Take this many frames from the head of the queue and run them.
    Run(usize),
    /// Sleep until a frame arrives or this long has passed, then decide again.
    Wait(Duration),
    /// Nothing queued: sleep until a frame arrives.
    Idle,
}

impl BatchPolicy {
    /// `queued`: frames waiting; `oldest_wait`: how long the oldest of them has waited.
    pub fn decide(&self, queued: usize, oldest_wait: Duration) -> Decision {
        if queued == 0 {
            Decision::Idle
        } else if queued >= self.max_batch || oldest_wait >= self.max_wait {
            Decision::Run(queued.min(self.max_batch))
        } else {
            Decision::Wait(self.max_wait - oldest_wait)
        }
    }
}

/// Batches in a row during which no frame arrived, before a worker watches an empty queue.
pub const QUIET_BATCHES_BEFORE_WATCH: u32 = 16;

/// Whether a worker that finds the queue empty watches it before it sleeps. Watching
/// saves the next frame the wake of a sleeping thread (a system call and, on a VM, an
/// interrupt to another vCPU), but a watching worker takes each frame the moment it
/// comes, alone, where a woken one finds the frames that came meanwhile. So a worker
/// watches only while batches cannot grow anyway: after `quiet_batches` batches in a row
/// during whose run no frame arrived (a client that sends its next frame once it has
/// the last, or a load so light that every frame runs alone).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WatchPolicy {
    /// How long to watch; zero never watches.
    pub spin: Duration,
    /// Quiet batches in a row that open the watch.
    pub quiet_batches: u32,
}

impl WatchPolicy {
    /// How long to watch, given the quiet batches in a row so far; `None`: sleep at once.
    pub fn watch(&self, quiet: u32) -> Option<Duration> {
        (!self.spin.is_zero() && quiet >= self.quiet_batches).then_some(self.spin)
    }

    /// The quiet batches in a row after one more batch, during whose run a frame did or
    /// did not arrive.
    pub fn after_batch(quiet: u32, arrived: bool) -> u32 {
        if arrived {
            0
        } else {
            quiet.saturating_add(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn empty_queue_idles() {
        let p = BatchPolicy {
            max_batch: 8,
            max_wait: 2 * MS,
        };
        assert_eq!(p.decide(0, Duration::ZERO), Decision::Idle);
        assert_eq!(p.decide(0, 10 * MS), Decision::Idle);
    }

    #[test]
    fn a_full_batch_runs_at_once() {
        let p = BatchPolicy {
            max_batch: 8,
            max_wait: 2 * MS,
        };
        assert_eq!(p.decide(8, Duration::ZERO), Decision::Run(8));
        assert_eq!(p.decide(20, Duration::ZERO), Decision::Run(8));
    }

    #[test]
    fn a_partial_batch_waits_only_until_the_oldest_frame_is_due() {
        let p = BatchPolicy {
            max_batch: 8,
            max_wait: 2 * MS,
        };
        assert_eq!(p.decide(3, Duration::ZERO), Decision::Wait(2 * MS));
        assert_eq!(
            p.decide(3, Duration::from_micros(1500)),
            Decision::Wait(Duration::from_micros(500))
        );
        assert_eq!(p.decide(3, 2 * MS), Decision::Run(3));
        assert_eq!(p.decide(3, 5 * MS), Decision::Run(3));
    }

    #[test]
    fn zero_wait_runs_whatever_is_queued() {
        let p = BatchPolicy {
            max_batch: 64,
            max_wait: Duration::ZERO,
        };
        assert_eq!(p.decide(1, Duration::ZERO), Decision::Run(1));
        assert_eq!(p.decide(65, Duration::ZERO), Decision::Run(64));
    }

    #[test]
    fn a_worker_watches_only_after_enough_quiet_batches() {
        let p = WatchPolicy {
            spin: Duration::from_micros(100),
            quiet_batches: 3,
        };
        let mut quiet = 0;
        let mut watches = Vec::new();
        for arrived in [false, false, false, false, true, false, false, false] {
            watches.push(p.watch(quiet).is_some());
            quiet = WatchPolicy::after_batch(quiet, arrived);
        }
        // Three quiet batches open the watch; one batch that saw a frame arrive closes it
        // until three more have passed.
        assert_eq!(
            watches,
            [false, false, false, true, true, false, false, false]
        );
        assert_eq!(p.watch(quiet), Some(Duration::from_micros(100)));
        assert_eq!(WatchPolicy::after_batch(u32::MAX, false), u32::MAX);
    }

    #[test]
    fn zero_spin_never_watches() {
        let p = WatchPolicy {
            spin: Duration::ZERO,
            quiet_batches: 0,
        };
        assert_eq!(p.watch(0), None);
        assert_eq!(p.watch(u32::MAX), None);
    }
}
