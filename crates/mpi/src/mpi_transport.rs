//! The MPI transport (feature `mpi`): the ranks of `MPI_COMM_WORLD`, talking with nonblocking
//! point-to-point messages polled against a deadline, so no step waits forever for a rank that
//! died or hangs.
//!
//! A step that fails while its own sends are still in flight cannot hand the error back (MPI
//! still reads the send buffers), so it ends the job from here: rank 0 prints the one line and
//! calls `MPI_Abort`; another rank tells rank 0 why and waits, at most one more timeout, for
//! rank 0 to end the job, then exits.

use crate::error::MpiError;
use crate::transport::{tag, Transport};
use mpi::environment::Universe;
use mpi::point_to_point::MatchedReceiveVec;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Set once rank 0 has printed its error line: a later termination signal prints no second one.
static REPORTED: AtomicBool = AtomicBool::new(false);

/// Set when the job is a conversion (the launcher's line then says nothing was published).
static CONVERTING: AtomicBool = AtomicBool::new(false);

/// Set when the job serves the viewer (the launcher's line then says the viewer stopped).
static VIEWING: AtomicBool = AtomicBool::new(false);

/// The line rank 0 writes when the launcher ends the job (a rank died or was killed).
const ENDED_LINE: &[u8] =
    b"voxcast: error: the MPI job was ended by its launcher (a rank died, was killed or aborted); no image written\n";
/// [`ENDED_LINE`] of a conversion.
const ENDED_CONVERT_LINE: &[u8] =
    b"voxcast: error: the MPI job was ended by its launcher (a rank died, was killed or aborted); nothing published\n";
/// [`ENDED_LINE`] of the viewer (Ctrl-C on `mpirun` ends it the same way).
const ENDED_VIEW_LINE: &[u8] =
    b"voxcast: error: the MPI job was ended by its launcher (Ctrl-C, or a rank died, was killed or aborted); the viewer stopped\n";

extern "C" fn on_terminate(_sig: libc::c_int) {
    if !REPORTED.swap(true, Ordering::SeqCst) {
        let line = if CONVERTING.load(Ordering::SeqCst) {
            ENDED_CONVERT_LINE
        } else if VIEWING.load(Ordering::SeqCst) {
            ENDED_VIEW_LINE
        } else {
            ENDED_LINE
        };
        // SAFETY: write(2) on stderr with a static buffer and _exit(2) are async-signal-safe.
        unsafe {
            libc::write(2, line.as_ptr().cast(), line.len());
        }
    }
    // SAFETY: _exit is async-signal-safe and ends the process without running destructors.
    unsafe { libc::_exit(1) }
}

/// The ranks of one MPI job.
pub struct MpiTransport {
    world: SimpleCommunicator,
    timeout: Duration,
    // Dropped last: finalizes MPI.
    _universe: Universe,
}

impl MpiTransport {
    /// Initialize MPI (once per process; `None` when it already was). Rank 0 prints one line and
    /// exits 1 when the launcher ends the job with SIGTERM or SIGINT.
    pub fn init(timeout: Duration) -> Option<MpiTransport> {
        Some(Self::start(mpi::initialize()?, timeout))
    }

    /// [`MpiTransport::init`] for the viewer: MPI at the `MPI_THREAD_FUNNELED` level (the
    /// server's threads run beside the main thread, which alone calls MPI), and the launcher's
    /// end of the job is reported as the viewer stopping. `None` when MPI already was
    /// initialized, or the library offers no thread support at all.
    pub fn init_viewer(timeout: Duration) -> Option<MpiTransport> {
        let (universe, level) = mpi::initialize_with_threading(mpi::Threading::Funneled)?;
        if level == mpi::Threading::Single {
            return None;
        }
        VIEWING.store(true, Ordering::SeqCst);
        Some(Self::start(universe, timeout))
    }

    fn start(universe: Universe, timeout: Duration) -> MpiTransport {
        let world = universe.world();
        if world.rank() == 0 {
            for sig in [libc::SIGTERM, libc::SIGINT] {
                // SAFETY: the handler only calls async-signal-safe functions (see on_terminate).
                unsafe { libc::signal(sig, on_terminate as *const () as libc::sighandler_t) };
            }
        }
        MpiTransport {
            world,
            timeout,
            _universe: universe,
        }
    }

    /// This job converts a dataset: a launcher's end of it is reported as "nothing published"
    /// (the staging directory it leaves is removed by the next conversion into that folder).
    pub fn converting(&self) {
        CONVERTING.store(true, Ordering::SeqCst);
    }

    /// End the job over `err`: rank 0 prints the line and aborts every rank; another rank
    /// reports to rank 0 and waits for it (at most one timeout), then exits.
    pub fn end_job(&self, err: &MpiError) -> ! {
        match err {
            // Rank 0 knows: it called the frame off.
            MpiError::CalledOff => self.end_job_with(None),
            e => self.end_job_with(Some(&e.to_string())),
        }
    }

