//! `clicker export`: every label (or good / bad press, or watch clip) of an experiment, read from the database page by page and written as JSON Lines or CSV.

use crate::domain::{Choice, ExperimentId};
use crate::store::{ExperimentRow, LabelDetail, PressRow, Store, WatchClipRow};
use anyhow::{bail, ensure, Context};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Labels read per query: memory stays one page, however many labels there are.
pub const PAGE: i64 = 1000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ExportFormat {
    /// One JSON object per line.
    Jsonl,
    /// A header line, then one row per label (RFC 4180 quoting).
    Csv,
}

impl ExportFormat {
    pub fn parse(s: &str) -> Result<ExportFormat, String> {
        match s {
            "jsonl" => Ok(ExportFormat::Jsonl),
            "csv" => Ok(ExportFormat::Csv),
            other => Err(format!("--format must be jsonl or csv, not {other:?}")),
        }
    }
}

/// Which records an export writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ExportRecords {
    /// Answers to pairs, with both segments' true returns.
    #[default]
    Labels,
    /// Good / bad presses given while watching, with their frame and value.
    Presses,
    /// The watch clips presses were given on: the policy and Ĥ that acted, the playback
    /// rate, and the segments whose steps the frames show.
    WatchClips,
}

/// What `clicker export` was asked for.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub data_dir: PathBuf,
    /// An experiment id, or its name.
    pub experiment: String,
    pub format: ExportFormat,
    /// `None`: standard output.
    pub out: Option<PathBuf>,
    pub records: ExportRecords,
}

/// What an export wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    pub experiment_id: ExperimentId,
    pub experiment: String,
    pub format: ExportFormat,
    pub records: ExportRecords,
    /// Labels written (0 for an export of presses).
    pub labels: u64,
    /// Presses written (0 for an export of labels).
    pub presses: u64,
    /// Watch clips written (0 unless they were asked for).
    pub watch_clips: u64,
    pub out: Option<PathBuf>,
}

/// One exported label: the API's fields plus the environment and both true returns.
#[derive(Debug, Clone, Serialize)]
struct LabelRecord<'a> {
    id: i64,
    experiment_id: i64,
    env: &'a str,
    task_id: i64,
    trainer_id: i64,
    choice: &'static str,
    left_segment_id: i64,
    right_segment_id: i64,
    response_ms: Option<i64>,
    created_at_ms: i64,
    /// Empty in CSV, null in JSON, where a client's segment came without its true rewards.
    left_true_return: Option<f64>,
    right_true_return: Option<f64>,
    /// A client's names for the two segments; empty / null where it gave none.
    left_client_ref: Option<&'a str>,
    right_client_ref: Option<&'a str>,
    /// The pair's gold answer when the label was given (an attention check); empty / null:
    /// an ordinary pair.
    gold_choice: Option<&'static str>,
    left_policy_version: i64,
    right_policy_version: i64,
    /// When the pair was withdrawn as stale; empty / null if it is open.
    pair_withdrawn_at_ms: Option<i64>,
    /// How the trainer played the pair (the label page reports it): time paused or stepped
    /// frame by frame, and the slowest speed; empty / null where not reported.
    paused_ms: Option<i64>,
    slowest_speed: Option<f64>,
    /// Time from the pair's hand-out (or the trainer's previous answer or skip, if later)
    /// to the label by the server's clock; empty / null for a label given without a lease.
    held_ms: Option<i64>,
}

const CSV_HEADER: &str = "id,experiment_id,env,task_id,trainer_id,choice,left_segment_id,\
                          right_segment_id,response_ms,created_at_ms,left_true_return,right_true_return,\
                          left_client_ref,right_client_ref,gold_choice,left_policy_version,\
                          right_policy_version,pair_withdrawn_at_ms,paused_ms,slowest_speed,held_ms";

