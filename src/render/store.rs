//! Content-addressed clip files: keys hashed from what was drawn, written once, atomically.

use sha2::{Digest, Sha256};
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Bumped whenever the pixels for the same render states change, so old clips are not reused.
pub const RENDERER_VERSION: &str = "clicker-render-1";

/// Hex characters in a key made by [`clip_key`] (128 bits).
pub const CLIP_KEY_LEN: usize = 32;

/// The content address of a clip: sha256 over the renderer version, environment id, frame
/// size and every render state's f32 bytes (each part length-prefixed), first 32 hex chars.
pub fn clip_key(env_id: &str, render_states: &[Vec<f32>], width: u32, height: u32) -> String {
    let mut hasher = Sha256::new();
    let mut part = |bytes: &[u8]| {
        hasher.update((bytes.len() as u64).to_le_bytes());
        hasher.update(bytes);
    };
    part(RENDERER_VERSION.as_bytes());
    part(env_id.as_bytes());
    part(&width.to_le_bytes());
    part(&height.to_le_bytes());
    part(&(render_states.len() as u64).to_le_bytes());
    for state in render_states {
        let bytes: Vec<u8> = state.iter().flat_map(|v| v.to_le_bytes()).collect();
        part(&bytes);
    }
    let digest = hasher.finalize();
    hex::encode(&digest[..CLIP_KEY_LEN / 2])
}

#[derive(Debug, thiserror::Error)]
pub enum ClipStoreError {
    #[error("clip key must be 1 to 64 lowercase hex characters")]
    InvalidKey,
    #[error("clip extension must be 1 to 8 lowercase letters or digits")]
    InvalidExtension,
    /// Its source (shown after it in an error chain) says what failed: named once.
    #[error("cannot read or write the clip directory {}", dir.display())]
    Io {
        dir: PathBuf,
        #[source]
        source: io::Error,
    },
}

impl ClipStoreError {
    /// The disk (or the user's quota) has no room.
    pub fn is_storage_full(&self) -> bool {
        match self {
            ClipStoreError::Io { source, .. } => matches!(
                source.raw_os_error(),
                Some(code) if code == libc::ENOSPC || code == libc::EDQUOT
            ),
            _ => false,
        }
    }
}

/// Logs a clip that could not be cached, at most once a minute: it is drawn again when
/// asked for, so the work goes on, but a disk that keeps refusing should be seen.
pub fn log_uncached_clip(e: &ClipStoreError) {
    static UNCACHED: crate::logging::OncePerMinute = crate::logging::OncePerMinute::new();
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64);
    if let Some(held_back) = UNCACHED.due(now_ms) {
        tracing::warn!(
            error = format!("{e:#}"),
            uncached_since_last_report = held_back,
            "a clip could not be cached; it is drawn again from the database when asked for"
        );
    }
}

/// A clip file as the cache's pruning sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredClip {
    pub key: String,
    pub ext: String,
    pub bytes: u64,
    pub modified: std::time::SystemTime,
}

/// A directory of immutable clip files named `<key>.<ext>`.
#[derive(Debug, Clone)]
pub struct ClipStore {
    dir: PathBuf,
}

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A temporary file this old at start-up belongs to a write that will never finish.
const STALE_TEMP_AGE: Duration = Duration::from_secs(60);

