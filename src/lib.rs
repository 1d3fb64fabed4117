//! Clicker: train reinforcement-learning agents from crowdsourced human feedback.

pub mod app;
pub mod bench;
pub mod bench_serve;
pub mod config;
pub mod domain;
pub mod export;
pub mod http;
pub mod inspect;
pub mod learn;
pub mod logging;
pub mod oracle;
pub mod render;
pub mod sim;
pub mod store;
pub mod worker;

pub use app::App;
pub use config::Config;

/// This build: the crate's version and the git commit it was built from, e.g.
/// `0.1.0 (3f2a9c1d0b7e)` — what `--version`, the start-up line and each configuration an
/// experiment ran under record, since the crate's version alone names many builds.
pub const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (", env!("CLICKER_COMMIT"), ")");
