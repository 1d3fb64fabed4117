//! The accept loop: serves the router over HTTP/1.1 with read and write timeouts and connection caps, and drains on shutdown.
//!
//! `axum::serve` sets no timer on hyper, so a client that sends its headers a byte at a
//! time (or never) held a connection and its file descriptor for ever; enough of them
//! and the server could accept nobody. Here a request's headers must arrive within
//! `read_timeout`, a body may not stall longer than that between chunks (the routes
//! answer 400), an answer the client stops reading fails the connection after as long
//! (hyper has no write timeout: the stream is wrapped), and at most `max_connections` are
//! open at once: past it the loop stops accepting, and new clients wait in the kernel's
//! backlog instead of being handed an error. One address (an IPv6 client's /64) may hold
//! `max_connections_per_ip` of them; past that it is answered 503, so it cannot take every
//! slot from the rest. Trusted proxies, which carry everyone's connections, are not counted.

use crate::config::IpNet;
use axum::extract::ConnectInfo;
use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::collections::HashMap;
use std::future::Future;
use std::net::IpAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Semaphore};
use tower::ServiceExt;

/// Bounds on what one connection may hold.
#[derive(Clone, Debug)]
pub struct ConnectionLimits {
    /// Longest wait for a request's headers, longest stall inside its body, and longest
    /// a client may leave its answer unread.
    pub read_timeout: Duration,
    /// Connections open at once.
    pub max_connections: usize,
    /// Connections one address (an IPv6 client's /64) may hold open at once.
    pub max_connections_per_ip: usize,
    /// Peers not counted per address: they carry many clients' connections.
    pub trusted_proxies: Vec<IpNet>,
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
    let whole_request = limits.read_timeout * 10;
    let router = router
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            limits.read_timeout,
        ))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            axum::http::StatusCode::REQUEST_TIMEOUT,
            whole_request,
        ))
        .layer(axum::middleware::map_response(move |response| {
            explain_timeout(response, whole_request)
        }));
    let max_connections = within_open_files(limits.max_connections);
    let slots = Arc::new(Semaphore::new(max_connections));
    let per_address = Arc::new(PerAddress::new(limits.max_connections_per_ip));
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
        let read_timeout = limits.read_timeout;
        let address_slot = if limits
            .trusted_proxies
            .iter()
            .any(|net| net.contains(remote.ip()))
        {
            None
        } else {
            match per_address.hold(remote.ip()) {
                Some(held) => Some(held),
                None => {
                    tokio::spawn(async move {
                        refuse_busy_address(stream).await;
                        drop(slot);
                    });
                    continue;
                }
            }
        };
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
                .header_read_timeout(read_timeout);
            let stream = WriteDeadline::new(stream, read_timeout);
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
            drop(address_slot);
            drop(slot);
        });
    }
    drop(listener);
    let _ = closing.send(true);
    drop(closing_rx);
    closing.closed().await;
    Ok(())
}

/// How many connections each address holds, for `max_connections_per_ip`; an entry lives
/// while its address has one open, so the table is never larger than the open connections.
struct PerAddress {
    cap: usize,
    open: Mutex<HashMap<IpAddr, usize>>,
    /// When an address was last refused in the log (once a minute, not per connection).
    last_warned: Mutex<Option<Instant>>,
}

/// One connection counted against its address until dropped.
struct AddressSlot {
    table: Arc<PerAddress>,
    block: IpAddr,
}

impl PerAddress {
    fn new(cap: usize) -> PerAddress {
        PerAddress {
            cap: cap.max(1),
            open: Mutex::new(HashMap::new()),
            last_warned: Mutex::new(None),
        }
    }

