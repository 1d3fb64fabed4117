//! Configuration: server settings (defaults → TOML file → CLICKER_* environment → flags) and per-experiment settings.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// A secret that never prints itself.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(s: impl Into<String>) -> Secret {
        Secret(s.into())
    }

    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(***)")
    }
}

/// Environment of the default experiment when none is set.
pub const DEFAULT_ENV: &str = "cartpole";

/// Settings of one server process.
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to listen on.
    pub bind: SocketAddr,
    /// Holds the SQLite file and the clip cache.
    pub data_dir: PathBuf,
    /// The admin token; generated and printed at start-up when unset.
    pub admin_token: Option<Secret>,
    /// Environment of the default experiment created on first run ([`DEFAULT_ENV`] when
    /// unset); on a data directory that has experiments it changes nothing.
    pub default_env: Option<String>,
    /// How long a leased task stays reserved for the trainer it was handed to.
    pub lease_ttl_secs: u64,
    /// Largest request body accepted, in bytes.
    pub max_body_bytes: usize,
    /// Largest segment upload (clip plus metadata) accepted from a client, in bytes.
    pub max_upload_bytes: usize,
    /// Start workers for running experiments (off in tests that drive workers themselves).
    pub start_workers: bool,
    /// Requests per second one trainer's credential may sustain; 0 turns the limit off.
    /// The admin is never limited.
    pub trainer_requests_per_s: u32,
    /// Requests one trainer may send at once above the sustained rate.
    pub trainer_burst: u32,
    /// Requests per second one client token (a researcher's program) may sustain; 0 turns
    /// its limit off.
    pub client_requests_per_s: u32,
    /// Requests one client token may send at once above the sustained rate.
    pub client_burst: u32,
    /// Requests per second one client IP may send without a credential (sign-in, /join, new
    /// sessions), and refused credentials it may try; 0 turns the limit off.
    pub ip_requests_per_s: u32,
    /// Requests one IP may send at once above the sustained rate.
    pub ip_burst: u32,
    /// Disk budget of the clip directory, in MiB (0: none). Clips of built-in environments
    /// are a cache of the database: past the budget the oldest are deleted and drawn again
    /// if asked for. A client's uploads are never deleted.
    pub clip_cache_mb: u64,
    /// Longest wait, in seconds, for a request's headers and longest stall inside its body
    /// before the connection is closed (slow or stuck clients cannot hold one for ever).
    pub read_timeout_secs: u64,
    /// Connections open at once; past it new clients wait in the listen backlog.
    pub max_connections: usize,
    /// Connections one client address (an IPv6 client's /64) may hold open at once; past
    /// it that address is answered 503 while everyone else is served. Trusted proxies
    /// carry everyone's connections and are not counted.
    pub max_connections_per_ip: usize,
    /// Where participants and the admin reach the server (a reverse proxy's address), for
    /// the join URLs handed out, the cross-origin check and the cookies' `Secure` flag;
    /// unset: read from each request's `Host` (or a proxy's `X-Forwarded-Host` / `-Proto`).
    pub public_url: Option<PublicUrl>,
    /// Addresses of reverse proxies whose `X-Forwarded-For` names the client: rate limits
    /// and logs then see each client's own address, not the proxy's. Empty: none trusted
    /// (the header is ignored, so nobody can choose their address).
    pub trusted_proxies: Vec<IpNet>,
    /// Settings of the default experiment when it is first created.
    pub default_experiment: ExperimentConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            bind: SocketAddr::from(([127, 0, 0, 1], 3000)),
            data_dir: PathBuf::from("data"),
            admin_token: None,
            default_env: None,
            lease_ttl_secs: 120,
            max_body_bytes: 64 * 1024,
            max_upload_bytes: 8 * 1024 * 1024,
            start_workers: true,
            // A load benchmark drives ~50 requests/s per simulated trainer; a person < 2.
            trainer_requests_per_s: 100,
            trainer_burst: 200,
            client_requests_per_s: 500,
            client_burst: 1000,
            ip_requests_per_s: 20,
            ip_burst: 60,
            clip_cache_mb: 2048,
            read_timeout_secs: 30,
            // A participant's page keeps 2-6 open (polls, two clips, a prefetch). The
            // server raises its open-files limit to fit, or serves fewer, saying so.
            max_connections: 4096,
            // A browser opens at most 6 per host; this leaves room for ~85 participants
            // behind one NAT (a lab, a campus, a carrier's) while one address cannot take
            // more than an eighth of the slots.
            max_connections_per_ip: 512,
            public_url: None,
            trusted_proxies: Vec::new(),
            default_experiment: ExperimentConfig::default(),
        }
    }
}

/// The shortest admin token accepted: it is the one secret that opens everything.
pub const MIN_ADMIN_TOKEN_CHARS: usize = 16;

impl Config {
    /// Refuses settings the server cannot run safely with, saying which and why. An empty
    /// admin token (`CLICKER_ADMIN_TOKEN=$UNSET`) would otherwise let anyone in.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(token) = &self.admin_token {
            let token = token.expose();
            if token.chars().any(|c| c.is_whitespace() || c.is_control()) {
                return Err("the admin token must not contain spaces or control characters".into());
            }
            // It travels in an `Authorization` header, which carries visible ASCII only.
            if !token.chars().all(|c| c.is_ascii_graphic()) {
                return Err(
                    "the admin token must be visible ASCII (letters a-z and A-Z, digits and \
                     punctuation): it is sent in an HTTP header, which cannot carry other \
                     characters"
                        .into(),
                );
            }
            if token.chars().count() < MIN_ADMIN_TOKEN_CHARS {
                return Err(format!(
                    "the admin token must be at least {MIN_ADMIN_TOKEN_CHARS} characters (it is {}); leave CLICKER_ADMIN_TOKEN unset to have one generated",
                    token.chars().count()
                ));
            }
        }
        let within = |name: &str, value: u64, low: u64, high: u64| {
            if (low..=high).contains(&value) {
                Ok(())
            } else {
                Err(format!(
                    "{name} must be between {low} and {high} (it is {value})"
                ))
            }
        };
        within("lease_ttl_secs", self.lease_ttl_secs, 1, 86_400)?;
        within(
            "max_body_bytes",
            self.max_body_bytes as u64,
            4 * 1024,
            64 * 1024 * 1024,
        )?;
        within(
            "max_upload_bytes",
            self.max_upload_bytes as u64,
            64 * 1024,
            1024 * 1024 * 1024,
        )?;
        within("read_timeout_secs", self.read_timeout_secs, 1, 3_600)?;
        within("max_connections", self.max_connections as u64, 1, 100_000)?;
        within(
            "max_connections_per_ip",
            self.max_connections_per_ip as u64,
            1,
            100_000,
        )?;
        Ok(())
    }
}

/// The keys a TOML configuration file may set; every one optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    #[serde(default, deserialize_with = "deserialize_bind")]
    pub bind: Option<SocketAddr>,
    pub data_dir: Option<PathBuf>,
    pub admin_token: Option<String>,
    pub default_env: Option<String>,
    pub lease_ttl_secs: Option<u64>,
    pub max_body_bytes: Option<usize>,
    pub max_upload_bytes: Option<usize>,
    pub trainer_requests_per_s: Option<u32>,
    pub trainer_burst: Option<u32>,
    pub client_requests_per_s: Option<u32>,
    pub client_burst: Option<u32>,
    pub ip_requests_per_s: Option<u32>,
    pub ip_burst: Option<u32>,
    pub clip_cache_mb: Option<u64>,
    pub read_timeout_secs: Option<u64>,
    pub max_connections: Option<usize>,
    pub max_connections_per_ip: Option<usize>,
    #[serde(default, deserialize_with = "deserialize_public_url")]
    pub public_url: Option<PublicUrl>,
    #[serde(default, deserialize_with = "deserialize_trusted_proxies")]
    pub trusted_proxies: Option<Vec<IpNet>>,
    /// A file holding the admin token (e.g. systemd's `LoadCredential=`), read at start.
    pub admin_token_file: Option<PathBuf>,
}

/// The public address of the server: `http` or `https`, and the host with its port if it
/// has one, as browsers write them in `Origin`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PublicUrl {
    pub https: bool,
    /// Lower case, e.g. `study.example.org` or `study.example.org:8443`.
    pub host: String,
}

impl PublicUrl {
    /// `https://study.example.org`, with no trailing slash.
    pub fn origin(&self) -> String {
        format!(
            "{}://{}",
            if self.https { "https" } else { "http" },
            self.host
        )
    }
}

impl fmt::Display for PublicUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.origin())
    }
}

