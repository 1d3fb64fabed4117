//! Logging: the tracing subscriber of the CLI, as text for people or as JSON lines for log collectors.

use tracing::Subscriber;
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::EnvFilter;

/// At most one log line a minute for a condition that repeats (a full disk, a clip that
/// cannot be cached), counting the occurrences held back in between.
pub struct OncePerMinute {
    last_ms: std::sync::atomic::AtomicI64,
    held_back: std::sync::atomic::AtomicU64,
}

impl OncePerMinute {
    pub const fn new() -> OncePerMinute {
        OncePerMinute {
            last_ms: std::sync::atomic::AtomicI64::new(i64::MIN),
            held_back: std::sync::atomic::AtomicU64::new(0),
        }
    }

    /// For an occurrence at `now_ms`: `Some(occurrences held back since the last line)` if
    /// this one is to be logged (the first, or a minute after the last logged), else `None`.
    pub fn due(&self, now_ms: i64) -> Option<u64> {
        use std::sync::atomic::Ordering;
        let last = self.last_ms.load(Ordering::Relaxed);
        let due = last == i64::MIN || now_ms.saturating_sub(last) >= 60_000;
        if due
            && self
                .last_ms
                .compare_exchange(last, now_ms, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            Some(self.held_back.swap(0, Ordering::Relaxed))
        } else {
            self.held_back.fetch_add(1, Ordering::Relaxed);
            None
        }
    }
}

impl Default for OncePerMinute {
    fn default() -> OncePerMinute {
        OncePerMinute::new()
    }
}

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line, the event's fields at the top level.
    Json,
}

impl LogFormat {
    pub fn parse(s: &str) -> Result<LogFormat, String> {
        match s {
            "text" => Ok(LogFormat::Text),
            "json" => Ok(LogFormat::Json),
            other => Err(format!("log format must be text or json, not {other:?}")),
        }
    }
}

/// A subscriber writing `format` lines that pass `filter` to `writer`, without colour
/// codes (see [`init`] for a terminal's).
pub fn subscriber<W>(
    format: LogFormat,
    filter: EnvFilter,
    writer: W,
) -> Box<dyn Subscriber + Send + Sync>
where
    W: for<'w> MakeWriter<'w> + Send + Sync + 'static,
{
    coloured_subscriber(format, filter, writer, false)
}

fn coloured_subscriber<W>(
    format: LogFormat,
    filter: EnvFilter,
    writer: W,
    ansi: bool,
) -> Box<dyn Subscriber + Send + Sync>
where
    W: for<'w> MakeWriter<'w> + Send + Sync + 'static,
{
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(writer);
    match format {
        LogFormat::Text => Box::new(builder.finish()),
        LogFormat::Json => Box::new(
            builder
                .json()
                .flatten_event(true)
                .with_current_span(false)
                .finish(),
        ),
    }
}

/// The format `init` chose, for the lines written on stdout for the person who started
/// the server (its address, a generated admin token).
static CHOSEN: std::sync::OnceLock<LogFormat> = std::sync::OnceLock::new();

/// A line for the person who started the server, on stdout: as written in text, and in the
/// JSON format one object with `timestamp`, `level`, `message` and the fields given at its
/// top level (as the log lines on stderr), so a collector reading stdout as JSON lines
/// parses it too.
pub fn announce(message: &str, fields: serde_json::Value) {
    println!(
        "{}",
        announcement(CHOSEN.get().copied().unwrap_or_default(), message, fields)
    );
}

fn announcement(format: LogFormat, message: &str, fields: serde_json::Value) -> String {
    match format {
        LogFormat::Text => message.to_string(),
        LogFormat::Json => {
            let mut line = match fields {
                serde_json::Value::Object(map) => map,
                _ => serde_json::Map::new(),
            };
            line.insert("message".into(), message.into());
            line.insert("level".into(), "INFO".into());
            // The clock the stderr lines are stamped with, formatted the same way.
            use tracing_subscriber::fmt::time::FormatTime;
            let mut stamp = String::new();
            let _ = tracing_subscriber::fmt::time::SystemTime.format_time(
                &mut tracing_subscriber::fmt::format::Writer::new(&mut stamp),
            );
            line.insert("timestamp".into(), stamp.into());
            serde_json::Value::Object(line).to_string()
        }
    }
}