impl<'a> LabelRecord<'a> {
    fn new(experiment: ExperimentId, d: &'a LabelDetail) -> LabelRecord<'a> {
        LabelRecord {
            id: d.label.id,
            experiment_id: experiment.0,
            env: &d.env_id,
            task_id: d.label.task_id.0,
            trainer_id: d.label.trainer_id.0,
            choice: d.label.choice.as_str(),
            left_segment_id: d.label.left_segment_id,
            right_segment_id: d.label.right_segment_id,
            response_ms: d.label.response_ms,
            created_at_ms: d.label.created_at,
            left_true_return: d.left_true_return,
            right_true_return: d.right_true_return,
            left_client_ref: d.left_client_ref.as_deref(),
            right_client_ref: d.right_client_ref.as_deref(),
            gold_choice: d.gold_choice.map(Choice::as_str),
            left_policy_version: d.left_policy_version,
            right_policy_version: d.right_policy_version,
            pair_withdrawn_at_ms: d.pair_withdrawn_at,
            paused_ms: d.playback.paused_ms,
            slowest_speed: d.playback.slowest_speed,
            held_ms: d.held_ms,
        }
    }

    fn csv_row(&self) -> String {
        [
            self.id.to_string(),
            self.experiment_id.to_string(),
            csv_field(self.env),
            self.task_id.to_string(),
            self.trainer_id.to_string(),
            csv_field(self.choice),
            self.left_segment_id.to_string(),
            self.right_segment_id.to_string(),
            self.response_ms.map(|m| m.to_string()).unwrap_or_default(),
            self.created_at_ms.to_string(),
            self.left_true_return
                .map(|r| r.to_string())
                .unwrap_or_default(),
            self.right_true_return
                .map(|r| r.to_string())
                .unwrap_or_default(),
            self.left_client_ref.map(csv_field).unwrap_or_default(),
            self.right_client_ref.map(csv_field).unwrap_or_default(),
            self.gold_choice.unwrap_or_default().to_string(),
            self.left_policy_version.to_string(),
            self.right_policy_version.to_string(),
            self.pair_withdrawn_at_ms
                .map(|t| t.to_string())
                .unwrap_or_default(),
            self.paused_ms.map(|m| m.to_string()).unwrap_or_default(),
            self.slowest_speed
                .map(|s| s.to_string())
                .unwrap_or_default(),
            self.held_ms.map(|m| m.to_string()).unwrap_or_default(),
        ]
        .join(",")
    }
}

/// One exported press: the API's fields plus the experiment and its environment.
#[derive(Debug, Clone, Serialize)]
struct PressRecord<'a> {
    id: i64,
    experiment_id: i64,
    env: &'a str,
    clip_id: i64,
    trainer_id: i64,
    frame: i64,
    word: &'a str,
    value: f64,
    display_fps: f64,
    client_at_ms: Option<i64>,
    created_at_ms: i64,
    /// The clip that played to its end right before this pass of `clip_id` (empty: none).
    after_clip_id: Option<i64>,
}

const PRESS_CSV_HEADER: &str = "id,experiment_id,env,clip_id,trainer_id,frame,word,value,\
                                display_fps,client_at_ms,created_at_ms,after_clip_id";

impl<'a> PressRecord<'a> {
    fn new(experiment: ExperimentId, env: &'a str, p: &'a PressRow) -> PressRecord<'a> {
        PressRecord {
            id: p.id,
            experiment_id: experiment.0,
            env,
            clip_id: p.clip_id.0,
            trainer_id: p.trainer_id.0,
            frame: p.frame,
            word: &p.word,
            value: p.value,
            display_fps: p.display_fps,
            client_at_ms: p.client_at_ms,
            created_at_ms: p.created_at,
            after_clip_id: p.after_clip.map(|c| c.0),
        }
    }

    fn csv_row(&self) -> String {
        [
            self.id.to_string(),
            self.experiment_id.to_string(),
            csv_field(self.env),
            self.clip_id.to_string(),
            self.trainer_id.to_string(),
            self.frame.to_string(),
            csv_field(self.word),
            self.value.to_string(),
            self.display_fps.to_string(),
            self.client_at_ms.map(|m| m.to_string()).unwrap_or_default(),
            self.created_at_ms.to_string(),
            self.after_clip_id
                .map(|c| c.to_string())
                .unwrap_or_default(),
        ]
        .join(",")
    }
}

/// One exported watch clip. Frame `f` of a clip shows steps `f·steps_per_frame` to
/// `(f+1)·steps_per_frame − 1` of its segments played one after another.
#[derive(Debug, Clone, Serialize)]
struct WatchClipRecord<'a> {
    id: i64,
    experiment_id: i64,
    env: &'a str,
    policy_version: i64,
    h_version: i64,
    fps: f64,
    frames: i64,
    steps_per_frame: i64,
    /// In playing order; space-separated in CSV.
    segment_ids: Vec<i64>,
    created_at_ms: i64,
}

