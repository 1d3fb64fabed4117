//! Rate limits: token buckets per trainer credential and per client IP, as middleware that answers 429 with Retry-After.
//
// Who is limited by what:
// - A request carrying a credential (a bearer token, or the session cookie the route reads) is
//   limited per credential, keyed by a hash of it, without resolving it: no second database
//   lookup. Crowd workers behind one NAT share an IP, so authenticated traffic is never
//   limited per IP. The admin is exempt: `resolve` marks the admin's credentials once it has
//   seen them (`AdminMark`), so only the admin's very first request is counted. A client
//   token (the researcher's program) is marked likewise and from then on spends its own,
//   larger budget: a leaked one cannot flood the server until it is revoked.
// - A request without one (sign-in, /join, a new session) is limited per client IP.
// - A credential that turns out bad costs its IP too: each 401 answer, and each new session
//   minted for an unknown cookie, takes a token from the IP's failure bucket, and while that is
//   empty the IP's credentialed requests are refused as well, which stops token guessing.
// Memory stays bounded: buckets that have refilled (idle ones) are indistinguishable from new
// ones, so they are swept every few seconds and whenever a shard reaches its cap.

use super::auth::{bearer_token, cookie_value, ADMIN_COOKIE, SESSION_COOKIE};
use super::AppError;
use crate::config::Config;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::collections::hash_map::RandomState;
use std::collections::HashMap;
use std::hash::{BuildHasher, Hash};
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Independent locks, so concurrent requests rarely wait for each other.
const SHARDS: usize = 16;
/// Buckets kept per shard of one table (so at most 16 × 4096 keys per table).
const SHARD_CAP: usize = 4096;
/// How often a shard drops its refilled buckets.
const SWEEP_EVERY: Duration = Duration::from_secs(10);

/// `/healthz` requests per second the server answers, all callers together (a proxy or
/// monitor asks about once a second).
const HEALTH_CHECKS_PER_S: f64 = 50.0;

/// A sustained rate and a burst; `None` where the configuration turns the limit off.
#[derive(Debug, Clone, Copy)]
struct Limit {
    per_s: f64,
    burst: f64,
}

impl Limit {
    fn new(per_s: u32, burst: u32) -> Option<Limit> {
        (per_s > 0).then(|| Limit {
            per_s: f64::from(per_s),
            burst: f64::from(burst.max(1)),
        })
    }
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    last: Instant,
    /// The admin's credential: never limited.
    exempt: bool,
    /// A client token's budget, instead of its table's.
    own: Option<Limit>,
}

impl Bucket {
    fn full(limit: Limit, now: Instant) -> Bucket {
        Bucket {
            tokens: limit.burst,
            last: now,
            exempt: false,
            own: None,
        }
    }

    fn refill(&mut self, limit: Limit, now: Instant) {
        let elapsed = now.saturating_duration_since(self.last).as_secs_f64();
        self.tokens = (self.tokens + elapsed * limit.per_s).min(limit.burst);
        self.last = now;
    }

    /// Whole seconds until one token is back (at least 1, as Retry-After wants).
    fn retry_after_s(&self, limit: Limit) -> u64 {
        (((1.0 - self.tokens) / limit.per_s).ceil() as u64).max(1)
    }

    fn is_idle(&self, limit: Limit, now: Instant) -> bool {
        let elapsed = now.saturating_duration_since(self.last).as_secs_f64();
        self.tokens + elapsed * limit.per_s >= limit.burst
    }
}

struct Shard<K> {
    buckets: HashMap<K, Bucket>,
    swept: Instant,
}

/// One table of buckets, keyed by `K`, sharded by the key's hash.
struct Buckets<K> {
    limit: Limit,
    shards: Vec<Mutex<Shard<K>>>,
    hasher: RandomState,
}

/// What a bucket should do with a request.
#[derive(Clone, Copy, PartialEq)]
enum Take {
    /// Spend a token, or refuse when there is none.
    One,
    /// Refuse when there is no token, spend nothing.
    Peek,
    /// Spend a token if there is one, never refuse (for answers already given).
    Charge,
}

