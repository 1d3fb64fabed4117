//! The one writer: labels, leases, segments, pairs and presses queue here and are group-committed, many to a transaction, each answered only once the commit holding it is fsynced.

use super::labels::{insert_label_on, LabelInsert, LabelStored, NewLabel};
use super::segments::{insert_segment_on, NewSegment};
use super::tasks::{
    insert_pair_task_on, insert_pair_tasks_on, lease_next_on, task_on, Lease, LeaseRequest,
    NewPairTask,
};
use super::watch::{insert_presses_on, PressBatch, PressBatchOutcome};
use super::StoreError;
use crate::domain::{ExperimentId, SegmentId, TrainerId};
use rusqlite::Connection;
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot, Mutex};

/// Most jobs committed in one transaction: bounds how long one commit holds the lock.
const MAX_BATCH: usize = 512;
/// Jobs waiting beyond this make senders wait (backpressure, not unbounded memory).
const QUEUE: usize = 8192;
/// Trainers whose label counts the writer keeps; past this it forgets them all and counts
/// again as they come back, so memory stays bounded by the active crowd.
const MAX_COUNTED_TRAINERS: usize = 50_000;
/// The remembered counts are dropped this often and read again from the table, so a label
/// written by another process (an import against the same file) is counted within a minute.
const COUNTS_MAX_AGE: Duration = Duration::from_secs(60);

/// A handle to the writer thread; cheap to clone.
///
/// SQLite takes one writer at a time. Many connections writing at once wait on each other
/// with sleeps (the busy handler) and fsync once per row; one connection that drains a
/// queue writes a whole batch under one lock and one fsync, so durability and throughput
/// stop fighting. The writer runs on its own OS thread with its own connection and cached
/// prepared statements: a statement costs SQLite's work only, not two thread hand-offs as
/// through the async pool. Reads stay on the pool (WAL lets them run beside the writer).
///
/// It also answers what a trainer's next request needs from the same transaction — the
/// leased task's row, the labelled task's row, the trainer's label counts (kept in memory:
/// every label is written here) — so labelling touches the pool not at all.
#[derive(Clone, Debug)]
pub(super) struct Writer {
    queue: mpsc::Sender<Message>,
    stats: Arc<Counters>,
}

/// Transactions committed and jobs answered from them, for `/metrics` and tests.
#[derive(Debug, Default)]
struct Counters {
    commits: AtomicU64,
    jobs: AtomicU64,
}

/// How much the writer has grouped: jobs per commit is `jobs / commits`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterStats {
    pub commits: u64,
    pub jobs: u64,
}

#[derive(Debug)]
enum Work {
    Label(NewLabel),
    Lease(LeaseRequest),
    Segment(ExperimentId, NewSegment),
    PairTask(NewPairTask),
    /// Many pairs of one experiment, with one redundancy.
    PairTasks(ExperimentId, Vec<(SegmentId, SegmentId)>, i64),
    Presses(PressBatch),
    /// `PRAGMA max_page_count` on the writer's connection: `extra` pages above the current
    /// size, or SQLite's ceiling for `None` (tests of a full disk).
    CapPages(Option<u64>),
}

#[derive(Debug)]
enum Done {
    Label(LabelStored),
    Lease(Lease),
    /// The id of a new row.
    Id(i64),
    /// Rows written.
    Rows(u64),
    Pages(u64),
    Presses(PressBatchOutcome),
}

#[derive(Debug)]
struct Job {
    work: Work,
    /// `None` once answered (a lease answered before its commit).
    reply: Option<oneshot::Sender<Result<Done, StoreError>>>,
}

#[derive(Debug)]
enum Message {
    Job(Job),
    /// Finish what is queued before this, close the connection, then answer.
    Close(oneshot::Sender<()>),
}

impl Writer {
    /// Opens the writer's own connection to `path` and starts its thread.
    pub(super) fn start(path: &Path, gate: Arc<Mutex<()>>) -> Result<Writer, StoreError> {
        let conn = open(path).map_err(store_error)?;
        let (queue, jobs) = mpsc::channel(QUEUE);
        let stats = Arc::new(Counters::default());
        let thread_stats = stats.clone();
        let restart_wanted = Arc::new(AtomicBool::new(false));
        let checkpoints = start_checkpointer(path, restart_wanted.clone())?;
        std::thread::Builder::new()
            .name("store-writer".into())
            .spawn(move || {
                run(
                    Session::new(conn),
                    jobs,
                    gate,
                    thread_stats,
                    &restart_wanted,
                );
                // Ends the checkpointer once the last commit is in.
                drop(checkpoints);
            })?;
        Ok(Writer { queue, stats })
    }

    pub(super) fn stats(&self) -> WriterStats {
        WriterStats {
            commits: self.stats.commits.load(Ordering::Relaxed),
            jobs: self.stats.jobs.load(Ordering::Relaxed),
        }
    }