const WATCH_CLIP_CSV_HEADER: &str = "id,experiment_id,env,policy_version,h_version,fps,frames,\
                                     steps_per_frame,segment_ids,created_at_ms";

impl<'a> WatchClipRecord<'a> {
    fn new(experiment: ExperimentId, env: &'a str, c: &WatchClipRow) -> WatchClipRecord<'a> {
        WatchClipRecord {
            id: c.id.0,
            experiment_id: experiment.0,
            env,
            policy_version: c.policy_version,
            h_version: c.h_version,
            fps: c.fps,
            frames: c.frames,
            steps_per_frame: c.steps_per_frame,
            segment_ids: c.segment_ids.iter().map(|s| s.0).collect(),
            created_at_ms: c.created_at,
        }
    }

    fn csv_row(&self) -> String {
        let segments: Vec<String> = self.segment_ids.iter().map(i64::to_string).collect();
        [
            self.id.to_string(),
            self.experiment_id.to_string(),
            csv_field(self.env),
            self.policy_version.to_string(),
            self.h_version.to_string(),
            self.fps.to_string(),
            self.frames.to_string(),
            self.steps_per_frame.to_string(),
            segments.join(" "),
            self.created_at_ms.to_string(),
        ]
        .join(",")
    }
}

/// Writes every press of `experiment`, oldest first, `page` presses per query (a CSV
/// header first).
pub async fn write_presses(
    store: &Store,
    experiment: &ExperimentRow,
    format: ExportFormat,
    page: i64,
    out: &mut impl Write,
) -> anyhow::Result<u64> {
    write_all(store, experiment, ExportRecords::Presses, format, page, out).await
}

/// The CSV header line of a kind of record, with its line break (nothing for JSON Lines).
pub fn header(records: ExportRecords, format: ExportFormat) -> String {
    match (records, format) {
        (_, ExportFormat::Jsonl) => String::new(),
        (ExportRecords::Labels, ExportFormat::Csv) => format!("{CSV_HEADER}\n"),
        (ExportRecords::Presses, ExportFormat::Csv) => format!("{PRESS_CSV_HEADER}\n"),
        (ExportRecords::WatchClips, ExportFormat::Csv) => format!("{WATCH_CLIP_CSV_HEADER}\n"),
    }
}

/// One page of an export: the lines of up to `page` records after record id `after`, how
/// many, and the id to continue after (`None` once this was the last page). A server route
/// streams an export page by page with this, holding one page at a time.
pub async fn export_page(
    store: &Store,
    experiment: &ExperimentRow,
    records: ExportRecords,
    format: ExportFormat,
    after: i64,
    page: i64,
) -> anyhow::Result<(Vec<u8>, u64, Option<i64>)> {
    let mut out = Vec::new();
    let (count, last) = match records {
        ExportRecords::Labels => {
            let rows = store
                .labels_with_truth_after(experiment.id, after, page)
                .await?;
            let records = rows.iter().map(|r| LabelRecord::new(experiment.id, r));
            write_lines(records, LabelRecord::csv_row, format, &mut out)?;
            (rows.len(), rows.last().map(|r| r.label.id))
        }
        ExportRecords::Presses => {
            let rows = store.presses_after(experiment.id, after, page).await?;
            let records = rows
                .iter()
                .map(|r| PressRecord::new(experiment.id, &experiment.env_id, r));
            write_lines(records, PressRecord::csv_row, format, &mut out)?;
            (rows.len(), rows.last().map(|r| r.id))
        }
        ExportRecords::WatchClips => {
            let rows = store.watch_clips_after(experiment.id, after, page).await?;
            let records = rows
                .iter()
                .map(|r| WatchClipRecord::new(experiment.id, &experiment.env_id, r));
            write_lines(records, WatchClipRecord::csv_row, format, &mut out)?;
            (rows.len(), rows.last().map(|r| r.id.0))
        }
    };
    let next = last.filter(|_| count as i64 == page);
    Ok((out, count as u64, next))
}

/// Writes every record of a kind, oldest first, `page` per query, header first.
async fn write_all(
    store: &Store,
    experiment: &ExperimentRow,
    records: ExportRecords,
    format: ExportFormat,
    page: i64,
    out: &mut impl Write,
) -> anyhow::Result<u64> {
    out.write_all(header(records, format).as_bytes())?;
    let (mut after, mut written) = (0, 0);
    loop {
        let (bytes, count, next) =
            export_page(store, experiment, records, format, after, page).await?;
        out.write_all(&bytes)?;
        written += count;
        match next {
            Some(next) => after = next,
            None => break,
        }
    }
    out.flush()?;
    Ok(written)
}

/// Writes every record of the kind asked for.
async fn write_records(
    store: &Store,
    experiment: &ExperimentRow,
    records: ExportRecords,
    format: ExportFormat,
    out: &mut impl Write,
) -> anyhow::Result<u64> {
    write_all(store, experiment, records, format, PAGE, out).await
}

/// A CSV field, quoted when it holds a comma, a quote or a line break (quotes doubled).
/// Text that a spreadsheet would run as a formula (starting `=`, `+`, `-`, `@`, a tab or a
/// carriage return: a client's `client_ref`, a trainer's name) gets a leading `'`, so
/// opening the export runs nothing (OWASP's advice on CSV injection).
pub fn csv_field(value: &str) -> String {
    let value = if value.starts_with(['=', '+', '-', '@', '\t', '\r']) {
        std::borrow::Cow::Owned(format!("'{value}"))
    } else {
        std::borrow::Cow::Borrowed(value)
    };
    if value.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", value.replace('"', "\"\""))
    } else {
        value.into_owned()
    }
}

