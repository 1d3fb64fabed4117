//! The accept loop: serves the router over HTTP/1.1 with read timeouts and a connection cap, and drains on shutdown.
//!
//! `axum::serve` sets no timer on hyper, so a client that sends its headers a byte at a
//! time (or never) held a connection and its file descriptor for ever; enough of them
//! and the server could accept nobody. Here a request's headers must arrive within
//! `read_timeout`, a body may not stall longer than that between chunks (the routes
//! answer 400), and at most `max_connections` are open at once: past it the loop stops
//! accepting, and new clients wait in the kernel's backlog instead of being handed an
//! error. Not bounded here: a client that reads its answer very slowly (no write timeout),
//! and how many connections one address opens (behind a proxy every client has its
//! address).

use axum::extract::ConnectInfo;
use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tower::ServiceExt;

/// Bounds on what one connection may hold.
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    /// Longest wait for a request's headers, and longest stall inside its body.
    pub read_timeout: Duration,
    /// Connections open at once.
    pub max_connections: usize,
}

/// The timeout layer's 408 has no body: it gets the JSON error every other refusal has,
/// saying what ran out.
async fn explain_timeout(
    response: axum::response::Response,
    limit: Duration,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    if response.status() != axum::http::StatusCode::REQUEST_TIMEOUT
        || response
            .headers()
            .contains_key(axum::http::header::CONTENT_TYPE)
    {
        return response;
    }
    let message = format!(
        "request timeout: the request was not received and answered within {} s; a label \
         sent again with its Idempotency-Key is stored once",
        limit.as_secs()
    );
    let body = serde_json::json!({"error": {"code": "request_timeout", "message": message}});
    let mut timed_out = (axum::http::StatusCode::REQUEST_TIMEOUT, axum::Json(body)).into_response();
    // Its body may be half read: the connection cannot be reused.
    timed_out.headers_mut().insert(
        axum::http::header::CONNECTION,
        axum::http::HeaderValue::from_static("close"),
    );
    timed_out
}

/// Serves `router` on `listener` until `shutdown` resolves, then lets open requests
/// finish (the caller bounds how long it waits) and returns.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    shutdown: impl std::future::Future<Output = ()>,
) -> std::io::Result<()> {
    // A body fed a byte just inside each read timeout would hold its connection for days:
    // a whole request (its body read and its handler run; a streamed download is not
    // counted) must be done within ten read timeouts, or it is a 408.
    let router = router
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            limits.read_timeout,
        ))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            axum::http::StatusCode::REQUEST_TIMEOUT,
            limits.read_timeout * 10,
        ))
        .layer(axum::middleware::map_response(move |response| {
            explain_timeout(response, limits.read_timeout * 10)
        }));
    let max_connections = within_open_files(limits.max_connections);
    let slots = Arc::new(Semaphore::new(max_connections));
    // Each connection holds a receiver; shutdown is a send, and the drain waits until
    // every receiver is dropped.
    let (closing, closing_rx) = watch::channel(false);
    let mut shutdown = std::pin::pin!(shutdown);
    let mut warned_full = false;
    loop {
        let slot = tokio::select! {
            slot = slots.clone().acquire_owned() => match slot {
                Ok(slot) => slot,
                Err(_) => break,
            },
            () = &mut shutdown => break,
        };
        let (stream, remote) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(e) => {
                    // Out of file descriptors and the like: say so, and back off instead
                    // of spinning on the error.
                    if !is_per_connection_error(&e) {
                        tracing::warn!(error = %e, "cannot accept a connection");
                        tokio::time::sleep(Duration::from_millis(200)).await;
                    }
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        if slots.available_permits() == 0 {
            if !warned_full {
                tracing::warn!(
                    max_connections,
                    "every connection slot is taken; new clients wait until one closes"
                );
                warned_full = true;
            }
        } else {
            warned_full = false;
        }
        let _ = stream.set_nodelay(true);
        let router = router.clone();
        let service = tower::service_fn(move |mut request: hyper::Request<_>| {
            // What `into_make_service_with_connect_info` gave: rate limits key
            // unauthenticated requests by the client's address.
            request.extensions_mut().insert(ConnectInfo(remote));
            router.clone().oneshot(request.map(axum::body::Body::new))
        });
        let mut closing = closing_rx.clone();
        tokio::spawn(async move {
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(limits.read_timeout);
            let connection =
                builder.serve_connection(TokioIo::new(stream), TowerToHyperService::new(service));
            let mut connection = std::pin::pin!(connection);
            tokio::select! {
                result = connection.as_mut() => {
                    if let Err(e) = result {
                        tracing::debug!(error = %e, %remote, "connection ended with an error");
                    }
                }
                _ = closing.changed() => {
                    connection.as_mut().graceful_shutdown();
                    let _ = connection.await;
                }
            }
            drop(slot);
        });
    }
    drop(listener);
    let _ = closing.send(true);
    drop(closing_rx);
    closing.closed().await;
    Ok(())
}

/// Errors of one half-open connection (the client gave up before we accepted it): the
/// listener itself is fine.
fn is_per_connection_error(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::ConnectionRefused
            | std::io::ErrorKind::ConnectionAborted
            | std::io::ErrorKind::ConnectionReset
    )
}

/// Open files kept for the database, its WAL, clips being served and logs.
const FILES_BESIDE_CONNECTIONS: u64 = 128;

/// `wanted` connections, or fewer if the process may not open that many files: each is
/// one, and past the limit `accept` fails for everyone. Raises the soft limit on open files
/// to the hard one first (the usual soft 1,024 is a default, not a choice).
fn within_open_files(wanted: usize) -> usize {
    let wanted = wanted.max(1);
    #[cfg(unix)]
    {
        let mut limit = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit / setrlimit only read and write the struct passed to them.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) } != 0 {
            return wanted;
        }
        let needed = wanted as u64 + FILES_BESIDE_CONNECTIONS;
        if limit.rlim_cur < needed && limit.rlim_cur < limit.rlim_max {
            let raised = libc::rlimit {
                rlim_cur: needed.min(limit.rlim_max),
                rlim_max: limit.rlim_max,
            };
            // SAFETY: as above.
            if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
                limit.rlim_cur = raised.rlim_cur;
            }
        }
        let room = limit
            .rlim_cur
            .saturating_sub(FILES_BESIDE_CONNECTIONS)
            .max(1);
        if (wanted as u64) > room {
            tracing::warn!(
                max_connections = wanted,
                open_files = limit.rlim_cur,
                "the process may open only {} files: serving at most {room} connections at once \
                 (raise `ulimit -n`)",
                limit.rlim_cur
            );
            return room as usize;
        }
    }
    wanted
}
