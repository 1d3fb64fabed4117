//! Workers: one thread per running experiment running the loop of rollouts, queries, refits and PPO; start, wake, shut down.

mod experiment;
mod gate;
mod status;

pub use crate::learn::evaluative::{CreditWindow, CreditedFrame};
pub use experiment::{
    check_update_size, config_as_run, credit_window, learner_config, ExperimentWorker, Outcome,
};
pub use gate::ComputeGate;
pub use status::{thousands, WorkerState, WorkerStatus};

use crate::domain::ExperimentId;
use crate::render::ClipStore;
use crate::store::{ExperimentStatus, Store};
use std::collections::{HashMap, HashSet};
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, LazyLock, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use tokio::sync::watch;

/// What a worker needs from the rest of the application.
#[derive(Clone)]
pub struct WorkerContext {
    pub store: Store,
    pub clips: Arc<ClipStore>,
    /// The server's runtime, for the database calls the worker's thread blocks on.
    pub runtime: tokio::runtime::Handle,
}

/// A wake-up signal: a counter under a mutex, so a wake sent while the worker is busy is not lost.
#[derive(Default)]
pub struct Wake {
    pending: Mutex<u64>,
    signal: Condvar,
}

impl Wake {
    pub fn notify(&self) {
        if let Ok(mut pending) = self.pending.lock() {
            *pending += 1;
            self.signal.notify_all();
        }
    }

    /// Waits until notified or `timeout` passes; consumes pending wake-ups.
    pub fn wait(&self, timeout: Duration) {
        let Ok(mut pending) = self.pending.lock() else {
            return;
        };
        if *pending == 0 {
            match self.signal.wait_timeout(pending, timeout) {
                Ok((guard, _)) => pending = guard,
                Err(_) => return,
            }
        }
        *pending = 0;
    }
}

struct Running {
    wake: Arc<Wake>,
    stop: Arc<AtomicBool>,
    /// Set when the loop has ended and the thread only records how (e.g. failed).
    ending: Arc<AtomicBool>,
    /// Set once `stop` has asked the thread to checkpoint and end.
    stopping: bool,
    /// Set by the thread as it exits, however it exits.
    exited: Arc<Exited>,
    /// What the loop is doing, published by the thread after every step.
    status: watch::Receiver<WorkerStatus>,
    /// How long watchers' pages lately took to download a watch clip, ms (a decaying max).
    viewer_download_ms: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

impl Running {
    /// Its loop still runs: the thread is alive and neither ending nor asked to stop.
    fn is_live(&self) -> bool {
        !self.exited.is_set() && !self.stopping && !self.ending.load(Ordering::SeqCst)
    }
}

/// A worker thread's exit, which the next worker of its experiment waits for: two threads
/// of one experiment would both queue pairs and write models under the same versions.
#[derive(Default)]
struct Exited {
    done: Mutex<bool>,
    signal: Condvar,
}

impl Exited {
    fn set(&self) {
        if let Ok(mut done) = self.done.lock() {
            *done = true;
            self.signal.notify_all();
        }
    }

    fn is_set(&self) -> bool {
        self.done.lock().map(|d| *d).unwrap_or(true)
    }

    fn wait(&self) {
        let Ok(mut done) = self.done.lock() else {
            return;
        };
        while !*done {
            match self.signal.wait(done) {
                Ok(guard) => done = guard,
                Err(_) => return,
            }
        }
    }
}

/// Sets [`Exited`] when dropped, so a panicking thread still says it has gone.
struct ExitGuard(Arc<Exited>);

impl Drop for ExitGuard {
    fn drop(&mut self) {
        self.0.set();
    }
}

/// The set of experiment workers in this process.
#[derive(Clone, Default)]
pub struct Workers {
    running: Arc<Mutex<HashMap<ExperimentId, Running>>>,
    /// Set by `shutdown`: no worker starts after it (a settings change finishing late
    /// would start one on a database about to close).
    shut_down: Arc<AtomicBool>,
    /// Held by a pause, a resume or a settings change of an experiment for its whole
    /// stop-and-start, so none runs inside another (a resume between a change's stop and
    /// start began a worker on the old budgets; a pause there left a live worker under
    /// "paused"). One lock per experiment, kept (a few bytes each).
    lifecycles: Arc<Mutex<HashMap<ExperimentId, Arc<tokio::sync::Mutex<()>>>>>,
    /// PPO iterations take turns through it, one per core at once (see [`ComputeGate`]).
    compute: Arc<ComputeGate>,
}

impl Workers {
    pub fn new() -> Workers {
        Workers::default()
    }