/// Reads `public_url`: `https://host[:port]`, optionally with a trailing `/`. A path is
/// refused: the pages, their scripts and cookies live at the root, so Clicker needs a host
/// (or subdomain) of its own behind a proxy.
pub fn parse_public_url(text: &str) -> Result<PublicUrl, String> {
    let text = text.trim();
    let example = "give the scheme and host participants open, e.g. https://study.example.org";
    let (scheme, rest) = text
        .split_once("://")
        .ok_or_else(|| format!("public_url {text:?} has no http:// or https://: {example}"))?;
    let https = match scheme.to_ascii_lowercase().as_str() {
        "https" => true,
        "http" => false,
        _ => {
            return Err(format!(
                "public_url {text:?} is not http or https: {example}"
            ))
        }
    };
    let host = rest.strip_suffix('/').unwrap_or(rest);
    if host.contains('/') {
        return Err(format!(
            "public_url {text:?} has a path: Clicker must be served at the root of a host or \
             subdomain of its own (its pages, scripts and cookies live at /), e.g. \
             https://clicker.example.org"
        ));
    }
    let bad = |c: char| c.is_whitespace() || c.is_control() || "?#@\\,\"<>".contains(c);
    if host.is_empty() || host.chars().any(bad) {
        return Err(format!("public_url {text:?} has no valid host: {example}"));
    }
    if let Some((_, port)) = host.rsplit_once(':').filter(|_| !host.ends_with(']')) {
        if port.parse::<u16>().is_err() {
            return Err(format!("public_url {text:?} has a bad port: {example}"));
        }
    }
    // Browsers send an internationalised host in its ASCII (punycode) form in `Origin`.
    let host = if host.is_ascii() {
        host.to_ascii_lowercase()
    } else {
        let (name, port) = match host.rsplit_once(':') {
            Some((name, port)) if !host.ends_with(']') => (name, Some(port)),
            _ => (host, None),
        };
        let ascii = idna::domain_to_ascii(name)
            .map_err(|_| format!("public_url {text:?} has no valid host: {example}"))?;
        match port {
            Some(port) => format!("{ascii}:{port}"),
            None => ascii,
        }
    };
    // Browsers leave the scheme's default port out of `Origin`.
    let host = host.to_ascii_lowercase();
    let default_port = if https { ":443" } else { ":80" };
    let host = host.strip_suffix(default_port).unwrap_or(&host).to_string();
    Ok(PublicUrl { https, host })
}

/// An address or a block of them, `10.0.0.0/8` or `::1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IpNet {
    pub addr: std::net::IpAddr,
    pub prefix: u8,
}

impl IpNet {
    pub fn contains(&self, ip: std::net::IpAddr) -> bool {
        use std::net::IpAddr;
        // An IPv4 peer on a dual-stack socket reads as ::ffff:a.b.c.d.
        let ip = match ip {
            IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
            v4 => v4,
        };
        match (self.addr, ip) {
            (IpAddr::V4(net), IpAddr::V4(ip)) => {
                let mask = u32::MAX
                    .checked_shl(32 - u32::from(self.prefix))
                    .unwrap_or(0);
                u32::from(net) & mask == u32::from(ip) & mask
            }
            (IpAddr::V6(net), IpAddr::V6(ip)) => {
                let mask = u128::MAX
                    .checked_shl(128 - u32::from(self.prefix))
                    .unwrap_or(0);
                u128::from(net) & mask == u128::from(ip) & mask
            }
            _ => false,
        }
    }
}

impl fmt::Display for IpNet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.addr, self.prefix)
    }
}

/// Reads `trusted_proxies`: addresses or CIDR blocks separated by commas or spaces
/// (`127.0.0.1, 10.0.0.0/8, ::1`).
pub fn parse_trusted_proxies(text: &str) -> Result<Vec<IpNet>, String> {
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|item| !item.is_empty())
        .map(parse_ip_net)
        .collect()
}

fn parse_ip_net(item: &str) -> Result<IpNet, String> {
    let bad = || {
        format!(
            "trusted proxy {item:?} is not an IP address or block: give e.g. 127.0.0.1, \
             10.0.0.0/8 or ::1"
        )
    };
    let (addr, prefix) = match item.split_once('/') {
        Some((addr, prefix)) => (addr, Some(prefix.parse::<u8>().map_err(|_| bad())?)),
        None => (item, None),
    };
    let addr: std::net::IpAddr = addr.parse().map_err(|_| bad())?;
    let most = if addr.is_ipv4() { 32 } else { 128 };
    let prefix = prefix.unwrap_or(most);
    if prefix > most {
        return Err(bad());
    }
    // `::ffff:127.0.0.1` is an IPv4 address written as IPv6: peers are compared as IPv4.
    if let std::net::IpAddr::V6(v6) = addr {
        if let (Some(v4), true) = (v6.to_ipv4_mapped(), prefix >= 96) {
            return Ok(IpNet {
                addr: std::net::IpAddr::V4(v4),
                prefix: prefix - 96,
            });
        }
    }
    Ok(IpNet { addr, prefix })
}

fn deserialize_public_url<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> Result<Option<PublicUrl>, D::Error> {
    let text = String::deserialize(deserializer)?;
    parse_public_url(&text)
        .map(Some)
        .map_err(serde::de::Error::custom)
}

fn deserialize_trusted_proxies<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> Result<Option<Vec<IpNet>>, D::Error> {
    let items = Vec::<String>::deserialize(deserializer)?;
    items
        .iter()
        .map(|item| parse_ip_net(item.trim()))
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
        .map_err(serde::de::Error::custom)
}

/// Reads a listen address: `IP:port` (`0.0.0.0:8080`, `[::1]:3000`) or `name:port`
/// (`localhost:3000`), a name resolved once at start-up to its first IPv4 address if it has
/// one (`localhost` is `::1` first on many systems, and a server there answers nobody who
/// types `127.0.0.1`).
pub fn parse_bind(text: &str) -> Result<SocketAddr, String> {
    use std::net::ToSocketAddrs;
    let text = text.trim();
    if let Ok(addr) = text.parse::<SocketAddr>() {
        return Ok(addr);
    }
    let Some((host, port)) = text.rsplit_once(':') else {
        return Err(format!(
            "{text:?} is not an address to listen on: give IP:port or host:port, e.g. \
             127.0.0.1:3000, 0.0.0.0:8080 or localhost:3000"
        ));
    };
    if host.is_empty() || port.parse::<u16>().is_err() {
        return Err(format!(
            "{text:?} is not an address to listen on: give IP:port or host:port with a port \
             of 0–65535, e.g. 127.0.0.1:3000 or localhost:3000"
        ));
    }
    let addrs: Vec<SocketAddr> = text
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {host:?} to listen on ({e}): give an IP address"))?
        .collect();
    addrs
        .iter()
        .find(|a| a.is_ipv4())
        .or(addrs.first())
        .copied()
        .ok_or_else(|| format!("{host:?} resolves to no address to listen on"))
}

fn deserialize_bind<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> Result<Option<SocketAddr>, D::Error> {
    let text = String::deserialize(deserializer)?;
    parse_bind(&text)
        .map(Some)
        .map_err(serde::de::Error::custom)
}