    pub(super) async fn insert_label(&self, label: NewLabel) -> Result<LabelStored, StoreError> {
        match self.submit(Work::Label(label)).await? {
            Done::Label(stored) => Ok(stored),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn lease(&self, request: LeaseRequest) -> Result<Lease, StoreError> {
        match self.submit(Work::Lease(request)).await? {
            Done::Lease(lease) => Ok(lease),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn insert_segment(
        &self,
        experiment: ExperimentId,
        segment: NewSegment,
    ) -> Result<i64, StoreError> {
        match self.submit(Work::Segment(experiment, segment)).await? {
            Done::Id(id) => Ok(id),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn insert_pair_task(&self, task: NewPairTask) -> Result<i64, StoreError> {
        match self.submit(Work::PairTask(task)).await? {
            Done::Id(id) => Ok(id),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn insert_pair_tasks(
        &self,
        experiment: ExperimentId,
        pairs: Vec<(SegmentId, SegmentId)>,
        redundancy: i64,
    ) -> Result<u64, StoreError> {
        match self
            .submit(Work::PairTasks(experiment, pairs, redundancy))
            .await?
        {
            Done::Rows(n) => Ok(n),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn insert_presses(
        &self,
        batch: PressBatch,
    ) -> Result<PressBatchOutcome, StoreError> {
        match self.submit(Work::Presses(batch)).await? {
            Done::Presses(outcome) => Ok(outcome),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn cap_pages(&self, extra: Option<u64>) -> Result<u64, StoreError> {
        match self.submit(Work::CapPages(extra)).await? {
            Done::Pages(cap) => Ok(cap),
            _ => Err(mismatch()),
        }
    }

    /// Lets queued jobs commit, then closes the connection; later jobs get `PoolClosed`.
    pub(super) async fn close(&self) {
        let (done, closed) = oneshot::channel();
        if self.queue.send(Message::Close(done)).await.is_ok() {
            let _ = closed.await;
        }
    }

    async fn submit(&self, work: Work) -> Result<Done, StoreError> {
        let (reply, answer) = oneshot::channel();
        self.queue
            .send(Message::Job(Job {
                work,
                reply: Some(reply),
            }))
            .await
            .map_err(|_| StoreError::PoolClosed)?;
        answer.await.map_err(|_| StoreError::PoolClosed)?
    }
}

fn mismatch() -> StoreError {
    StoreError::Protocol("the writer answered a job with another job's result".into())
}

/// The writer's connection, with the pool's durability settings.
fn open(path: &Path) -> rusqlite::Result<Connection> {
    let conn = Connection::open(path)?;
    conn.busy_timeout(BUSY_TIMEOUT)?;
    // The pool made the file WAL already; saying so again costs nothing and keeps this
    // connection right on its own.
    let _mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
    // FULL: a commit is fsynced before it returns, so an acknowledged label survives a
    // power cut as well as a killed process.
    conn.pragma_update(None, "synchronous", "FULL")?;
    conn.pragma_update(None, "foreign_keys", true)?;
    // The checkpointer thread checkpoints (see `start_checkpointer`).
    conn.pragma_update(None, "wal_autocheckpoint", 0)?;
    let _limit: i64 = conn.query_row(
        &format!("PRAGMA journal_size_limit = {WAL_SIZE_LIMIT}"),
        [],
        |r| r.get(0),
    )?;
    // 16 MiB of page cache (SQLite's default is 2 MiB): the task queue's index and the
    // label tables' hot pages stay in memory instead of being read back on every batch.
    conn.pragma_update(None, "cache_size", -16_384)?;
    // Statement journals (each insert with a trigger or ON CONFLICT keeps one) in memory,
    // not in a temporary file.
    conn.pragma_update(None, "temp_store", "MEMORY")?;
    // Keep each cached statement's plan: without this, SQLite recompiles a statement on
    // nearly every step once a bound value might change its plan (a bound value compared
    // with the partial index's terms does), which was a third of the writer's time.
    conn.set_db_config(
        rusqlite::config::DbConfig::SQLITE_DBCONFIG_ENABLE_QPSG,
        true,
    )?;
    conn.set_prepared_statement_cache_capacity(32);
    Ok(conn)
}

/// How often the WAL is copied back into the database file.
const CHECKPOINT_EVERY: Duration = Duration::from_millis(250);

/// How long the writer's statements wait for a lock another process holds.
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);
/// WAL frames (pages) past which the writer restarts the WAL from its beginning: 64 MiB of
/// 4 KiB pages. Passive checkpoints alone never get to: with writes going on, some reader
/// or the writer always uses the WAL, so it only ever grows.
const RESTART_WAL_FRAMES: i64 = 16_384;
/// What the WAL file is cut back to when it restarts.
const WAL_SIZE_LIMIT: i64 = 64 << 20;

/// Checkpoints the WAL on a thread and connection of its own, every [`CHECKPOINT_EVERY`],
/// until the returned sender is dropped. Every connection of the store turns SQLite's
/// automatic checkpoints off (`wal_autocheckpoint = 0`): done automatically, a checkpoint
/// runs inside whichever commit crosses the threshold — mostly the writer's, which then
/// holds every trainer waiting on it while the database file is written and fsynced. A
/// passive checkpoint from here never blocks the writer, which goes on appending to the WAL.
/// Once the WAL is past [`RESTART_WAL_FRAMES`] it sets `restart_wanted`, and the writer,
/// between two batches, finishes the checkpoint and restarts the WAL (see `Session::restart_wal`).
fn start_checkpointer(
    path: &Path,
    restart_wanted: Arc<AtomicBool>,
) -> Result<std::sync::mpsc::Sender<()>, StoreError> {
    let conn = open(path).map_err(store_error)?;
    let (stop, stopped) = std::sync::mpsc::channel::<()>();
    std::thread::Builder::new()
        .name("store-checkpoint".into())
        .spawn(move || {
            // A full disk fails every try (4 a second): say so once a minute, with how
            // many failed since, and once when it works again.
            let mut failing: Option<(std::time::Instant, u64)> = None;
            while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                stopped.recv_timeout(CHECKPOINT_EVERY)
            {
                let done: rusqlite::Result<(i64, i64, i64)> =
                    conn.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |r| {
                        Ok((r.get(0)?, r.get(1)?, r.get(2)?))
                    });
                match (done, &mut failing) {
                    (Ok((_, frames, _)), _) => {
                        if let Some((_, failed)) = failing.take() {
                            tracing::info!(failed, "WAL checkpoint works again");
                        }
                        if frames >= RESTART_WAL_FRAMES {
                            restart_wanted.store(true, Ordering::Relaxed);
                        }
                    }
                    (Err(e), Some((since, failed))) => {
                        *failed += 1;
                        if since.elapsed() >= std::time::Duration::from_secs(60) {
                            tracing::warn!(error = %e, failed = *failed, "WAL checkpoint still failing; retrying");
                            *since = std::time::Instant::now();
                        }
                    }
                    (Err(e), None) => {
                        tracing::warn!(error = %e, "WAL checkpoint failed; retrying (said again once a minute while it fails)");
                        failing = Some((std::time::Instant::now(), 1));
                    }
                }
            }
        })?;
    Ok(stop)
}

fn run(
    mut session: Session,
    mut queue: mpsc::Receiver<Message>,
    gate: Arc<Mutex<()>>,
    stats: Arc<Counters>,
    restart_wanted: &AtomicBool,
) {
    let mut batch: Vec<Job> = Vec::with_capacity(MAX_BATCH);
    let mut closing = None;
    while let Some(message) = queue.blocking_recv() {
        match message {
            Message::Job(job) => batch.push(job),
            Message::Close(done) => closing = Some(done),
        }
        drain(&mut queue, &mut batch, &mut closing);
        if !batch.is_empty() {
            // A plain thread, not a runtime's: blocking on the async gate is allowed here.
            let _write = gate.blocking_lock();
            // Jobs that queued while the gate was taken join this batch.
            drain(&mut queue, &mut batch, &mut closing);
            session.commit(&mut batch, &stats);
            if restart_wanted.swap(false, Ordering::Relaxed) {
                session.restart_wal();
            }
        }
        if let Some(done) = closing.take() {
            queue.close();
            // Jobs sent before the queue closed still get an answer.
            while let Ok(Message::Job(job)) = queue.try_recv() {
                if let Some(reply) = job.reply {
                    let _ = reply.send(Err(StoreError::PoolClosed));
                }
            }
            drop(session);
            let _ = done.send(());
            return;
        }
    }
}

/// Moves what is queued into `batch`, up to a full batch or a close.
fn drain(
    queue: &mut mpsc::Receiver<Message>,
    batch: &mut Vec<Job>,
    closing: &mut Option<oneshot::Sender<()>>,
) {
    while closing.is_none() && batch.len() < MAX_BATCH {
        match queue.try_recv() {
            Ok(Message::Job(job)) => batch.push(job),
            Ok(Message::Close(done)) => *closing = Some(done),
            Err(_) => break,
        }
    }
}

/// Labels one trainer gave: in all, and per experiment.
#[derive(Debug, Default, Clone)]
struct TrainerCounts {
    overall: i64,
    by_experiment: HashMap<ExperimentId, i64>,
}

impl TrainerCounts {
    fn add(&mut self, experiment: ExperimentId, n: i64) {
        self.overall += n;
        *self.by_experiment.entry(experiment).or_default() += n;
    }

    fn in_experiment(&self, experiment: ExperimentId) -> i64 {
        self.by_experiment.get(&experiment).copied().unwrap_or(0)
    }
}

/// The connection and the label counts it keeps exact.
///
/// `committed` holds counts as of the last commit; `pending` what the open transaction
/// added, merged on commit and dropped on rollback. A trainer's counts are read from the
/// table before the first job of theirs touches it in a transaction, so the read never
/// includes the transaction's own rows.
struct Session {
    conn: Connection,
    committed: HashMap<TrainerId, TrainerCounts>,
    pending: HashMap<TrainerId, TrainerCounts>,
    counted_since: Instant,
    /// No WAL restart is tried before this: readers held the last one up.
    restart_not_before: Instant,
}

/// How long a WAL restart may wait for readers, with every writer waiting behind it.
const RESTART_WAIT: Duration = Duration::from_millis(50);

/// How long after a WAL restart that readers held up the next one is tried.
const RESTART_BACKOFF: Duration = Duration::from_secs(5);

impl Session {
    fn new(conn: Connection) -> Session {
        Session {
            conn,
            committed: HashMap::new(),
            pending: HashMap::new(),
            counted_since: Instant::now(),
            restart_not_before: Instant::now(),
        }
    }

    /// Checkpoints what the checkpointer has not yet and restarts the WAL from its start (the
    /// next commit then writes at its beginning, and the file is cut to [`WAL_SIZE_LIMIT`]).
    /// It waits for readers of the pool to leave the WAL, so it runs only when the WAL is
    /// large, between two batches, with the gate held: no other writer is in the way.
    /// A long reader (a backup, a full scan) would hold it, and every label behind it, for
    /// the connection's whole busy timeout, so it waits at most [`RESTART_WAIT`] and, held
    /// up, is not tried again for [`RESTART_BACKOFF`].
    fn restart_wal(&mut self) {
        if Instant::now() < self.restart_not_before {
            return;
        }
        let waited = self.conn.busy_timeout(RESTART_WAIT).and_then(|()| {
            self.conn
                .query_row("PRAGMA wal_checkpoint(RESTART)", [], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                    ))
                })
        });
        if let Err(e) = self.conn.busy_timeout(BUSY_TIMEOUT) {
            tracing::warn!(error = %e, "cannot set the writer's busy timeout back");
        }
        match waited {
            Ok((0, _, _)) => {}
            // Readers stayed too long; the checkpointer will ask again after the backoff.
            Ok((_, frames, _)) => {
                self.restart_not_before = Instant::now() + RESTART_BACKOFF;
                tracing::debug!(frames, "the WAL could not restart yet");
            }
            Err(e) => {
                self.restart_not_before = Instant::now() + RESTART_BACKOFF;
                tracing::warn!(error = %e, "restarting the WAL failed");
            }
        }
    }

    /// Commits a batch in one transaction and answers every job. If any job or the commit
    /// fails, the batch is rolled back and each job runs alone, so one bad job cannot take
    /// the others down and no answer claims what was not committed.
    fn commit(&mut self, batch: &mut Vec<Job>, stats: &Counters) {
        if self.committed.len() > MAX_COUNTED_TRAINERS
            || self.counted_since.elapsed() > COUNTS_MAX_AGE
        {
            self.committed.clear();
            self.counted_since = Instant::now();
        }
        if batch.len() > 1 {
            match self.transaction(batch, true) {
                Ok(results) => {
                    stats.commits.fetch_add(1, Ordering::Relaxed);
                    stats
                        .jobs
                        .fetch_add(results.len() as u64, Ordering::Relaxed);
                    for (job, done) in batch.drain(..).zip(results) {
                        if let (Some(reply), Some(done)) = (job.reply, done) {
                            let _ = reply.send(Ok(done));
                        }
                    }
                    return;
                }
                // Another process holds the database: each job alone would wait the whole
                // busy timeout again, one after another. Nothing was written; they retry.
                Err(e) if super::is_busy(&e) => {
                    tracing::warn!(error = %e, jobs = batch.len(), "the database is locked by another process");
                    for job in batch.drain(..) {
                        if let Some(reply) = job.reply {
                            let _ = reply.send(Err(busy_error()));
                        }
                    }
                    return;
                }
                Err(_) => {}
            }
        }
        for job in batch.drain(..) {
            // A lease answered early from a batch that then failed is not run again: its
            // lease went with the rollback, and its trainer may still label the task shown.
            let Some(reply) = job.reply else {
                continue;
            };
            let mut one = [Job {
                work: job.work,
                reply: None,
            }];
            let result = self
                .transaction(&mut one, false)
                .and_then(|mut done| done.remove(0).ok_or_else(mismatch));
            if result.is_ok() {
                stats.commits.fetch_add(1, Ordering::Relaxed);
                stats.jobs.fetch_add(1, Ordering::Relaxed);
            }
            let _ = reply.send(result);
        }
    }

    /// Runs `jobs` in one `BEGIN IMMEDIATE` transaction: all of it commits, or none. With
    /// `answer_leases_early`, a lease is answered as soon as it is made, before the commit
    /// (its place in the result is then `None`): a lease is not a label, and losing one to
    /// a crash or a failed commit only means the task is free again, which a lease running
    /// out means anyway. The trainer then need not wait for the fsync to see their task.
    fn transaction(
        &mut self,
        jobs: &mut [Job],
        answer_leases_early: bool,
    ) -> Result<Vec<Option<Done>>, StoreError> {
        self.pending.clear();
        let outcome = self.run_all(jobs, answer_leases_early);
        if outcome.is_err() && !self.conn.is_autocommit() {
            let _ = self.conn.execute_batch("ROLLBACK");
        }
        match outcome {
            Ok(done) => {
                for (trainer, added) in self.pending.drain() {
                    let counts = self.committed.entry(trainer).or_default();
                    for (experiment, n) in added.by_experiment {
                        counts.add(experiment, n);
                    }
                }
                Ok(done)
            }
            Err(e) => {
                self.pending.clear();
                Err(e)
            }
        }
    }

    fn run_all(
        &mut self,
        jobs: &mut [Job],
        answer_leases_early: bool,
    ) -> Result<Vec<Option<Done>>, StoreError> {
        self.conn
            .execute_batch("BEGIN IMMEDIATE")
            .map_err(store_error)?;
        let mut results = Vec::with_capacity(jobs.len());
        // A lease made after this batch queued a task may hand out that task, which a
        // failed commit would roll back and a later task could take the id of: such leases
        // wait for the commit like everything else.
        let mut early = answer_leases_early;
        for job in jobs.iter_mut() {
            let done = self.execute(&job.work)?;
            if matches!(job.work, Work::PairTask(_) | Work::PairTasks(..)) {
                early = false;
            }
            match (early, &done, job.reply.take()) {
                (true, Done::Lease(_), Some(reply)) => {
                    let _ = reply.send(Ok(done));
                    results.push(None);
                }
                (_, _, reply) => {
                    job.reply = reply;
                    results.push(Some(done));
                }
            }
        }
        self.conn.execute_batch("COMMIT").map_err(store_error)?;
        Ok(results)
    }

    fn execute(&mut self, work: &Work) -> Result<Done, StoreError> {
        Ok(match work {
            Work::Label(label) => Done::Label(self.label(label)?),
            Work::Lease(request) => Done::Lease(self.lease(request)?),
            Work::Segment(experiment, segment) => {
                Done::Id(insert_segment_on(&self.conn, *experiment, segment).map_err(store_error)?)
            }
            Work::PairTask(task) => {
                Done::Id(insert_pair_task_on(&self.conn, task).map_err(store_error)?)
            }
            Work::PairTasks(experiment, pairs, redundancy) => Done::Rows(
                insert_pair_tasks_on(&self.conn, *experiment, pairs, *redundancy)
                    .map_err(store_error)?,
            ),
            Work::Presses(batch) => {
                Done::Presses(insert_presses_on(&self.conn, batch).map_err(store_error)?)
            }
            Work::CapPages(extra) => Done::Pages(cap_pages_on(&self.conn, *extra)?),
        })
    }

    fn label(&mut self, label: &NewLabel) -> Result<LabelStored, StoreError> {
        self.load_counts(label.trainer)?;
        let (outcome, task) = insert_label_on(&self.conn, label).map_err(store_error)?;
        if let (LabelInsert::Inserted(_), Some(task)) = (outcome, &task) {
            self.pending
                .entry(label.trainer)
                .or_default()
                .add(task.experiment_id, 1);
        }
        let (labels_in_experiment, labels_overall) = match &task {
            Some(task) => self.counts(label.trainer, task.experiment_id),
            None => (0, 0),
        };
        Ok(LabelStored {
            outcome,
            task,
            labels_in_experiment,
            labels_overall,
        })
    }

    fn lease(&mut self, request: &LeaseRequest) -> Result<Lease, StoreError> {
        if let (Some(experiment), Some(quota)) = (request.experiment, request.quota) {
            self.load_counts(request.trainer)?;
            let (labels, _) = self.counts(request.trainer, experiment);
            if labels >= quota {
                return Ok(Lease::QuotaMet { labels });
            }
        }
        let leased = lease_next_on(&self.conn, request).map_err(store_error)?;
        let task = match leased {
            Some(id) => {
                super::tasks::release_leases_beyond_on(&self.conn, request.trainer, id)
                    .map_err(store_error)?;
                task_on(&self.conn, id).map_err(store_error)?
            }
            None => None,
        };
        Ok(task.map_or(Lease::Nothing, Lease::Task))
    }

    /// Reads a trainer's counts from the table unless they are known.
    fn load_counts(&mut self, trainer: TrainerId) -> Result<(), StoreError> {
        if self.committed.contains_key(&trainer) {
            return Ok(());
        }
        let mut counts = TrainerCounts::default();
        for (experiment, n) in
            super::labels::label_counts_on(&self.conn, trainer).map_err(store_error)?
        {
            counts.add(experiment, n);
        }
        self.committed.insert(trainer, counts);
        Ok(())
    }

    /// Labels of `trainer` in `experiment` and in all, this transaction's included.
    fn counts(&self, trainer: TrainerId, experiment: ExperimentId) -> (i64, i64) {
        let sum = |c: Option<&TrainerCounts>| {
            c.map_or((0, 0), |c| (c.in_experiment(experiment), c.overall))
        };
        let (a, b) = sum(self.committed.get(&trainer));
        let (c, d) = sum(self.pending.get(&trainer));
        (a + c, b + d)
    }
}

/// Sets `PRAGMA max_page_count` on the writer's connection: `extra` pages above its current
/// size, or SQLite's own ceiling for `None`; returns the cap in force.
fn cap_pages_on(conn: &Connection, extra: Option<u64>) -> Result<u64, StoreError> {
    let pages: i64 = conn
        .query_row("PRAGMA page_count", [], |r| r.get(0))
        .map_err(store_error)?;
    let limit = super::backup::page_cap(pages, extra);
    let cap: i64 = conn
        .query_row(&format!("PRAGMA max_page_count = {limit}"), [], |r| {
            r.get(0)
        })
        .map_err(store_error)?;
    Ok(cap as u64)
}

/// An error of the writer's connection, shaped like the pool's so callers see one kind:
/// SQLite's extended result code as the code (13 is a full disk).
#[derive(Debug)]
struct WriterDbError {
    code: i32,
    message: String,
}

impl std::fmt::Display for WriterDbError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "(code: {}) {}", self.code, self.message)
    }
}

impl std::error::Error for WriterDbError {}

impl sqlx::error::DatabaseError for WriterDbError {
    fn message(&self) -> &str {
        &self.message
    }

    fn code(&self) -> Option<std::borrow::Cow<'_, str>> {
        Some(self.code.to_string().into())
    }

    fn as_error(&self) -> &(dyn std::error::Error + Send + Sync + 'static) {
        self
    }

    fn as_error_mut(&mut self) -> &mut (dyn std::error::Error + Send + Sync + 'static) {
        self
    }

    fn into_error(self: Box<Self>) -> Box<dyn std::error::Error + Send + Sync + 'static> {
        self
    }

    fn kind(&self) -> sqlx::error::ErrorKind {
        use rusqlite::ffi;
        match self.code {
            ffi::SQLITE_CONSTRAINT_UNIQUE | ffi::SQLITE_CONSTRAINT_PRIMARYKEY => {
                sqlx::error::ErrorKind::UniqueViolation
            }
            ffi::SQLITE_CONSTRAINT_FOREIGNKEY => sqlx::error::ErrorKind::ForeignKeyViolation,
            ffi::SQLITE_CONSTRAINT_NOTNULL => sqlx::error::ErrorKind::NotNullViolation,
            ffi::SQLITE_CONSTRAINT_CHECK => sqlx::error::ErrorKind::CheckViolation,
            _ => sqlx::error::ErrorKind::Other,
        }
    }
}

/// The store's error for one of the writer connection's.
/// The error each job of a batch another process locked out gets.
fn busy_error() -> StoreError {
    StoreError::Database(Box::new(WriterDbError {
        code: rusqlite::ffi::SQLITE_BUSY,
        message: "the database is locked by another process".into(),
    }))
}

fn store_error(e: rusqlite::Error) -> StoreError {
    match e {
        rusqlite::Error::SqliteFailure(failure, message) => {
            StoreError::Database(Box::new(WriterDbError {
                code: failure.extended_code,
                message: message.unwrap_or_else(|| failure.to_string()),
            }))
        }
        other => StoreError::Protocol(format!("the writer's connection: {other}")),
    }
}

#[cfg(test)]
mod tests {
    use crate::domain::{Choice, ExperimentId, SegmentId, TaskId, TrainerId};
    use crate::store::{
        LabelInsert, NewExperiment, NewLabel, NewSegment, Role, Store, WriterStats,
    };

    struct Fixture {
        _dir: tempfile::TempDir,
        store: Store,
        trainers: Vec<TrainerId>,
        tasks: Vec<TaskId>,
    }

    /// What "an acknowledged label is on disk" rests on: every connection that writes runs
    /// WAL with `synchronous = FULL` (2), so a commit is fsynced before it returns. A
    /// kill -9 test cannot tell FULL from NORMAL (only a power cut can), so this reads them.
    #[tokio::test]
    async fn every_writing_connection_fsyncs_each_commit() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(store.pool())
            .await
            .expect("pragma");
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(store.pool())
            .await
            .expect("pragma");
        assert_eq!((synchronous, mode.as_str()), (2, "wal"), "the pool");
        let writer = super::open(&dir.path().join(crate::store::DB_FILE)).expect("writer");
        let synchronous: i64 = writer
            .query_row("PRAGMA synchronous", [], |r| r.get(0))
            .expect("pragma");
        let mode: String = writer
            .query_row("PRAGMA journal_mode", [], |r| r.get(0))
            .expect("pragma");
        assert_eq!((synchronous, mode.as_str()), (2, "wal"), "the writer");
    }

    /// One experiment, `tasks` pairs wanting one label each, `trainers` trainers.
    async fn fixture(tasks: usize, trainers: usize) -> Fixture {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let experiment = store
            .create_experiment(&NewExperiment {
                name: "writer".into(),
                env_id: "cartpole".into(),
                config_json: "{}".into(),
            })
            .await
            .expect("experiment");
        let mut segments = Vec::new();
        for i in 0..2 {
            let segment = NewSegment {
                policy_version: 1,
                env_seed: 7,
                start_step: i * 20,
                length: 20,
                data_json: "{}".into(),
                true_return: 20.0,
                clip_key: format!("{i:032}"),
                clip_meta_json: "{}".into(),
            };
            segments.push(
                store
                    .insert_segment(experiment, &segment)
                    .await
                    .expect("segment"),
            );
        }
        let pairs: Vec<(SegmentId, SegmentId)> = vec![(segments[0], segments[1]); tasks];
        store
            .insert_pair_tasks(experiment, &pairs, 1)
            .await
            .expect("tasks");
        let mut ids = Vec::new();
        for i in 0..trainers {
            let hash = format!("hash-{i}");
            ids.push(
                store
                    .create_trainer("t", Role::Trainer, &hash)
                    .await
                    .expect("trainer"),
            );
        }
        assert_eq!(
            store.count_tasks(experiment).await.expect("count"),
            tasks as i64
        );
        Fixture {
            _dir: dir,
            store,
            trainers: ids,
            tasks: (1..=tasks as i64).map(TaskId).collect(),
        }
    }

    fn label(task: TaskId, trainer: TrainerId) -> NewLabel {
        NewLabel {
            task,
            trainer,
            choice: Choice::Left,
            response_ms: Some(10),
            idempotency_key: None,
            playback: Default::default(),
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_labels_share_commits_and_every_acknowledged_one_is_stored() {
        let f = fixture(200, 50).await;
        // The fixture's segments and pairs went through the writer too.
        let before = f.store.writer_stats();
        let mut handles = Vec::new();
        for (i, task) in f.tasks.iter().enumerate() {
            let store = f.store.clone();
            let job = label(*task, f.trainers[i % f.trainers.len()]);
            handles.push(tokio::spawn(async move { store.insert_label(&job).await }));
        }
        let mut inserted = 0;
        for handle in handles {
            match handle.await.expect("join").expect("stored") {
                LabelInsert::Inserted(_) => inserted += 1,
                other => panic!("unexpected {other:?}"),
            }
        }
        assert_eq!(inserted, 200);
        let stored = f.store.label_ids(ExperimentId(1)).await.expect("ids");
        assert_eq!(stored.len(), 200);
        let after = f.store.writer_stats();
        let stats = WriterStats {
            commits: after.commits - before.commits,
            jobs: after.jobs - before.jobs,
        };
        assert_eq!(stats.jobs, 200);
        assert!(
            stats.commits < stats.jobs / 2,
            "200 labels sent at once should share commits: {stats:?}"
        );
        // The trigger counted each label on its task: every task is now full.
        assert_eq!(
            f.store
                .count_open_tasks(ExperimentId(1))
                .await
                .expect("open"),
            0
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_failing_job_does_not_take_its_batch_down() {
        let f = fixture(20, 20).await;
        let mut handles = Vec::new();
        for (i, task) in f.tasks.iter().enumerate() {
            let store = f.store.clone();
            // No such trainer: the foreign key refuses this one label.
            let trainer = if i == 7 {
                TrainerId(9_999)
            } else {
                f.trainers[i]
            };
            let job = label(*task, trainer);
            handles.push(tokio::spawn(async move { store.insert_label(&job).await }));
        }
        let mut ok = 0;
        let mut failed = 0;
        for handle in handles {
            match handle.await.expect("join") {
                Ok(LabelInsert::Inserted(_)) => ok += 1,
                Ok(other) => panic!("unexpected {other:?}"),
                Err(_) => failed += 1,
            }
        }
        assert_eq!((ok, failed), (19, 1));
        assert_eq!(
            f.store.label_ids(ExperimentId(1)).await.expect("ids").len(),
            19
        );
    }

    #[tokio::test]
    async fn after_close_a_write_is_refused_not_lost_silently() {
        let f = fixture(2, 1).await;
        let first = f
            .store
            .insert_label(&label(f.tasks[0], f.trainers[0]))
            .await;
        assert!(matches!(first, Ok(LabelInsert::Inserted(_))));
        f.store.close().await;
        let after = f
            .store
            .insert_label(&label(f.tasks[1], f.trainers[0]))
            .await;
        assert!(matches!(after, Err(sqlx::Error::PoolClosed)), "{after:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn label_counts_come_back_exact_even_when_a_batch_is_rolled_back() {
        let f = fixture(30, 3).await;
        let mut handles = Vec::new();
        for (i, task) in f.tasks.iter().take(30).enumerate() {
            let store = f.store.clone();
            // Trainer 0 gives ten labels; one label of trainer 1 names no such trainer, so
            // its batch is rolled back and run again job by job.
            let trainer = match i % 3 {
                1 if i == 4 => TrainerId(9_999),
                n => f.trainers[n],
            };
            let job = label(*task, trainer);
            handles.push(tokio::spawn(async move {
                (trainer, store.store_label(&job).await)
            }));
        }
        let mut seen: Vec<(TrainerId, i64, i64)> = Vec::new();
        for handle in handles {
            let (trainer, stored) = handle.await.expect("join");
            if let Ok(stored) = stored {
                assert!(matches!(stored.outcome, LabelInsert::Inserted(_)));
                assert_eq!(stored.labels_in_experiment, stored.labels_overall);
                seen.push((trainer, stored.labels_in_experiment, stored.labels_overall));
            }
        }
        for (n, trainer) in f.trainers.iter().enumerate() {
            let mut counts: Vec<i64> = seen
                .iter()
                .filter(|(t, _, _)| t == trainer)
                .map(|(_, c, _)| *c)
                .collect();
            counts.sort_unstable();
            let given = if n == 1 { 9 } else { 10 };
            // Each label saw the trainer's count including itself: 1, 2, …, given.
            assert_eq!(counts, (1..=given).collect::<Vec<i64>>(), "trainer {n}");
            assert_eq!(
                f.store
                    .count_labels_by_trainer(*trainer)
                    .await
                    .expect("count"),
                given
            );
        }
    }

    #[tokio::test]
    async fn the_label_backlog_counts_what_lies_before_the_newest_trainable_labels() {
        let f = fixture(6, 1).await;
        let mut ids = Vec::new();
        for (i, task) in f.tasks.iter().enumerate() {
            let choice = if i == 4 {
                Choice::CantTell
            } else {
                Choice::Left
            };
            let stored = f
                .store
                .insert_label(&NewLabel {
                    choice,
                    ..label(*task, f.trainers[0])
                })
                .await
                .expect("label");
            let LabelInsert::Inserted(id) = stored else {
                panic!("{stored:?}");
            };
            ids.push(id);
        }
        // Labels 0-5, label 4 "can't tell": the newest two trainable are 5 and 3, so the
        // three before 3 (all trainable) need not be read.
        let backlog = f.store.label_backlog(ExperimentId(1), 2).await.unwrap();
        assert_eq!(
            backlog,
            crate::store::LabelBacklog {
                before: ids[2],
                labels: 3,
                trainable: 3
            }
        );
        let all = f.store.label_backlog(ExperimentId(1), 10).await.unwrap();
        assert_eq!(
            all,
            crate::store::LabelBacklog {
                before: 0,
                labels: 0,
                trainable: 0
            }
        );
        // One kept, label 5: reading starts after 3, so "can't tell" 4 is read again.
        let one = f.store.label_backlog(ExperimentId(1), 1).await.unwrap();
        assert_eq!((one.before, one.labels, one.trainable), (ids[3], 4, 4));
    }

    #[tokio::test]
    async fn a_trainer_at_the_quota_gets_no_lease() {
        let f = fixture(5, 1).await;
        let trainer = f.trainers[0];
        let request = |quota| crate::store::LeaseRequest {
            trainer,
            experiment: Some(ExperimentId(1)),
            exclude: Vec::new(),
            prefer_gold: false,
            ttl_ms: 60_000,
            quota,
            tab: None,
        };
        for _ in 0..2 {
            let lease = f.store.lease_task(request(Some(2))).await.expect("lease");
            let crate::store::Lease::Task(task) = lease else {
                panic!("expected a task, got {lease:?}");
            };
            f.store
                .insert_label(&label(task.id, trainer))
                .await
                .expect("label");
        }
        let lease = f.store.lease_task(request(Some(2))).await.expect("lease");
        assert!(
            matches!(lease, crate::store::Lease::QuotaMet { labels: 2 }),
            "{lease:?}"
        );
        // Without a quota the same trainer is handed the next task.
        let lease = f.store.lease_task(request(None)).await.expect("lease");
        assert!(matches!(lease, crate::store::Lease::Task(_)), "{lease:?}");
    }
}