/// Installs the process's subscriber on stderr. `RUST_LOG` overrides the default filter:
/// info (warnings only when `quiet`), with the noisy libraries at warn.
pub fn init(format: LogFormat, quiet: bool) {
    let default = if quiet {
        "warn"
    } else {
        "info,sqlx=warn,tower_http=warn"
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    // Colour for a person at a terminal only: in a file, journald or `docker logs` the
    // escape codes broke `grep` and took a third of each line. NO_COLOR turns it off.
    use std::io::IsTerminal;
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    // Fails only if a subscriber is already installed, which then keeps logging.
    let _ = coloured_subscriber(format, filter, std::io::stderr, ansi).try_init();
    let _ = CHOSEN.set(format);
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[test]
    fn a_repeated_condition_is_logged_once_a_minute_with_the_count_held_back() {
        let throttle = OncePerMinute::new();
        assert_eq!(throttle.due(1_000), Some(0), "the first is logged");
        assert_eq!(throttle.due(30_000), None);
        assert_eq!(throttle.due(60_999), None);
        assert_eq!(
            throttle.due(61_000),
            Some(2),
            "a minute on, with the two between"
        );
        assert_eq!(throttle.due(61_001), None);
    }

    /// A writer into a shared buffer, to read what was logged.
    #[derive(Clone, Default)]
    pub(crate) struct Captured(pub Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Captured {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'w> MakeWriter<'w> for Captured {
        type Writer = Captured;
        fn make_writer(&'w self) -> Captured {
            self.clone()
        }
    }

    #[test]
    fn json_lines_carry_the_event_fields_at_the_top_level() {
        let out = Captured::default();
        let sub = subscriber(LogFormat::Json, EnvFilter::new("info"), out.clone());
        tracing::subscriber::with_default(sub, || {
            tracing::info!(target: "clicker::http", method = "GET", status = 200u16, "request");
            tracing::debug!("filtered out");
        });
        let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).expect("a JSON line"))
            .collect();
        assert_eq!(lines.len(), 1, "{text}");
        assert_eq!(lines[0]["method"], "GET");
        assert_eq!(lines[0]["status"], 200);
        assert_eq!(lines[0]["message"], "request");
        assert_eq!(lines[0]["level"], "INFO");
    }

    #[test]
    fn text_lines_carry_no_colour_codes() {
        let out = Captured::default();
        let sub = subscriber(LogFormat::Text, EnvFilter::new("info"), out.clone());
        tracing::subscriber::with_default(sub, || {
            tracing::info!(status = 200u16, "request");
        });
        let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
        assert!(
            text.contains("INFO") && text.contains("status=200"),
            "{text}"
        );
        assert!(!text.contains('\u{1b}'), "{text:?}");
    }

    #[test]
    fn formats_parse_by_name() {
        assert_eq!(LogFormat::parse("json"), Ok(LogFormat::Json));
        assert_eq!(LogFormat::parse("text"), Ok(LogFormat::Text));
        assert!(LogFormat::parse("xml").is_err());
    }

    #[test]
    fn an_announcement_is_its_text_or_one_json_object_with_its_fields() {
        let fields = serde_json::json!({"url": "http://127.0.0.1:3000"});
        assert_eq!(
            announcement(LogFormat::Text, "serving on x", fields.clone()),
            "serving on x"
        );
        let line: serde_json::Value =
            serde_json::from_str(&announcement(LogFormat::Json, "serving on x", fields))
                .expect("one JSON object");
        assert_eq!(line["message"], "serving on x");
        assert_eq!(line["url"], "http://127.0.0.1:3000");
        assert_eq!(line["level"], "INFO");
        assert!(
            line["timestamp"]
                .as_str()
                .is_some_and(|t| t.starts_with("20")),
            "{line}"
        );
    }
}
