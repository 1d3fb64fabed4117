//! When labels are wanted: a quarter up front, the rest at a rate ∝ timescale / (T + timescale).

/// Label budget over a run (Christiano et al. 2017, MuJoCo schedule).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct LabelSchedule {
    /// Total labels of the run; `None` asks for labels without bound.
    pub total_labels: Option<usize>,
    /// Fraction of the budget taken from the random initial policy (0.25).
    pub initial_fraction: f64,
    /// Environment steps of the run: the whole budget is wanted by then.
    pub total_timesteps: usize,
    /// Time scale of the decaying label rate, in env steps (2·10⁶ on MuJoCo).
    pub timescale: f64,
}

impl LabelSchedule {
    pub fn new(total_labels: Option<usize>, total_timesteps: usize) -> Self {
        LabelSchedule {
            total_labels,
            initial_fraction: 0.25,
            total_timesteps,
            timescale: 2e6,
        }
    }

    /// Cumulative labels wanted after `env_steps` steps.
    ///
    /// The rate after T steps is ∝ τ/(T+τ), whose integral is τ·ln(1 + T/τ); the remaining
    /// budget is spread in proportion to it, reaching the total at `total_timesteps`.
    pub fn labels_wanted(&self, env_steps: usize) -> usize {
        let Some(total) = self.total_labels else {
            return usize::MAX;
        };
        let initial = (total as f64 * self.initial_fraction).round();
        let tau = self.timescale.max(1.0);
        let progress = |t: f64| (1.0 + t / tau).ln();
        let end = progress(self.total_timesteps.max(1) as f64);
        let frac = (progress(env_steps as f64) / end).clamp(0.0, 1.0);
        ((initial + (total as f64 - initial) * frac).round() as usize).min(total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quarter_first_then_a_decaying_rate_up_to_the_budget() {
        let s = LabelSchedule::new(Some(100), 1_000_000);
        assert_eq!(s.labels_wanted(0), 25);
        assert_eq!(s.labels_wanted(1_000_000), 100);
        assert_eq!(s.labels_wanted(5_000_000), 100);
        let half = s.labels_wanted(500_000);
        // ln(1.25)/ln(1.5) = 0.5503 of the 75 remaining: 25 + 41.3.
        assert_eq!(half, 66);
        let first = s.labels_wanted(250_000) - s.labels_wanted(0);
        let last = s.labels_wanted(1_000_000) - s.labels_wanted(750_000);
        assert!(first > last, "the rate decays: {first} then {last}");
        assert_eq!(LabelSchedule::new(None, 10).labels_wanted(3), usize::MAX);
    }
}