impl<K: Hash + Eq + Copy> Buckets<K> {
    fn new(limit: Limit) -> Buckets<K> {
        let now = Instant::now();
        Buckets {
            limit,
            shards: (0..SHARDS)
                .map(|_| {
                    Mutex::new(Shard {
                        buckets: HashMap::new(),
                        swept: now,
                    })
                })
                .collect(),
            hasher: RandomState::new(),
        }
    }

    fn shard(&self, key: &K) -> std::sync::MutexGuard<'_, Shard<K>> {
        let i = self.hasher.hash_one(key) as usize % SHARDS;
        // A panic while holding the lock leaves only counters behind: keep using them.
        self.shards[i].lock().unwrap_or_else(|e| e.into_inner())
    }

    /// `Err(retry_after_s)` when the key's budget is spent (`Refused::own`: a budget of
    /// its own, not the table's).
    fn take(&self, key: K, how: Take) -> Result<(), Refused> {
        let table = self.limit;
        let now = Instant::now();
        let mut shard = self.shard(&key);
        if now.saturating_duration_since(shard.swept) >= SWEEP_EVERY {
            shard
                .buckets
                .retain(|_, b| !b.is_idle(b.own.unwrap_or(table), now));
            shard.swept = now;
        }
        if !shard.buckets.contains_key(&key) {
            if how == Take::Peek {
                // A key never seen has its whole burst.
                return Ok(());
            }
            make_room(&mut shard.buckets, table, now);
        }
        let bucket = shard
            .buckets
            .entry(key)
            .or_insert_with(|| Bucket::full(table, now));
        if bucket.exempt {
            return Ok(());
        }
        let limit = bucket.own.unwrap_or(table);
        bucket.refill(limit, now);
        if bucket.tokens >= 1.0 {
            if how != Take::Peek {
                bucket.tokens -= 1.0;
            }
            Ok(())
        } else if how == Take::Charge {
            Ok(())
        } else {
            Err(Refused {
                retry_after_s: bucket.retry_after_s(limit),
                own: bucket.own.is_some(),
            })
        }
    }

    fn bucket_of(&self, key: K, change: impl FnOnce(&mut Bucket)) {
        let limit = self.limit;
        let now = Instant::now();
        let mut shard = self.shard(&key);
        if !shard.buckets.contains_key(&key) {
            make_room(&mut shard.buckets, limit, now);
        }
        change(
            shard
                .buckets
                .entry(key)
                .or_insert_with(|| Bucket::full(limit, now)),
        );
    }

    fn exempt(&self, key: K) {
        self.bucket_of(key, |b| b.exempt = true);
    }

    /// From now on the key spends `limit` instead of the table's, starting from its burst
    /// less the request that found out whose key it is.
    fn give_own(&self, key: K, limit: Limit) {
        self.bucket_of(key, |b| {
            if b.own.is_none() {
                b.own = Some(limit);
                b.tokens = (limit.burst - 1.0).max(0.0);
            }
        });
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.shards
            .iter()
            .map(|s| s.lock().unwrap().buckets.len())
            .sum()
    }
}

/// A refusal: when to come back, and whether the key's own budget refused it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Refused {
    retry_after_s: u64,
    own: bool,
}

/// Keeps a shard under its cap before a new key goes in: idle buckets first, then any
/// bucket (its key starts afresh with a full burst: failing open beats refusing everyone).
fn make_room<K: Hash + Eq>(buckets: &mut HashMap<K, Bucket>, limit: Limit, now: Instant) {
    if buckets.len() < SHARD_CAP {
        return;
    }
    buckets.retain(|_, b| !b.is_idle(b.own.unwrap_or(limit), now));
    if buckets.len() >= SHARD_CAP {
        tracing::warn!(
            keys = buckets.len(),
            "rate-limit table full of active keys; forgetting a shard"
        );
        buckets.clear();
    }
}

