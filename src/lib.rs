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
