//! Operations: `/metrics` in Prometheus text format, and the middleware that counts, times and logs every request by its route template.

// `/metrics` needs no token: it shows what the public `GET /api/v1/experiments` already
// shows (label counts, queue depth, versions, env steps) plus request counts per route, and
// nothing secret or hidden (no true returns, no trainer ids), so a scraper needs no admin
// token lying in its config.

use super::openapi::ErrorBody;
use super::{AppError, AppState};
use crate::store::ExperimentGauges;
use axum::extract::{MatchedPath, Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Extension;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::{Arc, Mutex};
use std::time::Instant;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(metrics))
}

/// Upper bounds of the latency histogram's buckets, in seconds (Prometheus' defaults).
const BUCKETS: [f64; 11] = [
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

/// The route label of requests no route matched: one value, whatever the raw path.
const UNMATCHED: &str = "unmatched";

#[derive(Debug, Default, Clone)]
struct Histogram {
    /// Cumulative counts per bucket of `BUCKETS`.
    buckets: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    fn observe(&mut self, seconds: f64) {
        for (bucket, bound) in self.buckets.iter_mut().zip(BUCKETS) {
            if seconds <= bound {
                *bucket += 1;
            }
        }
        self.count += 1;
        self.sum += seconds;
    }
}

#[derive(Debug, Default)]
struct Counters {
    /// (method, route template, status) → requests.
    requests: BTreeMap<(&'static str, String, u16), u64>,
    /// (method, route template) → latency.
    latency: BTreeMap<(&'static str, String), Histogram>,
}

/// Request counters and latency histograms, kept in memory. Keys are route templates
/// (`/api/v1/tasks/{id}/label`), never raw paths, so there are at most routes × methods ×
/// statuses of them however many ids clients send.
#[derive(Debug, Default)]
pub struct HttpMetrics {
    counters: Mutex<Counters>,
}

/// Methods are a label too: anything unusual is one value, so it cannot grow the map.
fn method_label(method: &axum::http::Method) -> &'static str {
    use axum::http::Method;
    match *method {
        Method::GET => "GET",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::PATCH => "PATCH",
        Method::DELETE => "DELETE",
        Method::HEAD => "HEAD",
        Method::OPTIONS => "OPTIONS",
        _ => "OTHER",
    }
}

impl HttpMetrics {
    fn record(&self, method: &'static str, route: &str, status: u16, seconds: f64) {
        // A poisoned lock only means another request panicked mid-update: counts stay usable.
        let mut c = self.counters.lock().unwrap_or_else(|p| p.into_inner());
        *c.requests
            .entry((method, route.to_string(), status))
            .or_default() += 1;
        c.latency
            .entry((method, route.to_string()))
            .or_default()
            .observe(seconds);
    }

    fn write(&self, out: &mut String) {
        let c = self.counters.lock().unwrap_or_else(|p| p.into_inner());
        family(
            out,
            "clicker_http_requests_total",
            "counter",
            "HTTP requests answered, by method, route template and status.",
        );
        for ((method, route, status), n) in &c.requests {
            let labels = format!(
                "method=\"{method}\",route=\"{}\",status=\"{status}\"",
                escape(route)
            );
            let _ = writeln!(out, "clicker_http_requests_total{{{labels}}} {n}");
        }
        family(
            out,
            "clicker_http_request_duration_seconds",
            "histogram",
            "Time to answer an HTTP request, by method and route template.",
        );
        for ((method, route), h) in &c.latency {
            let labels = format!("method=\"{method}\",route=\"{}\"", escape(route));
            let name = "clicker_http_request_duration_seconds";
            for (bound, n) in BUCKETS.iter().zip(h.buckets) {
                let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{bound}\"}} {n}");
            }
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", h.count);
            let _ = writeln!(out, "{name}_sum{{{labels}}} {}", h.sum);
            let _ = writeln!(out, "{name}_count{{{labels}}} {}", h.count);
        }
    }
}

/// Counts, times and logs one request under its matched route template.
pub async fn track(
    State(metrics): State<Arc<HttpMetrics>>,
    request: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    let method = method_label(request.method());
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| UNMATCHED.to_string());
    let client = request
        .extensions()
        .get::<super::public::ClientIp>()
        .map(|c| c.0);
    let response = next.run(request).await;
    let elapsed = started.elapsed();
    let status = response.status().as_u16();
    metrics.record(method, &route, status, elapsed.as_secs_f64());
    // Whole microseconds: the log reads 0.169, not 0.16942300000000002. The time is to the
    // response's headers; a streamed download goes on after it.
    let latency_ms = elapsed.as_micros() as f64 / 1000.0;
    match status {
        // Refused credentials and spent limits name the address they came from, so an
        // operator sees who guesses tokens (ordinary requests do not: a participant's
        // address is theirs).
        401 | 403 | 429 => tracing::info!(
            target: "clicker::http",
            method,
            route = %route,
            status,
            latency_ms,
            client = %client.map_or_else(|| "-".to_string(), |ip| ip.to_string()),
            "request refused"
        ),
        // Polls that found nothing (a waiting page asks every second or two), probes and
        // unchanged files: three quarters of a study's lines, at debug.
        204 | 304 => {
            tracing::debug!(target: "clicker::http", method, route = %route, status, latency_ms, "request")
        }
        _ if route == "/healthz" || route == "/metrics" => {
            tracing::debug!(target: "clicker::http", method, route = %route, status, latency_ms, "request")
        }
        _ => {
            tracing::info!(target: "clicker::http", method, route = %route, status, latency_ms, "request")
        }
    }
    response
}