/// The experiment named by `id_or_name`: an id first, then a name (in composed form, as
/// names are stored). Names of digits alone are refused since 25 Dec; an older database's
/// such name, when it is also another experiment's id, is reported on stderr.
pub async fn find_experiment(store: &Store, id_or_name: &str) -> anyhow::Result<ExperimentRow> {
    use unicode_normalization::UnicodeNormalization;
    let name: String = id_or_name.trim().nfc().collect();
    // As typed first: a name stored before names were composed may be decomposed.
    let by_name = match store.experiment_by_name(id_or_name).await? {
        Some(row) => Some(row),
        None => store.experiment_by_name(&name).await?,
    };
    if let Ok(id) = id_or_name.parse::<i64>() {
        if let Some(row) = store.experiment(ExperimentId(id)).await? {
            if let Some(other) = by_name.filter(|other| other.id != row.id) {
                eprintln!(
                    "note: {id_or_name:?} is read as the id of experiment {} ({:?}); experiment \
                     {} is named {id_or_name:?}: pass --experiment {} for that one",
                    row.id, row.name, other.id, other.id
                );
            }
            return Ok(row);
        }
    }
    if let Some(row) = by_name {
        return Ok(row);
    }
    let known: Vec<String> = store
        .list_experiments()
        .await?
        .into_iter()
        .map(|e| format!("{} ({})", e.id, e.name))
        .collect();
    bail!(
        "no experiment with id or name {id_or_name:?}; there are: {}",
        if known.is_empty() {
            "none".to_string()
        } else {
            known.join(", ")
        }
    )
}

/// Writes records one line each: a JSON object, or the record's CSV row.
fn write_lines<R: Serialize>(
    records: impl Iterator<Item = R>,
    csv_row: impl Fn(&R) -> String,
    format: ExportFormat,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    for record in records {
        match format {
            ExportFormat::Jsonl => {
                serde_json::to_writer(&mut *out, &record)?;
                writeln!(out)?;
            }
            ExportFormat::Csv => writeln!(out, "{}", csv_row(&record))?,
        }
    }
    Ok(())
}

/// Writes every label of `experiment`, oldest first, `page` labels per query.
pub async fn write_labels(
    store: &Store,
    experiment: ExperimentId,
    format: ExportFormat,
    page: i64,
    out: &mut impl Write,
) -> anyhow::Result<u64> {
    let row = store
        .experiment(experiment)
        .await?
        .ok_or_else(|| anyhow::anyhow!("no experiment {experiment}"))?;
    write_all(store, &row, ExportRecords::Labels, format, page, out).await
}

