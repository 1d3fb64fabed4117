//! What a running worker is doing or waiting for, published after every step for the dashboard and the API.

use serde::Serialize;
use utoipa::ToSchema;

/// The kind of thing a worker is doing, as a stable code for API clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum WorkerState {
    /// Loading the experiment and its checkpoint.
    Starting,
    /// Rolling out the initial policy for the first pairs' clips.
    RollingOut,
    /// PPO is training on the learned reward.
    Training,
    /// Nothing to do until trainers give more pair labels.
    WaitingForLabels,
    /// Nothing to do until trainers give more good / bad presses.
    WaitingForPresses,
    /// TAMER: the agent acts on Ĥ as presses come (alone, or while they come first).
    ActingOnH,
    /// Every label wanted is in and PPO's budget is spent.
    Finished,
}

impl WorkerState {
    /// The state in a word or two, as the dashboard shows it.
    pub fn as_words(self) -> &'static str {
        match self {
            WorkerState::Starting => "starting",
            WorkerState::RollingOut => "rolling out",
            WorkerState::Training => "training",
            WorkerState::WaitingForLabels => "waiting for labels",
            WorkerState::WaitingForPresses => "waiting for presses",
            WorkerState::ActingOnH => "acting on Ĥ",
            WorkerState::Finished => "finished",
        }
    }
}

/// What a worker is doing, with a sentence saying so and, when it waits, for what.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, ToSchema)]
pub struct WorkerStatus {
    pub state: WorkerState,
    /// E.g. "PPO waits for labels: the label schedule wants 61 by 385,024 env steps and 60
    /// are in (100 in all)".
    pub message: String,
}

impl WorkerStatus {
    pub fn new(state: WorkerState, message: impl Into<String>) -> WorkerStatus {
        WorkerStatus {
            state,
            message: message.into(),
        }
    }

    pub fn starting() -> WorkerStatus {
        WorkerStatus::new(WorkerState::Starting, "starting: loading the checkpoint")
    }

    /// True while nothing happens until trainers give more feedback.
    pub fn is_waiting_for_trainers(&self) -> bool {
        matches!(
            self.state,
            WorkerState::WaitingForLabels | WorkerState::WaitingForPresses
        )
    }
}

/// `n` with thousands separated by commas, as the dashboard writes counts.
pub fn thousands(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::with_capacity(digits.len() + digits.len() / 3);
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_are_written_with_thousands_separated() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(1_000), "1,000");
        assert_eq!(thousands(385_024), "385,024");
        assert_eq!(thousands(1_000_000), "1,000,000");
    }

    #[test]
    fn the_state_is_a_snake_case_code() {
        let status = WorkerStatus::new(WorkerState::WaitingForLabels, "x");
        let json = serde_json::to_value(&status).unwrap();
        assert_eq!(json["state"], "waiting_for_labels");
        assert!(status.is_waiting_for_trainers());
        assert!(!WorkerStatus::starting().is_waiting_for_trainers());
    }
}