impl FileConfig {
    pub fn read(path: &Path) -> anyhow::Result<FileConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read config file {}: {e}", path.display()))?;
        toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("config file {} is invalid: {e}", path.display()))
    }

    /// Lays the file's values over `config`; a token file that cannot be read is an error.
    pub fn apply(self, config: &mut Config) -> anyhow::Result<()> {
        if self.admin_token.is_some() && self.admin_token_file.is_some() {
            anyhow::bail!(
                "admin_token and admin_token_file are both set: give one (the file, to keep \
                 the token out of the configuration)"
            );
        }
        if let Some(path) = &self.admin_token_file {
            let token = std::fs::read_to_string(path).map_err(|e| {
                anyhow::anyhow!("cannot read the admin token file {}: {e}", path.display())
            })?;
            config.admin_token = Some(Secret::new(token.trim()));
        }
        if let Some(v) = self.bind {
            config.bind = v;
        }
        if let Some(v) = self.data_dir {
            config.data_dir = v;
        }
        if let Some(v) = self.admin_token {
            config.admin_token = Some(Secret::new(v));
        }
        if let Some(v) = self.default_env {
            config.default_env = Some(v);
        }
        if let Some(v) = self.lease_ttl_secs {
            config.lease_ttl_secs = v;
        }
        if let Some(v) = self.max_body_bytes {
            config.max_body_bytes = v;
        }
        if let Some(v) = self.max_upload_bytes {
            config.max_upload_bytes = v;
        }
        if let Some(v) = self.trainer_requests_per_s {
            config.trainer_requests_per_s = v;
        }
        if let Some(v) = self.trainer_burst {
            config.trainer_burst = v;
        }
        if let Some(v) = self.client_requests_per_s {
            config.client_requests_per_s = v;
        }
        if let Some(v) = self.client_burst {
            config.client_burst = v;
        }
        if let Some(v) = self.ip_requests_per_s {
            config.ip_requests_per_s = v;
        }
        if let Some(v) = self.ip_burst {
            config.ip_burst = v;
        }
        if let Some(v) = self.clip_cache_mb {
            config.clip_cache_mb = v;
        }
        if let Some(v) = self.read_timeout_secs {
            config.read_timeout_secs = v;
        }
        if let Some(v) = self.max_connections {
            config.max_connections = v;
        }
        if let Some(v) = self.max_connections_per_ip {
            config.max_connections_per_ip = v;
        }
        if let Some(v) = self.public_url {
            config.public_url = Some(v);
        }
        if let Some(v) = self.trusted_proxies {
            config.trusted_proxies = v;
        }
        Ok(())
    }

    /// The settings that have no flag, from `CLICKER_` and the TOML key in capitals (e.g.
    /// `CLICKER_LEASE_TTL_SECS`), read with `var`. A value that is not a number is an error
    /// naming the variable, not a silently ignored setting.
    pub fn from_env(var: impl Fn(&str) -> Option<String>) -> anyhow::Result<FileConfig> {
        fn read<T: std::str::FromStr>(
            var: &impl Fn(&str) -> Option<String>,
            key: &str,
        ) -> anyhow::Result<Option<T>>
        where
            T::Err: fmt::Display,
        {
            let name = format!("CLICKER_{}", key.to_ascii_uppercase());
            match var(&name) {
                None => Ok(None),
                Some(raw) => raw.trim().parse().map(Some).map_err(|e| {
                    anyhow::anyhow!(
                        "{name}={raw:?} is not a valid {key} ({e}): give a whole number"
                    )
                }),
            }
        }
        Ok(FileConfig {
            lease_ttl_secs: read(&var, "lease_ttl_secs")?,
            max_body_bytes: read(&var, "max_body_bytes")?,
            max_upload_bytes: read(&var, "max_upload_bytes")?,
            trainer_requests_per_s: read(&var, "trainer_requests_per_s")?,
            trainer_burst: read(&var, "trainer_burst")?,
            client_requests_per_s: read(&var, "client_requests_per_s")?,
            client_burst: read(&var, "client_burst")?,
            ip_requests_per_s: read(&var, "ip_requests_per_s")?,
            ip_burst: read(&var, "ip_burst")?,
            clip_cache_mb: read(&var, "clip_cache_mb")?,
            read_timeout_secs: read(&var, "read_timeout_secs")?,
            max_connections: read(&var, "max_connections")?,
            max_connections_per_ip: read(&var, "max_connections_per_ip")?,
            ..FileConfig::default()
        })
    }
}

/// How candidate pairs are chosen for labelling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum QueryMode {
    /// Keep the pairs the reward ensemble disagrees on most (Christiano et al.).
    Disagreement,
    /// Uniformly random pairs (the ablation).
    Uniform,
}

/// How an experiment whose environment lives in the client turns uploads into pairs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Pairing {
    /// Each uploaded segment is paired with a uniformly random earlier one.
    Uniform,
    /// Only the pairs the client queues itself, with its own priorities.
    Client,
}

/// Most labels (or presses) an experiment may ask for: counts are kept as SQLite integers.
pub const MAX_TOTAL_LABELS: usize = 1_000_000_000;

/// Largest PPO budget an experiment may set, in environment steps (as PPO's own setting).
pub const MAX_TOTAL_TIMESTEPS: u64 = 1_000_000_000;

/// Settings of one experiment, stored as JSON with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Seeds environments, networks and query sampling.
    #[schema(minimum = 0)]
    pub seed: u64,
    /// Total labels wanted; `None` keeps asking as long as trainers answer, and then PPO
    /// does not wait for them.
    #[schema(minimum = 1, maximum = 1_000_000_000)]
    pub total_labels: Option<usize>,
    /// PPO's training budget in environment steps; `None` takes the environment's default.
    #[schema(minimum = 1, maximum = 1_000_000_000)]
    pub total_timesteps: Option<u64>,
    /// Steps per segment (one clip); `None` takes the environment's default.
    #[schema(minimum = 10, maximum = 200)]
    pub segment_len: Option<usize>,
    pub query: QueryMode,
    /// Oversampling factor of candidate pairs for disagreement selection.
    #[schema(minimum = 1, maximum = 100)]
    pub oversample: usize,
    /// Labels wanted per task from different trainers.
    #[schema(minimum = 1, maximum = 10)]
    pub redundancy: i64,
    /// Unlabelled tasks kept queued ahead of trainers.
    #[schema(minimum = 1, maximum = 1000)]
    pub queue_ahead: usize,
    /// Labels needed before the first reward-model fit (and so before PPO starts); `None`
    /// waits for the schedule's whole first batch from the initial policy (25 % of the
    /// budget), or 10 labels when the budget is open. A first model fitted on fewer of those
    /// labels than PPO then trains on was seen to collapse the policy for good.
    #[schema(minimum = 1, maximum = 1_000_000_000)]
    pub first_fit_labels: Option<usize>,
    /// New labels that trigger a refit of the reward model.
    #[schema(minimum = 1, maximum = 1_000_000_000)]
    pub refit_every_labels: usize,
    /// PPO also waits until every queued task is answered: labels then reach the learner at
    /// the same points of training in every run, so a run with a simulated teacher is
    /// reproducible from its seed (benchmarks). People should not wait on this: off by default.
    pub lockstep_labels: bool,
    /// PPO iterations between evaluations on the true reward (TAMER alone, which trains no
    /// PPO, follows `evaluative.eval_every_presses`).
    #[schema(minimum = 1, maximum = 1_000_000)]
    pub eval_every_iterations: u64,
    /// Episodes per periodic evaluation.
    #[schema(minimum = 1, maximum = 1000)]
    pub eval_episodes: usize,
    /// Episodes of the final evaluation once training is done.
    #[schema(minimum = 1, maximum = 1000)]
    pub final_eval_episodes: usize,
    /// PPO iterations between checkpoints.
    #[schema(minimum = 1, maximum = 1_000_000)]
    pub checkpoint_every_iterations: u64,
    /// Markdown shown to trainers before their first task (empty: none).
    #[schema(max_length = 20_000)]
    pub instructions: String,
    /// Labels a trainer gives in this experiment before the completion code is shown;
    /// `None`: no quota, trainers label as long as they like.
    #[schema(minimum = 1, maximum = 100_000)]
    pub quota: Option<usize>,
    /// Seconds of the agent a trainer watches on `/watch` (each clip counted once, up to the
    /// furthest frame they saw, at its own rate) before the completion code is shown; with
    /// `quota` too ("both"), a trainer completes once they have met each.
    #[schema(minimum = 1, maximum = 86_400)]
    pub watch_quota_seconds: Option<f64>,
    /// The code shown at the quota, e.g. the Prolific or MTurk completion code.
    #[schema(pattern = "^[A-Za-z0-9_-]{1,64}$", max_length = 64)]
    pub completion_code: Option<String>,
    /// Share of handed-out tasks that are gold (known answer), 0-0.5.
    #[schema(minimum = 0, maximum = 0.5)]
    pub gold_rate: f64,
    /// Built-in environments: pairs whose true returns differ by at least this share of the
    /// range seen so far become gold tasks, answered by the true return.
    #[schema(minimum = 0, maximum = 1)]
    pub gold_min_return_gap: f64,
    /// Weight each trainer's labels in the reward model by their estimated reliability (a
    /// per-trainer noise rate in the Bradley–Terry likelihood).
    pub weight_by_reliability: bool,
    /// Pause a trainer whose accuracy on gold falls below this, once they answered
    /// `min_gold_labels` gold tasks; `None`: never.
    #[schema(minimum = 0, maximum = 1)]
    pub pause_below_gold_accuracy: Option<f64>,
    #[schema(minimum = 1, maximum = 1000)]
    pub min_gold_labels: usize,
    /// External environments only: how uploaded segments become pairs.
    pub pairing: Pairing,
    /// Which feedback trainers give: A/B preferences, good / bad presses while watching, or both.
    pub feedback: FeedbackMode,
    /// Settings of evaluative (good dog / bad dog) feedback; used when `feedback` includes it.
    pub evaluative: EvaluativeConfig,
    /// PPO settings laid over the environment's learned-reward defaults, by CleanRL's names
    /// (e.g. `{"learning_rate": 5e-4, "num_envs": 8}`); checked against the environment when
    /// the experiment is created. Empty: the defaults. `total_timesteps` above wins over a
    /// `total_timesteps` here.
    pub ppo: std::collections::BTreeMap<String, serde_json::Value>,
    /// Reward-model settings laid over the environment's defaults, by `RewardConfig`'s field
    /// names (e.g. `{"use_actions": false, "members": 5}`); checked like `ppo`.
    pub reward: std::collections::BTreeMap<String, serde_json::Value>,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            seed: 0,
            // The benchmark's budget: enough for CartPole, ~5-7 minutes of one person's time.
            total_labels: Some(100),
            total_timesteps: None,
            segment_len: None,
            query: QueryMode::Disagreement,
            oversample: 10,
            redundancy: 1,
            queue_ahead: 6,
            first_fit_labels: None,
            refit_every_labels: 10,
            lockstep_labels: false,
            eval_every_iterations: 10,
            eval_episodes: 5,
            final_eval_episodes: 20,
            checkpoint_every_iterations: 20,
            instructions: String::new(),
            quota: None,
            watch_quota_seconds: None,
            completion_code: None,
            gold_rate: 0.0,
            gold_min_return_gap: 0.5,
            weight_by_reliability: false,
            pause_below_gold_accuracy: None,
            min_gold_labels: 5,
            pairing: Pairing::Uniform,
            feedback: FeedbackMode::Pairs,
            evaluative: EvaluativeConfig::default(),
            ppo: Default::default(),
            reward: Default::default(),
        }
    }
}