/// `clicker export`: opens the database of `data_dir` and writes the labels to a file
/// (complete or not at all: it is written beside and renamed) or to standard output.
pub async fn run_export(options: ExportOptions) -> anyhow::Result<ExportReport> {
    let db = options.data_dir.join(crate::store::DB_FILE);
    ensure!(
        db.exists(),
        "no database in {} (pass --data-dir of a server that has run)",
        options.data_dir.display()
    );
    if let Some(out) = &options.out {
        ensure!(
            !is_database_file(out, &options.data_dir),
            "--out {} would replace the database itself; write the export elsewhere",
            out.display()
        );
    }
    let store = Store::open_existing(&options.data_dir)
        .await
        .with_context(|| format!("cannot open {}", db.display()))?;
    let experiment = find_experiment(&store, &options.experiment).await?;
    let records = options.records;
    let written = match &options.out {
        Some(path) => write_file(&store, &experiment, records, options.format, path).await?,
        None => {
            let mut out = std::io::BufWriter::new(std::io::stdout());
            match write_records(&store, &experiment, records, options.format, &mut out).await {
                Ok(n) => n,
                // `clicker export … | head` closing the pipe is not a failure of the export.
                Err(e) if is_broken_pipe(&e) => 0,
                Err(e) => return Err(e.context("writing the export to standard output")),
            }
        }
    };
    store.close().await;
    let count = |kind| if records == kind { written } else { 0 };
    Ok(ExportReport {
        experiment_id: experiment.id,
        experiment: experiment.name,
        format: options.format,
        records,
        labels: count(ExportRecords::Labels),
        presses: count(ExportRecords::Presses),
        watch_clips: count(ExportRecords::WatchClips),
        out: options.out,
    })
}

async fn write_file(
    store: &Store,
    experiment: &ExperimentRow,
    records: ExportRecords,
    format: ExportFormat,
    path: &Path,
) -> anyhow::Result<u64> {
    let mut partial = path.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    let file = std::fs::File::create(&partial)
        .with_context(|| format!("cannot create {}", partial.display()))?;
    let mut out = std::io::BufWriter::new(file);
    let result = write_records(store, experiment, records, format, &mut out).await;
    // Flushed and fsynced before it takes its name: dropping the buffer would swallow a
    // full disk's error, and a power cut could leave the name on an empty file.
    let result = result.and_then(|n| {
        let file = out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(n)
    });
    match result {
        Ok(n) => {
            std::fs::rename(&partial, path)
                .with_context(|| format!("cannot write {}", path.display()))?;
            Ok(n)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&partial);
            Err(e.context(format!("writing {}", path.display())))
        }
    }
}