fn valid_key(key: &str) -> bool {
    (1..=64).contains(&key.len())
        && key
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

fn valid_ext(ext: &str) -> bool {
    (1..=8).contains(&ext.len())
        && ext
            .bytes()
            .all(|b| b.is_ascii_digit() || b.is_ascii_lowercase())
}

impl ClipStore {
    /// Opens the store at `dir`, creating the directory if needed.
    pub fn new(dir: impl Into<PathBuf>) -> Result<ClipStore, ClipStoreError> {
        let dir = dir.into();
        fs::create_dir_all(&dir).map_err(|source| ClipStoreError::Io {
            dir: dir.clone(),
            source,
        })?;
        let store = ClipStore { dir };
        store.remove_stale_temp_files(STALE_TEMP_AGE)?;
        Ok(store)
    }

    /// Deletes the temporary files of writes a crash cut short (older than `age`, so a
    /// write of another process in progress is left alone): nothing else ever would, and
    /// the budget does not count them. How many were deleted.
    pub fn remove_stale_temp_files(&self, age: Duration) -> Result<usize, ClipStoreError> {
        let mut removed = 0;
        for entry in fs::read_dir(&self.dir).map_err(|e| self.io(e))? {
            let entry = entry.map_err(|e| self.io(e))?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else {
                continue;
            };
            if !(name.starts_with('.') && name.ends_with(".tmp")) {
                continue;
            }
            let old = entry
                .metadata()
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|elapsed| elapsed >= age);
            if old && fs::remove_file(entry.path()).is_ok() {
                removed += 1;
            }
        }
        Ok(removed)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn io(&self, source: io::Error) -> ClipStoreError {
        ClipStoreError::Io {
            dir: self.dir.clone(),
            source,
        }
    }

    /// Where the clip lives; only validated keys and extensions ever become paths.
    pub fn path(&self, key: &str, ext: &str) -> Result<PathBuf, ClipStoreError> {
        if !valid_key(key) {
            return Err(ClipStoreError::InvalidKey);
        }
        if !valid_ext(ext) {
            return Err(ClipStoreError::InvalidExtension);
        }
        Ok(self.dir.join(format!("{key}.{ext}")))
    }

    /// Whether the clip is stored; an invalid key is simply not there, nor is an empty file
    /// (what a power cut can leave of a clip written without an fsync).
    pub fn exists(&self, key: &str, ext: &str) -> bool {
        self.path(key, ext).is_ok_and(|p| stored(&p))
    }

    /// Stores `bytes` under the key unless it is already present (content addressing: the
    /// same key means the same bytes). Written to a temporary file, synced, then renamed, so
    /// readers see the whole file or none. For what exists nowhere else: a client's upload.
    /// Returns whether this call stored it.
    pub fn write(&self, key: &str, ext: &str, bytes: &[u8]) -> Result<bool, ClipStoreError> {
        self.put(key, ext, bytes, true)
    }

    /// [`ClipStore::write`] without the fsync, for a clip that can be drawn again from its
    /// segment in the database (every clip of a built-in environment): under load the
    /// worker stores over a hundred a second, and an fsync each competes with the label
    /// commits' own fsyncs for the disk's journal. A clip a power cut loses or leaves empty
    /// is drawn again when next asked for (`GET /clips/…`).
    pub fn write_redrawable(
        &self,
        key: &str,
        ext: &str,
        bytes: &[u8],
    ) -> Result<bool, ClipStoreError> {
        self.put(key, ext, bytes, false)
    }

    fn put(&self, key: &str, ext: &str, bytes: &[u8], sync: bool) -> Result<bool, ClipStoreError> {
        let path = self.path(key, ext)?;
        if stored(&path) {
            return Ok(false);
        }
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let temp = self
            .dir
            .join(format!(".{key}.{ext}.{}.{n}.tmp", std::process::id()));
        let result = (|| -> io::Result<()> {
            let mut file = fs::File::create(&temp)?;
            file.write_all(bytes)?;
            if sync {
                file.sync_all()?;
            }
            // A racing writer of the same key wrote identical bytes, so either rename may win.
            fs::rename(&temp, &path)?;
            if sync {
                // The new name is durable only once its directory is: without this a power
                // cut can keep the segment's row and lose the file it names.
                fs::File::open(&self.dir)?.sync_all()?;
            }
            Ok(())
        })();
        if let Err(e) = result {
            let _ = fs::remove_file(&temp);
            return Err(self.io(e));
        }
        Ok(true)
    }

    /// The stored bytes, or `None` if the clip is not stored (or is an empty file).
    pub fn read(&self, key: &str, ext: &str) -> Result<Option<Vec<u8>>, ClipStoreError> {
        let path = self.path(key, ext)?;
        match fs::read(path) {
            Ok(bytes) if bytes.is_empty() => Ok(None),
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(self.io(e)),
        }
    }

    /// Every clip file of the directory (not the temporary files of writes under way), in
    /// no particular order.
    pub fn stored_clips(&self) -> Result<Vec<StoredClip>, ClipStoreError> {
        let mut out = Vec::new();
        for entry in fs::read_dir(&self.dir).map_err(|e| self.io(e))? {
            let entry = entry.map_err(|e| self.io(e))?;
            let name = entry.file_name();
            let Some((key, ext)) = name.to_str().and_then(|n| n.rsplit_once('.')) else {
                continue;
            };
            if !valid_key(key) || !valid_ext(ext) {
                continue;
            }
            let Ok(meta) = entry.metadata() else {
                continue; // removed meanwhile
            };
            if meta.is_file() {
                out.push(StoredClip {
                    key: key.to_string(),
                    ext: ext.to_string(),
                    bytes: meta.len(),
                    modified: meta.modified().map_err(|e| self.io(e))?,
                });
            }
        }
        Ok(out)
    }

    /// Deletes a clip file; one already gone is no error.
    pub fn remove(&self, key: &str, ext: &str) -> Result<(), ClipStoreError> {
        match fs::remove_file(self.path(key, ext)?) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(self.io(e)),
            _ => Ok(()),
        }
    }
}