/// The limits of one server: a table per trainer credential, per IP, and per IP's failures.
pub struct RateLimiter {
    trainers: Option<Buckets<u64>>,
    ips: Option<Buckets<IpAddr>>,
    ip_failures: Option<Buckets<IpAddr>>,
    /// `/healthz`, one bucket for every caller: apart from the per-IP one, so a burst of
    /// joins behind one proxy address never fails the proxy's or monitor's health check,
    /// and bounded, since each check is a database round trip.
    health: Buckets<()>,
    /// A client token's budget; `None`: not limited.
    client: Option<Limit>,
    trainer_text: String,
    client_text: String,
    ip_text: String,
    /// A credential's request from an address whose refused credentials spent its budget.
    ip_failures_text: String,
    health_text: String,
    /// Keys credentials; random per process, so keys say nothing about the secrets.
    hasher: RandomState,
}

impl RateLimiter {
    pub fn new(config: &Config) -> RateLimiter {
        let trainer = Limit::new(config.trainer_requests_per_s, config.trainer_burst);
        let ip = Limit::new(config.ip_requests_per_s, config.ip_burst);
        RateLimiter {
            trainers: trainer.map(Buckets::new),
            ips: ip.map(Buckets::new),
            ip_failures: ip.map(Buckets::new),
            health: Buckets::new(Limit {
                per_s: HEALTH_CHECKS_PER_S,
                burst: HEALTH_CHECKS_PER_S * 2.0,
            }),
            client: Limit::new(config.client_requests_per_s, config.client_burst),
            trainer_text: format!(
                "{} requests/s (bursts of {}) per trainer",
                config.trainer_requests_per_s, config.trainer_burst
            ),
            client_text: format!(
                "{} requests/s (bursts of {}) per client token",
                config.client_requests_per_s, config.client_burst
            ),
            ip_text: format!(
                "{} requests/s (bursts of {}) per client IP without a valid token or session",
                config.ip_requests_per_s, config.ip_burst
            ),
            ip_failures_text: format!(
                "{} requests/s (bursts of {}) per client IP, which this address spent on \
                 tokens or sessions that were refused; valid ones from it wait too",
                config.ip_requests_per_s, config.ip_burst
            ),
            health_text: format!("{HEALTH_CHECKS_PER_S} health checks/s from all callers together"),
            hasher: RandomState::new(),
        }
    }

    /// The key of the credential this request's auth will read, if it carries one: the same
    /// choice of header or cookie as `auth::credential`.
    fn credential_key(&self, headers: &HeaderMap, path: &str) -> Option<(u64, bool)> {
        if let Some(value) = headers.get(header::AUTHORIZATION) {
            let token = value.to_str().ok().and_then(bearer_token);
            let key = match token {
                Some(token) => self.hasher.hash_one(token.as_bytes()),
                // Auth refuses it with a 401, which the IP pays for.
                None => self.hasher.hash_one(value.as_bytes()),
            };
            return Some((key, false));
        }
        let name = if path.starts_with("/admin") {
            ADMIN_COOKIE
        } else {
            SESSION_COOKIE
        };
        cookie_value(headers, name).map(|c| (self.hasher.hash_one(c.as_bytes()), true))
    }

    fn refuse(limit: &str, retry_after_s: u64) -> Response {
        AppError::TooManyRequests {
            limit: limit.to_string(),
            retry_after_s,
        }
        .into_response()
    }
}

/// Put in a request's extensions by the middleware; `auth` calls `mark` when the credential
/// turns out to be the admin's, which exempts it from then on, and `mark_client` when it is
/// a client token (the researcher's own program), which gives it the client budget.
#[derive(Clone)]
pub struct AdminMark {
    limiter: Arc<RateLimiter>,
    key: u64,
    /// Set by auth when the request's cookie names no session.
    unknown_cookie: Arc<AtomicBool>,
}

impl AdminMark {
    pub fn mark_unknown_cookie(&self) {
        self.unknown_cookie.store(true, Ordering::Relaxed);
    }

