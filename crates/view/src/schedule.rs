//! Fair scheduling of render passes across sessions.
//!
//! The principal type is [`Scheduler`]: every session's worker asks it for a [`Turn`] before each
//! render pass and holds the turn while it renders. At most one moving (interactive) pass and one
//! still pass run at once, each with its session's pool (threads capped at the core count), so a
//! drag stays responsive while another tab refines a final frame, and the machine is never asked
//! for more than two renders at a time however many tabs are open. "Moving" is any reduced pass
//! (a drag's frame or a still request's preview); "still" is a full-resolution pass. Waiting passes of each kind are
//! served in the order they asked; since a worker asks for one pass at a time, that order is
//! round-robin over the sessions. A waiting worker gives up its place as soon as its request is
//! superseded (`give_up` returns true), so stale passes never hold up others.
//!
//! The two slots do not share the cores equally: while a still pass runs or waits, moving passes
//! render on one thread ([`Scheduler::still_busy`]) and shrink their resolution to keep their
//! time, so final frames, which cannot shrink, are not slowed to half speed by a stream of drags.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// How often a waiting worker checks whether its request was superseded.
const POLL: Duration = Duration::from_millis(5);

#[derive(Default)]
struct State {
    /// Tickets waiting, in arrival order: (ticket, interactive).
    queue: VecDeque<(u64, bool)>,
    next_ticket: u64,
    running_moving: usize,
    running_still: usize,
}

/// Admits render passes one moving and one still at a time, first come first served per kind.
pub struct Scheduler {
    state: Mutex<State>,
    changed: Condvar,
    moving_slots: usize,
    still_slots: usize,
}

impl Default for Scheduler {
    fn default() -> Self {
        Scheduler::new(1, 1)
    }
}

/// The right to run one render pass; released on drop.
pub struct Turn<'a> {
    scheduler: &'a Scheduler,
    interactive: bool,
}

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        let mut st = self.scheduler.state.lock().unwrap_or_else(|e| e.into_inner());
        if self.interactive {
            st.running_moving -= 1;
        } else {
            st.running_still -= 1;
        }
        self.scheduler.changed.notify_all();
    }
}

impl Scheduler {
    /// A scheduler running at most `moving_slots` interactive and `still_slots` still passes at once.
    pub fn new(moving_slots: usize, still_slots: usize) -> Scheduler {
        Scheduler {
            state: Mutex::new(State::default()),
            changed: Condvar::new(),
            moving_slots: moving_slots.max(1),
            still_slots: still_slots.max(1),
        }
    }

    /// Wait for a turn to render one pass; `None` when `give_up` said the pass is no longer wanted.
    pub fn turn(&self, interactive: bool, give_up: impl Fn() -> bool) -> Option<Turn<'_>> {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let ticket = st.next_ticket;
        st.next_ticket += 1;
        st.queue.push_back((ticket, interactive));
        loop {
            let first_of_kind = st.queue.iter().find(|(_, i)| *i == interactive).map(|(t, _)| *t);
            let free = if interactive {
                st.running_moving < self.moving_slots
            } else {
                st.running_still < self.still_slots
            };
            if first_of_kind == Some(ticket) && free {
                st.queue.retain(|(t, _)| *t != ticket);
                if interactive {
                    st.running_moving += 1;
                } else {
                    st.running_still += 1;
                }
                return Some(Turn {
                    scheduler: self,
                    interactive,
                });
            }
            if give_up() {
                st.queue.retain(|(t, _)| *t != ticket);
                self.changed.notify_all();
                return None;
            }
            st = self.changed.wait_timeout(st, POLL).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    /// Moving passes running or waiting now: how many share the moving slots' time.
    pub fn moving_demand(&self) -> usize {
        let st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        st.running_moving + st.queue.iter().filter(|(_, moving)| *moving).count()
    }

    /// Whether a still pass runs or waits now: moving passes then render on one thread, so the
    /// still pass (which always takes every core) gets the larger share of the machine.
    pub fn still_busy(&self) -> bool {
        let st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        st.running_still > 0 || st.queue.iter().any(|(_, moving)| !*moving)
    }

    /// Passes waiting for a turn now.
    pub fn waiting(&self) -> usize {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).queue.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex as StdMutex};

    /// Sessions that ask while a still pass runs are served in the order they asked (round-robin,
    /// since each asks for one pass at a time), and a moving pass does not wait for still ones.
    #[test]
    fn still_passes_are_served_round_robin_and_moving_ones_alongside() {
        let s = Arc::new(Scheduler::default());
        let order = Arc::new(StdMutex::new(Vec::new()));
        let first = s.turn(false, || false).unwrap();
        let mut handles = Vec::new();
        for session in 0..4 {
            let (s2, order) = (s.clone(), order.clone());
            handles.push(std::thread::spawn(move || {
                let _t = s2.turn(false, || false).unwrap();
                order.lock().unwrap().push(session);
                std::thread::sleep(Duration::from_millis(5));
            }));
            // Let each ask before the next one.
            while s.waiting() < session + 1 {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        // A moving pass gets its turn at once although four still passes wait.
        let moving = s.turn(true, || false);
        assert!(moving.is_some());
        drop(moving);
        drop(first);
        for h in handles {
            h.join().unwrap();
        }
        assert_eq!(*order.lock().unwrap(), vec![0, 1, 2, 3]);
    }

    /// Moving passes yield while a still pass runs or waits, and only then.
    #[test]
    fn still_busy_follows_running_and_waiting_still_passes() {
        let s = Arc::new(Scheduler::default());
        assert!(!s.still_busy());
        let moving = s.turn(true, || false).unwrap();
        assert!(!s.still_busy(), "a moving pass alone does not count");
        let still = s.turn(false, || false).unwrap();
        assert!(s.still_busy());
        let s2 = s.clone();
        let waiter = std::thread::spawn(move || drop(s2.turn(false, || false)));
        while s.waiting() == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
        drop(still);
        waiter.join().unwrap();
        assert!(!s.still_busy());
        drop(moving);
    }

    /// A superseded request leaves the queue without a turn.
    #[test]
    fn a_superseded_pass_gives_up_its_place() {
        let s = Scheduler::default();
        let busy = s.turn(false, || false).unwrap();
        let superseded = AtomicBool::new(false);
        std::thread::scope(|scope| {
            let waiter = scope.spawn(|| s.turn(false, || superseded.load(Ordering::SeqCst)).is_none());
            while s.waiting() == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
            superseded.store(true, Ordering::SeqCst);
            assert!(waiter.join().unwrap());
        });
        assert_eq!(s.waiting(), 0);
        drop(busy);
        assert!(s.turn(false, || false).is_some());
    }
}