    /// A slot for a connection from `ip`, or `None` when its address holds the cap already.
    fn hold(self: &Arc<Self>, ip: IpAddr) -> Option<AddressSlot> {
        let block = super::public::address_block(ip);
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        let count = open.entry(block).or_insert(0);
        if *count >= self.cap {
            drop(open);
            let mut last = self.last_warned.lock().unwrap_or_else(|e| e.into_inner());
            if last.is_none_or(|at| at.elapsed() >= Duration::from_secs(60)) {
                *last = Some(Instant::now());
                tracing::warn!(
                    client = %block,
                    max_connections_per_ip = self.cap,
                    "an address holds every connection it may; its new ones are answered 503 \
                     (behind a reverse proxy, name it in trusted_proxies)"
                );
            }
            return None;
        }
        *count += 1;
        Some(AddressSlot {
            table: self.clone(),
            block,
        })
    }
}

impl Drop for AddressSlot {
    fn drop(&mut self) {
        let mut open = self.table.open.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(count) = open.get_mut(&self.block) {
            *count -= 1;
            if *count == 0 {
                open.remove(&self.block);
            }
        }
    }
}

/// How long a refused connection may keep its slot: the answer written, the client's
/// request read away until it closes.
const REFUSAL_GRACE: Duration = Duration::from_secs(2);

/// Answers a connection from an address over its cap at once (before its request: hyper
/// would wait up to the read timeout for that, each refusal holding a slot, so one address
/// could still fill every slot with refused connections), then closes it.
async fn refuse_busy_address(mut stream: TcpStream) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let body = serde_json::json!({"error": {
        "code": "too_many_connections",
        "message": "too many connections from your address are open at once; close some or \
                    retry shortly",
    }})
    .to_string();
    let answer = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\n\
         retry-after: 5\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let exchange = async {
        stream.write_all(answer.as_bytes()).await?;
        stream.shutdown().await?;
        // Closing with the request unread would reset the connection, and the client could
        // lose the answer: read until it closes its side.
        let mut sink = [0u8; 1024];
        while stream.read(&mut sink).await? > 0 {}
        Ok::<_, std::io::Error>(())
    };
    let _ = tokio::time::timeout(REFUSAL_GRACE, exchange).await;
}

/// A connection whose writes fail once the client has taken nothing for `limit`: hyper
/// would otherwise wait for ever on a client that stops reading its answer, holding the
/// connection's slot and the answer's buffers. A slow reader that keeps taking bytes is
/// not cut off.
struct WriteDeadline {
    stream: TcpStream,
    limit: Duration,
    /// Armed when a write cannot proceed; cleared when one does.
    stalled: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl WriteDeadline {
    fn new(stream: TcpStream, limit: Duration) -> WriteDeadline {
        WriteDeadline {
            stream,
            limit,
            stalled: None,
        }
    }

    /// After a write returned `Pending`: still pending, or an error once the stall is long.
    fn poll_stall<T>(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<T>> {
        let limit = self.limit;
        let stall = self
            .stalled
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(limit)));
        match stall.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!(
                    "the client read nothing of its answer for {} s",
                    limit.as_secs()
                ),
            ))),
            Poll::Pending => Poll::Pending,
        }
    }

    fn progressed<T>(
        &mut self,
        result: Poll<std::io::Result<T>>,
        cx: &mut Context<'_>,
    ) -> Poll<std::io::Result<T>> {
        match result {
            Poll::Ready(done) => {
                self.stalled = None;
                Poll::Ready(done)
            }
            Poll::Pending => self.poll_stall(cx),
        }
    }
}

impl AsyncRead for WriteDeadline {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for WriteDeadline {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        let result = Pin::new(&mut this.stream).poll_write(cx, buf);
        this.progressed(result, cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        let result = Pin::new(&mut this.stream).poll_write_vectored(cx, bufs);
        this.progressed(result, cx)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let result = Pin::new(&mut this.stream).poll_flush(cx);
        this.progressed(result, cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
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
        // Under a low limit half of it is kept for files (the process holds ~25 at rest):
        // a fixed 128 left a limit of 64 one connection, which one idle client held.
        let reserve = FILES_BESIDE_CONNECTIONS.min(limit.rlim_cur / 2);
        let room = limit.rlim_cur.saturating_sub(reserve).max(1);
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