    /// Starts the worker thread of `experiment` unless one is already running.
    pub fn start(&self, ctx: WorkerContext, experiment: ExperimentId) {
        let Ok(mut running) = self.running.lock() else {
            return;
        };
        if self.shut_down.load(Ordering::SeqCst) {
            return;
        }
        // A thread whose loop has ended may still be writing "failed", and one asked to stop
        // may still be writing its checkpoint: a resume right after must not be ignored as
        // "already running", nor load before that checkpoint, so the new worker waits for
        // the old thread to exit first.
        let mut previous = None;
        if let Some(r) = running.get(&experiment) {
            if r.is_live() {
                return;
            }
            if !r.exited.is_set() {
                previous = Some(r.exited.clone());
            }
        }
        let wake = Arc::new(Wake::default());
        let stop = Arc::new(AtomicBool::new(false));
        let ending = Arc::new(AtomicBool::new(false));
        let exited = Arc::new(Exited::default());
        let (publish, status) = watch::channel(WorkerStatus::starting());
        let viewer_download_ms = Arc::new(AtomicU64::new(0));
        let thread = std::thread::Builder::new()
            .name(format!("worker-{experiment}"))
            .spawn({
                let (wake, stop, ending) = (wake.clone(), stop.clone(), ending.clone());
                let downloads = viewer_download_ms.clone();
                let compute = self.compute.clone();
                let exit = ExitGuard(exited.clone());
                move || {
                    let _exit = exit;
                    if let Some(previous) = previous {
                        previous.wait();
                    }
                    yield_to_requests();
                    let signals = Signals {
                        wake,
                        stop,
                        ending,
                        publish,
                        viewer_download_ms: downloads,
                        compute,
                    };
                    run_worker(ctx, experiment, signals)
                }
            });
        match thread {
            Ok(thread) => {
                running.insert(
                    experiment,
                    Running {
                        wake,
                        stop,
                        ending,
                        stopping: false,
                        exited,
                        status,
                        viewer_download_ms,
                        thread: Some(thread),
                    },
                );
            }
            Err(e) => tracing::error!(%experiment, error = %e, "cannot spawn worker thread"),
        }
    }

    /// Waits for any other pause, resume or settings change of `experiment` to end; hold
    /// the guard for the whole of one.
    pub async fn lifecycle(&self, experiment: ExperimentId) -> tokio::sync::OwnedMutexGuard<()> {
        let lock = match self.lifecycles.lock() {
            Ok(mut locks) => locks.entry(experiment).or_default().clone(),
            // A poisoned map (a panic while it was held): a lock of its own, as before.
            Err(_) => Arc::new(tokio::sync::Mutex::new(())),
        };
        lock.lock_owned().await
    }

    /// Tells an experiment's worker that labels arrived.
    pub fn wake(&self, experiment: ExperimentId) {
        if let Ok(running) = self.running.lock() {
            if let Some(r) = running.get(&experiment) {
                r.wake.notify();
            }
        }
    }

    /// Tells an experiment's worker how long a watcher's page took to download its last
    /// clips, so it makes the next clip that much earlier (a decaying max over watchers: a
    /// slow one's reports every second hold it up, fast ones' bring it down by an eighth).
    pub fn note_viewer_download(&self, experiment: ExperimentId, ms: u64) {
        if let Ok(running) = self.running.lock() {
            if let Some(r) = running.get(&experiment) {
                let _ = r.viewer_download_ms.fetch_update(
                    Ordering::Relaxed,
                    Ordering::Relaxed,
                    |old| Some(ms.max(old - old / 8)),
                );
            }
        }
    }