/// One per-experiment family: name, type, help, and how to read it off the gauges.
type Gauge = (
    &'static str,
    &'static str,
    &'static str,
    fn(&ExperimentGauges) -> f64,
);

fn family(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}

/// A label value as the text format wants it: backslash, quote and newline escaped.
fn escape(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// Prometheus text format 0.0.4: per-experiment labels, queue, leases, steps and model
/// versions, and request counts and latency per route.
#[utoipa::path(get, path = "/metrics", tag = "operations",
    responses(
        (status = 200, description = "Prometheus text format 0.0.4", content_type = "text/plain; version=0.0.4", body = String),
        (status = 500, description = "The database does not answer", body = ErrorBody),
    ))]
async fn metrics(
    State(state): State<AppState>,
    Extension(http): Extension<Arc<HttpMetrics>>,
) -> Result<Response, AppError> {
    let experiments = state.store.experiment_gauges().await?;
    let mut out = String::new();
    let gauges: [Gauge; 7] = [
        (
            "clicker_labels_total",
            "counter",
            "Labels stored for the experiment.",
            |g| g.labels as f64,
        ),
        (
            "clicker_presses_total",
            "counter",
            "Good / bad presses stored for the experiment.",
            |g| g.presses as f64,
        ),
        (
            "clicker_tasks_open",
            "gauge",
            "Tasks still wanting labels (the queue depth).",
            |g| g.tasks_open as f64,
        ),
        (
            "clicker_leases_active",
            "gauge",
            "Tasks leased to a trainer right now.",
            |g| g.leases_active as f64,
        ),
        (
            "clicker_env_steps",
            "counter",
            "Environment steps the policy has trained for (TAMER alone: acted in watched clips).",
            |g| g.env_steps as f64,
        ),
        (
            "clicker_policy_version",
            "gauge",
            "Version of the latest policy.",
            |g| g.policy_version as f64,
        ),
        (
            "clicker_reward_model_version",
            "gauge",
            "Version of the latest reward model.",
            |g| g.reward_model_version as f64,
        ),
    ];
    for (name, kind, help, value) in gauges {
        family(&mut out, name, kind, help);
        for g in &experiments {
            let _ = writeln!(
                out,
                "{name}{{experiment=\"{}\",name=\"{}\"}} {}",
                g.id,
                escape(&g.name),
                value(g)
            );
        }
    }
    // One series per status, 1 for the experiment's own: alert on `status="failed"`.
    family(
        &mut out,
        "clicker_experiment_status",
        "gauge",
        "1 for the experiment's status (running, paused, finished or failed), else 0.",
    );
    for g in &experiments {
        for status in ["running", "paused", "finished", "failed"] {
            let _ = writeln!(
                out,
                "clicker_experiment_status{{experiment=\"{}\",name=\"{}\",status=\"{status}\"}} {}",
                g.id,
                escape(&g.name),
                u8::from(g.status == status)
            );
        }
    }
    let writes = state.store.writer_stats();
    family(
        &mut out,
        "clicker_store_commits_total",
        "counter",
        "Transactions the label and lease writer committed (one fsync each).",
    );
    let _ = writeln!(out, "clicker_store_commits_total {}", writes.commits);
    family(
        &mut out,
        "clicker_store_writes_total",
        "counter",
        "Labels and leases written; divided by commits, how many share an fsync.",
    );
    let _ = writeln!(out, "clicker_store_writes_total {}", writes.jobs);
    http.write(&mut out);
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        out,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_histogram_is_cumulative_and_counts_every_request() {
        let m = HttpMetrics::default();
        m.record("GET", "/a/{id}", 200, 0.003);
        m.record("GET", "/a/{id}", 200, 0.2);
        m.record("GET", "/a/{id}", 404, 20.0);
        let mut out = String::new();
        m.write(&mut out);
        assert!(out.contains(
            "clicker_http_requests_total{method=\"GET\",route=\"/a/{id}\",status=\"200\"} 2"
        ));
        assert!(out.contains("le=\"0.005\"} 1"), "{out}");
        assert!(out.contains("le=\"0.25\"} 2"), "{out}");
        assert!(out.contains("le=\"10\"} 2"), "{out}");
        assert!(out.contains("le=\"+Inf\"} 3"), "{out}");
        assert!(out.contains(
            "clicker_http_request_duration_seconds_count{method=\"GET\",route=\"/a/{id}\"} 3"
        ));
    }

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(escape("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
    }

    /// This thread's info-level events as JSON lines into a buffer, while the guard lives.
    fn capture_info_log() -> (
        crate::logging::tests::Captured,
        tracing::subscriber::DefaultGuard,
    ) {
        let out = crate::logging::tests::Captured::default();
        let sub = crate::logging::subscriber(
            crate::logging::LogFormat::Json,
            tracing_subscriber::EnvFilter::new("info"),
            out.clone(),
        );
        (out, tracing::subscriber::set_default(sub))
    }

    /// What was logged, as text and as one JSON value a line.
    fn logged_lines(out: &crate::logging::tests::Captured) -> (String, Vec<serde_json::Value>) {
        let logged = String::from_utf8(out.0.lock().expect("log").clone()).expect("utf-8");
        let lines = logged
            .lines()
            .map(|l| serde_json::from_str(l).expect("JSON line"))
            .collect();
        (logged, lines)
    }

    #[tokio::test]
    async fn requests_are_counted_and_logged_under_their_route_template() {
        use axum::body::Body;
        use tower::ServiceExt;

        let m = Arc::new(HttpMetrics::default());
        let app = axum::Router::new()
            .route("/things/{id}", axum::routing::get(|| async { "ok" }))
            .layer(axum::middleware::from_fn_with_state(m.clone(), track));
        let (out, _guard) = capture_info_log();
        for path in ["/things/42", "/things/43", "/elsewhere/44"] {
            let request = Request::get(path).body(Body::empty()).expect("request");
            app.clone().oneshot(request).await.expect("response");
        }

        let mut text = String::new();
        m.write(&mut text);
        assert!(text.contains(
            "clicker_http_requests_total{method=\"GET\",route=\"/things/{id}\",status=\"200\"} 2"
        ));
        assert!(text.contains(
            "clicker_http_requests_total{method=\"GET\",route=\"unmatched\",status=\"404\"} 1"
        ));
        // Raw paths never become labels (a bare "42" may be a digit of a latency sum).
        assert!(
            !text.contains("/things/42") && !text.contains("/elsewhere"),
            "{text}"
        );

        let (logged, lines) = logged_lines(&out);
        assert_eq!(lines.len(), 3, "{logged}");
        assert_eq!(lines[0]["method"], "GET");
        assert_eq!(lines[0]["route"], "/things/{id}");
        assert_eq!(lines[0]["status"], 200);
        assert!(lines[0]["latency_ms"].as_f64().is_some_and(|ms| ms >= 0.0));
        assert_eq!(lines[2]["route"], "unmatched");
    }

    #[tokio::test]
    async fn polls_that_find_nothing_are_logged_at_debug_and_refusals_with_their_address() {
        use axum::body::Body;
        use axum::http::StatusCode;
        use tower::ServiceExt;

        let m = Arc::new(HttpMetrics::default());
        // The probe's path by name: this router is the test's, not the API's.
        let probe = "/healthz";
        let app = axum::Router::new()
            .route(
                "/next",
                axum::routing::get(|| async { StatusCode::NO_CONTENT }),
            )
            .route(
                "/secret",
                axum::routing::get(|| async { StatusCode::UNAUTHORIZED }),
            )
            .route(probe, axum::routing::get(|| async { "ok" }))
            .layer(axum::middleware::from_fn_with_state(m.clone(), track));
        let (out, _guard) = capture_info_log();
        for path in ["/next", "/healthz", "/secret"] {
            let mut request = Request::get(path).body(Body::empty()).expect("request");
            // As `public::record_client_ip` records it for every request.
            request
                .extensions_mut()
                .insert(super::super::public::ClientIp(std::net::IpAddr::from([
                    192, 0, 2, 7,
                ])));
            app.clone().oneshot(request).await.expect("response");
        }
        let (logged, lines) = logged_lines(&out);
        assert_eq!(lines.len(), 1, "{logged}");
        assert_eq!(lines[0]["route"], "/secret");
        assert_eq!(lines[0]["status"], 401);
        assert_eq!(lines[0]["client"], "192.0.2.7");
        assert_eq!(lines[0]["message"], "request refused");
        // Every request is still counted.
        let mut text = String::new();
        m.write(&mut text);
        assert!(text.contains("route=\"/next\",status=\"204\"} 1"), "{text}");
    }
}
