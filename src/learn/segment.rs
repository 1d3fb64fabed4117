//! Segments (short clips of a rollout) and preferences between two of them.

use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// A run of consecutive steps of one fixed-horizon episode: what a trainer sees as one clip.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Segment {
    /// Seed the episode was reset with.
    pub env_seed: u64,
    /// Index within the episode of the segment's first step.
    pub start_step: usize,
    /// Version of the policy that acted.
    pub policy_version: i64,
    /// `[len][obs_dim]`: the observation each action was taken in.
    pub observations: Vec<Vec<f32>>,
    /// `[len]`: each action as [`crate::sim::Action::to_stored`].
    pub actions: Vec<Vec<f32>>,
    /// `[len]`: hidden true reward of each step (never used for learning).
    pub true_rewards: Vec<f32>,
    /// `[len]`: the frame to draw for each step (state the action was taken in).
    pub render_states: Vec<Vec<f32>>,
}

impl Segment {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.observations.len()
    }

    pub fn is_empty(&self) -> bool {
        self.observations.is_empty()
    }

    /// Sum of the hidden true rewards.
    pub fn true_return(&self) -> f32 {
        self.true_rewards.iter().sum()
    }

    /// What a reward model trains on: observations and actions, without the render states
    /// and true rewards only drawing and evaluation read (a third of a stored segment's
    /// memory, kept for every segment of the worker's label buffer).
    pub fn for_training(mut self) -> Segment {
        self.render_states = Vec::new();
        self.true_rewards = Vec::new();
        self.observations.shrink_to_fit();
        self.actions.shrink_to_fit();
        self
    }
}

/// One trainer's comparison of two segments.
#[derive(Clone, Debug)]
pub struct Preference {
    pub left: Arc<Segment>,
    pub right: Arc<Segment>,
    /// Target probability that left is better: 1 left, 0 right, 0.5 equal.
    pub mu_left: f32,
    /// This label's chance of being an answer at random (the trainer's estimated noise
    /// rate, 0-1); `None` takes the reward model's default `label_noise`.
    pub noise: Option<f32>,
}
