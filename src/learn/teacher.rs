//! Simulated teachers (B-Pref, Lee et al. 2021) that answer pair queries from the hidden true reward.

use crate::domain::Choice;
use rand::Rng;

/// A synthetic labeller. Thresholds are absolute returns: B-Pref sets them to a fraction (0.1)
/// of the current policy's mean segment return, see [`Teacher::scaled_to`].
#[derive(Clone, Debug, PartialEq)]
pub enum Teacher {
    /// Prefers the larger true return; equal returns → equal.
    Oracle,
    /// P(left) = σ(β·(R_left − R_right)).
    Stochastic { beta: f32 },
    /// Compares returns with step t of H weighted by γ^(H−t): recent steps count most.
    Myopic { gamma: f32 },
    /// The oracle's answer, flipped with probability ε.
    Mistake { epsilon: f32 },
    /// "Can't tell" when both returns are below the threshold, else the oracle.
    Skip { threshold: f32 },
    /// "Equal" when the returns differ by less than the threshold, else the oracle.
    Equal { threshold: f32 },
}

fn oracle(left: f32, right: f32) -> Choice {
    if left > right {
        Choice::Left
    } else if right > left {
        Choice::Right
    } else {
        Choice::Equal
    }
}

impl Teacher {
    /// Parses a CLI name with B-Pref's presets: `oracle`, `stochastic` (β 1), `myopic` (γ 0.9),
    /// `mistake` (ε 0.1), `skip` and `equal` (threshold 0.1, a fraction until [`Teacher::scaled_to`]).
    pub fn parse(name: &str) -> Result<Teacher, String> {
        Ok(match name {
            "oracle" => Teacher::Oracle,
            "stochastic" => Teacher::Stochastic { beta: 1.0 },
            "myopic" => Teacher::Myopic { gamma: 0.9 },
            "mistake" => Teacher::Mistake { epsilon: 0.1 },
            "skip" => Teacher::Skip { threshold: 0.1 },
            "equal" => Teacher::Equal { threshold: 0.1 },
            _ => {
                return Err(format!(
                    "teacher must be one of oracle, stochastic, myopic, mistake, skip, equal; got {name:?}"
                ))
            }
        })
    }

    /// The teacher with its threshold (a fraction) multiplied by the mean segment return.
    pub fn scaled_to(&self, mean_segment_return: f32) -> Teacher {
        match self {
            Teacher::Skip { threshold } => Teacher::Skip {
                threshold: threshold * mean_segment_return,
            },
            Teacher::Equal { threshold } => Teacher::Equal {
                threshold: threshold * mean_segment_return,
            },
            other => other.clone(),
        }
    }

    /// Answers a query from the true per-step rewards of both segments.
    pub fn choose(
        &self,
        left_rewards: &[f32],
        right_rewards: &[f32],
        rng: &mut impl Rng,
    ) -> Choice {
        let left: f32 = left_rewards.iter().sum();
        let right: f32 = right_rewards.iter().sum();
        match self {
            Teacher::Oracle => oracle(left, right),
            Teacher::Stochastic { beta } => {
                let p_left = 1.0 / (1.0 + (-beta * (left - right)).exp());
                if rng.gen::<f32>() < p_left {
                    Choice::Left
                } else {
                    Choice::Right
                }
            }
            Teacher::Myopic { gamma } => {
                let weighted = |r: &[f32]| {
                    let h = r.len();
                    r.iter()
                        .enumerate()
                        .map(|(t, x)| gamma.powi((h - 1 - t) as i32) * x)
                        .sum::<f32>()
                };
                oracle(weighted(left_rewards), weighted(right_rewards))
            }
            Teacher::Mistake { epsilon } => match oracle(left, right) {
                Choice::Left if rng.gen::<f32>() < *epsilon => Choice::Right,
                Choice::Right if rng.gen::<f32>() < *epsilon => Choice::Left,
                c => c,
            },
            Teacher::Skip { threshold } => {
                if left < *threshold && right < *threshold {
                    Choice::CantTell
                } else {
                    oracle(left, right)
                }
            }
            Teacher::Equal { threshold } => {
                if (left - right).abs() < *threshold {
                    Choice::Equal
                } else {
                    oracle(left, right)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng() -> rand_chacha::ChaCha8Rng {
        rand_chacha::ChaCha8Rng::seed_from_u64(0)
    }

    #[test]
    fn the_oracle_prefers_the_larger_return_and_ties_are_equal() {
        let r = &mut rng();
        assert_eq!(
            Teacher::Oracle.choose(&[1.0, 1.0], &[1.0, 0.0], r),
            Choice::Left
        );
        assert_eq!(
            Teacher::Oracle.choose(&[0.0, 0.0], &[1.0, 0.0], r),
            Choice::Right
        );
        assert_eq!(
            Teacher::Oracle.choose(&[0.0, 1.0], &[1.0, 0.0], r),
            Choice::Equal
        );
    }

    #[test]
    fn the_myopic_teacher_weights_recent_steps_most() {
        let r = &mut rng();
        // Same return; the right segment earns its reward at the end.
        let t = Teacher::Myopic { gamma: 0.9 };
        assert_eq!(
            t.choose(&[1.0, 0.0, 0.0], &[0.0, 0.0, 1.0], r),
            Choice::Right
        );
        // Weights 0.81, 0.9, 1: 0.81 + 0.9 = 1.71 beats 1.
        assert_eq!(
            t.choose(&[1.0, 1.0, 0.0], &[0.0, 0.0, 1.0], r),
            Choice::Left
        );
    }

    #[test]
    fn the_stochastic_and_mistaken_teachers_err_at_their_rates() {
        let r = &mut rng();
        let n = 4000;
        let s = Teacher::Stochastic { beta: 1.0 };
        let left = (0..n)
            .filter(|_| s.choose(&[1.0], &[0.0], r) == Choice::Left)
            .count() as f32
            / n as f32;
        assert!((left - 0.731).abs() < 0.03, "{left}");
        let m = Teacher::Mistake { epsilon: 0.1 };
        let wrong = (0..n)
            .filter(|_| m.choose(&[1.0], &[0.0], r) == Choice::Right)
            .count() as f32
            / n as f32;
        assert!((wrong - 0.1).abs() < 0.02, "{wrong}");
    }

    #[test]
    fn skip_and_equal_teachers_use_their_thresholds() {
        let r = &mut rng();
        let skip = Teacher::parse("skip").unwrap().scaled_to(10.0);
        assert_eq!(skip.choose(&[0.5], &[0.9], r), Choice::CantTell);
        assert_eq!(skip.choose(&[0.5], &[1.5], r), Choice::Right);
        let equal = Teacher::Equal { threshold: 1.0 };
        assert_eq!(equal.choose(&[3.0], &[3.5], r), Choice::Equal);
        assert_eq!(equal.choose(&[3.0], &[4.5], r), Choice::Right);
        assert!(Teacher::parse("grumpy").is_err());
    }
}
