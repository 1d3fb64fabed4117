//! Where clients reach this server: its public origin (the `public_url` setting, else a proxy's or the request's host), and each request's client address (`trusted_proxies`).

use crate::config::{Config, IpNet};
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{header, HeaderMap};
use axum::middleware::Next;
use axum::response::Response;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

/// The first value of a header that proxies may send as a list (`X-Forwarded-Proto:
/// https, http` after two hops: the first is what the client used), trimmed; `None` when
/// absent or empty.
fn first_forwarded<'h>(headers: &'h HeaderMap, name: &str) -> Option<&'h str> {
    headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(',').next())
        .map(str::trim)
        .filter(|v| !v.is_empty())
}

/// Whether the client reached us over HTTPS: `public_url`'s scheme when it is set, else a
/// TLS-terminating proxy's `X-Forwarded-Proto`.
pub fn is_https(config: &Config, headers: &HeaderMap) -> bool {
    match &config.public_url {
        Some(url) => url.https,
        None => first_forwarded(headers, "x-forwarded-proto")
            .is_some_and(|proto| proto.eq_ignore_ascii_case("https")),
    }
}

/// The scheme and host clients reach us by, for absolute URLs (join links): `public_url`
/// when set, else a proxy's `X-Forwarded-Host` / `-Proto`, else the `Host` header; `None`
/// without any.
pub fn public_origin(config: &Config, headers: &HeaderMap) -> Option<String> {
    if let Some(url) = &config.public_url {
        return Some(url.origin());
    }
    let host = first_forwarded(headers, "x-forwarded-host")
        .or_else(|| first_forwarded(headers, header::HOST.as_str()))?;
    let scheme = if is_https(config, headers) {
        "https"
    } else {
        "http"
    };
    Some(format!("{scheme}://{host}"))
}

/// Whether a browser's write came from one of our own pages: its `Origin`, if sent, names
/// the host of `public_url`, of a proxy's `X-Forwarded-Host`, or of the request's `Host`.
/// A page of another site cannot make the browser send any of them (its `Origin` is its
/// own, and a cross-site form cannot set headers), so each is safe to accept; a proxy
/// that rewrites `Host` (nginx's default) leaves the first two.
pub fn same_origin(config: &Config, headers: &HeaderMap) -> bool {
    let Some(origin) = headers.get(header::ORIGIN) else {
        return true;
    };
    let Some(origin) = origin.to_str().ok() else {
        return false;
    };
    let origin_host = origin.split_once("://").map_or(origin, |(_, rest)| rest);
    let matches = |host: &str| !host.is_empty() && origin_host.eq_ignore_ascii_case(host);
    // The public URL names its scheme too: a page served over plain HTTP is not ours.
    config
        .public_url
        .as_ref()
        .is_some_and(|u| origin.eq_ignore_ascii_case(&u.origin()))
        || first_forwarded(headers, "x-forwarded-host").is_some_and(matches)
        || first_forwarded(headers, header::HOST.as_str()).is_some_and(matches)
}

/// The address a request came from, as rate limits and logs count it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClientIp(pub IpAddr);

/// The block one client is counted as, by rate limits and the per-address connection cap:
/// an IPv6 client's /64, since one subscriber is given a whole /64 and may take a new
/// address inside it for every request; an IPv4 one (also when written IPv4-mapped) as is.
pub fn address_block(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V4(_) => ip,
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => {
                let prefix = u128::from(v6) & !((1u128 << 64) - 1);
                IpAddr::V6(std::net::Ipv6Addr::from(prefix))
            }
        },
    }
}

/// The client of a connection from `peer`: the peer itself, unless it is a trusted proxy,
/// whose `X-Forwarded-For` is then read from the right (each proxy appends the address it
/// was reached from) to the first address that is not a trusted proxy. Entries further
/// left were written by the client and are not believed.
pub fn client_ip(trusted: &[IpNet], peer: IpAddr, headers: &HeaderMap) -> IpAddr {
    let is_trusted = |ip: IpAddr| trusted.iter().any(|net| net.contains(ip));
    if !is_trusted(peer) {
        return peer;
    }
    let mut client = peer;
    let hops = headers
        .get_all("x-forwarded-for")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .collect::<Vec<_>>();
    for hop in hops.iter().rev() {
        let Some(ip) = parse_hop(hop.trim()) else {
            // Garbage where an address should be: stop at the last address believed.
            break;
        };
        client = ip;
        if !is_trusted(ip) {
            break;
        }
    }
    client
}

/// An `X-Forwarded-For` entry: `1.2.3.4`, `1.2.3.4:5678`, `2001:db8::1` or `[2001:db8::1]:5678`.
fn parse_hop(hop: &str) -> Option<IpAddr> {
    hop.parse::<IpAddr>()
        .ok()
        .or_else(|| hop.parse::<SocketAddr>().ok().map(|a| a.ip()))
}

/// The middleware: records each request's [`ClientIp`] (absent when the router is driven
/// without a socket, as in unit tests).
pub async fn record_client_ip(
    State(trusted): State<Arc<Vec<IpNet>>>,
    mut request: Request,
    next: Next,
) -> Response {
    let peer = request
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.ip());
    if let Some(peer) = peer {
        let ip = client_ip(&trusted, peer, request.headers());
        if ip == peer && request.headers().contains_key("x-forwarded-for") {
            warn_untrusted_proxy(peer, &trusted);
        }
        request.extensions_mut().insert(ClientIp(ip));
    }
    next.run(request).await
}

