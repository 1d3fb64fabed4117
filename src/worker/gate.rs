//! The compute gate: PPO iterations of a server's experiments take turns, at most one per core at once, so refits, clips and requests keep CPU and memory while many studies train.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// A fair counting semaphore for PPO iterations: a worker takes a place in line and keeps
/// doing its other work (refits, pairs, clips) until its place comes up; places are served
/// in the order they were taken (the first as many as cores are free).
pub struct ComputeGate {
    permits: usize,
    state: Mutex<GateState>,
    turn_ended: Condvar,
}

#[derive(Default)]
struct GateState {
    running: usize,
    next_ticket: u64,
    waiting: VecDeque<u64>,
}

/// A worker's place in line; dropped (the worker stopped), it leaves the line.
pub struct Place {
    gate: Arc<ComputeGate>,
    ticket: u64,
    /// Taken out of the line by its turn.
    served: bool,
}

/// One PPO iteration's turn; the next place in line may go when it is dropped.
pub struct Turn {
    gate: Arc<ComputeGate>,
}

impl Default for ComputeGate {
    /// One turn per core the process may use.
    fn default() -> ComputeGate {
        ComputeGate::new(std::thread::available_parallelism().map_or(1, |n| n.get()))
    }
}

impl ComputeGate {
    pub fn new(permits: usize) -> ComputeGate {
        ComputeGate {
            permits: permits.max(1),
            state: Mutex::new(GateState::default()),
            turn_ended: Condvar::new(),
        }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, GateState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A place at the end of the line.
    pub fn join_line(gate: &Arc<ComputeGate>) -> Place {
        let mut state = gate.state();
        let ticket = state.next_ticket;
        state.next_ticket += 1;
        state.waiting.push_back(ticket);
        Place {
            gate: gate.clone(),
            ticket,
            served: false,
        }
    }

    /// Waits until a turn ends or `timeout` passes (a worker whose place has not come up).
    pub fn wait_for_a_turn_to_end(&self, timeout: Duration) {
        let state = self.state();
        let _ = self.turn_ended.wait_timeout(state, timeout);
    }

    /// Turns being taken now and places in line, for the worker's status line.
    pub fn load(&self) -> (usize, usize) {
        let state = self.state();
        (state.running, state.waiting.len())
    }
}

impl Place {
    /// The turn, if a core is free for this place (see below); else the place back.
    pub fn try_turn(mut self) -> Result<Turn, Place> {
        let gate = self.gate.clone();
        let mut state = gate.state();
        // The first places in line, as many as cores are free, may go: one at the front
        // still busy refitting does not keep a free core idle for the one behind it.
        let free = gate.permits.saturating_sub(state.running);
        let position = state.waiting.iter().position(|&t| t == self.ticket);
        if let Some(position) = position.filter(|&p| p < free) {
            state.waiting.remove(position);
            state.running += 1;
            drop(state);
            self.served = true;
            // The next in line may fit too.
            gate.turn_ended.notify_all();
            return Ok(Turn { gate });
        }
        drop(state);
        Err(self)
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        if self.served {
            return;
        }
        let mut state = self.gate.state();
        state.waiting.retain(|&t| t != self.ticket);
        drop(state);
        self.gate.turn_ended.notify_all();
    }
}

impl Drop for Turn {
    fn drop(&mut self) {
        let mut state = self.gate.state();
        state.running -= 1;
        drop(state);
        self.gate.turn_ended.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Waits for a turn as a worker does, between its other work.
    fn turn(gate: &Arc<ComputeGate>) -> Turn {
        let mut place = ComputeGate::join_line(gate);
        loop {
            match place.try_turn() {
                Ok(turn) => return turn,
                Err(back) => place = back,
            }
            gate.wait_for_a_turn_to_end(Duration::from_millis(50));
        }
    }

    #[test]
    fn at_most_one_turn_per_permit_runs_and_places_are_served_in_the_order_taken() {
        let gate = Arc::new(ComputeGate::new(2));
        let inside = Arc::new(AtomicUsize::new(0));
        let most = Arc::new(AtomicUsize::new(0));
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let (gate, inside, most) = (gate.clone(), inside.clone(), most.clone());
                std::thread::spawn(move || {
                    for _ in 0..20 {
                        let _turn = turn(&gate);
                        let now = inside.fetch_add(1, Ordering::SeqCst) + 1;
                        most.fetch_max(now, Ordering::SeqCst);
                        std::thread::sleep(Duration::from_micros(200));
                        inside.fetch_sub(1, Ordering::SeqCst);
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(most.load(Ordering::SeqCst), 2, "two permits, two at once");
        assert_eq!(gate.load(), (0, 0));

        // With the one permit held, places wait; the first taken is served first, and a
        // later one cannot jump it while it waits.
        let gate = Arc::new(ComputeGate::new(1));
        let held = turn(&gate);
        let first = ComputeGate::join_line(&gate);
        let second = ComputeGate::join_line(&gate);
        let first = first.try_turn().err().expect("the permit is held");
        drop(held);
        let second = second.try_turn().err().expect("the first place goes first");
        let first = first.try_turn().ok().expect("its place came up");
        let second = second.try_turn().err().expect("one permit");
        drop(first);
        assert!(second.try_turn().is_ok());
        assert_eq!(gate.load(), (0, 0));
    }

    #[test]
    fn a_place_given_up_leaves_the_line_and_the_next_one_goes() {
        let gate = Arc::new(ComputeGate::new(1));
        let held = turn(&gate);
        let stopping = ComputeGate::join_line(&gate);
        let next = ComputeGate::join_line(&gate);
        assert_eq!(gate.load(), (1, 2));
        drop(stopping); // its worker stopped
        drop(held);
        assert!(next.try_turn().is_ok(), "the one behind it got the turn");
        assert_eq!(gate.load(), (0, 0));
    }
}
