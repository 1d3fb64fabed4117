//! Evaluative feedback: watch clips of the current policy, the good / bad presses given while watching, and who watched how far.

use super::segments::insert_client_segment_on;
use super::{now_ms, NewClientSegment, Store, StoreError};
use crate::domain::{ExperimentId, SegmentId, TrainerId, WatchClipId};

/// A clip for trainers to watch, as the worker makes it.
#[derive(Debug, Clone, PartialEq)]
pub struct NewWatchClip {
    pub policy_version: i64,
    pub h_version: i64,
    /// Playback frames per second of the whole clip.
    pub fps: f64,
    /// Total frames over all its segments.
    pub frames: i64,
    pub steps_per_frame: i64,
    /// Consecutive steps of one episode, in playing order.
    pub segment_ids: Vec<SegmentId>,
}

/// Presses one trainer may store on one clip, per frame of it: a person presses a few
/// times a second, on replays too; one script's 400 presses on an 8-frame clip filled a
/// study's press budget.
pub const MAX_PRESSES_PER_CLIP_FRAME: i64 = 4;

#[derive(Debug, Clone, PartialEq)]
pub struct WatchClipRow {
    pub id: WatchClipId,
    pub experiment_id: ExperimentId,
    pub policy_version: i64,
    pub h_version: i64,
    pub fps: f64,
    pub frames: i64,
    pub steps_per_frame: i64,
    pub segment_ids: Vec<SegmentId>,
    pub created_at: i64,
}

/// One press as it is stored: the value is the server's, looked up in the vocabulary.
#[derive(Debug, Clone, PartialEq)]
pub struct NewPress {
    /// Global frame index within the clip on screen at the key event.
    pub frame: i64,
    pub word: String,
    pub value: f64,
    /// Frames per second shown at the press (clip fps × the trainer's speed).
    pub display_fps: f64,
    /// The browser's wall clock at the key event, Unix ms.
    pub client_at_ms: Option<i64>,
    /// The browser's id for this press; a second press with the same id is a duplicate.
    pub client_event_id: String,
    /// The clip that played to its end right before this pass of the clip, on screen with
    /// no gap (the clip itself when it replayed): the press's credit may reach into it.
    pub after_clip: Option<WatchClipId>,
}

/// What a batch of presses did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PressBatchOutcome {
    /// Stored now.
    pub accepted: usize,
    /// Stored before (the same trainer sent the same client event id): no new row.
    pub duplicates: usize,
    /// Where the trainer stands in the experiment once the batch is in, if it was asked
    /// for ([`Store::insert_presses_reading_standing`]).
    pub standing: Option<Standing>,
}

/// A trainer's work in one experiment: what its quotas count.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Standing {
    /// Labels of pairs they gave.
    pub labels: i64,
    /// Seconds of its clips they watched: each clip once, up to the furthest frame they
    /// reached, at the clip's own rate (replays and slow motion add nothing).
    pub watched_seconds: f64,
}

/// A trainer's [`Standing`] in an experiment, in one statement. The seconds watched are
/// what their views add up to, but no more than the time from their first view's report to
/// their last one plus 5 s (the page reports about a second in, and the first report holds
/// what was watched until then): a page plays at most in real time, so a script that
/// claims whole clips at once is credited what real time allows, not the quota.
const STANDING_SQL: &str =
    "SELECT (SELECT COUNT(*) FROM labels WHERE trainer_id = ?1 AND experiment_id = ?2),
            (SELECT CASE WHEN MIN(v.created_at) IS NULL
                         THEN COALESCE(SUM(v.frames_watched / c.fps), 0.0)
                         ELSE MIN(SUM(v.frames_watched / c.fps),
                                  (MAX(v.updated_at) - MIN(v.created_at)) / 1000.0 + 5.0)
                    END
             FROM watch_views v JOIN watch_clips c ON c.id = v.clip_id
             WHERE v.trainer_id = ?1 AND c.experiment_id = ?2)";

/// One request's presses, as the writer stores them.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct PressBatch {
    pub experiment: ExperimentId,
    pub clip: WatchClipId,
    pub trainer: TrainerId,
    pub presses: Vec<NewPress>,
    pub frames_watched: Option<i64>,
    /// Also read the trainer's [`Standing`] once the batch is in, in the same transaction.
    pub read_standing: bool,
}

