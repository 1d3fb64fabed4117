//! Trainer quality: per-trainer label counts, accuracy on gold tasks, agreement with other trainers and response times.

use super::{Store, StoreError, TrainerStatus};
use crate::domain::{ExperimentId, TrainerId};
use serde::Serialize;
use std::collections::HashMap;

/// One trainer's record in one experiment.
#[derive(Debug, Clone, Serialize)]
pub struct TrainerStats {
    pub trainer_id: TrainerId,
    /// The admin token's own labels (it may label, to try a study out): listed so that the
    /// table adds up to the experiment's labels, and marked, as the admin is not the crowd.
    pub admin: bool,
    pub display_name: String,
    pub platform: Option<String>,
    pub external_id: Option<String>,
    pub status: TrainerStatus,
    pub status_reason: Option<String>,
    pub labels: i64,
    /// Gold tasks answered, and answered as the gold answer.
    pub gold_answered: i64,
    pub gold_correct: i64,
    /// Pairs of (this trainer's label, another trainer's label) on the same ordinary
    /// (not gold) task, neither "can't tell", and how many of them chose the same. Gold
    /// pairs are left out: everyone labels them, so they would outweigh the pairs that
    /// train the reward model.
    pub agreement_pairs: i64,
    pub agreement_same: i64,
    /// Median of the times their page reported (`response_ms`), and of the times the
    /// server measured from each pair's hand-out (`held_ms`, which a script cannot set).
    pub median_response_ms: Option<i64>,
    pub median_held_ms: Option<i64>,
    pub last_label_at: Option<i64>,
    pub completed_at: Option<i64>,
    /// How they completed (set with `completed_at`).
    pub completed_by: Option<super::trainers::CompletedBy>,
    /// The platform's ids for this study visit (Prolific STUDY_ID and SESSION_ID, MTurk
    /// hitId and assignmentId) and when they enrolled; `None` for a trainer who labelled
    /// without enrolling (an API trainer).
    pub study_id: Option<String>,
    pub session_id: Option<String>,
    pub enrolled_at: Option<i64>,
    /// Session ids (Prolific SESSION_ID, MTurk assignmentId) of their later visits that
    /// differ from the enrolment's, oldest first.
    pub later_session_ids: Vec<String>,
    /// Pairs of the experiment they passed on (Skip, or a pair whose clips did not load on
    /// their page), each counted once however often.
    pub skips: i64,
    /// Good / bad presses they gave on the experiment's watch clips.
    pub presses: i64,
    /// Seconds of its watch clips they watched, as the watch quota counts them.
    pub watched_seconds: f64,
}

impl TrainerStats {
    pub fn gold_accuracy(&self) -> Option<f64> {
        (self.gold_answered > 0).then(|| self.gold_correct as f64 / self.gold_answered as f64)
    }

    pub fn agreement(&self) -> Option<f64> {
        (self.agreement_pairs > 0).then(|| self.agreement_same as f64 / self.agreement_pairs as f64)
    }
}

/// id, name, platform, external id, status, reason, labels, gold answered, gold correct,
/// last label, completed, study id, session id, enrolled, completed by, later session ids
/// (a JSON array).
type StatsTuple = (
    i64,
    String,
    Option<String>,
    Option<String>,
    String,
    Option<String>,
    i64,
    i64,
    i64,
    Option<i64>,
    Option<i64>,
    Option<String>,
    Option<String>,
    Option<i64>,
    Option<String>,
    Option<String>,
);