/// `path` is the database of `data_dir`, or its WAL or shared-memory file (a slip of tab
/// completion away from `--out labels.csv`).
fn is_database_file(path: &Path, data_dir: &Path) -> bool {
    let named_so = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with(crate::store::DB_FILE));
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let same_dir = match (parent.canonicalize(), data_dir.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    named_so && same_dir
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::Choice;
    use crate::store::{NewExperiment, NewLabel, NewSegment, Role};

    /// A database with `n` labels on one experiment named "export-me", and its directory.
    async fn seeded(n: usize) -> (tempfile::TempDir, Store, ExperimentId) {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let experiment = store
            .create_experiment(&NewExperiment {
                name: "export-me".into(),
                env_id: "cartpole".into(),
                config_json: "{}".into(),
            })
            .await
            .expect("experiment");
        let trainer = store
            .create_trainer("t", Role::Trainer, "hash")
            .await
            .expect("trainer");
        for i in 0..n {
            let segment = |ret: f64| NewSegment {
                policy_version: 10 + i as i64,
                env_seed: i as i64,
                start_step: 0,
                length: 1,
                data_json: "{}".into(),
                true_return: ret,
                clip_key: format!("{i:032}"),
                clip_meta_json: "{}".into(),
            };
            let left = store
                .insert_segment(experiment, &segment(i as f64))
                .await
                .expect("left");
            let right = store
                .insert_segment(experiment, &segment(0.5))
                .await
                .expect("right");
            let task = store
                .insert_pair_task(experiment, left, right, 0.0, 1)
                .await
                .expect("task");
            // The second pair is an attention check when it is answered.
            if i == 1 {
                store
                    .set_task_gold(task, Some(Choice::Right))
                    .await
                    .expect("gold");
            }
            store
                .insert_label(&NewLabel {
                    task,
                    trainer,
                    choice: if i % 2 == 0 {
                        Choice::Left
                    } else {
                        Choice::CantTell
                    },
                    response_ms: (i > 0).then_some(1000 + i as i64),
                    idempotency_key: None,
                    playback: crate::store::Playback {
                        paused_ms: (i > 0).then_some(250),
                        slowest_speed: (i > 0).then_some(0.5),
                    },
                })
                .await
                .expect("label");
            // Made plain again afterwards: the label keeps the answer its pair had.
            if i == 1 {
                store.set_task_gold(task, None).await.expect("plain");
            }
            // The third pair is withdrawn as stale after its label: it says so.
            if i == 2 {
                store.withdraw_task(task).await.expect("withdrawn");
            }
        }
        (dir, store, experiment)
    }

    #[tokio::test]
    async fn jsonl_has_one_object_per_label_across_pages() {
        let (_dir, store, experiment) = seeded(5).await;
        let mut out = Vec::new();
        // Pages of 2 make the cursor turn twice and end on a short page.
        let n = write_labels(&store, experiment, ExportFormat::Jsonl, 2, &mut out)
            .await
            .expect("export");
        assert_eq!(n, 5);
        let text = String::from_utf8(out).expect("utf-8");
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).expect("json line"))
            .collect();
        assert_eq!(lines.len(), 5);
        let ids: Vec<i64> = lines.iter().map(|l| l["id"].as_i64().unwrap()).collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
        assert_eq!(lines[0]["env"], "cartpole");
        assert_eq!(lines[0]["choice"], "left");
        assert_eq!(lines[1]["choice"], "cant_tell");
        assert_eq!(lines[3]["left_true_return"], 3.0);
        assert_eq!(lines[3]["right_true_return"], 0.5);
        assert!(lines[0]["response_ms"].is_null());
        assert!(lines[0]["gold_choice"].is_null());
        assert_eq!(lines[1]["gold_choice"], "right");
        assert_eq!(lines[3]["left_policy_version"], 13);
        assert_eq!(lines[3]["right_policy_version"], 13);
        assert!(lines[2]["pair_withdrawn_at_ms"].is_i64(), "{}", lines[2]);
        assert!(lines[3]["pair_withdrawn_at_ms"].is_null());
        assert!(lines[0]["paused_ms"].is_null() && lines[0]["slowest_speed"].is_null());
        assert_eq!(
            (&lines[3]["paused_ms"], &lines[3]["slowest_speed"]),
            (&250.into(), &0.5.into())
        );
    }

    #[tokio::test]
    async fn csv_has_a_header_and_one_row_per_label() {
        let (_dir, store, experiment) = seeded(3).await;
        let mut out = Vec::new();
        write_labels(&store, experiment, ExportFormat::Csv, PAGE, &mut out)
            .await
            .expect("export");
        let text = String::from_utf8(out).expect("utf-8");
        let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 4);
        assert_eq!(rows[0].len(), 21);
        assert_eq!(rows[0][5], "choice");
        assert!(rows[1..].iter().all(|r| r.len() == 21));
        assert_eq!(rows[0][18..], ["paused_ms", "slowest_speed", "held_ms"]);
        assert_eq!(rows[1][18..], ["", "", ""], "labels given without a lease");
        assert_eq!(rows[2][18..], ["250", "0.5", ""]);
        assert_eq!(rows[1][8], "", "a missing response time is an empty field");
        assert_eq!(rows[2][5], "cant_tell");
        assert_eq!(rows[3][10], "2");
        assert_eq!(
            rows[0][14..],
            [
                "gold_choice",
                "left_policy_version",
                "right_policy_version",
                "pair_withdrawn_at_ms",
                "paused_ms",
                "slowest_speed",
                "held_ms"
            ]
        );
        assert!(!rows[3][17].is_empty(), "the third pair was withdrawn");
        assert_eq!(rows[1][14], "", "an ordinary pair has no gold answer");
        assert_eq!(rows[2][14..18], ["right", "11", "11", ""]);
    }

    #[tokio::test]
    async fn an_export_into_the_database_file_is_refused_before_anything_is_written() {
        let (dir, store, _) = seeded(1).await;
        store.close().await;
        let db = dir.path().join(crate::store::DB_FILE);
        // The last connection to close moves the WAL into the file and deletes it, which
        // a pool connection may do just after `close` returns: wait for it to be done.
        let wal = dir.path().join(format!("{}-wal", crate::store::DB_FILE));
        for _ in 0..500 {
            if !wal.exists() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        let before = std::fs::metadata(&db).unwrap().len();
        let error = run_export(ExportOptions {
            data_dir: dir.path().to_path_buf(),
            experiment: "1".into(),
            format: ExportFormat::Csv,
            out: Some(db.clone()),
            records: ExportRecords::Labels,
        })
        .await
        .expect_err("refused");
        assert!(
            format!("{error:#}").contains("would replace the database"),
            "{error:#}"
        );
        assert_eq!(std::fs::metadata(&db).unwrap().len(), before);
        let elsewhere = dir.path().join("labels.csv");
        let report = run_export(ExportOptions {
            data_dir: dir.path().to_path_buf(),
            experiment: "1".into(),
            format: ExportFormat::Csv,
            out: Some(elsewhere.clone()),
            records: ExportRecords::Labels,
        })
        .await
        .expect("beside it is fine");
        assert_eq!(report.labels, 1);
        assert!(elsewhere.exists());
    }

    #[tokio::test]
    async fn an_empty_experiment_exports_only_the_header() {
        let (_dir, store, experiment) = seeded(0).await;
        let mut out = Vec::new();
        let n = write_labels(&store, experiment, ExportFormat::Csv, PAGE, &mut out)
            .await
            .expect("export");
        assert_eq!(n, 0);
        assert_eq!(String::from_utf8(out).unwrap().lines().count(), 1);
    }

    #[tokio::test]
    async fn the_experiment_is_found_by_id_or_name_and_a_miss_lists_the_known_ones() {
        let (dir, store, experiment) = seeded(1).await;
        assert_eq!(
            find_experiment(&store, "export-me").await.unwrap().id,
            experiment
        );
        assert_eq!(
            find_experiment(&store, &experiment.0.to_string())
                .await
                .unwrap()
                .id,
            experiment
        );
        let miss = find_experiment(&store, "nope")
            .await
            .unwrap_err()
            .to_string();
        assert!(miss.contains("export-me"), "{miss}");
        store.close().await;

        let out = dir.path().join("labels.jsonl");
        let report = run_export(ExportOptions {
            data_dir: dir.path().to_path_buf(),
            experiment: "export-me".into(),
            format: ExportFormat::Jsonl,
            out: Some(out.clone()),
            records: ExportRecords::Labels,
        })
        .await
        .expect("export");
        assert_eq!(report.labels, 1);
        assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 1);
        let missing = run_export(ExportOptions {
            data_dir: dir.path().join("elsewhere"),
            experiment: "1".into(),
            format: ExportFormat::Csv,
            out: None,
            records: ExportRecords::Labels,
        })
        .await
        .unwrap_err();
        assert!(missing.to_string().contains("no database"), "{missing}");
    }

    #[tokio::test]
    async fn presses_export_with_their_frame_word_and_value_across_pages() {
        use crate::store::{NewPress, NewWatchClip};
        let (dir, store, experiment) = seeded(1).await;
        let trainer = store
            .create_trainer("p", Role::Trainer, "hash-p")
            .await
            .expect("trainer");
        let segment = store.labels_after(experiment, 0, 1).await.expect("label")[0].left_segment_id;
        let clip = store
            .insert_watch_clip(
                experiment,
                &NewWatchClip {
                    policy_version: 0,
                    h_version: 0,
                    fps: 10.0,
                    frames: 30,
                    steps_per_frame: 1,
                    segment_ids: vec![crate::domain::SegmentId(segment)],
                },
            )
            .await
            .expect("clip");
        let presses: Vec<NewPress> = (0..3)
            .map(|i| NewPress {
                frame: i * 10,
                word: if i == 1 { "bad" } else { "good" }.into(),
                value: if i == 1 { -1.0 } else { 1.0 },
                display_fps: 5.0,
                client_at_ms: (i > 0).then_some(1_700_000_000_000 + i),
                client_event_id: format!("e{i}"),
                after_clip: (i == 2).then_some(clip),
            })
            .collect();
        store
            .insert_presses(experiment, clip, trainer, &presses, None)
            .await
            .expect("presses");
        let row = store.experiment(experiment).await.unwrap().unwrap();
        let mut out = Vec::new();
        let n = write_presses(&store, &row, ExportFormat::Jsonl, 2, &mut out)
            .await
            .expect("export");
        assert_eq!(n, 3);
        let lines: Vec<serde_json::Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).expect("json line"))
            .collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[1]["frame"], 10);
        assert_eq!(lines[1]["word"], "bad");
        assert_eq!(lines[1]["value"], -1.0);
        assert_eq!(lines[1]["clip_id"], clip.0);
        assert_eq!(lines[1]["trainer_id"], trainer.0);
        assert_eq!(lines[1]["env"], "cartpole");
        assert!(lines[0]["client_at_ms"].is_null());
        assert!(lines[1]["after_clip_id"].is_null());
        assert_eq!(lines[2]["after_clip_id"], clip.0);

        let mut out = Vec::new();
        write_presses(&store, &row, ExportFormat::Csv, PAGE, &mut out)
            .await
            .expect("export");
        let text = String::from_utf8(out).unwrap();
        let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 4);
        assert_eq!(rows[0][6], "word");
        assert!(rows.iter().all(|r| r.len() == 12));
        assert_eq!((rows[0][11], rows[2][11]), ("after_clip_id", ""));
        assert_eq!(rows[3][11], clip.0.to_string());
        assert_eq!((rows[2][5], rows[2][6], rows[2][7]), ("10", "bad", "-1"));
        store.close().await;

        let file = dir.path().join("presses.csv");
        let report = run_export(ExportOptions {
            data_dir: dir.path().to_path_buf(),
            experiment: "export-me".into(),
            format: ExportFormat::Csv,
            out: Some(file.clone()),
            records: ExportRecords::Presses,
        })
        .await
        .expect("export");
        assert_eq!((report.presses, report.labels), (3, 0));
        assert_eq!(std::fs::read_to_string(&file).unwrap().lines().count(), 4);
    }

    #[tokio::test]
    async fn watch_clips_export_with_their_versions_rate_and_segments_across_pages() {
        use crate::domain::SegmentId;
        use crate::store::NewWatchClip;
        let (dir, store, experiment) = seeded(2).await;
        let labels = store.labels_after(experiment, 0, 2).await.expect("labels");
        let segments = [labels[0].left_segment_id, labels[1].right_segment_id];
        for i in 0..3 {
            store
                .insert_watch_clip(
                    experiment,
                    &NewWatchClip {
                        policy_version: 4 + i,
                        h_version: i,
                        fps: 12.5,
                        frames: 30,
                        steps_per_frame: 2,
                        segment_ids: segments.iter().map(|&s| SegmentId(s)).collect(),
                    },
                )
                .await
                .expect("clip");
        }
        store.close().await;
        let export = |format: ExportFormat| {
            run_export(ExportOptions {
                data_dir: dir.path().to_path_buf(),
                experiment: "export-me".into(),
                format,
                out: Some(dir.path().join("clips")),
                records: ExportRecords::WatchClips,
            })
        };
        let report = export(ExportFormat::Jsonl).await.expect("export");
        assert_eq!(
            (report.watch_clips, report.labels, report.presses),
            (3, 0, 0)
        );
        let text = std::fs::read_to_string(dir.path().join("clips")).unwrap();
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).expect("json line"))
            .collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[2]["policy_version"], 6);
        assert_eq!(lines[2]["h_version"], 2);
        assert_eq!(lines[2]["fps"], 12.5);
        assert_eq!(lines[2]["steps_per_frame"], 2);
        assert_eq!(lines[2]["segment_ids"], serde_json::json!(segments));
        assert_eq!(lines[0]["env"], "cartpole");

        export(ExportFormat::Csv).await.expect("export");
        let text = std::fs::read_to_string(dir.path().join("clips")).unwrap();
        let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 4);
        assert!(rows.iter().all(|r| r.len() == 10));
        assert_eq!(rows[0][8], "segment_ids");
        assert_eq!(rows[1][8], format!("{} {}", segments[0], segments[1]));
        // Pages of one clip each turn the cursor past every clip.
        let store = Store::open_existing(dir.path()).await.expect("store");
        let row = store.experiment(experiment).await.unwrap().unwrap();
        let mut out = Vec::new();
        let n = write_all(
            &store,
            &row,
            ExportRecords::WatchClips,
            ExportFormat::Jsonl,
            1,
            &mut out,
        )
        .await
        .expect("export");
        assert_eq!(n, 3);
    }

    #[test]
    fn csv_fields_are_quoted_only_when_needed() {
        assert_eq!(csv_field("cartpole"), "cartpole");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_field("two\nlines"), "\"two\nlines\"");
        // A formula runs nothing when the file is opened in a spreadsheet.
        assert_eq!(
            csv_field("=HYPERLINK(\"http://x\",\"open\")"),
            "\"'=HYPERLINK(\"\"http://x\"\",\"\"open\"\")\""
        );
        assert_eq!(csv_field("-run1"), "'-run1");
        assert_eq!(csv_field("@sum"), "'@sum");
        assert_eq!(ExportFormat::parse("csv"), Ok(ExportFormat::Csv));
        assert!(ExportFormat::parse("xml")
            .unwrap_err()
            .contains("jsonl or csv"));
    }
}