/// Inserts a batch of presses and grows the trainer's view of the clip, inside the
/// writer's open transaction.
pub(super) fn insert_presses_on(
    conn: &rusqlite::Connection,
    batch: &PressBatch,
) -> rusqlite::Result<PressBatchOutcome> {
    use rusqlite::params;
    let mut outcome = PressBatchOutcome::default();
    let watched = batch
        .presses
        .iter()
        .map(|p| p.frame + 1)
        .chain(batch.frames_watched)
        .max();
    let Some(watched) = watched else {
        return Ok(outcome);
    };
    let now = now_ms();
    let mut insert = conn.prepare_cached(
        "INSERT INTO presses (experiment_id, clip_id, trainer_id, frame, word, value,
         display_fps, client_at_ms, client_event_id, after_clip_id, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
         ON CONFLICT (trainer_id, client_event_id) DO NOTHING",
    )?;
    for press in &batch.presses {
        let added = insert.execute(params![
            batch.experiment.0,
            batch.clip.0,
            batch.trainer.0,
            press.frame,
            press.word,
            press.value,
            press.display_fps,
            press.client_at_ms,
            press.client_event_id,
            press.after_clip.map(|c| c.0),
            now,
        ])?;
        if added == 1 {
            outcome.accepted += 1;
        } else {
            outcome.duplicates += 1;
        }
    }
    conn.prepare_cached(
        "INSERT INTO watch_views (clip_id, trainer_id, frames_watched, updated_at, created_at)
         VALUES (?1, ?2, ?3, ?4, ?4)
         ON CONFLICT (clip_id, trainer_id) DO UPDATE SET
           frames_watched = MAX(frames_watched, excluded.frames_watched),
           updated_at = excluded.updated_at",
    )?
    .execute(params![batch.clip.0, batch.trainer.0, watched.max(0), now])?;
    if batch.read_standing {
        outcome.standing = Some(conn.prepare_cached(STANDING_SQL)?.query_row(
            params![batch.trainer.0, batch.experiment.0],
            |row| {
                Ok(Standing {
                    labels: row.get(0)?,
                    watched_seconds: row.get(1)?,
                })
            },
        )?);
    }
    Ok(outcome)
}

/// What the worker's stock of watch clips stands at ([`Store::watch_stock`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchStock {
    /// Clips made after the front (all of them while nobody has begun one).
    pub unwatched: i64,
    pub front: Option<WatchFront>,
}

/// The newest clip somebody has begun to watch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchFront {
    pub clip: WatchClipId,
    pub frames: i64,
    pub fps: f64,
    /// The furthest any trainer has got into it (frames reached + 1).
    pub frames_watched: i64,
}