impl ExperimentConfig {
    /// The rule that combines presses with the policy, as the learner applies it: none
    /// without presses, and TAMER alone would ignore the preferences, so with both kinds Ĥ
    /// shapes r̂ instead.
    pub fn applied_combination(&self) -> Option<Combination> {
        if !self.feedback.wants_presses() {
            return None;
        }
        Some(match (self.feedback, self.evaluative.combination) {
            (FeedbackMode::Both, Combination::Tamer { .. }) => Combination::RewardShaping,
            (_, rule) => rule,
        })
    }

    /// TAMER alone: the agent acts on Ĥ and no policy is trained.
    pub fn is_tamer_alone(&self) -> bool {
        matches!(self.applied_combination(), Some(Combination::Tamer { .. }))
    }

    /// A stored config as this release reads it: counts an older release took out of
    /// today's ranges (0, which its worker ran as 1, or u64::MAX) become the value it ran
    /// with, so that a PATCH of such an experiment (a raised budget) is not refused for a
    /// field it cannot send.
    pub fn upgraded(mut self) -> ExperimentConfig {
        let most = 1_000_000;
        self.eval_every_iterations = self.eval_every_iterations.clamp(1, most);
        self.checkpoint_every_iterations = self.checkpoint_every_iterations.clamp(1, most);
        self.refit_every_labels = self.refit_every_labels.clamp(1, MAX_TOTAL_LABELS);
        self.first_fit_labels = self.first_fit_labels.map(|n| n.clamp(1, MAX_TOTAL_LABELS));
        match &mut self.evaluative.beta {
            BetaSchedule::Linear { steps, .. } => *steps = (*steps).max(1),
            BetaSchedule::Exponential {
                half_life_steps, ..
            } => *half_life_steps = (*half_life_steps).max(1),
            BetaSchedule::Constant { .. } => {}
        }
        self
    }

    /// Checks ranges; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(len) = self.segment_len {
            if !(10..=200).contains(&len) {
                return Err(format!("segment_len must be 10-200 steps; got {len}"));
            }
        }
        if !(1..=10).contains(&self.redundancy) {
            return Err(format!("redundancy must be 1-10; got {}", self.redundancy));
        }
        if !(1..=100).contains(&self.oversample) {
            return Err(format!("oversample must be 1-100; got {}", self.oversample));
        }
        if self.queue_ahead == 0 || self.queue_ahead > 1000 {
            return Err(format!(
                "queue_ahead must be 1-1000; got {}",
                self.queue_ahead
            ));
        }
        if let Some(total) = self.total_labels {
            if !(1..=MAX_TOTAL_LABELS).contains(&total) {
                return Err(format!(
                    "total_labels must be 1-{MAX_TOTAL_LABELS} when set; got {total}"
                ));
            }
        }
        if let Some(steps) = self.total_timesteps {
            if !(1..=MAX_TOTAL_TIMESTEPS).contains(&steps) {
                return Err(format!(
                    "total_timesteps must be 1-{MAX_TOTAL_TIMESTEPS} when set; got {steps}"
                ));
            }
        }
        if let Some(first) = self.first_fit_labels {
            if !(1..=MAX_TOTAL_LABELS).contains(&first) {
                return Err(format!(
                    "first_fit_labels must be 1-{MAX_TOTAL_LABELS} when set; got {first}"
                ));
            }
            // The reward model would never be fitted: PPO would wait for good.
            if let Some(total) = self.total_labels.filter(|_| self.feedback.wants_pairs()) {
                if first > total {
                    return Err(format!(
                        "first_fit_labels {first} is more than total_labels {total}: the reward \
                         model would never be fitted, so the policy would never train"
                    ));
                }
            }
        }
        if !(1..=MAX_TOTAL_LABELS).contains(&self.refit_every_labels) {
            return Err(format!(
                "refit_every_labels must be 1-{MAX_TOTAL_LABELS}; got {}",
                self.refit_every_labels
            ));
        }
        // A million iterations is never, in practice (the benchmarks turn periodic
        // evaluations off so; a pause, a change and a shutdown still checkpoint).
        for (name, every) in [
            ("eval_every_iterations", self.eval_every_iterations),
            (
                "checkpoint_every_iterations",
                self.checkpoint_every_iterations,
            ),
        ] {
            if !(1..=1_000_000).contains(&every) {
                return Err(format!("{name} must be 1-1000000; got {every}"));
            }
        }
        // An evaluation is one worker step: 300,000 episodes held a pause or a settings
        // change for minutes.
        for (name, episodes) in [
            ("eval_episodes", self.eval_episodes),
            ("final_eval_episodes", self.final_eval_episodes),
        ] {
            if !(1..=1000).contains(&episodes) {
                return Err(format!("{name} must be 1-1000; got {episodes}"));
            }
        }
        if self.instructions.chars().count() > 20_000 {
            return Err("instructions must be at most 20000 characters".into());
        }
        if let Some(q) = self.quota {
            if !(1..=100_000).contains(&q) {
                return Err(format!("quota must be 1-100000 labels; got {q}"));
            }
        }
        if self.quota.is_some() && self.feedback == FeedbackMode::Evaluative {
            return Err(
                "quota counts a trainer's pair labels, and an evaluative experiment asks for \
                 none: set watch_quota_seconds (seconds watched) instead"
                    .into(),
            );
        }
        if let Some(seconds) = self.watch_quota_seconds {
            if !self.feedback.wants_presses() {
                return Err(format!(
                    "watch_quota_seconds counts time watched on /watch, and this experiment has \
                     feedback {:?} (no watching): set quota (labels) instead",
                    self.feedback.as_str()
                ));
            }
            if !(1.0..=86_400.0).contains(&seconds) {
                return Err(format!(
                    "watch_quota_seconds must be 1-86400 seconds; got {seconds}"
                ));
            }
        }
        if let Some(code) = &self.completion_code {
            let ok = (1..=64).contains(&code.len())
                && code
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
            if !ok {
                return Err(format!(
                    "completion_code must be 1-64 letters, digits, '-' or '_'; got {code:?}"
                ));
            }
        }
        if !(0.0..=0.5).contains(&self.gold_rate) {
            return Err(format!("gold_rate must be 0-0.5; got {}", self.gold_rate));
        }
        // 0: the worker makes no gold pairs of its own (a pair of equal returns has no
        // answer); the admin's and a client's gold are still handed out.
        if !(0.0..=1.0).contains(&self.gold_min_return_gap) {
            return Err(format!(
                "gold_min_return_gap must be 0-1; got {}",
                self.gold_min_return_gap
            ));
        }
        if let Some(a) = self.pause_below_gold_accuracy {
            if !(0.0..=1.0).contains(&a) {
                return Err(format!("pause_below_gold_accuracy must be 0-1; got {a}"));
            }
        }
        if !(1..=1000).contains(&self.min_gold_labels) {
            return Err(format!(
                "min_gold_labels must be 1-1000; got {}",
                self.min_gold_labels
            ));
        }
        if let Some(n) = self.evaluative.presses_first {
            if self.feedback != FeedbackMode::Both {
                return Err(format!(
                    "evaluative.presses_first orders the two kinds of feedback \"both\"; this experiment has feedback {:?}",
                    self.feedback.as_str()
                ));
            }
            if !(1..=100_000).contains(&n) {
                return Err(format!(
                    "evaluative.presses_first must be 1-100000 presses; got {n}"
                ));
            }
        }
        let acts_only = matches!(
            self.evaluative.combination,
            Combination::ActionBiasing
                | Combination::ControlSharing
                | Combination::PolicyShaping { .. }
        );
        if self.feedback == FeedbackMode::Evaluative && acts_only && !self.evaluative.use_env_reward
        {
            return Err(format!(
                "evaluative.combination {:?} uses Ĥ only to choose the actions of a policy that \
                 PPO trains on a reward, and presses alone give it none: use feedback \"both\" \
                 (PPO on the pairs' r̂), evaluative.use_env_reward (built-in tasks), or the rule \
                 tamer, reward_shaping or q_augmentation",
                self.evaluative.combination.name()
            ));
        }
        self.evaluative
            .validate()
            .map_err(|e| format!("evaluative.{e}"))
    }
}

/// The feedback kinds an experiment asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FeedbackMode {
    /// A/B preferences between two clips (`/label`).
    Pairs,
    /// Good / bad presses while the agent plays (`/watch`).
    Evaluative,
    /// Both, feeding one learner: r̂ from preferences plus β·Ĥ.
    Both,
}

