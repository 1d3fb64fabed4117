//! The one writer: labels and leases queue here and are group-committed, many to a transaction, each answered only once the commit holding it is fsynced.
//!
//! SQLite takes one writer at a time. Many connections writing at once wait on each other
//! with sleeps (the busy handler) and fsync once per row; one connection that drains a
//! queue writes a whole batch under one lock and one fsync, so durability and throughput
//! stop fighting. Reads stay on the pool (WAL lets them run beside the writer).

use super::labels::{insert_label_in, LabelInsert, NewLabel};
use super::tasks::{lease_next_in, LeaseRequest};
use super::StoreError;
use crate::domain::TaskId;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection, SqliteConnection};
use std::sync::Arc;
use tokio::sync::{mpsc, oneshot, Mutex};

/// Most jobs committed in one transaction: bounds how long one commit holds the lock.
const MAX_BATCH: usize = 512;
/// Jobs waiting beyond this make senders wait (backpressure, not unbounded memory).
const QUEUE: usize = 8192;

/// A handle to the writer task; cheap to clone.
#[derive(Clone, Debug)]
pub(super) struct Writer {
    queue: mpsc::Sender<Message>,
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
        tokio::spawn(run(conn, jobs, gate));
        Ok(Writer { queue })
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

async fn run(mut conn: SqliteConnection, mut queue: mpsc::Receiver<Message>, gate: Arc<Mutex<()>>) {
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
            commit(&mut conn, &mut batch).await;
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
async fn commit(conn: &mut SqliteConnection, batch: &mut Vec<Job>) {
    if batch.len() > 1 {
        if let Ok(results) = run_together(conn, batch).await {
            for (job, done) in batch.drain(..).zip(results) {
                let _ = job.reply.send(Ok(done));
            }
            return;
        }
    }
    for job in batch.drain(..) {
        let result = run_alone(conn, &job.work).await;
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
