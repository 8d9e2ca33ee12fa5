//! The batching policy as a plain value: given what is queued, run now or wait. The
//! worker only carries out the decision, so the policy is tested on its own.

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
}