/// A clip file is there and not empty.
fn stored(path: &Path) -> bool {
    fs::metadata(path).is_ok_and(|m| m.is_file() && m.len() > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_disk_or_quota_is_told_apart_from_other_failures() {
        let io = |code: i32| ClipStoreError::Io {
            dir: PathBuf::from("clips"),
            source: io::Error::from_raw_os_error(code),
        };
        assert!(io(libc::ENOSPC).is_storage_full());
        assert!(io(libc::EDQUOT).is_storage_full());
        assert!(!io(libc::EACCES).is_storage_full());
        assert!(!ClipStoreError::InvalidKey.is_storage_full());
    }

    fn states(v: f32) -> Vec<Vec<f32>> {
        vec![vec![0.0, 0.1], vec![v, 0.2]]
    }

    #[test]
    fn clip_keys_are_stable_hex_and_change_with_any_input() {
        let key = clip_key("cartpole", &states(1.0), 320, 240);
        assert_eq!(key.len(), CLIP_KEY_LEN);
        assert!(valid_key(&key));
        assert_eq!(key, clip_key("cartpole", &states(1.0), 320, 240));
        let others = [
            clip_key("cartpole", &states(1.0001), 320, 240),
            clip_key("hopper", &states(1.0), 320, 240),
            clip_key("cartpole", &states(1.0), 240, 320),
            clip_key("cartpole", &states(1.0)[..1], 320, 240),
            // Same floats, regrouped into different states.
            clip_key("cartpole", &[vec![0.0], vec![0.1, 1.0, 0.2]], 320, 240),
        ];
        for other in &others {
            assert_ne!(&key, other);
        }
    }

    #[test]
    fn temporary_files_a_crash_left_are_deleted_but_clips_and_fresh_writes_stay() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = ClipStore::new(dir.path()).expect("store");
        let key = clip_key("cartpole", &states(1.0), 320, 240);
        store.write(&key, "png", b"clip").expect("writes");
        let stale = dir.path().join(format!(".{key}.gif.123.0.tmp"));
        fs::write(&stale, b"half a gif").expect("writes");
        assert_eq!(
            store
                .remove_stale_temp_files(Duration::from_secs(60))
                .expect("lists"),
            0,
            "a write maybe in progress is left alone"
        );
        assert_eq!(
            store
                .remove_stale_temp_files(Duration::ZERO)
                .expect("lists"),
            1
        );
        assert!(!stale.exists());
        assert!(store.exists(&key, "png"));
    }

    #[test]
    fn a_stored_clip_reads_back_and_is_never_overwritten() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = ClipStore::new(dir.path().join("clips")).expect("store");
        let key = clip_key("cartpole", &states(1.0), 320, 240);
        assert!(!store.exists(&key, "png"));
        assert!(store.read(&key, "png").expect("reads").is_none());
        assert!(store.write(&key, "png", b"first").expect("writes"));
        assert!(!store.write(&key, "png", b"second").expect("writes"));
        assert_eq!(
            store.read(&key, "png").expect("reads").as_deref(),
            Some(&b"first"[..])
        );
        assert!(store.exists(&key, "png"));
        assert!(!store.exists(&key, "gif"));
        let leftovers = fs::read_dir(store.dir()).expect("lists").count();
        assert_eq!(leftovers, 1, "no temporary files are left behind");
    }

    #[test]
    fn an_empty_clip_file_counts_as_missing_and_is_written_again() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = ClipStore::new(dir.path()).expect("store");
        let key = clip_key("cartpole", &states(2.0), 320, 240);
        fs::write(store.path(&key, "png").expect("path"), b"").expect("empty file");
        assert!(!store.exists(&key, "png"));
        assert_eq!(store.read(&key, "png").expect("read"), None);
        assert!(store
            .write_redrawable(&key, "png", b"drawn")
            .expect("write"));
        assert_eq!(
            store.read(&key, "png").expect("read"),
            Some(b"drawn".to_vec())
        );
        // Present now: never overwritten.
        assert!(!store
            .write_redrawable(&key, "png", b"other")
            .expect("write"));
    }

    #[test]
    fn keys_that_are_not_hex_never_become_paths() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = ClipStore::new(dir.path()).expect("store");
        for bad in [
            "",
            "../etc/passwd",
            "ABCDEF",
            "abc/def",
            "abc.png",
            "zz",
            &"a".repeat(65),
        ] {
            assert!(
                matches!(store.path(bad, "png"), Err(ClipStoreError::InvalidKey)),
                "{bad:?}"
            );
            assert!(!store.exists(bad, "png"));
            assert!(store.write(bad, "png", b"x").is_err());
        }
        assert!(matches!(
            store.path("abc", "p/g"),
            Err(ClipStoreError::InvalidExtension)
        ));
        assert!(matches!(
            store.path("abc", ""),
            Err(ClipStoreError::InvalidExtension)
        ));
    }
}