impl FeedbackMode {
    pub fn wants_pairs(self) -> bool {
        matches!(self, FeedbackMode::Pairs | FeedbackMode::Both)
    }
    pub fn wants_presses(self) -> bool {
        matches!(self, FeedbackMode::Evaluative | FeedbackMode::Both)
    }
    pub fn as_str(self) -> &'static str {
        match self {
            FeedbackMode::Pairs => "pairs",
            FeedbackMode::Evaluative => "evaluative",
            FeedbackMode::Both => "both",
        }
    }
}

/// One button of the watch page: a word, the key that presses it, and its value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FeedbackWord {
    /// Stored with each press, e.g. `"good"`: 1-24 lowercase letters, digits or `_`.
    #[schema(pattern = "^[a-z0-9_]{1,24}$", min_length = 1, max_length = 24)]
    pub word: String,
    /// Shown on the button, e.g. `"Good"`: no control or invisible characters.
    #[schema(min_length = 1, max_length = 40)]
    pub label: String,
    /// `KeyboardEvent.key` that presses it, e.g. `"g"` or `"ArrowUp"`: not space, `s` or
    /// `r` (the watch page's pause, slow-down and replay).
    #[schema(min_length = 1, max_length = 20)]
    pub key: String,
    /// The reinforcement it stands for (+1 good, −1 bad; the graded words +10 … −10, goal +100).
    pub value: f32,
}

impl FeedbackWord {
    fn new(word: &str, label: &str, key: &str, value: f32) -> FeedbackWord {
        FeedbackWord {
            word: word.into(),
            label: label.into(),
            key: key.into(),
            value,
        }
    }

    /// Good (+1, key `g` or ↑) and bad (−1, key `b` or ↓): classic TAMER's two keys.
    pub fn good_bad() -> Vec<FeedbackWord> {
        vec![
            FeedbackWord::new("good", "Good", "g", 1.0),
            FeedbackWord::new("bad", "Bad", "b", -1.0),
        ]
    }

    /// The graded words of "Teaching a Robot New Tasks through Imitation and Feedback":
    /// Goal +100, Excellent +10, Good +5, Bad −5, Terrible −10.
    pub fn graded() -> Vec<FeedbackWord> {
        vec![
            FeedbackWord::new("excellent", "Excellent", "e", 10.0),
            FeedbackWord::new("good", "Good", "g", 5.0),
            FeedbackWord::new("bad", "Bad", "b", -5.0),
            FeedbackWord::new("terrible", "Terrible", "t", -10.0),
            FeedbackWord::new("goal", "Goal", "o", 100.0),
        ]
    }
}

/// How Ĥ (the model of the trainer's reinforcement) is combined with the policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case", tag = "rule", deny_unknown_fields)]
pub enum Combination {
    /// TAMER: act on Ĥ alone, greedily (temperature 0) or by a softmax over Ĥ.
    Tamer { temperature: f32 },
    /// TAMER+RL reward shaping: PPO on r̂ + β·Ĥ (or the MDP reward + β·Ĥ when asked).
    RewardShaping,
    /// TAMER+RL action biasing: β·Ĥ added to the policy's logits only when acting.
    ActionBiasing,
    /// TAMER+RL control sharing: with probability min(β, 1) take argmax Ĥ.
    ControlSharing,
    /// TAMER+RL Q augmentation, for an actor-critic: Q'(s, a) = Q(s, a) + β·Ĥ(s, a) enters
    /// PPO's update as β·(Ĥ(s, a) − the mean of Ĥ(s, ·) over the actions) added to each
    /// normalised advantage, so the policy also climbs its expected Ĥ at the states it visits.
    /// Ĥ is not summed into returns (no pull toward states where Ĥ is high); acting is the
    /// policy's own.
    QAugmentation,
    /// Policy shaping (Griffith et al. 2013): feedback consistent with probability `consistency`;
    /// the policy's distribution times C^Δ / (C^Δ + (1 − C)^Δ). Discrete actions only.
    PolicyShaping { consistency: f32 },
}

impl Combination {
    /// The rules by name, as `{"rule": …}` spells them.
    pub const NAMES: [&'static str; 6] = [
        "tamer",
        "reward_shaping",
        "action_biasing",
        "control_sharing",
        "q_augmentation",
        "policy_shaping",
    ];

    /// The rule of that name with its constants: TAMER acts greedily on Ĥ; policy shaping
    /// assumes feedback consistent with the trainer's policy with probability C = 0.8.
    pub fn named(name: &str) -> Option<Combination> {
        Some(match name {
            "tamer" => Combination::Tamer { temperature: 0.0 },
            "reward_shaping" => Combination::RewardShaping,
            "action_biasing" => Combination::ActionBiasing,
            "control_sharing" => Combination::ControlSharing,
            "q_augmentation" => Combination::QAugmentation,
            "policy_shaping" => Combination::PolicyShaping { consistency: 0.8 },
            _ => return None,
        })
    }

    /// Action biasing and policy shaping work on a distribution over discrete actions.
    pub fn needs_discrete_actions(&self) -> bool {
        matches!(
            self,
            Combination::ActionBiasing | Combination::PolicyShaping { .. }
        )
    }

    /// The agent acts on Ĥ (alone or with PPO's policy), not on PPO's policy alone.
    pub fn acts_on_h(&self) -> bool {
        !matches!(
            self,
            Combination::RewardShaping | Combination::QAugmentation
        )
    }

    /// Why this rule cannot drive `env_id`, whose actions are `discrete` or not.
    pub fn check_fits(&self, env_id: &str, discrete: bool) -> Result<(), String> {
        if self.needs_discrete_actions() && !discrete {
            return Err(format!(
                "evaluative.combination {} needs discrete actions; {env_id} has continuous \
                 ones (use tamer, reward_shaping, control_sharing or q_augmentation)",
                self.name()
            ));
        }
        Ok(())
    }

    pub fn name(&self) -> &'static str {
        match self {
            Combination::Tamer { .. } => "tamer",
            Combination::RewardShaping => "reward_shaping",
            Combination::ActionBiasing => "action_biasing",
            Combination::ControlSharing => "control_sharing",
            Combination::QAugmentation => "q_augmentation",
            Combination::PolicyShaping { .. } => "policy_shaping",
        }
    }
}

/// How a press's credit is spread over the frames of its window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum CreditShape {
    /// Equal weight on every frame (Deep TAMER).
    Uniform,
    /// Weight by the probability of a Gamma(shape, scale) reaction delay from each frame's
    /// time on screen to the press's (`learn::evaluative::CreditWindow::credit`)
    /// (classic TAMER, Knox & Stone 2009: shape 2, scale 0.28 s).
    Gamma { shape: f32, scale: f32 },
}

/// How β, the weight of Ĥ, decays with environment steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case", tag = "decay", deny_unknown_fields)]
pub enum BetaSchedule {
    Constant {
        initial: f32,
    },
    /// Straight down to 0 at `steps`.
    Linear {
        initial: f32,
        steps: u64,
    },
    /// Halves every `half_life_steps`.
    Exponential {
        initial: f32,
        half_life_steps: u64,
    },
}

impl BetaSchedule {
    /// β after `env_steps` steps of training.
    pub fn beta(&self, env_steps: u64) -> f32 {
        match *self {
            BetaSchedule::Constant { initial } => initial,
            BetaSchedule::Linear { initial, steps } => {
                initial * (1.0 - env_steps as f32 / steps.max(1) as f32).max(0.0)
            }
            BetaSchedule::Exponential {
                initial,
                half_life_steps,
            } => initial * 0.5f32.powf(env_steps as f32 / half_life_steps.max(1) as f32),
        }
    }
}

/// What a stretch of watched frames with no press means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SilenceModel {
    /// Nothing: only presses train Ĥ.
    Ignore,
    /// SABL (Loftin et al. 2015): each trainer's μ⁺ and μ⁻ (how often they reward a right
    /// action and punish a wrong one) are estimated, and silence is a weak label from them.
    Sabl,
}

/// The vocabularies a config may name instead of listing their words.
pub const VOCABULARY_PRESETS: [&str; 2] = ["good_bad", "graded"];

impl FeedbackWord {
    /// The words of a preset ([`VOCABULARY_PRESETS`]).
    pub fn preset(name: &str) -> Option<Vec<FeedbackWord>> {
        match name {
            "good_bad" => Some(FeedbackWord::good_bad()),
            "graded" => Some(FeedbackWord::graded()),
            _ => None,
        }
    }
}

/// A vocabulary as its list of words, or as the name of a preset.
fn words_or_preset<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> Result<Vec<FeedbackWord>, D::Error> {
    use serde::de::Error;
    match serde_json::Value::deserialize(deserializer)? {
        serde_json::Value::String(name) => FeedbackWord::preset(&name).ok_or_else(|| {
            D::Error::custom(format!(
                "a vocabulary is a list of words or one of {}; got {name:?}",
                VOCABULARY_PRESETS.join(", ")
            ))
        }),
        words => serde_json::from_value(words).map_err(D::Error::custom),
    }
}