    /// True while the experiment's worker thread is alive and not asked to stop.
    pub fn is_running(&self, experiment: ExperimentId) -> bool {
        self.running.lock().is_ok_and(|running| {
            running
                .get(&experiment)
                .is_some_and(|r| !r.exited.is_set() && !r.stopping)
        })
    }

    /// What the experiment's worker is doing, while its loop runs.
    pub fn status(&self, experiment: ExperimentId) -> Option<WorkerStatus> {
        let running = self.running.lock().ok()?;
        let r = running.get(&experiment)?;
        r.is_live().then(|| r.status.borrow().clone())
    }

    /// Asks one experiment's worker to checkpoint and stop, and waits for it (blocking:
    /// call from a blocking thread). True if a worker was running. Its entry stays until
    /// the thread has exited, so a worker started meanwhile waits for it.
    pub fn stop(&self, experiment: ExperimentId) -> bool {
        let stopped = match self.running.lock() {
            Ok(mut running) => running.get_mut(&experiment).and_then(|r| {
                r.stop.store(true, Ordering::SeqCst);
                r.stopping = true;
                r.wake.notify();
                r.thread.take().map(|t| (t, r.exited.clone()))
            }),
            Err(_) => None,
        };
        let Some((thread, exited)) = stopped else {
            return false;
        };
        let _ = thread.join();
        if let Ok(mut running) = self.running.lock() {
            // Unless a new worker took the entry while this one stopped.
            if running
                .get(&experiment)
                .is_some_and(|r| Arc::ptr_eq(&r.exited, &exited))
            {
                running.remove(&experiment);
            }
        }
        true
    }

