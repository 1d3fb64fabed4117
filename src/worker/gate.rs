//! The compute gate: PPO iterations of a server's experiments take turns, at most one per core at once, so refits, clips and requests keep CPU and memory while many studies train.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// A fair counting semaphore for PPO iterations: waiters are let in in the order they
/// came, and a waiter whose worker is asked to stop gives up its place.
pub struct ComputeGate {
    permits: usize,
    state: Mutex<GateState>,
    turn: Condvar,
}

#[derive(Default)]
struct GateState {
    running: usize,
    next_ticket: u64,
    waiting: VecDeque<u64>,
}

/// One PPO iteration's turn; the next waiter goes when it is dropped.
pub struct Turn<'a> {
    gate: &'a ComputeGate,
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
            turn: Condvar::new(),
        }
    }

    /// Waits for a turn; `None` once `stop` is set while waiting (the worker is stopping).
    pub fn take_turn(&self, stop: Option<&AtomicBool>) -> Option<Turn<'_>> {
        let stopping = || stop.is_some_and(|s| s.load(Ordering::SeqCst));
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let ticket = state.next_ticket;
        state.next_ticket += 1;
        state.waiting.push_back(ticket);
        loop {
            if state.running < self.permits && state.waiting.front() == Some(&ticket) {
                state.waiting.pop_front();
                state.running += 1;
                // The next in line may fit too.
                self.turn.notify_all();
                return Some(Turn { gate: self });
            }
            if stopping() {
                state.waiting.retain(|&t| t != ticket);
                self.turn.notify_all();
                return None;
            }
            // Woken by a turn ending; the timeout is for `stop`, which no one signals here.
            state = self
                .turn
                .wait_timeout(state, Duration::from_millis(100))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// Turns being taken now and waiters, for the worker's status line.
    pub fn load(&self) -> (usize, usize) {
        let state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        (state.running, state.waiting.len())
    }
}

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        let mut state = self.gate.state.lock().unwrap_or_else(|e| e.into_inner());
        state.running -= 1;
        self.gate.turn.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;
    use std::sync::Arc;

    #[test]
    fn at_most_one_turn_per_permit_runs_and_waiters_go_in_the_order_they_came() {
        let gate = Arc::new(ComputeGate::new(2));
        let inside = Arc::new(AtomicUsize::new(0));
        let most = Arc::new(AtomicUsize::new(0));
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let (gate, inside, most) = (gate.clone(), inside.clone(), most.clone());
                std::thread::spawn(move || {
                    for _ in 0..20 {
                        let _turn = gate.take_turn(None).expect("a turn");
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

        // FIFO: with the one permit held, waiters queue; they are let in as they came.
        let gate = Arc::new(ComputeGate::new(1));
        let held = gate.take_turn(None).expect("a turn");
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut waiters = Vec::new();
        for i in 0..4 {
            let (waiter, order) = (gate.clone(), order.clone());
            waiters.push(std::thread::spawn(move || {
                let _turn = waiter.take_turn(None).expect("a turn");
                order.lock().unwrap().push(i);
            }));
            // Each is queued before the next comes.
            while gate.load().1 < i + 1 {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        drop(held);
        for w in waiters {
            w.join().unwrap();
        }
        assert_eq!(*order.lock().unwrap(), vec![0, 1, 2, 3]);
    }

    #[test]
    fn a_waiter_asked_to_stop_gives_up_its_place_and_the_next_one_goes() {
        let gate = Arc::new(ComputeGate::new(1));
        let held = gate.take_turn(None).expect("a turn");
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = {
            let (gate, stop) = (gate.clone(), stop.clone());
            std::thread::spawn(move || gate.take_turn(Some(&stop)).is_none())
        };
        while gate.load().1 < 1 {
            std::thread::sleep(Duration::from_millis(1));
        }
        let next = {
            let gate = gate.clone();
            std::thread::spawn(move || gate.take_turn(None).is_some())
        };
        while gate.load().1 < 2 {
            std::thread::sleep(Duration::from_millis(1));
        }
        stop.store(true, Ordering::SeqCst);
        assert!(stopping.join().unwrap(), "gave up without a turn");
        drop(held);
        assert!(next.join().unwrap(), "the one behind it got the turn");
        assert_eq!(gate.load(), (0, 0));
    }
}
