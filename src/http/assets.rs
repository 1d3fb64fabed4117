//! The pages' scripts and stylesheets, compiled in: served with an ETag (a 304 while unchanged) and gzipped for browsers that take it.

use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use std::io::Write;
use std::sync::OnceLock;

/// One compiled-in file, with its ETag and gzipped bytes made at its first request.
pub struct Asset {
    content_type: &'static str,
    body: &'static str,
    prepared: OnceLock<Prepared>,
}

struct Prepared {
    etag: HeaderValue,
    /// The gzipped bytes' own tag (a strong ETag names one representation).
    gzip_etag: HeaderValue,
    /// `None` if gzip did not make it smaller (or failed).
    gzip: Option<Vec<u8>>,
}

impl Asset {
    pub const fn new(content_type: &'static str, body: &'static str) -> Asset {
        Asset {
            content_type,
            body,
            prepared: OnceLock::new(),
        }
    }

    fn prepared(&self) -> &Prepared {
        self.prepared.get_or_init(|| {
            let digest = super::auth::hash_token(self.body);
            let etag = HeaderValue::from_str(&format!("\"{}\"", &digest[..16]))
                .unwrap_or_else(|_| HeaderValue::from_static("\"static\""));
            let gzip_etag = HeaderValue::from_str(&format!("\"{}-gz\"", &digest[..16]))
                .unwrap_or_else(|_| HeaderValue::from_static("\"static-gz\""));
            let mut encoder =
                flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
            let gzip = encoder
                .write_all(self.body.as_bytes())
                .and_then(|()| encoder.finish())
                .ok()
                .filter(|bytes| bytes.len() < self.body.len());
            Prepared {
                etag,
                gzip_etag,
                gzip,
            }
        })
    }

    /// The file, or a 304 when the browser's copy is this one. `no-cache` still: a new
    /// binary's files are asked for at once, but an unchanged one costs a round trip, not
    /// its bytes (a participant's page loads four of them, ~47 KB, on every page).
    pub fn respond(&'static self, headers: &HeaderMap) -> Response {
        let prepared = self.prepared();
        let gzipped = prepared.gzip.as_ref().filter(|_| accepts_gzip(headers));
        let etag = match gzipped {
            Some(_) => &prepared.gzip_etag,
            None => &prepared.etag,
        };
        // Either representation's tag: both are this file.
        let fresh = headers
            .get_all(header::IF_NONE_MATCH)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .any(|tag| {
                let tag = tag.trim();
                let tag = tag.trim_start_matches("W/").as_bytes();
                tag == b"*"
                    || tag == prepared.etag.as_bytes()
                    || tag == prepared.gzip_etag.as_bytes()
            });
        let common = [
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
            (header::ETAG, etag.clone()),
            (header::VARY, HeaderValue::from_static("accept-encoding")),
        ];
        if fresh {
            return (StatusCode::NOT_MODIFIED, common).into_response();
        }
        let content_type = (
            header::CONTENT_TYPE,
            HeaderValue::from_static(self.content_type),
        );
        match gzipped {
            Some(gzip) => (
                StatusCode::OK,
                common,
                [
                    content_type,
                    (header::CONTENT_ENCODING, HeaderValue::from_static("gzip")),
                ],
                gzip.clone(),
            )
                .into_response(),
            _ => (StatusCode::OK, common, [content_type], self.body).into_response(),
        }
    }
}

/// Whether `Accept-Encoding` takes gzip: named with a weight above 0, or not named and
/// `*` taken (RFC 9110 §12.5.3: a coding named wins over `*`).
fn accepts_gzip(headers: &HeaderMap) -> bool {
    let codings: Vec<(String, bool)> = headers
        .get_all(header::ACCEPT_ENCODING)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|coding| {
            let mut parts = coding.split(';').map(str::trim);
            let name = parts.next().unwrap_or("").to_ascii_lowercase();
            let refused = parts.any(|p| {
                p.strip_prefix("q=")
                    .and_then(|q| q.parse::<f32>().ok())
                    .is_some_and(|q| q == 0.0)
            });
            (name, !refused)
        })
        .collect();
    let weight = |name: &str| codings.iter().find(|(n, _)| n == name).map(|(_, ok)| *ok);
    weight("gzip").or_else(|| weight("*")).unwrap_or(false)
}

pub static PLAYER_JS: Asset = Asset::new(
    "text/javascript; charset=utf-8",
    include_str!("../../static/player.js"),
);
pub static LABEL_JS: Asset = Asset::new(
    "text/javascript; charset=utf-8",
    include_str!("../../static/label.js"),
);
pub static WATCH_JS: Asset = Asset::new(
    "text/javascript; charset=utf-8",
    include_str!("../../static/watch.js"),
);
pub static STYLE_CSS: Asset = Asset::new(
    "text/css; charset=utf-8",
    include_str!("../../static/style.css"),
);
pub static ADMIN_JS: Asset = Asset::new(
    "text/javascript; charset=utf-8",
    include_str!("../../static/admin.js"),
);
pub static ADMIN_CSS: Asset = Asset::new(
    "text/css; charset=utf-8",
    include_str!("../../static/admin.css"),
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gzip_is_taken_unless_refused() {
        let with = |value: &'static str| {
            let mut h = HeaderMap::new();
            h.insert(header::ACCEPT_ENCODING, HeaderValue::from_static(value));
            accepts_gzip(&h)
        };
        assert!(with("gzip, deflate, br"));
        assert!(with("br;q=1.0, GZIP;q=0.5"));
        assert!(with("*"));
        assert!(!with("gzip;q=0"));
        assert!(!with("gzip;q=0, *"), "named wins over *");
        assert!(!with("*;q=0"));
        assert!(!with("br, identity"));
        assert!(!accepts_gzip(&HeaderMap::new()));
    }
}