impl Store {
    /// Every trainer enrolled in, labelling, skipping or watching in `experiment`, most
    /// labels first; the admin too if it labelled there.
    pub async fn trainer_stats(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<TrainerStats>, StoreError> {
        let rows: Vec<StatsTuple> = sqlx::query_as(concat!(
            "WITH members AS (",
            experiment_members_sql!(),
            ")
             SELECT t.id, t.display_name, t.platform, t.external_id, t.status, t.status_reason,
                    COUNT(l.id),
                    COALESCE(SUM(l.gold_choice IS NOT NULL), 0),
                    COALESCE(SUM(l.gold_choice IS NOT NULL AND l.choice = l.gold_choice), 0),
                    MAX(l.created_at), en.completed_at, en.study_id, en.session_id, en.created_at,
                    en.completed_by,
                    (SELECT json_group_array(v.session_id ORDER BY v.id)
                       FROM enrolment_visits v
                      WHERE v.trainer_id = t.id AND v.experiment_id = ?1
                        AND v.session_id IS NOT NULL)
             FROM members m JOIN trainers t ON t.id = m.trainer_id
             LEFT JOIN enrolments en ON en.trainer_id = t.id AND en.experiment_id = ?1
             LEFT JOIN labels l ON l.trainer_id = t.id AND l.experiment_id = ?1
             GROUP BY t.id
             -- The admin only with labels: previewing /watch or skipping is not work.
             HAVING t.role = 'trainer' OR COUNT(l.id) > 0
             ORDER BY COUNT(l.id) DESC, t.id",
        ))
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        // Each label against every other trainer's on its task: a trainer labels a task
        // once, so that is the task's other labels, n − 1, of which the ones with the same
        // choice are that choice's count − 1. Counted per task and choice, it reads each
        // label once; joining labels to labels grew with the square of a task's labels
        // (a gold task is labelled by everyone: 5,000 trainers took minutes).
        let agreement: Vec<(i64, i64, i64)> = sqlx::query_as(
            "WITH per_choice AS (
                 SELECT task_id, choice, COUNT(*) AS n FROM labels
                 WHERE experiment_id = ?1 AND choice != 'cant_tell' AND gold_choice IS NULL
                 GROUP BY task_id, choice
             ), per_task AS (
                 SELECT task_id, SUM(n) AS n FROM per_choice GROUP BY task_id
             )
             SELECT l.trainer_id, SUM(t.n - 1), SUM(c.n - 1)
             FROM labels l
             JOIN per_choice c ON c.task_id = l.task_id AND c.choice = l.choice
             JOIN per_task t ON t.task_id = l.task_id
             WHERE l.experiment_id = ?1 AND l.choice != 'cant_tell' AND l.gold_choice IS NULL
             GROUP BY l.trainer_id HAVING SUM(t.n - 1) > 0",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        let agreement: HashMap<i64, (i64, i64)> =
            agreement.into_iter().map(|(t, n, s)| (t, (n, s))).collect();
        let medians = self.median_times(experiment, LabelTime::Reported).await?;
        let held = self.median_times(experiment, LabelTime::Held).await?;
        // A press is always on a clip the trainer has a view of: the views name everyone.
        // Time watched as the watch quota counts it (`watch::STANDING_SQL`): no more than
        // real time since the trainer's first report, plus 5 s.
        let watching: Vec<(i64, i64, f64)> = sqlx::query_as(
            "SELECT v.trainer_id,
                    (SELECT COUNT(*) FROM presses p
                     WHERE p.trainer_id = v.trainer_id AND p.experiment_id = ?1),
                    CASE WHEN MIN(v.created_at) IS NULL
                         THEN COALESCE(SUM(v.frames_watched / c.fps), 0.0)
                         ELSE MIN(SUM(v.frames_watched / c.fps),
                                  (MAX(v.updated_at) - MIN(v.created_at)) / 1000.0 + 5.0)
                    END
             FROM watch_views v JOIN watch_clips c ON c.id = v.clip_id
             WHERE c.experiment_id = ?1 GROUP BY v.trainer_id",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        let watching: HashMap<i64, (i64, f64)> =
            watching.into_iter().map(|(t, n, s)| (t, (n, s))).collect();
        let admins: std::collections::HashSet<i64> =
            sqlx::query_scalar::<_, i64>("SELECT id FROM trainers WHERE role = 'admin'")
                .fetch_all(self.pool())
                .await?
                .into_iter()
                .collect();
        let skips: HashMap<i64, i64> = sqlx::query_as::<_, (i64, i64)>(
            "SELECT s.trainer_id, COUNT(*) FROM skips s JOIN tasks t ON t.id = s.task_id
             WHERE t.experiment_id = ? GROUP BY s.trainer_id",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?
        .into_iter()
        .collect();
        Ok(rows
            .into_iter()
            .map(|r| {
                let (pairs, same) = agreement.get(&r.0).copied().unwrap_or((0, 0));
                let (presses, watched) = watching.get(&r.0).copied().unwrap_or((0, 0.0));
                TrainerStats {
                    trainer_id: TrainerId(r.0),
                    admin: admins.contains(&r.0),
                    display_name: r.1,
                    platform: r.2,
                    external_id: r.3,
                    status: TrainerStatus::from_db(&r.4),
                    status_reason: r.5,
                    labels: r.6,
                    gold_answered: r.7,
                    gold_correct: r.8,
                    agreement_pairs: pairs,
                    agreement_same: same,
                    median_response_ms: medians.get(&r.0).copied(),
                    median_held_ms: held.get(&r.0).copied(),
                    last_label_at: r.9,
                    completed_at: r.10,
                    study_id: r.11,
                    session_id: r.12,
                    enrolled_at: r.13,
                    completed_by: r
                        .10
                        .map(|_| super::trainers::CompletedBy::from_db(r.14.as_deref())),
                    later_session_ids: r
                        .15
                        .as_deref()
                        .and_then(|json| serde_json::from_str(json).ok())
                        .unwrap_or_default(),
                    skips: skips.get(&r.0).copied().unwrap_or(0),
                    presses,
                    watched_seconds: watched,
                }
            })
            .collect())
    }

    /// Gold answered and answered right by one trainer in one experiment.
    pub async fn gold_record(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
    ) -> Result<(i64, i64), StoreError> {
        sqlx::query_as(
            "SELECT COUNT(*), COALESCE(SUM(choice = gold_choice), 0) FROM labels
             WHERE trainer_id = ? AND experiment_id = ? AND gold_choice IS NOT NULL",
        )
        .bind(trainer.0)
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await
    }

    /// Gold record of every trainer of an experiment: trainer → (answered, correct).
    pub async fn gold_records(
        &self,
        experiment: ExperimentId,
    ) -> Result<HashMap<TrainerId, (i64, i64)>, StoreError> {
        let rows: Vec<(i64, i64, i64)> = sqlx::query_as(
            "SELECT trainer_id, COUNT(*), COALESCE(SUM(choice = gold_choice), 0) FROM labels
             WHERE experiment_id = ? AND gold_choice IS NOT NULL GROUP BY trainer_id",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(|(t, n, c)| (TrainerId(t), (n, c)))
            .collect())
    }

    /// Median time per trainer, of the times they reported or the server measured.
    async fn median_times(
        &self,
        experiment: ExperimentId,
        time: LabelTime,
    ) -> Result<HashMap<i64, i64>, StoreError> {
        use futures_util::TryStreamExt;
        // Streamed in trainer order, so memory holds one trainer's times at once, not every
        // label of the experiment.
        let mut rows = sqlx::query_as::<_, (i64, i64)>(match time {
            LabelTime::Reported => {
                "SELECT trainer_id, response_ms FROM labels
                 WHERE experiment_id = ? AND response_ms IS NOT NULL
                 ORDER BY trainer_id, response_ms"
            }
            LabelTime::Held => {
                "SELECT trainer_id, held_ms FROM labels
                 WHERE experiment_id = ? AND held_ms IS NOT NULL ORDER BY trainer_id, held_ms"
            }
        })
        .bind(experiment.0)
        .fetch(self.pool());
        let mut medians = HashMap::new();
        let mut run: Vec<i64> = Vec::new();
        let mut trainer = None;
        while let Some((t, ms)) = rows.try_next().await? {
            if trainer != Some(t) {
                if let (Some(done), Some(median)) = (trainer, median_of_sorted(&run)) {
                    medians.insert(done, median);
                }
                run.clear();
                trainer = Some(t);
            }
            run.push(ms);
        }
        if let (Some(done), Some(median)) = (trainer, median_of_sorted(&run)) {
            medians.insert(done, median);
        }
        Ok(medians)
    }
}

/// Which of a label's times [`Store::median_times`] takes.
#[derive(Debug, Clone, Copy)]
enum LabelTime {
    /// `response_ms`, the trainer's page's own figure.
    Reported,
    /// `held_ms`, from the pair's hand-out by the server's clock.
    Held,
}

/// The median of sorted times: the middle one, or the mean of the middle two (rounded
/// half up) for an even count; `None` for none.
fn median_of_sorted(sorted: &[i64]) -> Option<i64> {
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some((sorted[n / 2 - 1] + sorted[n / 2] + 1).div_euclid(2)),
    }
}