    /// [`MpiTransport::end_job`] with the line to print (rank 0) or report to rank 0 (others;
    /// `None`: rank 0 knows already).
    pub fn end_job_with(&self, line: Option<&str>) -> ! {
        if self.rank() == 0 {
            if !REPORTED.swap(true, Ordering::SeqCst) {
                eprintln!("voxcast: error: {}", line.unwrap_or("the parallel frame failed"));
            }
            self.world.abort(1)
        }
        if let Some(l) = line {
            self.report_failure(l);
        }
        std::thread::sleep(self.timeout);
        std::process::exit(1)
    }

    /// A failure reported to rank 0 since the last look, if any.
    fn reported_failure(&self) -> Option<MpiError> {
        let probed = self.world.any_process().immediate_matched_probe_with_tag(tag::FAILED)?;
        let (bytes, status) = probed.matched_receive_vec::<u8>();
        Some(MpiError::Remote {
            rank: status.source_rank() as usize,
            message: String::from_utf8_lossy(&bytes).into_owned(),
        })
    }
}

/// A pause between polls: a few yields (an answer already on its way is seen at once), then
/// 100 us sleeps, so a waiting rank leaves the core to ranks still rendering (oversubscribed
/// nodes, or the rank's own threads).
fn pause(polls: &mut u32) {
    *polls += 1;
    if *polls < 20 {
        std::thread::yield_now();
    } else {
        std::thread::sleep(Duration::from_micros(100));
    }
}

impl Transport for MpiTransport {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }

    fn size(&self) -> usize {
        self.world.size() as usize
    }

    fn timeout(&self) -> Duration {
        self.timeout
    }

    fn exchange(&self, tag: i32, sends: Vec<(usize, Vec<u8>)>, from: &[usize]) -> Result<Vec<Vec<u8>>, MpiError> {
        let deadline = Instant::now() + self.timeout;
        let seconds = self.timeout.as_secs_f64();
        mpi::request::scope(|scope| {
            let mut requests: Vec<_> = sends
                .iter()
                .map(|(to, bytes)| {
                    Some((
                        *to,
                        self.world
                            .process_at_rank(*to as i32)
                            .immediate_send_with_tag(scope, &bytes[..], tag),
                    ))
                })
                .collect();
            let mut got: Vec<Option<Vec<u8>>> = vec![None; from.len()];
            let mut polls = 0;
            loop {
                for (slot, &peer) in got.iter_mut().zip(from) {
                    if slot.is_none() {
                        if let Some(probed) = self
                            .world
                            .process_at_rank(peer as i32)
                            .immediate_matched_probe_with_tag(tag)
                        {
                            *slot = Some(probed.matched_receive_vec::<u8>().0);
                        }
                    }
                }
                for r in requests.iter_mut() {
                    if let Some((to, req)) = r.take() {
                        if let Err(req) = req.test() {
                            *r = Some((to, req));
                        }
                    }
                }
                let sending = requests.iter().flatten().map(|(to, _)| *to).next();
                let receiving = got.iter().zip(from).find(|(g, _)| g.is_none()).map(|(_, &p)| p);
                let failure = if self.rank() == 0 {
                    self.reported_failure()
                } else {
                    None
                };
                let err = match (failure, sending.or(receiving)) {
                    (Some(f), _) => f,
                    (None, None) => return Ok(got.into_iter().map(|g| g.expect("received")).collect()),
                    (None, Some(peer)) if Instant::now() >= deadline => MpiError::Timeout { peer, tag, seconds },
                    (None, Some(_)) => {
                        pause(&mut polls);
                        continue;
                    }
                };
                // MPI still reads the buffers of sends in flight: the error cannot leave this
                // scope, so the job ends here.
                if sending.is_some() {
                    self.end_job(&err);
                }
                return Err(err);
            }
        })
    }

    fn report_failure(&self, message: &str) {
        // The buffer outlives any send still in flight when this rank exits.
        let bytes: &'static [u8] = Box::leak(message.as_bytes().to_vec().into_boxed_slice());
        let req = self
            .world
            .process_at_rank(0)
            .immediate_send_with_tag(mpi::request::StaticScope, bytes, tag::FAILED);
        let deadline = Instant::now() + Duration::from_secs(1).min(self.timeout);
        let mut req = Some(req);
        while let Some(r) = req.take() {
            match r.test() {
                Ok(_) => return,
                Err(r) if Instant::now() < deadline => {
                    req = Some(r);
                    std::thread::yield_now();
                }
                // Rank 0 does not take it: leave it in flight (its buffer is leaked, so that is
                // safe) rather than block.
                Err(r) => std::mem::forget(r),
            }
        }
    }
}