/// Says once that a proxy's requests are read as its own: behind it every participant
/// counts as its address, in rate limits, logs and `max_connections_per_ip`.
fn warn_untrusted_proxy(peer: IpAddr, trusted: &[IpNet]) {
    use std::sync::atomic::{AtomicBool, Ordering};
    static WARNED: AtomicBool = AtomicBool::new(false);
    // A trusted proxy's chain that ends in trusted hops is read as the nearest: not this.
    if trusted.iter().any(|net| net.contains(peer)) || WARNED.swap(true, Ordering::Relaxed) {
        return;
    }
    tracing::warn!(
        peer = %peer,
        "requests from {peer} name a client in X-Forwarded-For, but {peer} is not in \
         trusted_proxies: every client behind it counts as {peer} (rate limits, logs, and \
         max_connections_per_ip, past which they are refused). If it is your reverse proxy, \
         add it to trusted_proxies"
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{parse_public_url, parse_trusted_proxies};

    fn headers(pairs: &[(&'static str, &'static str)]) -> HeaderMap {
        let mut map = HeaderMap::new();
        for (name, value) in pairs {
            map.append(*name, value.parse().expect("header value"));
        }
        map
    }

    #[test]
    fn the_client_is_read_from_the_right_past_trusted_proxies_only() {
        let trusted = parse_trusted_proxies("127.0.0.1, 10.0.0.0/8").expect("parses");
        let ip = |s: &str| s.parse::<IpAddr>().expect("ip");
        let xff = headers(&[("x-forwarded-for", "6.6.6.6, 203.0.113.9, 10.1.2.3")]);
        // Through two proxies of ours: the address the outer one was reached from.
        assert_eq!(
            client_ip(&trusted, ip("127.0.0.1"), &xff),
            ip("203.0.113.9")
        );
        // Straight from the internet, the header is whatever the client wrote: ignored.
        assert_eq!(
            client_ip(&trusted, ip("198.51.100.1"), &xff),
            ip("198.51.100.1")
        );
        // No proxies trusted: never read.
        assert_eq!(client_ip(&[], ip("127.0.0.1"), &xff), ip("127.0.0.1"));
        // A proxy that sent no header, or garbage: the proxy (or the last address believed).
        assert_eq!(
            client_ip(&trusted, ip("127.0.0.1"), &HeaderMap::new()),
            ip("127.0.0.1")
        );
        let garbage = headers(&[("x-forwarded-for", "203.0.113.9, nonsense")]);
        assert_eq!(
            client_ip(&trusted, ip("127.0.0.1"), &garbage),
            ip("127.0.0.1")
        );
        // Ports, IPv6, repeated headers, and an IPv4 proxy seen on a dual-stack socket.
        let many = headers(&[
            ("x-forwarded-for", "[2001:db8::7]:4711"),
            ("x-forwarded-for", "10.0.0.2:80"),
        ]);
        assert_eq!(
            client_ip(&trusted, ip("::ffff:127.0.0.1"), &many),
            ip("2001:db8::7")
        );
    }

    #[test]
    fn the_public_url_wins_and_without_it_the_proxys_host_and_scheme_are_read_as_lists() {
        let mut config = Config::default();
        let proxied = headers(&[
            ("host", "127.0.0.1:3000"),
            ("x-forwarded-host", "study.example.org, internal:8080"),
            ("x-forwarded-proto", "HTTPS, http"),
        ]);
        assert!(is_https(&config, &proxied));
        assert_eq!(
            public_origin(&config, &proxied).as_deref(),
            Some("https://study.example.org")
        );
        let direct = headers(&[("host", "localhost:3000")]);
        assert_eq!(
            public_origin(&config, &direct).as_deref(),
            Some("http://localhost:3000")
        );
        assert_eq!(public_origin(&config, &HeaderMap::new()), None);
        config.public_url = Some(parse_public_url("https://Study.Example.org/").expect("url"));
        assert_eq!(
            public_origin(&config, &direct).as_deref(),
            Some("https://study.example.org")
        );
        assert!(is_https(&config, &direct), "the public URL says https");
    }

    #[test]
    fn a_write_from_our_own_page_passes_behind_a_proxy_that_rewrites_host_and_another_sites_does_not(
    ) {
        let mut config = Config::default();
        let from = |origin: &'static str, extra: &[(&'static str, &'static str)]| {
            let mut h = headers(&[("host", "127.0.0.1:3000"), ("origin", origin)]);
            for (name, value) in extra {
                h.append(*name, value.parse().expect("value"));
            }
            h
        };
        // nginx's default: Host rewritten, nothing forwarded. Refused without public_url
        // (nothing says which host is ours) and passed with it.
        let page = from("https://study.example.org", &[]);
        assert!(!same_origin(&config, &page));
        config.public_url = Some(parse_public_url("https://study.example.org").expect("url"));
        assert!(same_origin(&config, &page));
        assert!(!same_origin(&config, &from("https://evil.example", &[])));
        assert!(
            !same_origin(&config, &from("http://study.example.org", &[])),
            "plain HTTP"
        );
        config.public_url = None;
        // A proxy naming the host it was reached by.
        let forwarded = [("x-forwarded-host", "study.example.org")];
        assert!(same_origin(
            &config,
            &from("https://study.example.org", &forwarded)
        ));
        assert!(!same_origin(
            &config,
            &from("https://evil.example", &forwarded)
        ));
        // The request's own Host (no proxy, an SSH tunnel), and no Origin (not a browser).
        assert!(same_origin(&config, &from("http://127.0.0.1:3000", &[])));
        assert!(same_origin(&config, &headers(&[("host", "x")])));
        assert!(!same_origin(&config, &from("null", &[])));
    }
}
