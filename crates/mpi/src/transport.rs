//! How ranks talk ([`Transport`]): one primitive, an exchange of whole messages with a deadline,
//! and a way to tell rank 0 that this rank failed. [`LocalGroup`] runs a group of ranks as
//! threads of one process (the tests, and any front end without MPI); the MPI transport
//! (feature `mpi`) runs them as processes.

use crate::error::MpiError;
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Message tags: the failure report, the status check, the compositing rounds and the gather.
pub mod tag {
    /// A rank tells rank 0 it failed (the text of its error).
    pub const FAILED: i32 = 1;
    /// Every rank's status before the frame (empty: ready; else its error).
    pub const STATUS: i32 = 2;
    /// Rank 0's verdict on the status check (empty: go).
    pub const VERDICT: i32 = 3;
    /// Each rank's final image region and stats, to rank 0.
    pub const GATHER: i32 = 4;
    /// The steps of a parallel conversion (each an exchange among all ranks).
    pub const CONVERT: i32 = 5;
    /// The viewer's orders from rank 0 (`voxcast view --mpi`): a frame, a keep-alive or the end.
    pub const VIEW: i32 = 6;
    /// Compositing round `r` uses `ROUND + r`.
    pub const ROUND: i32 = 16;
}

/// Whole-message exchange between the ranks of one job.
pub trait Transport {
    /// This rank (0 writes the image).
    fn rank(&self) -> usize;
    /// Ranks in the job.
    fn size(&self) -> usize;
    /// How long one step waits for a peer.
    fn timeout(&self) -> Duration;
    /// Send each `(to, bytes)` and receive one message from each rank of `from` (returned in that
    /// order), all under `tag`. Fails with [`MpiError::Timeout`] when a peer has not answered
    /// within [`Transport::timeout`] of the call, and on rank 0 with [`MpiError::Remote`] as soon
    /// as another rank reports a failure.
    fn exchange(&self, tag: i32, sends: Vec<(usize, Vec<u8>)>, from: &[usize]) -> Result<Vec<Vec<u8>>, MpiError>;
    /// Tell rank 0 that this rank failed with `message` (best effort, never blocks for long).
    fn report_failure(&self, message: &str);
}

/// The shared mailboxes of a [`LocalGroup`].
#[derive(Default)]
struct Mailboxes {
    /// Messages by (from, to, tag), oldest first.
    queues: HashMap<(usize, usize, i32), VecDeque<Vec<u8>>>,
    /// The first failure a rank reported to rank 0.
    failed: Option<(usize, String)>,
}

/// A group of ranks inside one process, one [`LocalGroup`] per thread.
#[derive(Clone)]
pub struct LocalGroup {
    rank: usize,
    size: usize,
    timeout: Duration,
    shared: Arc<(Mutex<Mailboxes>, Condvar)>,
}

impl LocalGroup {
    /// `size` connected ranks whose steps wait at most `timeout`.
    pub fn new(size: usize, timeout: Duration) -> Vec<LocalGroup> {
        let shared = Arc::new((Mutex::new(Mailboxes::default()), Condvar::new()));
        (0..size)
            .map(|rank| LocalGroup {
                rank,
                size,
                timeout,
                shared: shared.clone(),
            })
            .collect()
    }
}

impl Transport for LocalGroup {
    fn rank(&self) -> usize {
        self.rank
    }

    fn size(&self) -> usize {
        self.size
    }

    fn timeout(&self) -> Duration {
        self.timeout
    }

    fn exchange(&self, tag: i32, sends: Vec<(usize, Vec<u8>)>, from: &[usize]) -> Result<Vec<Vec<u8>>, MpiError> {
        let (lock, cv) = &*self.shared;
        let deadline = Instant::now() + self.timeout;
        let mut boxes = lock.lock().unwrap_or_else(|e| e.into_inner());
        for (to, bytes) in sends {
            boxes.queues.entry((self.rank, to, tag)).or_default().push_back(bytes);
        }
        cv.notify_all();
        let mut got = Vec::with_capacity(from.len());
        for &peer in from {
            loop {
                if self.rank == 0 {
                    if let Some((rank, message)) = boxes.failed.clone() {
                        return Err(MpiError::Remote { rank, message });
                    }
                }
                if let Some(m) = boxes
                    .queues
                    .get_mut(&(peer, self.rank, tag))
                    .and_then(|q| q.pop_front())
                {
                    got.push(m);
                    break;
                }
                let now = Instant::now();
                if now >= deadline {
                    return Err(MpiError::Timeout {
                        peer,
                        tag,
                        seconds: self.timeout.as_secs_f64(),
                    });
                }
                boxes = cv
                    .wait_timeout(boxes, deadline - now)
                    .map(|(g, _)| g)
                    .unwrap_or_else(|e| e.into_inner().0);
            }
        }
        Ok(got)
    }

    fn report_failure(&self, message: &str) {
        let (lock, cv) = &*self.shared;
        let mut boxes = lock.lock().unwrap_or_else(|e| e.into_inner());
        if boxes.failed.is_none() {
            boxes.failed = Some((self.rank, message.to_string()));
        }
        cv.notify_all();
    }
}