    /// Asks every worker to checkpoint and stop, and waits for them: also for those a pause
    /// or a settings change is already stopping (their thread is that caller's to join, and
    /// the database closed under them lost their checkpoint).
    pub fn shutdown(&self) {
        let (threads, exits): (Vec<JoinHandle<()>>, Vec<Arc<Exited>>) = match self.running.lock() {
            Ok(mut running) => {
                self.shut_down.store(true, Ordering::SeqCst);
                let mut threads = Vec::new();
                let mut exits = Vec::new();
                for r in running.values_mut() {
                    r.stop.store(true, Ordering::SeqCst);
                    r.stopping = true;
                    r.wake.notify();
                    match r.thread.take() {
                        Some(thread) => threads.push(thread),
                        None => exits.push(r.exited.clone()),
                    }
                }
                (threads, exits)
            }
            Err(_) => (Vec::new(), Vec::new()),
        };
        for thread in threads {
            let _ = thread.join();
        }
        for exited in exits {
            exited.wait();
        }
    }
}

/// Experiments whose worker panics at its next loop step (a test's fault injection).
static INJECTED_PANICS: LazyLock<Mutex<HashSet<ExperimentId>>> = LazyLock::new(Mutex::default);

/// Makes `experiment`'s worker panic once, at the top of its next loop step, as a bug in
/// training would: for tests of the panic boundary.
#[doc(hidden)]
pub fn inject_panic(experiment: ExperimentId) {
    if let Ok(mut set) = INJECTED_PANICS.lock() {
        set.insert(experiment);
    }
}

fn take_injected_panic(experiment: ExperimentId) -> bool {
    INJECTED_PANICS
        .lock()
        .is_ok_and(|mut set| set.remove(&experiment))
}

/// Experiments whose worker's next loop step takes this much longer (a test's stand-in for
/// a long evaluation or fit).
static INJECTED_SLOW_STEPS: LazyLock<Mutex<HashMap<ExperimentId, Duration>>> =
    LazyLock::new(Mutex::default);

/// Makes `experiment`'s next worker step last `extra` longer, once, as a long evaluation,
/// fit or slow environment would: for tests of what happens while a step runs.
#[doc(hidden)]
pub fn inject_slow_step(experiment: ExperimentId, extra: Duration) {
    if let Ok(mut steps) = INJECTED_SLOW_STEPS.lock() {
        steps.insert(experiment, extra);
    }
}

/// True while an injected slow step has not begun.
#[doc(hidden)]
pub fn slow_step_pending(experiment: ExperimentId) -> bool {
    INJECTED_SLOW_STEPS
        .lock()
        .is_ok_and(|steps| steps.contains_key(&experiment))
}

fn take_injected_slow_step(experiment: ExperimentId) -> Option<Duration> {
    INJECTED_SLOW_STEPS
        .lock()
        .ok()
        .and_then(|mut steps| steps.remove(&experiment))
}

/// What a worker thread shares with [`Workers`].
struct Signals {
    wake: Arc<Wake>,
    stop: Arc<AtomicBool>,
    ending: Arc<AtomicBool>,
    publish: watch::Sender<WorkerStatus>,
    viewer_download_ms: Arc<AtomicU64>,
    compute: Arc<ComputeGate>,
}

/// The worker thread: the loop with a panic boundary; a failure marks the experiment failed.
fn run_worker(ctx: WorkerContext, experiment: ExperimentId, signals: Signals) {
    let Signals {
        wake,
        stop,
        ending,
        publish,
        viewer_download_ms,
        compute,
    } = signals;
    let result = std::panic::catch_unwind(AssertUnwindSafe(|| -> anyhow::Result<()> {
        let report = |status: WorkerStatus| {
            publish.send_replace(status);
        };
        let mut worker = ExperimentWorker::load_reporting(ctx.clone(), experiment, &report)?;
        worker.follow_viewer_downloads(viewer_download_ms);
        worker.share_compute(compute.clone());
        tracing::info!(%experiment, "worker started");
        loop {
            if take_injected_panic(experiment) {
                panic!("injected fault: experiment {experiment}'s worker panicked on purpose");
            }
            if stop.load(Ordering::SeqCst) {
                worker.checkpoint()?;
                tracing::info!(%experiment, "worker stopped at shutdown");
                return Ok(());
            }
            if let Some(extra) = take_injected_slow_step(experiment) {
                std::thread::sleep(extra);
            }
            let outcome = worker.run_once()?;
            let status = worker.status(outcome);
            publish.send_if_modified(|published| {
                let changed = *published != status;
                if changed {
                    *published = status;
                }
                changed
            });
            match outcome {
                Outcome::Progressed => {}
                Outcome::WaitingForLabels => wake.wait(Duration::from_millis(500)),
                Outcome::WaitingForTurn => {
                    compute.wait_for_a_turn_to_end(Duration::from_millis(200))
                }
                Outcome::Finished => {
                    tracing::info!(%experiment, "experiment finished");
                    return Ok(());
                }
                Outcome::DoneWhilePaused => {
                    tracing::info!(
                        %experiment,
                        "done, but paused meanwhile: it stays paused and finishes when resumed"
                    );
                    return Ok(());
                }
            }
        }
    }));
    ending.store(true, Ordering::SeqCst);
    let failure = match result {
        Ok(Ok(())) => None,
        Ok(Err(e)) => Some(format!("{e:#}")),
        Err(panic) => Some(
            panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "worker panicked".into()),
        ),
    };
    if let Some(message) = failure {
        tracing::error!(%experiment, error = %message, "worker failed");
        let store = ctx.store.clone();
        if let Err(e) = ctx.runtime.block_on(store.set_experiment_status(
            experiment,
            ExperimentStatus::Failed,
            Some(&message),
        )) {
            // E.g. a full disk: the experiment still says running until the next start-up.
            tracing::error!(%experiment, error = %e, "cannot mark the experiment failed");
        }
    }
}

/// Niceness of worker threads: training takes the CPU that requests leave idle, so on a
/// 2-core machine labelling stays fast while the worker trains.
const WORKER_NICENESS: i32 = 10;

/// Lowers the calling thread's scheduling priority (Linux: niceness is per thread).
fn yield_to_requests() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority take plain integers and touch no memory of ours.
        let done = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, WORKER_NICENESS)
        };
        if done != 0 {
            tracing::debug!("cannot lower the worker thread's priority");
        }
    }
}
