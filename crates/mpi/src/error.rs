//! The errors of parallel rendering.

use crate::transport::tag;
use thiserror::Error;

/// The step a message tag belongs to, for error lines.
fn step_name(t: i32) -> String {
    match t {
        tag::FAILED => "failure report".into(),
        tag::STATUS => "status check".into(),
        tag::VERDICT => "rank 0's verdict".into(),
        tag::GATHER => "gather at rank 0".into(),
        tag::CONVERT => "conversion step".into(),
        r if r >= tag::ROUND => format!("compositing round {}", r - tag::ROUND + 1),
        other => format!("step {other}"),
    }
}

/// What can go wrong in a parallel frame.
#[derive(Debug, Error)]
pub enum MpiError {
    /// A peer did not answer one step within the timeout (it died, hangs, or is far slower).
    #[error("rank {peer} did not answer within {seconds:.0} s ({}): it died, hangs or is still working (raise --mpi-timeout)", step_name(*tag))]
    Timeout {
        /// The rank waited for.
        peer: usize,
        /// The step's message tag.
        tag: i32,
        /// The timeout.
        seconds: f64,
    },
    /// Another rank failed and said why (seen by rank 0).
    #[error("rank {rank}: {message}")]
    Remote {
        /// The rank that failed.
        rank: usize,
        /// Its error, one line.
        message: String,
    },
    /// Rank 0 called the frame off because another rank failed (seen by the other ranks).
    #[error("rank 0 called the frame off")]
    CalledOff,
    /// A message did not have the expected shape.
    #[error("malformed message from rank {rank}: {what}")]
    Protocol {
        /// The sender.
        rank: usize,
        /// What was wrong.
        what: String,
    },
    /// This rank could not open or render its part.
    #[error("{0}")]
    Local(String),
}