/// The vocabulary as a client may write it (for the OpenAPI document): the words, or the
/// name of a preset (`good_bad`, `graded`); it is always answered as the words.
#[derive(Serialize, utoipa::ToSchema)]
#[allow(dead_code)]
#[serde(untagged)]
enum VocabularyJson {
    Words(Vec<FeedbackWord>),
    Preset(String),
}

/// Settings of evaluative feedback and of the Ĥ model it trains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluativeConfig {
    /// The buttons and keys of the watch page, with their values; in JSON either the words
    /// or a preset's name ([`VOCABULARY_PRESETS`]).
    #[serde(deserialize_with = "words_or_preset")]
    #[schema(value_type = VocabularyJson)]
    pub vocabulary: Vec<FeedbackWord>,
    /// A press credits the steps shown between `credit_from_s` and `credit_to_s` before it
    /// (Deep TAMER: 4.0 s to 0.2 s), weighted by `credit_shape`.
    pub credit_from_s: f32,
    pub credit_to_s: f32,
    /// `None` takes the environment's default (`learn::defaults`: gamma on cartpole and
    /// mountaincar, uniform elsewhere).
    pub credit_shape: Option<CreditShape>,
    /// Length of one watched clip, in seconds of playback (5-10 s).
    pub watch_seconds: f32,
    /// Playback rate of watch clips in frames per second; `None` takes the environment's
    /// default for watching (real time, or slowed for fast tasks).
    pub watch_fps: Option<f32>,
    pub combination: Combination,
    pub beta: BetaSchedule,
    pub silence: SilenceModel,
    /// Built-in environments: PPO's base reward, before any reward model from pairs, is the
    /// environment's own (TAMER+RL on the MDP reward) instead of nothing but β·Ĥ.
    pub use_env_reward: bool,
    /// New presses that trigger a refit of Ĥ (while the agent acts on Ĥ, the worker also
    /// refits before each watch clip if any came since the last fit).
    pub refit_every_presses: usize,
    /// TAMER alone: the first Ĥ refit past every this many presses evaluates the agent on
    /// the true reward, so its curve shows while the presses come.
    pub eval_every_presses: usize,
    /// Unwatched clips kept ready ahead of trainers; `None`: 1 while the agent acts on Ĥ,
    /// 2 while PPO's policy acts ([`EvaluativeConfig::watch_stock`]).
    pub watch_ahead: Option<usize>,
    /// With feedback `both` (discrete actions): this many presses come first, the agent
    /// acting by TAMER on Ĥ as trainers watch, with no pairs and no PPO; then PPO's policy
    /// is cloned from Ĥ's and learns from r̂ + β·Ĥ as the pairs come (`bench learn
    /// --presses-first`). `None`: presses and pairs from the start.
    pub presses_first: Option<usize>,
}

/// `/watch` asks for the next clip this long before the one on screen ends, so it has
/// loaded by then.
pub const WATCH_PREFETCH_SECONDS: f64 = 2.0;

/// `/watch` says how far into the clip on screen it is this often while it plays, so the
/// worker can make the next clip as late as it safely can.
pub const WATCH_REPORT_SECONDS: f64 = 1.0;

impl Default for EvaluativeConfig {
    fn default() -> Self {
        EvaluativeConfig {
            vocabulary: FeedbackWord::good_bad(),
            credit_from_s: 4.0,
            credit_to_s: 0.2,
            credit_shape: None,
            watch_seconds: 8.0,
            watch_fps: None,
            combination: Combination::Tamer { temperature: 0.0 },
            beta: BetaSchedule::Constant { initial: 1.0 },
            silence: SilenceModel::Ignore,
            use_env_reward: false,
            refit_every_presses: 20,
            eval_every_presses: 50,
            watch_ahead: None,
            presses_first: None,
        }
    }
}

impl EvaluativeConfig {
    /// The rules on the vocabulary's text added on 25 Dec, checked when an experiment is
    /// created only: a study stored before them keeps its words (the vocabulary cannot be
    /// PATCHed, so refusing them there would refuse every change of its settings).
    pub fn check_vocabulary_text(&self) -> Result<(), String> {
        for w in &self.vocabulary {
            if let Some(c) = crate::domain::unseen_character(&w.label) {
                return Err(crate::domain::unseen_character_message(
                    &format!("vocabulary: label of {:?}", w.word),
                    c,
                ));
            }
            // A `KeyboardEvent.key`: one visible character, or a key's name ("ArrowUp").
            let key_ok = !w.key.is_empty()
                && w.key.chars().count() <= 20
                && !w.key.chars().any(char::is_whitespace)
                && crate::domain::unseen_character(&w.key).is_none();
            if !key_ok {
                return Err(format!(
                    "vocabulary: key of {:?} must be one visible character or a key's name such \
                     as \"ArrowUp\" (1-20 characters, no spaces: space pauses); got {:?}",
                    w.word, w.key
                ));
            }
            if matches!(w.key.as_str(), "s" | "S" | "r" | "R") {
                return Err(format!(
                    "vocabulary: key of {:?} is {:?}, which the watch page keeps for slowing \
                     down (s) and replaying (r); choose another",
                    w.word, w.key
                ));
            }
        }
        Ok(())
    }

