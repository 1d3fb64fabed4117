//! The one writer: labels and leases queue here and are group-committed, many to a transaction, each answered only once the commit holding it is fsynced.

use super::labels::{insert_label_in, LabelInsert, NewLabel};
use super::tasks::{lease_next_in, LeaseRequest};
use super::StoreError;
use crate::domain::TaskId;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection, SqliteConnection};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::sync::{mpsc, oneshot, Mutex};

/// Most jobs committed in one transaction: bounds how long one commit holds the lock.
const MAX_BATCH: usize = 512;
/// Jobs waiting beyond this make senders wait (backpressure, not unbounded memory).
const QUEUE: usize = 8192;

/// A handle to the writer task; cheap to clone.
///
/// SQLite takes one writer at a time. Many connections writing at once wait on each other
/// with sleeps (the busy handler) and fsync once per row; one connection that drains a
/// queue writes a whole batch under one lock and one fsync, so durability and throughput
/// stop fighting. Reads stay on the pool (WAL lets them run beside the writer).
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
    /// `PRAGMA max_page_count` on the writer's connection: `extra` pages above the current
    /// size, or SQLite's ceiling for `None` (tests of a full disk).
    CapPages(Option<u64>),
}

#[derive(Debug)]
enum Done {
    Label(LabelInsert),
    Lease(Option<TaskId>),
    Pages(u64),
}

#[derive(Debug)]
struct Job {
    work: Work,
    reply: oneshot::Sender<Result<Done, StoreError>>,
}

#[derive(Debug)]
enum Message {
    Job(Job),
    /// Finish what is queued before this, close the connection, then answer.
    Close(oneshot::Sender<()>),
}

impl Writer {
    /// Opens the writer's own connection and starts its task on the current runtime.
    pub(super) async fn start(
        options: &SqliteConnectOptions,
        gate: Arc<Mutex<()>>,
    ) -> Result<Writer, StoreError> {
        let conn = options.connect().await?;
        let (queue, jobs) = mpsc::channel(QUEUE);
        let stats = Arc::new(Counters::default());
        tokio::spawn(run(conn, jobs, gate, stats.clone()));
        Ok(Writer { queue, stats })
    }

    pub(super) fn stats(&self) -> WriterStats {
        WriterStats {
            commits: self.stats.commits.load(Ordering::Relaxed),
            jobs: self.stats.jobs.load(Ordering::Relaxed),
        }
    }

    pub(super) async fn insert_label(&self, label: NewLabel) -> Result<LabelInsert, StoreError> {
        match self.submit(Work::Label(label)).await? {
            Done::Label(outcome) => Ok(outcome),
            _ => Err(mismatch()),
        }
    }