impl WatchFront {
    /// Seconds of the clip left to play for its furthest viewer, at its own rate.
    pub fn seconds_left(&self) -> f64 {
        (self.frames - self.frames_watched).max(0) as f64 / self.fps
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PressRow {
    pub id: i64,
    pub clip_id: WatchClipId,
    pub trainer_id: TrainerId,
    pub frame: i64,
    pub word: String,
    pub value: f64,
    pub display_fps: f64,
    pub client_at_ms: Option<i64>,
    /// See [`NewPress::after_clip`].
    pub after_clip: Option<WatchClipId>,
    pub created_at: i64,
}

type ClipTuple = (i64, i64, i64, i64, f64, i64, i64, String, i64);

const CLIP_COLUMNS: &str = "c.id, c.experiment_id, c.policy_version, c.h_version, c.fps, \
                            c.frames, c.steps_per_frame, c.segment_ids, c.created_at";

fn clip_from(r: ClipTuple) -> Result<WatchClipRow, StoreError> {
    // A clip whose segment list does not parse is a corrupt row: an error, not an empty clip.
    let ids: Vec<i64> = serde_json::from_str(&r.7).map_err(|e| StoreError::Decode(Box::new(e)))?;
    Ok(WatchClipRow {
        id: WatchClipId(r.0),
        experiment_id: ExperimentId(r.1),
        policy_version: r.2,
        h_version: r.3,
        fps: r.4,
        frames: r.5,
        steps_per_frame: r.6,
        segment_ids: ids.into_iter().map(SegmentId).collect(),
        created_at: r.8,
    })
}

/// (clip, trainer, frames watched) rows as ids.
fn views_from(rows: Vec<(i64, i64, i64)>) -> Vec<(WatchClipId, TrainerId, i64)> {
    rows.into_iter()
        .map(|(c, t, n)| (WatchClipId(c), TrainerId(t), n))
        .collect()
}

type PressTuple = (
    i64,
    i64,
    i64,
    i64,
    String,
    f64,
    f64,
    Option<i64>,
    Option<i64>,
    i64,
);

fn press_from(r: PressTuple) -> PressRow {
    PressRow {
        id: r.0,
        clip_id: WatchClipId(r.1),
        trainer_id: TrainerId(r.2),
        frame: r.3,
        word: r.4,
        value: r.5,
        display_fps: r.6,
        client_at_ms: r.7,
        after_clip: r.8.map(WatchClipId),
        created_at: r.9,
    }
}

impl Store {
    pub async fn insert_watch_clip(
        &self,
        experiment: ExperimentId,
        clip: &NewWatchClip,
    ) -> Result<WatchClipId, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let segment_ids =
            serde_json::to_string(&clip.segment_ids.iter().map(|s| s.0).collect::<Vec<i64>>())
                .map_err(|e| StoreError::Encode(Box::new(e)))?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO watch_clips (experiment_id, policy_version, h_version, fps, frames,
             steps_per_frame, segment_ids, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(experiment.0)
        .bind(clip.policy_version)
        .bind(clip.h_version)
        .bind(clip.fps)
        .bind(clip.frames)
        .bind(clip.steps_per_frame)
        .bind(segment_ids)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(WatchClipId(id))
    }

    /// An experiment's watch clips after clip id `after`, oldest first, at most `limit`
    /// (`clicker export --watch-clips`).
    pub async fn watch_clips_after(
        &self,
        experiment: ExperimentId,
        after: i64,
        limit: i64,
    ) -> Result<Vec<WatchClipRow>, StoreError> {
        let sql = format!(
            "SELECT {CLIP_COLUMNS} FROM watch_clips c WHERE c.experiment_id = ? AND c.id > ?
             ORDER BY c.id LIMIT ?"
        );
        let rows: Vec<ClipTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(experiment.0)
            .bind(after)
            .bind(limit)
            .fetch_all(self.pool())
            .await?;
        rows.into_iter().map(clip_from).collect()
    }

    pub async fn watch_clip(&self, id: WatchClipId) -> Result<Option<WatchClipRow>, StoreError> {
        let sql = format!("SELECT {CLIP_COLUMNS} FROM watch_clips c WHERE c.id = ?");
        let row: Option<ClipTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(id.0)
            .fetch_optional(self.pool())
            .await?;
        row.map(clip_from).transpose()
    }

    /// The clip `trainer` should watch next in `experiment` (see
    /// [`Store::next_watch_clip_except`]), with nothing excluded, or `None`.
    pub async fn next_watch_clip(
        &self,
        experiment: ExperimentId,
        trainer: TrainerId,
        max_lag: usize,
    ) -> Result<Option<WatchClipRow>, StoreError> {
        self.next_watch_clip_except(experiment, trainer, &[], max_lag)
            .await
    }

    /// The clip `trainer` should watch next in `experiment`, never one they watched or one
    /// in `exclude` (e.g. what their page plays, whose view may not be recorded yet), or
    /// `None`. The watched episode goes on from clip to clip, so after the newest clip the
    /// trainer watched or excludes comes the one made right after it, as long as at most
    /// `max_lag` clips are newer than that one. A trainer new to the experiment, or further
    /// behind, gets the newest clip (the latest policy).
    pub async fn next_watch_clip_except(
        &self,
        experiment: ExperimentId,
        trainer: TrainerId,
        exclude: &[WatchClipId],
        max_lag: usize,
    ) -> Result<Option<WatchClipRow>, StoreError> {
        let exclude_json = serde_json::to_string(&exclude.iter().map(|c| c.0).collect::<Vec<_>>())
            .map_err(|e| StoreError::Encode(Box::new(e)))?;
        // `top`, the experiment's newest `max_lag` + 2 clips, each marked if the trainer
        // watched or excludes it: the one after the newest such can only be taken when it
        // lies among them. `following` is that one; failing it, the newest unwatched clip.
        let sql = format!(
            "WITH
             top(id, seen) AS (SELECT c.id,
                 EXISTS (SELECT 1 FROM watch_views v WHERE v.clip_id = c.id AND v.trainer_id = ?2)
                 OR c.id IN (SELECT value FROM json_each(?3))
                 FROM watch_clips c WHERE c.experiment_id = ?1 ORDER BY c.id DESC LIMIT ?4 + 2),
             following(id) AS (SELECT MIN(id) FROM top
                 WHERE NOT seen AND id > (SELECT MAX(id) FROM top WHERE seen))
             SELECT {CLIP_COLUMNS} FROM watch_clips c WHERE c.id = COALESCE(
                 (SELECT f.id FROM following f WHERE (SELECT COUNT(*) FROM top WHERE id > f.id) <= ?4),
                 (SELECT n.id FROM watch_clips n WHERE n.experiment_id = ?1
                  AND NOT EXISTS (SELECT 1 FROM watch_views v WHERE v.clip_id = n.id AND v.trainer_id = ?2)
                  AND n.id NOT IN (SELECT value FROM json_each(?3))
                  ORDER BY n.id DESC LIMIT 1))"
        );
        let row: Option<ClipTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(experiment.0)
            .bind(trainer.0)
            .bind(exclude_json)
            .bind(max_lag as i64)
            .fetch_optional(self.pool())
            .await?;
        row.map(clip_from).transpose()
    }

    /// Clips nobody has watched yet, made after the newest clip somebody has begun to watch
    /// (the page reports a clip's first second): the stock the worker keeps `watch_ahead`
    /// deep.
    pub async fn count_unwatched_clips(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        Ok(self.watch_stock(experiment).await?.unwatched)
    }

    /// In one query: the clips made after the newest one somebody has begun to watch, and
    /// that one (the front) with the furthest any trainer has got into it, which says how
    /// soon the clip after it is needed.
    pub async fn watch_stock(&self, experiment: ExperimentId) -> Result<WatchStock, StoreError> {
        type Row = (i64, Option<i64>, Option<i64>, Option<f64>, Option<i64>);
        let (unwatched, id, frames, fps, frames_watched): Row = sqlx::query_as(
            "WITH front(id) AS (SELECT MAX(v.clip_id) FROM watch_views v
                                JOIN watch_clips w ON w.id = v.clip_id
                                WHERE w.experiment_id = ?1)
             SELECT (SELECT COUNT(*) FROM watch_clips n WHERE n.experiment_id = ?1
                     AND n.id > COALESCE((SELECT id FROM front), 0)),
                    c.id, c.frames, c.fps,
                    (SELECT MAX(v.frames_watched) FROM watch_views v WHERE v.clip_id = c.id)
             FROM (SELECT 1) LEFT JOIN watch_clips c ON c.id = (SELECT id FROM front)",
        )
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await?;
        let front = match (id, frames, fps, frames_watched) {
            (Some(id), Some(frames), Some(fps), Some(frames_watched)) => Some(WatchFront {
                clip: WatchClipId(id),
                frames,
                fps,
                frames_watched,
            }),
            _ => None,
        };
        Ok(WatchStock { unwatched, front })
    }

    /// Stores a batch of presses on one clip and how far the trainer watched it, in one
    /// transaction of the group-committing writer (acknowledged only after the commit). A
    /// press whose client event id this trainer sent before is a duplicate and makes no row.
    /// The view's frames watched only grows: the larger of the stored one, `frames_watched`
    /// and the last pressed frame + 1.
    pub async fn insert_presses(
        &self,
        experiment: ExperimentId,
        clip: WatchClipId,
        trainer: TrainerId,
        presses: &[NewPress],
        frames_watched: Option<i64>,
    ) -> Result<PressBatchOutcome, StoreError> {
        self.store_presses(experiment, clip, trainer, presses, frames_watched, false)
            .await
    }

    /// [`Store::insert_presses`], with the trainer's [`Standing`] after the batch read in
    /// the same transaction (what a watch quota needs on every report, without a query of
    /// its own). `standing` is `None` for a batch with nothing to store.
    pub async fn insert_presses_reading_standing(
        &self,
        experiment: ExperimentId,
        clip: WatchClipId,
        trainer: TrainerId,
        presses: &[NewPress],
        frames_watched: Option<i64>,
    ) -> Result<PressBatchOutcome, StoreError> {
        self.store_presses(experiment, clip, trainer, presses, frames_watched, true)
            .await
    }

    async fn store_presses(
        &self,
        experiment: ExperimentId,
        clip: WatchClipId,
        trainer: TrainerId,
        presses: &[NewPress],
        frames_watched: Option<i64>,
        read_standing: bool,
    ) -> Result<PressBatchOutcome, StoreError> {
        if presses.is_empty() && frames_watched.is_none() {
            return Ok(PressBatchOutcome::default());
        }
        self.writer()
            .insert_presses(PressBatch {
                experiment,
                clip,
                trainer,
                presses: presses.to_vec(),
                frames_watched,
                read_standing,
            })
            .await
    }

    /// A trainer's [`Standing`] in an experiment.
    pub async fn standing(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
    ) -> Result<Standing, StoreError> {
        let (labels, watched_seconds): (i64, f64) = sqlx::query_as(STANDING_SQL)
            .bind(trainer.0)
            .bind(experiment.0)
            .fetch_one(self.pool())
            .await?;
        Ok(Standing {
            labels,
            watched_seconds,
        })
    }

    /// Presses of `experiment` with id > `after_id`, oldest first (a cursor for export and
    /// for the learner).
    pub async fn presses_after(
        &self,
        experiment: ExperimentId,
        after_id: i64,
        limit: i64,
    ) -> Result<Vec<PressRow>, StoreError> {
        let rows: Vec<PressTuple> = sqlx::query_as(
            "SELECT id, clip_id, trainer_id, frame, word, value, display_fps, client_at_ms,
             after_clip_id, created_at FROM presses WHERE experiment_id = ? AND id > ?
             ORDER BY id LIMIT ?",
        )
        .bind(experiment.0)
        .bind(after_id)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        Ok(rows.into_iter().map(press_from).collect())
    }

    /// Every (clip, trainer, frames watched) of `experiment`, by clip then trainer.
    pub async fn watch_views(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<(WatchClipId, TrainerId, i64)>, StoreError> {
        let rows: Vec<(i64, i64, i64)> = sqlx::query_as(
            "SELECT v.clip_id, v.trainer_id, v.frames_watched FROM watch_views v
             JOIN watch_clips c ON c.id = v.clip_id WHERE c.experiment_id = ?
             ORDER BY v.clip_id, v.trainer_id",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        Ok(views_from(rows))
    }

    /// The (clip, trainer, frames watched) of the given clips only, by clip then trainer: what
    /// the worker reads for SABL each refit, which must not grow with every view ever made.
    pub async fn views_of_clips(
        &self,
        clips: &[WatchClipId],
    ) -> Result<Vec<(WatchClipId, TrainerId, i64)>, StoreError> {
        if clips.is_empty() {
            return Ok(Vec::new());
        }
        // A JSON array of integers, for json_each.
        let ids = format!(
            "[{}]",
            clips
                .iter()
                .map(|c| c.0.to_string())
                .collect::<Vec<_>>()
                .join(",")
        );
        let rows: Vec<(i64, i64, i64)> = sqlx::query_as(
            "SELECT clip_id, trainer_id, frames_watched FROM watch_views
             WHERE clip_id IN (SELECT value FROM json_each(?)) ORDER BY clip_id, trainer_id",
        )
        .bind(ids)
        .fetch_all(self.pool())
        .await?;
        Ok(views_from(rows))
    }

    pub async fn count_presses(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM presses WHERE experiment_id = ?")
            .bind(experiment.0)
            .fetch_one(self.pool())
            .await
    }

    /// How many of `trainer`'s presses on one clip are stored under ids other than
    /// `batch_ids` (a retried batch's own presses are not counted against it).
    pub async fn presses_on_clip_besides(
        &self,
        trainer: TrainerId,
        clip: WatchClipId,
        batch_ids: &[&str],
    ) -> Result<i64, StoreError> {
        let ids = serde_json::to_string(batch_ids)
            .map_err(|e| StoreError::Configuration(e.to_string().into()))?;
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM presses WHERE clip_id = ?1 AND trainer_id = ?2
                AND client_event_id NOT IN (SELECT value FROM json_each(?3))",
        )
        .bind(clip.0)
        .bind(trainer.0)
        .bind(ids)
        .fetch_one(self.pool())
        .await
    }

    /// Presses one trainer gave in one experiment.
    pub async fn count_presses_by(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
    ) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM presses WHERE trainer_id = ? AND experiment_id = ?",
        )
        .bind(trainer.0)
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await
    }

