//! In-process caches of rows read on every request (callers, experiments, clips), kept exact by generation counters that every write to their table bumps.

use super::{ExperimentRow, TrainerRow};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Entries kept per cache before it is emptied and refilled (bounds memory).
const CAPACITY: usize = 20_000;
/// A cached caller is re-read at least this often, so a session's end is honoured soon
/// after it passes even though expiry needs no write.
const CALLER_TTL: Duration = Duration::from_secs(10);

/// What a reader must note before its query: the generation it read under.
#[derive(Clone, Copy)]
pub(super) struct Generation(u64);

/// A map whose entries are valid only while their table's generation stands still.
struct Generational<K, V> {
    generation: AtomicU64,
    entries: Mutex<HashMap<K, (V, u64, Instant)>>,
}

impl<K: std::hash::Hash + Eq, V: Clone> Generational<K, V> {
    fn new() -> Self {
        Generational {
            generation: AtomicU64::new(0),
            entries: Mutex::new(HashMap::new()),
        }
    }

    fn generation(&self) -> Generation {
        Generation(self.generation.load(Ordering::SeqCst))
    }

    fn get(&self, key: &K, ttl: Option<Duration>) -> Option<V> {
        let now = self.generation.load(Ordering::SeqCst);
        let entries = self.entries.lock().ok()?;
        let (value, generation, at) = entries.get(key)?;
        let fresh = ttl.is_none_or(|ttl| at.elapsed() < ttl);
        (*generation == now && fresh).then(|| value.clone())
    }

    /// Keeps a row read under `read_under`; a write since then makes it stale at once.
    fn put(&self, key: K, value: V, read_under: Generation) {
        if let Ok(mut entries) = self.entries.lock() {
            if entries.len() >= CAPACITY {
                entries.clear();
            }
            entries.insert(key, (value, read_under.0, Instant::now()));
        }
    }

    /// Called after a write to the table commits.
    fn changed(&self) {
        self.generation.fetch_add(1, Ordering::SeqCst);
    }
}

/// The store's caches.
pub(super) struct Caches {
    callers: Generational<String, Option<TrainerRow>>,
    experiments: Generational<i64, Option<ExperimentRow>>,
    /// Clip key and clip meta of a segment: never change once written.
    clips: Generational<i64, (String, String)>,
}

impl Caches {
    pub(super) fn new() -> Caches {
        Caches {
            callers: Generational::new(),
            experiments: Generational::new(),
            clips: Generational::new(),
        }
    }

    pub(super) fn callers_generation(&self) -> Generation {
        self.callers.generation()
    }
    pub(super) fn caller(&self, token_hash: &str) -> Option<Option<TrainerRow>> {
        self.callers.get(&token_hash.to_string(), Some(CALLER_TTL))
    }
    pub(super) fn put_caller(&self, token_hash: &str, row: Option<TrainerRow>, g: Generation) {
        self.callers.put(token_hash.to_string(), row, g);
    }
    fn callers_changed(&self) {
        self.callers.changed();
    }

    pub(super) fn experiments_generation(&self) -> Generation {
        self.experiments.generation()
    }
    pub(super) fn experiment(&self, id: i64) -> Option<Option<ExperimentRow>> {
        self.experiments.get(&id, None)
    }
    pub(super) fn put_experiment(&self, id: i64, row: Option<ExperimentRow>, g: Generation) {
        self.experiments.put(id, row, g);
    }
    fn experiments_changed(&self) {
        self.experiments.changed();
    }

    pub(super) fn clip(&self, segment: i64) -> Option<(String, String)> {
        self.clips.get(&segment, None)
    }
    pub(super) fn put_clip(&self, segment: i64, clip: (String, String)) {
        let g = self.clips.generation();
        self.clips.put(segment, clip, g);
    }
}

/// The cached tables a write may change.
#[derive(Clone, Copy)]
pub(super) enum Table {
    Callers,
    Experiments,
}

/// Bumps a table's generation when dropped: at the end of the write that holds it, after
/// its commit.
pub(super) struct Changes<'a> {
    pub(super) caches: &'a Caches,
    pub(super) table: Table,
}

impl Drop for Changes<'_> {
    fn drop(&mut self) {
        match self.table {
            Table::Callers => self.caches.callers_changed(),
            Table::Experiments => self.caches.experiments_changed(),
        }
    }
}

impl std::fmt::Debug for Caches {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Caches").finish_non_exhaustive()
    }
}