    /// Checks ranges; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if self.vocabulary.is_empty() || self.vocabulary.len() > 12 {
            return Err(format!(
                "vocabulary must have 1-12 words; got {}",
                self.vocabulary.len()
            ));
        }
        let mut seen = std::collections::HashSet::new();
        for w in &self.vocabulary {
            let ok = (1..=24).contains(&w.word.len())
                && w.word
                    .bytes()
                    .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
            if !ok {
                return Err(format!(
                    "vocabulary: word must be 1-24 lowercase letters, digits or '_'; got {:?}",
                    w.word
                ));
            }
            if !seen.insert(w.word.as_str()) {
                return Err(format!("vocabulary: word {:?} appears twice", w.word));
            }
            if w.label.trim().is_empty() || w.label.chars().count() > 40 {
                return Err(format!(
                    "vocabulary: label of {:?} must be 1-40 characters",
                    w.word
                ));
            }
            if w.key.is_empty() || w.key.chars().count() > 20 || w.key == " " {
                return Err(format!(
                    "vocabulary: key of {:?} must be 1-20 characters and not space (space pauses)",
                    w.word
                ));
            }
            if !w.value.is_finite() || w.value.abs() > 1000.0 {
                return Err(format!(
                    "vocabulary: value of {:?} must be a number within ±1000",
                    w.word
                ));
            }
        }
        let keys: std::collections::HashSet<&str> =
            self.vocabulary.iter().map(|w| w.key.as_str()).collect();
        if keys.len() != self.vocabulary.len() {
            return Err("vocabulary: two words share a key".into());
        }
        if !(self.credit_to_s >= 0.0
            && self.credit_from_s > self.credit_to_s
            && self.credit_from_s <= 10.0)
        {
            return Err(format!(
                "credit window must have 0 ≤ credit_to_s < credit_from_s ≤ 10; got {}-{} s",
                self.credit_from_s, self.credit_to_s
            ));
        }
        if !(1.0..=30.0).contains(&self.watch_seconds) {
            return Err(format!(
                "watch_seconds must be 1-30; got {}",
                self.watch_seconds
            ));
        }
        if let Some(fps) = self.watch_fps {
            if !(1.0..=120.0).contains(&fps) {
                return Err(format!("watch_fps must be 1-120; got {fps}"));
            }
        }
        if let Some(CreditShape::Gamma { shape, scale }) = self.credit_shape {
            if !(1.0..=10.0).contains(&shape) || !(0.01..=5.0).contains(&scale) {
                return Err(format!(
                    "credit_shape: gamma needs shape 1-10 and scale 0.01-5 s; got {shape}, {scale}"
                ));
            }
        }
        match self.combination {
            Combination::Tamer { temperature } if !(0.0..=100.0).contains(&temperature) => {
                return Err(format!(
                    "combination: temperature must be 0-100; got {temperature}"
                ))
            }
            Combination::PolicyShaping { consistency }
                if !(consistency > 0.5 && consistency < 1.0) =>
            {
                return Err(format!(
                    "combination: consistency must be between 0.5 and 1 (exclusive); got {consistency}"
                ))
            }
            _ => {}
        }
        let initial = match self.beta {
            BetaSchedule::Constant { initial }
            | BetaSchedule::Linear { initial, .. }
            | BetaSchedule::Exponential { initial, .. } => initial,
        };
        if !(0.0..=100.0).contains(&initial) {
            return Err(format!("beta: initial must be 0-100; got {initial}"));
        }
        match self.beta {
            BetaSchedule::Linear { steps: 0, .. } => {
                return Err("beta: steps (to reach 0) must be at least 1".into())
            }
            BetaSchedule::Exponential {
                half_life_steps: 0, ..
            } => return Err("beta: half_life_steps must be at least 1".into()),
            _ => {}
        }
        if !(1..=10_000).contains(&self.refit_every_presses) {
            return Err(format!(
                "refit_every_presses must be 1-10000; got {}",
                self.refit_every_presses
            ));
        }
        if !(1..=100_000).contains(&self.eval_every_presses) {
            return Err(format!(
                "eval_every_presses must be 1-100000; got {}",
                self.eval_every_presses
            ));
        }
        if let Some(ahead) = self.watch_ahead.filter(|n| !(1..=20).contains(n)) {
            return Err(format!("watch_ahead must be 1-20; got {ahead}"));
        }
        Ok(())
    }

    /// Unwatched clips the worker keeps ready: `watch_ahead`, else 1 while the agent acts on
    /// Ĥ (TAMER alone, or the presses that come first), since a clip is made in milliseconds
    /// and the next then acts on Ĥ refit with the presses on the clip on screen (which
    /// counts as unwatched until it nears its end, [`EvaluativeConfig::watch_lead_seconds`]);
    /// and 2 while PPO's policy acts, since an iteration may keep the worker busy for seconds.
    pub fn watch_stock(&self, acting_on_h: bool) -> usize {
        self.watch_ahead.unwrap_or(if acting_on_h { 1 } else { 2 })
    }

    /// How long before the end of the clip on screen the worker makes the next one while
    /// the agent acts on Ĥ, given `work`, the time its making (and a refit of Ĥ before it)
    /// has lately taken: the page asks [`WATCH_PREFETCH_SECONDS`] before the end and says
    /// how far it is every [`WATCH_REPORT_SECONDS`], so the clip is ready by then with
    /// room for the work twice over and half a second to spare. The later it is made, the
    /// more of the presses on the clip on screen it acts on.
    pub fn watch_lead_seconds(work: f64) -> f64 {
        WATCH_PREFETCH_SECONDS + WATCH_REPORT_SECONDS + 2.0 * work.max(0.0) + 0.5
    }

    /// How many clips may be newer than the one right after a trainer's last clip for that
    /// one still to come next, so the trainer sees the episode go on without a gap: the
    /// stock plus one, which keeps a trainer up to two clips behind another in order.
    /// Further behind, the trainer gets the newest clip, showing the latest policy.
    pub fn watch_lag(&self, acting_on_h: bool) -> usize {
        self.watch_stock(acting_on_h) + 1
    }

    /// The value a word stands for, or `None` for a word not in the vocabulary.
    pub fn value_of(&self, word: &str) -> Option<f32> {
        self.vocabulary
            .iter()
            .find(|w| w.word == word)
            .map(|w| w.value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_listen_address_is_an_ip_or_a_host_name_with_a_port_and_a_bad_one_says_how_to_write_it() {
        assert_eq!(
            parse_bind("0.0.0.0:8080"),
            Ok(SocketAddr::from(([0, 0, 0, 0], 8080)))
        );
        assert_eq!(parse_bind("[::1]:3000").map(|a| a.port()), Ok(3000));
        // A name resolves, IPv4 first: localhost is 127.0.0.1, not ::1.
        assert_eq!(
            parse_bind("localhost:3000"),
            Ok(SocketAddr::from(([127, 0, 0, 1], 3000)))
        );
        for bad in [
            "localhost",
            "3000",
            ":3000",
            "localhost:70000",
            "localhost:http",
        ] {
            let message = parse_bind(bad).expect_err(bad);
            assert!(message.contains("host:port"), "{bad}: {message}");
        }
        let file: FileConfig = toml::from_str("bind = \"localhost:3001\"").expect("parses");
        assert_eq!(file.bind, Some(SocketAddr::from(([127, 0, 0, 1], 3001))));
        let bad = toml::from_str::<FileConfig>("bind = \"nowhere\"").expect_err("refused");
        assert!(bad.to_string().contains("host:port"), "{bad}");
    }

    #[test]
    fn clicker_variables_set_the_settings_without_flags_over_the_file_and_name_a_bad_one() {
        let vars = |pairs: &'static [(&'static str, &'static str)]| {
            move |name: &str| {
                pairs
                    .iter()
                    .find(|(k, _)| *k == name)
                    .map(|(_, v)| v.to_string())
            }
        };
        let mut config = Config::default();
        toml::from_str::<FileConfig>("lease_ttl_secs = 90\nip_burst = 3")
            .expect("parses")
            .apply(&mut config)
            .expect("applies");
        FileConfig::from_env(vars(&[
            ("CLICKER_LEASE_TTL_SECS", "45"),
            ("CLICKER_CLIP_CACHE_MB", " 0 "),
        ]))
        .expect("read")
        .apply(&mut config)
        .expect("applies");
        assert_eq!(
            (config.lease_ttl_secs, config.clip_cache_mb, config.ip_burst),
            (45, 0, 3),
            "the variables over the file, the file's other keys kept"
        );
        let bad = FileConfig::from_env(vars(&[("CLICKER_MAX_BODY_BYTES", "64k")]))
            .expect_err("not a number");
        assert!(bad.to_string().contains("CLICKER_MAX_BODY_BYTES"), "{bad}");
    }

    #[test]
    fn a_public_url_is_a_scheme_and_host_and_a_path_or_other_scheme_says_how_to_write_it() {
        let url = parse_public_url(" HTTPS://Study.Example.org:8443/ ").expect("parses");
        assert_eq!(url.origin(), "https://study.example.org:8443");
        // As browsers write it in Origin: without the scheme's default port.
        let url = parse_public_url("https://study.example.org:443").expect("parses");
        assert_eq!(url.origin(), "https://study.example.org");
        assert!(!parse_public_url("http://[::1]:3000").expect("ipv6").https);
        // An internationalised host is compared in the punycode form browsers send.
        let url = parse_public_url("https://Stüdy.Example.org:8443").expect("parses");
        assert_eq!(url.origin(), "https://xn--stdy-1ra.example.org:8443");
        for (bad, says) in [
            ("study.example.org", "https://"),
            ("ftp://study.example.org", "http or https"),
            ("https://study.example.org/clicker", "root"),
            ("https://", "no valid host"),
            ("https://user@host", "no valid host"),
            ("https://host:port", "bad port"),
        ] {
            let message = parse_public_url(bad).expect_err(bad);
            assert!(message.contains(says), "{bad}: {message}");
        }
        let file: FileConfig = toml::from_str(
            "public_url = \"https://a.example\"\ntrusted_proxies = [\"10.0.0.0/8\"]",
        )
        .expect("parses");
        let mut config = Config::default();
        file.apply(&mut config).expect("applies");
        assert_eq!(config.public_url.expect("set").host, "a.example");
        assert!(config.trusted_proxies[0].contains("10.9.8.7".parse().unwrap()));
        assert!(!config.trusted_proxies[0].contains("11.0.0.1".parse().unwrap()));
        let bad = toml::from_str::<FileConfig>("trusted_proxies = [\"10.0.0.0/33\"]")
            .expect_err("refused");
        assert!(bad.to_string().contains("10.0.0.0/33"), "{bad}");
        let nets = parse_trusted_proxies("127.0.0.1, ::1 192.168.0.0/16").expect("parses");
        assert_eq!(nets.len(), 3);
        assert!(nets[1].contains("::1".parse().unwrap()));
        let mapped = parse_trusted_proxies("::ffff:127.0.0.1").expect("parses");
        assert!(mapped[0].contains("127.0.0.1".parse().unwrap()));
        assert!(parse_trusted_proxies("localhost").is_err());
    }

    #[test]
    fn an_admin_token_file_sets_the_token_and_one_that_cannot_be_read_stops_the_start() {
        let dir = tempfile::tempdir().expect("dir");
        let path = dir.path().join("admin-token");
        std::fs::write(&path, "a-token-from-a-credential-file\n").expect("written");
        let mut config = Config::default();
        FileConfig {
            admin_token_file: Some(path),
            ..FileConfig::default()
        }
        .apply(&mut config)
        .expect("applies");
        assert_eq!(
            config.admin_token.expect("set").expose(),
            "a-token-from-a-credential-file"
        );
        let missing = FileConfig {
            admin_token_file: Some(dir.path().join("nowhere")),
            ..FileConfig::default()
        }
        .apply(&mut Config::default())
        .expect_err("unreadable");
        assert!(
            missing.to_string().contains("admin token file"),
            "{missing}"
        );
        let both: FileConfig = toml::from_str(
            "admin_token = \"a-token-in-the-file-itself\"\nadmin_token_file = \"/run/x\"",
        )
        .expect("parses");
        let both = both.apply(&mut Config::default()).expect_err("ambiguous");
        assert!(both.to_string().contains("both set"), "{both}");
    }

    #[test]
    fn a_config_file_sets_the_clip_budget_and_refuses_unknown_keys() {
        let file: FileConfig = toml::from_str("clip_cache_mb = 10\nip_burst = 3").expect("parses");
        let mut config = Config::default();
        assert_eq!(config.clip_cache_mb, 2048);
        file.apply(&mut config).expect("applies");
        assert_eq!((config.clip_cache_mb, config.ip_burst), (10, 3));
        assert!(toml::from_str::<FileConfig>("clip_cache = 10").is_err());
    }

    #[test]
    fn a_vocabulary_is_its_words_or_a_presets_name() {
        let config = |json: &str| serde_json::from_str::<EvaluativeConfig>(json);
        let graded = config(r#"{"vocabulary": "graded"}"#).expect("a preset");
        assert_eq!(graded.vocabulary, FeedbackWord::graded());
        assert_eq!(graded.validate(), Ok(()));
        let listed = config(
            r#"{"vocabulary": [{"word": "yes", "label": "Yes", "key": "y", "value": 2.0}]}"#,
        )
        .expect("a list");
        assert_eq!(
            listed.vocabulary,
            [FeedbackWord::new("yes", "Yes", "y", 2.0)]
        );
        let unknown = config(r#"{"vocabulary": "loud"}"#).unwrap_err().to_string();
        assert!(
            unknown.contains("good_bad, graded") && unknown.contains("loud"),
            "{unknown}"
        );
        let broken = config(r#"{"vocabulary": [{"word": "yes"}]}"#)
            .unwrap_err()
            .to_string();
        assert!(broken.contains("label"), "a list's own error: {broken}");
        // Stored, it is the words themselves.
        let stored = serde_json::to_value(&graded).unwrap();
        assert_eq!(stored["vocabulary"].as_array().map(Vec::len), Some(5));
        for name in Combination::NAMES {
            assert_eq!(Combination::named(name).map(|c| c.name()), Some(name));
        }
        assert_eq!(Combination::named("magic"), None);
    }

    #[test]
    fn a_vocabulary_label_or_key_that_hides_text_or_takes_a_control_is_refused() {
        let with = |label: &str, key: &str| EvaluativeConfig {
            vocabulary: vec![
                FeedbackWord::new("good", label, key, 1.0),
                FeedbackWord::new("bad", "Bad", "b", -1.0),
            ],
            ..EvaluativeConfig::default()
        };
        assert_eq!(with("Güt 👍", "ArrowUp").check_vocabulary_text(), Ok(()));
        assert_eq!(with("Good", "👍").check_vocabulary_text(), Ok(()));
        // Joiners and direction marks are text: an emoji sequence, Persian with a ZWNJ.
        assert_eq!(
            with("\u{1f469}\u{200d}\u{1f52c}", "g").check_vocabulary_text(),
            Ok(())
        );
        assert_eq!(with("می\u{200c}خواهم", "g").check_vocabulary_text(), Ok(()));
        // Checked at creation only: a study stored before the rules keeps its words, and
        // its other settings can still be changed.
        assert_eq!(with("Good", "s").validate(), Ok(()));
        assert_eq!(with("\u{202e}Good", "g").validate(), Ok(()));
        for (label, key, says) in [
            ("\u{202e}Good", "g", "U+202E"),
            ("Go\u{0}od", "g", "U+0000"),
            ("\u{200b}", "g", "U+200B"),
            ("\u{3164}", "g", "U+3164"),
            ("Good\r\n", "g", "U+000D"),
            ("Good", "s", "slowing"),
            ("Good", "R", "replaying"),
            ("Good", "\u{0}", "one visible character"),
            ("Good", "a b", "one visible character"),
            ("Good", "\t", "one visible character"),
        ] {
            let error = with(label, key).check_vocabulary_text().expect_err(label);
            assert!(error.contains(says), "{label:?} / {key:?}: {error}");
        }
    }

    #[test]
    fn every_combination_rule_reads_from_an_experiments_json_and_unknown_ones_are_refused() {
        for (json, rule) in [
            (
                r#"{"rule":"tamer","temperature":0.0}"#,
                Combination::Tamer { temperature: 0.0 },
            ),
            (r#"{"rule":"reward_shaping"}"#, Combination::RewardShaping),
            (r#"{"rule":"action_biasing"}"#, Combination::ActionBiasing),
            (r#"{"rule":"control_sharing"}"#, Combination::ControlSharing),
            (r#"{"rule":"q_augmentation"}"#, Combination::QAugmentation),
            (
                r#"{"rule":"policy_shaping","consistency":0.8}"#,
                Combination::PolicyShaping { consistency: 0.8 },
            ),
        ] {
            let parsed: Combination = serde_json::from_str(json).unwrap();
            assert_eq!(parsed, rule, "{json}");
            assert_eq!(serde_json::to_string(&rule).unwrap(), json);
        }
        assert!(serde_json::from_str::<Combination>(r#"{"rule":"q_boost"}"#).is_err());
    }

    #[test]
    fn tamer_alone_is_presses_only_and_with_pairs_too_the_rule_becomes_reward_shaping() {
        let tamer = Combination::Tamer { temperature: 0.0 };
        let config = |feedback, combination| {
            let mut c = ExperimentConfig {
                feedback,
                ..ExperimentConfig::default()
            };
            c.evaluative.combination = combination;
            c
        };
        let evaluative = config(FeedbackMode::Evaluative, tamer);
        assert_eq!(evaluative.applied_combination(), Some(tamer));
        assert!(evaluative.is_tamer_alone());
        let both = config(FeedbackMode::Both, tamer);
        assert_eq!(both.applied_combination(), Some(Combination::RewardShaping));
        assert!(!both.is_tamer_alone());
        let pairs = config(FeedbackMode::Pairs, tamer);
        assert_eq!(pairs.applied_combination(), None);
        assert!(!pairs.is_tamer_alone());
        let biasing = config(FeedbackMode::Both, Combination::ActionBiasing);
        assert_eq!(
            biasing.applied_combination(),
            Some(Combination::ActionBiasing)
        );
    }

    /// Counts that would stall or silently change a study are refused, naming the field.
    #[test]
    fn a_first_fit_past_the_label_budget_and_unbounded_intervals_are_refused() {
        let refused = |edit: &dyn Fn(&mut ExperimentConfig), field: &str| {
            let mut config = ExperimentConfig::default();
            edit(&mut config);
            let error = config.validate().expect_err(field);
            assert!(error.contains(field), "{field}: {error}");
        };
        // 100 labels asked for, the first fit at 101: PPO would wait for ever.
        refused(&|c| c.first_fit_labels = Some(101), "first_fit_labels");
        refused(&|c| c.first_fit_labels = Some(0), "first_fit_labels");
        refused(&|c| c.refit_every_labels = 0, "refit_every_labels");
        refused(
            &|c| c.eval_every_iterations = u64::MAX,
            "eval_every_iterations",
        );
        refused(
            &|c| c.checkpoint_every_iterations = u64::MAX,
            "checkpoint_every_iterations",
        );
        refused(&|c| c.gold_min_return_gap = -0.1, "gold_min_return_gap");
        refused(
            &|c| {
                c.evaluative.beta = BetaSchedule::Linear {
                    initial: 1.0,
                    steps: 0,
                }
            },
            "steps",
        );
        refused(
            &|c| {
                c.evaluative.beta = BetaSchedule::Exponential {
                    initial: 1.0,
                    half_life_steps: 0,
                }
            },
            "half_life_steps",
        );
        // Within the budget, or with none, the first fit may come as late as the budget.
        let mut fine = ExperimentConfig {
            first_fit_labels: Some(100),
            ..ExperimentConfig::default()
        };
        assert_eq!(fine.validate(), Ok(()));
        fine.total_labels = None;
        fine.first_fit_labels = Some(5_000);
        assert_eq!(fine.validate(), Ok(()));
        // An older release's config with counts it took out of today's ranges is read as
        // it ran, so it can still be changed.
        let mut legacy = ExperimentConfig {
            eval_every_iterations: 0,
            checkpoint_every_iterations: u64::MAX,
            refit_every_labels: 0,
            ..ExperimentConfig::default()
        };
        legacy.evaluative.beta = BetaSchedule::Linear {
            initial: 1.0,
            steps: 0,
        };
        assert!(legacy.validate().is_err());
        let upgraded = legacy.upgraded();
        assert_eq!(upgraded.validate(), Ok(()));
        assert_eq!(
            (
                upgraded.eval_every_iterations,
                upgraded.checkpoint_every_iterations,
                upgraded.refit_every_labels
            ),
            (1, 1_000_000, 1)
        );
    }

    #[test]
    fn an_evaluation_is_bounded_so_no_worker_step_runs_for_minutes() {
        let with = |eval: usize, last: usize| ExperimentConfig {
            eval_episodes: eval,
            final_eval_episodes: last,
            ..ExperimentConfig::default()
        };
        assert_eq!(with(1000, 1000).validate(), Ok(()));
        assert_eq!(
            with(300_000, 20).validate(),
            Err("eval_episodes must be 1-1000; got 300000".into())
        );
        assert_eq!(
            with(5, 0).validate(),
            Err("final_eval_episodes must be 1-1000; got 0".into())
        );
    }
}