    /// Presses of `experiment` per word, the most pressed first.
    pub async fn press_counts_by_word(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<(String, i64)>, StoreError> {
        sqlx::query_as(
            "SELECT word, COUNT(*) FROM presses WHERE experiment_id = ?
             GROUP BY word ORDER BY COUNT(*) DESC, word",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await
    }

    pub async fn count_watch_clips(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM watch_clips WHERE experiment_id = ?")
            .bind(experiment.0)
            .fetch_one(self.pool())
            .await
    }

    /// The Ĥ version of the newest watch clip of `experiment`, if it has any.
    pub async fn latest_h_version(
        &self,
        experiment: ExperimentId,
    ) -> Result<Option<i64>, StoreError> {
        sqlx::query_scalar(
            "SELECT h_version FROM watch_clips WHERE experiment_id = ? ORDER BY id DESC LIMIT 1",
        )
        .bind(experiment.0)
        .fetch_optional(self.pool())
        .await
    }

    /// Stores a client's uploaded clip as a segment and a watch clip that plays it, in one
    /// transaction: an upload either makes both rows or neither.
    pub async fn insert_client_watch_clip(
        &self,
        experiment: ExperimentId,
        segment: &NewClientSegment,
        fps: f64,
    ) -> Result<(SegmentId, WatchClipId), StoreError> {
        let _write = self.write_gate().await;
        let now = now_ms();
        let mut tx = self.pool().begin().await?;
        let segment_id = insert_client_segment_on(&mut *tx, experiment, segment, now).await?;
        let clip_id: i64 = sqlx::query_scalar(
            "INSERT INTO watch_clips (experiment_id, policy_version, h_version, fps, frames,
             steps_per_frame, segment_ids, created_at) VALUES (?, 0, 0, ?, ?, 1, ?, ?) RETURNING id",
        )
        .bind(experiment.0)
        .bind(fps)
        .bind(segment.length)
        .bind(format!("[{}]", segment_id.0))
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok((segment_id, WatchClipId(clip_id)))
    }

    /// The watch clip of `experiment` that plays `segment`, if one does.
    pub async fn watch_clip_playing(
        &self,
        experiment: ExperimentId,
        segment: SegmentId,
    ) -> Result<Option<WatchClipId>, StoreError> {
        let id: Option<i64> = sqlx::query_scalar(
            "SELECT w.id FROM watch_clips w, json_each(w.segment_ids) j
             WHERE w.experiment_id = ? AND j.value = ? LIMIT 1",
        )
        .bind(experiment.0)
        .bind(segment.0)
        .fetch_optional(self.pool())
        .await?;
        Ok(id.map(WatchClipId))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{NewExperiment, NewSegment, Role};

    struct Fixture {
        _dir: tempfile::TempDir,
        store: Store,
        experiment: ExperimentId,
        segments: Vec<SegmentId>,
        alice: TrainerId,
        bob: TrainerId,
    }

    async fn fixture() -> Fixture {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let experiment = store
            .create_experiment(&NewExperiment {
                name: "watch-me".into(),
                env_id: "cartpole".into(),
                config_json: "{}".into(),
            })
            .await
            .expect("experiment");
        let mut segments = Vec::new();
        for i in 0..3 {
            let id = store
                .insert_segment(
                    experiment,
                    &NewSegment {
                        policy_version: 1,
                        env_seed: 7,
                        start_step: i * 20,
                        length: 20,
                        data_json: "{}".into(),
                        true_return: 20.0,
                        clip_key: format!("{i:032}"),
                        clip_meta_json: "{}".into(),
                    },
                )
                .await
                .expect("segment");
            segments.push(id);
        }
        let alice = store
            .create_trainer("alice", Role::Trainer, "hash-a")
            .await
            .expect("alice");
        let bob = store
            .create_trainer("bob", Role::Trainer, "hash-b")
            .await
            .expect("bob");
        Fixture {
            _dir: dir,
            store,
            experiment,
            segments,
            alice,
            bob,
        }
    }

    fn clip(f: &Fixture, policy_version: i64) -> NewWatchClip {
        NewWatchClip {
            policy_version,
            h_version: policy_version * 10,
            fps: 12.5,
            frames: 60,
            steps_per_frame: 2,
            segment_ids: f.segments.clone(),
        }
    }

    fn press(id: &str, frame: i64, word: &str, value: f64) -> NewPress {
        NewPress {
            frame,
            word: word.into(),
            value,
            display_fps: 12.5,
            client_at_ms: Some(1_700_000_000_000 + frame),
            client_event_id: id.into(),
            after_clip: None,
        }
    }

    #[tokio::test]
    async fn a_watch_clip_reads_back_as_written() {
        let f = fixture().await;
        let id = f
            .store
            .insert_watch_clip(f.experiment, &clip(&f, 3))
            .await
            .unwrap();
        let row = f.store.watch_clip(id).await.unwrap().expect("stored");
        assert_eq!(row.experiment_id, f.experiment);
        assert_eq!((row.policy_version, row.h_version), (3, 30));
        assert_eq!((row.fps, row.frames, row.steps_per_frame), (12.5, 60, 2));
        assert_eq!(row.segment_ids, f.segments);
        assert!(row.created_at > 0);
        assert_eq!(f.store.watch_clip(WatchClipId(999)).await.unwrap(), None);
        assert_eq!(
            f.store.latest_h_version(f.experiment).await.unwrap(),
            Some(30)
        );
        assert_eq!(f.store.count_watch_clips(f.experiment).await.unwrap(), 1);
    }

    #[tokio::test]
    async fn each_trainer_gets_the_newest_clip_they_have_not_watched() {
        let f = fixture().await;
        let s = &f.store;
        assert_eq!(
            s.next_watch_clip(f.experiment, f.alice, 3).await.unwrap(),
            None
        );
        let old = s
            .insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        let new = s
            .insert_watch_clip(f.experiment, &clip(&f, 2))
            .await
            .unwrap();
        let next = |t| async move {
            s.next_watch_clip(f.experiment, t, 3)
                .await
                .unwrap()
                .map(|c| c.id)
        };
        assert_eq!(next(f.alice).await, Some(new));
        s.insert_presses(f.experiment, new, f.alice, &[], Some(10))
            .await
            .unwrap();
        assert_eq!(next(f.alice).await, Some(old), "then the older one");
        assert_eq!(next(f.bob).await, Some(new), "bob has watched nothing");
        let except = s
            .next_watch_clip_except(f.experiment, f.bob, &[new], 3)
            .await
            .unwrap()
            .map(|c| c.id);
        assert_eq!(except, Some(old));
        s.insert_presses(f.experiment, old, f.alice, &[], Some(0))
            .await
            .unwrap();
        assert_eq!(next(f.alice).await, None);
    }

    #[tokio::test]
    async fn unwatched_clips_are_those_after_the_newest_watched_one() {
        let f = fixture().await;
        let s = &f.store;
        let a = s
            .insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        let b = s
            .insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        s.insert_watch_clip(f.experiment, &clip(&f, 2))
            .await
            .unwrap();
        assert_eq!(s.count_unwatched_clips(f.experiment).await.unwrap(), 3);
        s.insert_presses(f.experiment, a, f.bob, &[], Some(5))
            .await
            .unwrap();
        assert_eq!(s.count_unwatched_clips(f.experiment).await.unwrap(), 2);
        // Watching b makes a (older, skipped) stale too: only the clip after b is ahead.
        s.insert_presses(f.experiment, b, f.alice, &[], Some(5))
            .await
            .unwrap();
        assert_eq!(s.count_unwatched_clips(f.experiment).await.unwrap(), 1);
        // The front is b, as far as its furthest viewer got; a's views do not count.
        s.insert_presses(f.experiment, a, f.alice, &[], Some(9))
            .await
            .unwrap();
        s.insert_presses(f.experiment, b, f.bob, &[], Some(7))
            .await
            .unwrap();
        let stock = s.watch_stock(f.experiment).await.unwrap();
        assert_eq!(stock.unwatched, 1);
        let front = stock.front.unwrap();
        assert_eq!((front.clip, front.frames_watched), (b, 7));
        assert_eq!(front.frames, clip(&f, 1).frames);
    }

    #[tokio::test]
    async fn nobody_has_begun_a_clip_so_there_is_no_front() {
        let f = fixture().await;
        let s = &f.store;
        s.insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        let stock = s.watch_stock(f.experiment).await.unwrap();
        assert_eq!((stock.unwatched, stock.front), (1, None));
    }

    #[tokio::test]
    async fn a_retried_batch_counts_duplicates_and_writes_no_second_row() {
        let f = fixture().await;
        let s = &f.store;
        let c = s
            .insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        let batch = [press("e1", 4, "good", 1.0), press("e2", 30, "bad", -1.0)];
        let first = s
            .insert_presses(f.experiment, c, f.alice, &batch, Some(20))
            .await
            .unwrap();
        assert_eq!(
            first,
            PressBatchOutcome {
                accepted: 2,
                duplicates: 0,
                standing: None,
            }
        );
        let again = s
            .insert_presses(f.experiment, c, f.alice, &batch, Some(12))
            .await
            .unwrap();
        assert_eq!(
            again,
            PressBatchOutcome {
                accepted: 0,
                duplicates: 2,
                standing: None,
            }
        );
        // The same client id from another trainer is another press.
        let bobs = s
            .insert_presses(f.experiment, c, f.bob, &batch[..1], None)
            .await
            .unwrap();
        assert_eq!(bobs.accepted, 1);
        assert_eq!(s.count_presses(f.experiment).await.unwrap(), 3);
        assert_eq!(s.count_presses_by(f.alice, f.experiment).await.unwrap(), 2);
        let rows = s.presses_after(f.experiment, 0, 10).await.unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(
            (
                rows[0].clip_id,
                rows[0].trainer_id,
                rows[0].frame,
                rows[0].word.as_str(),
                rows[0].value
            ),
            (c, f.alice, 4, "good", 1.0)
        );
        assert_eq!(rows[0].client_at_ms, Some(1_700_000_000_004));
        assert_eq!(rows[1].display_fps, 12.5);
        let page = s.presses_after(f.experiment, rows[0].id, 1).await.unwrap();
        assert_eq!(page.len(), 1);
        assert_eq!(page[0].id, rows[1].id);
        // Frames watched only grows: 31 from alice's press on frame 30, not her later 12.
        let views = s.watch_views(f.experiment).await.unwrap();
        assert_eq!(views, vec![(c, f.alice, 31), (c, f.bob, 5)]);
        assert_eq!(s.views_of_clips(&[c]).await.unwrap(), views);
        assert!(s
            .views_of_clips(&[WatchClipId(c.0 + 1000)])
            .await
            .unwrap()
            .is_empty());
        assert!(s.views_of_clips(&[]).await.unwrap().is_empty());
        let by_word = s.press_counts_by_word(f.experiment).await.unwrap();
        assert_eq!(
            by_word,
            vec![("good".to_string(), 2), ("bad".to_string(), 1)]
        );
        // Alice reached frame 31 of the 12.5 fps clip (pressed on frame 30): 2.48 s watched;
        // a second clip's 25 frames add 2 s. The writer reads it in the batch's transaction.
        let d = s
            .insert_watch_clip(f.experiment, &clip(&f, 2))
            .await
            .unwrap();
        let read = s
            .insert_presses_reading_standing(f.experiment, d, f.alice, &[], Some(25))
            .await
            .unwrap();
        let standing = read.standing.expect("asked for");
        assert_eq!(standing.labels, 0);
        assert!(
            (standing.watched_seconds - 4.48).abs() < 1e-9,
            "{standing:?}"
        );
        assert_eq!(s.standing(f.alice, f.experiment).await.unwrap(), standing);
    }

    #[tokio::test]
    async fn an_empty_batch_without_frames_watched_writes_nothing() {
        let f = fixture().await;
        let c = f
            .store
            .insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        let outcome = f
            .store
            .insert_presses(f.experiment, c, f.alice, &[], None)
            .await
            .unwrap();
        assert_eq!(outcome, PressBatchOutcome::default());
        assert!(f.store.watch_views(f.experiment).await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn a_failing_batch_leaves_no_half_written_rows() {
        let f = fixture().await;
        let c = f
            .store
            .insert_watch_clip(f.experiment, &clip(&f, 1))
            .await
            .unwrap();
        // The second press breaks the table's CHECK: the first must not stay behind.
        let batch = [press("ok", 1, "good", 1.0), press("bad", -3, "good", 1.0)];
        assert!(f
            .store
            .insert_presses(f.experiment, c, f.alice, &batch, Some(2))
            .await
            .is_err());
        assert_eq!(f.store.count_presses(f.experiment).await.unwrap(), 0);
        assert!(f.store.watch_views(f.experiment).await.unwrap().is_empty());
    }
}