    pub fn mark(&self) {
        if let Some(trainers) = &self.limiter.trainers {
            trainers.exempt(self.key);
        }
    }

    pub fn mark_client(&self) {
        if let Some(trainers) = &self.limiter.trainers {
            match self.limiter.client {
                Some(limit) => trainers.give_own(self.key, limit),
                None => trainers.exempt(self.key),
            }
        }
    }
}

/// The middleware: refuses a request over its budget with 429 before it reaches a handler.
pub async fn limit(
    State(limiter): State<Arc<RateLimiter>>,
    mut request: Request,
    next: Next,
) -> Response {
    // A proxy's or monitor's health check has a budget of its own: a burst of joins
    // behind one proxy address would otherwise mark the server down when it is busiest.
    if request.uri().path() == "/healthz" {
        if let Err(r) = limiter.health.take((), Take::One) {
            return RateLimiter::refuse(&limiter.health_text, r.retry_after_s);
        }
        return next.run(request).await;
    }
    // Absent when the router is driven without a socket (e.g. `oneshot` in unit tests).
    let ip = request
        .extensions()
        .get::<super::public::ClientIp>()
        .map(|c| super::public::address_block(c.0));
    let credential = limiter.credential_key(request.headers(), request.uri().path());
    let unknown_cookie = Arc::new(AtomicBool::new(false));
    match credential {
        Some((key, _)) => {
            if let (Some(failures), Some(ip)) = (&limiter.ip_failures, ip) {
                if let Err(r) = failures.take(ip, Take::Peek) {
                    return RateLimiter::refuse(&limiter.ip_failures_text, r.retry_after_s);
                }
            }
            if let Some(trainers) = &limiter.trainers {
                if let Err(r) = trainers.take(key, Take::One) {
                    let text = if r.own {
                        &limiter.client_text
                    } else {
                        &limiter.trainer_text
                    };
                    return RateLimiter::refuse(text, r.retry_after_s);
                }
            }
            request.extensions_mut().insert(AdminMark {
                limiter: limiter.clone(),
                key,
                unknown_cookie: unknown_cookie.clone(),
            });
        }
        None => {
            if let (Some(ips), Some(ip)) = (&limiter.ips, ip) {
                if let Err(r) = ips.take(ip, Take::One) {
                    return RateLimiter::refuse(&limiter.ip_text, r.retry_after_s);
                }
            }
        }
    }
    let response = next.run(request).await;
    if let (Some((_, from_cookie)), Some(failures), Some(ip)) =
        (credential, &limiter.ip_failures, ip)
    {
        let refused = response.status() == StatusCode::UNAUTHORIZED;
        // An unknown cookie gets a fresh session, or is read as nobody, instead of a 401:
        // that costs the IP too.
        let unknown = from_cookie
            && (sets_session_cookie(&response) || unknown_cookie.load(Ordering::Relaxed));
        if refused || unknown {
            let _ = failures.take(ip, Take::Charge);
        }
    }
    response
}

