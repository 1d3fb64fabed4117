//! Clicker: train reinforcement-learning agents from crowdsourced human feedback.

pub mod domain;
pub mod learn;
pub mod render;
pub mod sim;