    pub(super) async fn lease(&self, request: LeaseRequest) -> Result<Option<TaskId>, StoreError> {
        match self.submit(Work::Lease(request)).await? {
            Done::Lease(task) => Ok(task),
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
            .send(Message::Job(Job { work, reply }))
            .await
            .map_err(|_| StoreError::PoolClosed)?;
        answer.await.map_err(|_| StoreError::PoolClosed)?
    }
}

fn mismatch() -> StoreError {
    StoreError::Protocol("the writer answered a job with another job's result".into())
}

async fn run(
    mut conn: SqliteConnection,
    mut queue: mpsc::Receiver<Message>,
    gate: Arc<Mutex<()>>,
    stats: Arc<Counters>,
) {
    let mut batch: Vec<Job> = Vec::with_capacity(MAX_BATCH);
    let mut closing = None;
    while let Some(message) = queue.recv().await {
        match message {
            Message::Job(job) => batch.push(job),
            Message::Close(done) => closing = Some(done),
        }
        while closing.is_none() && batch.len() < MAX_BATCH {
            match queue.try_recv() {
                Ok(Message::Job(job)) => batch.push(job),
                Ok(Message::Close(done)) => closing = Some(done),
                Err(_) => break,
            }
        }
        if !batch.is_empty() {
            let _write = gate.lock().await;
            // Jobs that queued while the gate was taken join this batch.
            while closing.is_none() && batch.len() < MAX_BATCH {
                match queue.try_recv() {
                    Ok(Message::Job(job)) => batch.push(job),
                    Ok(Message::Close(done)) => closing = Some(done),
                    Err(_) => break,
                }
            }
            commit(&mut conn, &mut batch, &stats).await;
        }
        if let Some(done) = closing.take() {
            queue.close();
            // Jobs sent before the queue closed still get an answer.
            while let Ok(Message::Job(job)) = queue.try_recv() {
                let _ = job.reply.send(Err(StoreError::PoolClosed));
            }
            let _ = conn.close().await;
            let _ = done.send(());
            return;
        }
    }
    let _ = conn.close().await;
}

/// Commits a batch in one transaction and answers every job. If any job or the commit
/// fails, the batch is rolled back and each job runs alone, so one bad job cannot take the
/// others down and no answer claims what was not committed.
async fn commit(conn: &mut SqliteConnection, batch: &mut Vec<Job>, stats: &Counters) {
    if batch.len() > 1 {
        if let Ok(results) = run_together(conn, batch).await {
            stats.commits.fetch_add(1, Ordering::Relaxed);
            stats
                .jobs
                .fetch_add(results.len() as u64, Ordering::Relaxed);
            for (job, done) in batch.drain(..).zip(results) {
                let _ = job.reply.send(Ok(done));
            }
            return;
        }
    }
    for job in batch.drain(..) {
        let result = run_alone(conn, &job.work).await;
        if result.is_ok() {
            stats.commits.fetch_add(1, Ordering::Relaxed);
            stats.jobs.fetch_add(1, Ordering::Relaxed);
        }
        let _ = job.reply.send(result);
    }
}

async fn run_together(conn: &mut SqliteConnection, batch: &[Job]) -> Result<Vec<Done>, StoreError> {
    let mut tx = conn.begin_with("BEGIN IMMEDIATE").await?;
    let mut results = Vec::with_capacity(batch.len());
    for job in batch {
        match execute(&mut tx, &job.work).await {
            Ok(done) => results.push(done),
            Err(e) => {
                let _ = tx.rollback().await;
                return Err(e);
            }
        }
    }
    tx.commit().await?;
    Ok(results)
}

async fn run_alone(conn: &mut SqliteConnection, work: &Work) -> Result<Done, StoreError> {
    let mut tx = conn.begin_with("BEGIN IMMEDIATE").await?;
    match execute(&mut tx, work).await {
        Ok(done) => {
            tx.commit().await?;
            Ok(done)
        }
        Err(e) => {
            let _ = tx.rollback().await;
            Err(e)
        }
    }
}

async fn execute(conn: &mut SqliteConnection, work: &Work) -> Result<Done, StoreError> {
    Ok(match work {
        Work::Label(label) => Done::Label(insert_label_in(conn, label).await?),
        Work::Lease(request) => Done::Lease(lease_next_in(conn, request).await?),
        Work::CapPages(extra) => Done::Pages(cap_pages_in(conn, *extra).await?),
    })
}

/// Sets `PRAGMA max_page_count` on one connection: `extra` pages above its current size, or
/// SQLite's own ceiling for `None`; returns the cap in force.
pub(super) async fn cap_pages_in(
    conn: &mut SqliteConnection,
    extra: Option<u64>,
) -> Result<u64, StoreError> {
    let pages: i64 = sqlx::query_scalar("PRAGMA page_count")
        .fetch_one(&mut *conn)
        .await?;
    // SQLite's own ceiling; it refuses a cap below the current size anyway.
    let limit = match extra {
        Some(extra) => pages as u64 + extra,
        None => 4_294_967_294,
    };
    let sql = format!("PRAGMA max_page_count = {limit}");
    Ok(sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(sql))
        .fetch_one(&mut *conn)
        .await? as u64)
}

#[cfg(test)]
mod tests {
    use crate::domain::{Choice, ExperimentId, SegmentId, TaskId, TrainerId};
    use crate::store::{LabelInsert, NewExperiment, NewLabel, NewSegment, Role, Store};

    struct Fixture {
        _dir: tempfile::TempDir,
        store: Store,
        trainers: Vec<TrainerId>,
        tasks: Vec<TaskId>,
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
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_labels_share_commits_and_every_acknowledged_one_is_stored() {
        let f = fixture(200, 50).await;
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
        let stats = f.store.writer_stats();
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
}