fn sets_session_cookie(response: &Response) -> bool {
    response
        .headers()
        .get_all(header::SET_COOKIE)
        .iter()
        .any(|v| v.as_bytes().starts_with(SESSION_COOKIE.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::super::public::address_block;
    use super::*;

    fn limit(per_s: u32, burst: u32) -> Limit {
        Limit::new(per_s, burst).unwrap()
    }

    #[test]
    fn an_ipv6_client_has_one_budget_for_its_64_and_an_ipv4_one_for_its_address() {
        let ip = |s: &str| s.parse::<IpAddr>().expect("ip");
        let same = address_block(ip("2001:db8:1:2:aaaa::1"));
        assert_eq!(same, address_block(ip("2001:db8:1:2:ffff:1:2:3")));
        assert_eq!(same, ip("2001:db8:1:2::"));
        assert_ne!(same, address_block(ip("2001:db8:1:3::1")));
        assert_eq!(address_block(ip("10.0.0.7")), ip("10.0.0.7"));
        assert_ne!(address_block(ip("10.0.0.7")), address_block(ip("10.0.0.8")));
        assert_eq!(address_block(ip("::ffff:10.0.0.7")), ip("10.0.0.7"));
        // One /64's rotating addresses spend one bucket.
        let buckets = Buckets::new(limit(1, 2));
        for host in 1..=2 {
            let addr = ip(&format!("2001:db8:1:2::{host}"));
            assert!(buckets.take(address_block(addr), Take::One).is_ok());
        }
        assert!(buckets
            .take(address_block(ip("2001:db8:1:2::3")), Take::One)
            .is_err());
        assert!(buckets
            .take(address_block(ip("2001:db8:1:3::3")), Take::One)
            .is_ok());
    }

    #[test]
    fn a_bucket_allows_its_burst_then_refuses_with_a_whole_second_wait() {
        let buckets = Buckets::<u64>::new(limit(1, 3));
        for _ in 0..3 {
            assert_eq!(buckets.take(7, Take::One), Ok(()));
        }
        assert_eq!(
            buckets.take(7, Take::One),
            Err(Refused {
                retry_after_s: 1,
                own: false
            })
        );
        assert_eq!(buckets.take(8, Take::One), Ok(()), "other keys are apart");
    }

    #[test]
    fn peeking_spends_nothing_and_charging_never_refuses() {
        let buckets = Buckets::<u64>::new(limit(1, 2));
        assert_eq!(buckets.take(1, Take::Peek), Ok(()));
        assert_eq!(buckets.len(), 0, "a peek at an unknown key stores nothing");
        for _ in 0..5 {
            assert_eq!(buckets.take(1, Take::Charge), Ok(()));
        }
        assert_eq!(
            buckets.take(1, Take::Peek).map_err(|r| r.retry_after_s),
            Err(1)
        );
    }

    #[test]
    fn an_exempt_key_is_never_refused() {
        let buckets = Buckets::<u64>::new(limit(1, 1));
        buckets.exempt(5);
        for _ in 0..100 {
            assert_eq!(buckets.take(5, Take::One), Ok(()));
        }
    }

    #[test]
    fn a_key_with_a_budget_of_its_own_spends_that_and_says_so() {
        let buckets = Buckets::<u64>::new(limit(1, 1));
        assert_eq!(
            buckets.take(5, Take::One),
            Ok(()),
            "its first request: the table's"
        );
        buckets.give_own(5, limit(1, 4));
        buckets.give_own(5, limit(1, 4));
        for _ in 0..3 {
            assert_eq!(buckets.take(5, Take::One), Ok(()));
        }
        assert_eq!(
            buckets.take(5, Take::One),
            Err(Refused {
                retry_after_s: 1,
                own: true
            }),
            "4 in all, marking twice gave no more"
        );
        assert_eq!(buckets.take(6, Take::One), Ok(()));
        assert!(buckets.take(6, Take::One).is_err_and(|r| !r.own));
    }

    #[test]
    fn zero_turns_a_limit_off() {
        assert!(Limit::new(0, 10).is_none());
        assert_eq!(
            limit(5, 0).burst,
            1.0,
            "a burst below one would refuse everything"
        );
    }

    #[test]
    fn the_tables_stay_bounded_under_many_keys() {
        let buckets = Buckets::<u64>::new(limit(1, 1));
        for key in 0..(SHARDS * SHARD_CAP * 3) as u64 {
            let _ = buckets.take(key, Take::One);
        }
        assert!(buckets.len() <= SHARDS * SHARD_CAP, "{}", buckets.len());
    }

    #[test]
    fn refilled_buckets_are_idle_and_may_go() {
        let l = limit(10, 2);
        let now = Instant::now();
        let mut bucket = Bucket::full(l, now);
        bucket.tokens = 0.0;
        assert!(!bucket.is_idle(l, now));
        assert!(bucket.is_idle(l, now + Duration::from_millis(250)));
        assert_eq!(bucket.retry_after_s(l), 1);
    }
}
