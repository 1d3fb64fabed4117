//! The whole loop in memory with simulated teachers for pairs, presses or both: the engine of `bench learn --feedback`.

use super::evaluative::{
    agrees_with, covered_steps, credited_samples_after, silence_samples, EvaluativeTeacher,
    FeedbackTally, PressEvent, SimulatedPress,
};
use super::hmodel::{HFitReport, HSample};
use super::learner::{Learner, LearnerConfig, DISTIL_STEPS};
use super::ppo::Ppo;
use super::rollout::{self, Evaluation};
use super::schedule::LabelSchedule;
use super::segment::Preference;
use super::teacher::Teacher;
use crate::config::{Combination, SilenceModel};
use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Budgets and pacing of a simulated feedback run.
#[derive(Clone, Debug)]
pub struct FeedbackRunConfig {
    /// Presses to give (0: no evaluative feedback).
    pub presses: usize,
    /// Pair labels to give (0: none).
    pub pairs: usize,
    /// Steps per watch clip.
    pub watch_steps: usize,
    /// Playback rate of watch clips, frames per second (one step per frame).
    pub display_fps: f32,
    pub refit_every_presses: usize,
    pub refit_every_pairs: usize,
    pub eval_episodes: usize,
    /// With both kinds: every press first, the agent acting by TAMER on Ĥ as the trainer
    /// watches; then PPO starts from Ĥ's policy (behaviour cloning on the watched states)
    /// and learns from r̂ + β·Ĥ as the pairs come.
    pub presses_first: bool,
    /// What becomes of the teacher's presses that come after a clip's end.
    pub late_presses: LatePresses,
}

/// What becomes of a simulated trainer's presses that come after the clip they react to
/// has ended (its reaction delay ran past the clip's last frame).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LatePresses {
    /// Lost, as if the trainer stopped watching at each clip's end.
    #[default]
    Lost,
    /// They land on the next clip's first frames, as a person's do, and their credit runs
    /// back into the clip before (the server's way: `/watch` names it in `after_clip`).
    Spill,
    /// They land on the next clip, and their credit is cut at its first frame (the server
    /// before `after_clip`): the frames they reacted to are not credited.
    SpillCut,
}

impl LatePresses {
    pub fn parse(s: &str) -> Result<LatePresses, String> {
        match s {
            "lost" => Ok(LatePresses::Lost),
            "spill" => Ok(LatePresses::Spill),
            "spill-cut" => Ok(LatePresses::SpillCut),
            other => Err(format!(
                "late presses must be lost, spill or spill-cut; got {other:?}"
            )),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            LatePresses::Lost => "lost",
            LatePresses::Spill => "spill",
            LatePresses::SpillCut => "spill-cut",
        }
    }
}

/// Seconds of a person's time per pair label (Christiano et al.: a few seconds each).
pub const SECONDS_PER_PAIR: f64 = 4.0;

/// How a simulated feedback run went.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FeedbackRun {
    pub evaluation: Evaluation,
    pub presses: usize,
    pub pairs: usize,
    /// Simulated human time: 4 s per pair plus the watched time.
    pub trainer_seconds: f64,
    pub env_steps: usize,
    pub h_refits: usize,
    pub last_h_fit: Option<HFitReport>,
    /// With presses first: the fraction of watched states where PPO, once cloned from Ĥ,
    /// picks Ĥ's action.
    pub distilled_agreement: Option<f32>,
    pub wall_seconds: f64,
}

/// An expert for the simulated evaluative teacher: PPO trained on the env's true reward
/// with the env's `bench rl` settings.
pub fn train_expert(env_id: &str, seed: u64) -> Result<Ppo> {
    let cfg = super::defaults::env_defaults(env_id).ppo;
    Ok(rollout::train_on_true_reward(env_id, cfg, seed)?.ppo)
}

struct PressSide<'a> {
    teacher: &'a EvaluativeTeacher,
    expert: &'a Ppo,
    rng: ChaCha8Rng,
    samples: Vec<HSample>,
    tally: FeedbackTally,
    given: usize,
    since_fit: usize,
    refits: usize,
    seconds: f64,
    last_fit: Option<HFitReport>,
    /// The observations of every watched frame, flat (kept only when presses come first).
    watched: Option<Vec<f32>>,
    /// Presses that came after the last clip's end, at their frame in the next clip.
    carried: Vec<SimulatedPress>,
    /// The clip watched last (kept only when late presses spill).
    previous: Option<super::Segment>,
}

impl PressSide<'_> {
    /// One watch clip, the agent acting by `acting` if given, else by the learner's rule:
    /// the teacher presses (at most `budget − given`), Ĥ is refit when due.
    fn watch_once(
        &mut self,
        learner: &mut Learner,
        run: &FeedbackRunConfig,
        acting: Option<Combination>,
    ) -> Result<()> {
        let ev = learner
            .config()
            .evaluative
            .clone()
            .context("presses need an evaluative learner")?;
        let seg = match acting {
            Some(rule) => learner.watch_clip_acting(run.watch_steps, rule)?,
            None => learner.watch_clip(run.watch_steps)?,
        };
        let space = learner.ppo().action_space().clone();
        let expert = self.expert;
        // Late presses of the clip before come first; this clip's wait for the next (or
        // are lost).
        let mut presses: Vec<SimulatedPress> = self
            .teacher
            .watch_next(
                seg.len(),
                run.display_fps,
                |frame| match expert.greedy_action(&seg.observations[frame]) {
                    Ok(best) => agrees_with(&space, &seg.actions[frame], &best),
                    Err(_) => false,
                },
                &mut self.carried,
                run.late_presses != LatePresses::Lost,
                &mut self.rng,
            )
            .into_iter()
            .map(|(p, _)| p)
            .collect();
        let left = run.presses - self.given;
        let watched_frames = if presses.len() > left {
            presses.truncate(left);
            presses.last().map_or(0, |p| p.frame + 1)
        } else {
            seg.len()
        };
        self.seconds += watched_frames as f64 / run.display_fps as f64;
        if let Some(watched) = &mut self.watched {
            watched.extend(seg.observations[..watched_frames].iter().flatten());
        }
        let events: Vec<PressEvent> = presses
            .iter()
            .enumerate()
            .map(|(i, p)| PressEvent {
                id: (self.given + i) as u64,
                frame: p.frame,
                value: p.value,
                display_fps: run.display_fps,
            })
            .collect();
        let window = ev.window();
        let before = match (&self.previous, run.late_presses) {
            (Some(b), LatePresses::Spill) => {
                Some((b.observations.as_slice(), b.actions.as_slice()))
            }
            _ => None,
        };
        let (credited, _) =
            credited_samples_after(before, &seg.observations, &seg.actions, 1, &events, window);
        self.samples.extend(credited);
        if ev.silence == SilenceModel::Sabl {
            if let Some(h) = learner.h_model() {
                let n = watched_frames;
                let flat: Vec<f32> = seg.observations[..n].iter().flatten().copied().collect();
                let right: Vec<bool> = h
                    .predict(&flat, &seg.actions[..n])?
                    .into_iter()
                    .map(|x| x > 0.0)
                    .collect();
                let (pos, neg) = covered_steps(n, 1, &events, window);
                self.tally.add(&right, &pos, &neg);
                let weight = 1.0 / ((window.from_s - window.to_s) * run.display_fps).max(1.0);
                self.samples.extend(silence_samples(
                    &seg.observations[..n],
                    &seg.actions[..n],
                    &pos,
                    &neg,
                    self.tally.rates(),
                    weight,
                ));
            }
        }
        self.given += presses.len();
        self.since_fit += presses.len();
        let done = self.given >= run.presses;
        if !self.samples.is_empty() && (self.since_fit >= run.refit_every_presses.max(1) || done) {
            self.last_fit = Some(learner.fit_h(&self.samples)?);
            self.refits += 1;
            self.since_fit = 0;
        }
        if run.late_presses != LatePresses::Lost {
            self.previous = Some(seg);
        }
        Ok(())
    }
}

/// Runs pairs and / or presses against `cfg`'s learner with simulated teachers answering at
/// once. Pairs follow the label schedule as in [`super::learner::simulate`]; presses follow
/// the same schedule over PPO's budget, or, for TAMER alone (no PPO), are all given clip
/// after clip.
pub fn simulate_feedback(
    cfg: LearnerConfig,
    run: &FeedbackRunConfig,
    pair_teacher: &Teacher,
    press_teacher: &EvaluativeTeacher,
    expert: Option<&Ppo>,
) -> Result<FeedbackRun> {
    let started = std::time::Instant::now();
    let seed = cfg.seed;
    let total_timesteps = cfg.ppo.total_timesteps;
    let mut learner = Learner::new(cfg)?;
    anyhow::ensure!(
        run.presses == 0 || (learner.config().evaluative.is_some() && expert.is_some()),
        "presses need an evaluative learner and an expert"
    );
    anyhow::ensure!(
        run.pairs > 0 || run.presses > 0,
        "a run needs pairs or presses"
    );
    let placeholder;
    let expert = match expert {
        Some(e) => e,
        None => {
            placeholder = Ppo::new(
                learner.ppo().obs_dim(),
                learner.ppo().action_space().clone(),
                learner.config().ppo.clone(),
                0,
            )?;
            &placeholder
        }
    };
    let mut side = PressSide {
        teacher: press_teacher,
        expert,
        rng: ChaCha8Rng::seed_from_u64(seed.wrapping_add(8)),
        samples: Vec::new(),
        tally: FeedbackTally::default(),
        given: 0,
        since_fit: 0,
        refits: 0,
        seconds: 0.0,
        last_fit: None,
        watched: run.presses_first.then(Vec::new),
        carried: Vec::new(),
        previous: None,
    };
    let mut distilled = None;
    if !learner.uses_ppo() {
        while side.given < run.presses {
            side.watch_once(&mut learner, run, None)?;
        }
    } else {
        if run.presses_first {
            let tamer = Combination::Tamer { temperature: 0.0 };
            while side.given < run.presses {
                side.watch_once(&mut learner, run, Some(tamer))?;
            }
            let watched = side.watched.take().unwrap_or_default();
            distilled = learner.distil_h(&watched, DISTIL_STEPS)?;
        }
        let press_schedule = LabelSchedule::new(Some(run.presses), total_timesteps);
        let pair_schedule = LabelSchedule::new(Some(run.pairs), total_timesteps);
        let mut pair_rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(4));
        let mut prefs: Vec<Preference> = Vec::new();
        let mut asked = 0usize;
        if run.pairs > 0 {
            let initial = pair_schedule.labels_wanted(0);
            while learner.pool_len() < (2 * initial).max(8) {
                learner.train_iteration()?;
            }
        }
        loop {
            if run.pairs > 0 {
                let wanted = pair_schedule.labels_wanted(learner.env_steps());
                let due = wanted.saturating_sub(asked);
                if due > 0
                    && (learner.ensemble().is_none()
                        || due >= run.refit_every_pairs.max(1)
                        || wanted >= run.pairs)
                {
                    for (left, right) in learner.propose_pairs(due)? {
                        asked += 1;
                        let choice = pair_teacher.choose(
                            &left.true_rewards,
                            &right.true_rewards,
                            &mut pair_rng,
                        );
                        if let Some(mu_left) = choice.mu_left() {
                            prefs.push(Preference {
                                left,
                                right,
                                mu_left,
                                noise: None,
                            });
                        }
                    }
                    if !prefs.is_empty() {
                        learner.fit_reward(&prefs)?;
                    }
                }
            }
            if run.presses > 0 {
                let wanted = press_schedule.labels_wanted(learner.env_steps());
                while side.given < wanted.min(run.presses) {
                    side.watch_once(&mut learner, run, None)?;
                }
            }
            if learner.env_steps() >= total_timesteps {
                break;
            }
            learner.train_iteration()?;
        }
        // Presses the schedule still owed (it reaches the total only at the very end).
        while side.given < run.presses {
            side.watch_once(&mut learner, run, None)?;
        }
        side.seconds += asked as f64 * SECONDS_PER_PAIR;
        side.given = side.given.min(run.presses);
        let evaluation = learner.evaluate(run.eval_episodes, seed.wrapping_add(1000))?;
        return Ok(FeedbackRun {
            evaluation,
            presses: side.given,
            pairs: asked,
            trainer_seconds: side.seconds,
            env_steps: learner.env_steps(),
            h_refits: side.refits,
            last_h_fit: side.last_fit,
            distilled_agreement: distilled,
            wall_seconds: started.elapsed().as_secs_f64(),
        });
    }
    let evaluation = learner.evaluate(run.eval_episodes, seed.wrapping_add(1000))?;
    Ok(FeedbackRun {
        evaluation,
        presses: side.given,
        pairs: 0,
        trainer_seconds: side.seconds,
        env_steps: learner.env_steps(),
        h_refits: side.refits,
        last_h_fit: side.last_fit,
        distilled_agreement: None,
        wall_seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BetaSchedule;
    use crate::learn::learner::EvaluativeLearning;

    /// A short run of both kinds on cartpole, teaching an untrained policy's choices.
    fn both_run(presses_first: bool) -> FeedbackRun {
        let mut cfg = LearnerConfig::for_env("cartpole", 0);
        cfg.ppo.total_timesteps = 4 * cfg.ppo.batch_size();
        cfg.evaluative = Some(EvaluativeLearning::new(
            "cartpole",
            Combination::RewardShaping,
            BetaSchedule::Constant { initial: 1.0 },
        ));
        let expert = Ppo::new(4, crate::sim::ActionSpace::Discrete(2), cfg.ppo.clone(), 9).unwrap();
        let run = FeedbackRunConfig {
            presses: 60,
            pairs: 6,
            watch_steps: 8,
            display_fps: 1.0,
            refit_every_presses: 20,
            refit_every_pairs: 3,
            eval_episodes: 2,
            presses_first,
            late_presses: LatePresses::Lost,
        };
        let teacher = EvaluativeTeacher::default();
        simulate_feedback(cfg, &run, &Teacher::Oracle, &teacher, Some(&expert)).unwrap()
    }

    #[test]
    fn late_presses_read_by_their_names_and_unknown_ones_are_refused() {
        for late in [LatePresses::Lost, LatePresses::Spill, LatePresses::SpillCut] {
            assert_eq!(LatePresses::parse(late.as_str()), Ok(late));
        }
        let refused = LatePresses::parse("kept").unwrap_err();
        assert!(refused.contains("lost, spill or spill-cut"), "{refused}");
    }

    #[test]
    fn presses_first_starts_ppo_from_the_policy_the_presses_taught() {
        let first = both_run(true);
        assert_eq!((first.presses, first.pairs), (60, 6));
        // PPO, cloned from Ĥ, picks Ĥ's action in nearly every watched state.
        let agreement = first.distilled_agreement.expect("cloned");
        assert!(agreement > 0.9, "agreement {agreement}");
        let spread = both_run(false);
        assert_eq!((spread.presses, spread.pairs), (60, 6));
        assert_eq!(spread.distilled_agreement, None);
    }
}

#[cfg(test)]
mod tuning {
    use super::*;
    use crate::config::BetaSchedule;
    use crate::learn::learner::EvaluativeLearning;

    fn env_f(name: &str, default: f64) -> f64 {
        std::env::var(name)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(default)
    }

    /// `ENV=cartpole RULE=tamer PRESSES=400 FPS=50 cargo test --release --lib -- --ignored evaluative_run --nocapture`
    #[test]
    #[ignore]
    fn evaluative_run() {
        let env_id = std::env::var("ENV").unwrap_or_else(|_| "cartpole".into());
        let seed = env_f("SEED", 0.0) as u64;
        let t = std::time::Instant::now();
        let expert = train_expert(&env_id, seed).unwrap();
        let e = rollout::evaluate(&env_id, &expert, 10, 7)
            .unwrap()
            .mean_return;
        eprintln!("expert {e:.1} in {:.1}s", t.elapsed().as_secs_f64());
        let rule = match std::env::var("RULE").as_deref().unwrap_or("tamer") {
            "tamer" => Combination::Tamer {
                temperature: env_f("TEMP", 0.0) as f32,
            },
            "shaping" => Combination::RewardShaping,
            "biasing" => Combination::ActionBiasing,
            "sharing" => Combination::ControlSharing,
            _ => Combination::PolicyShaping { consistency: 0.8 },
        };
        let mut cfg = LearnerConfig::for_env(&env_id, seed);
        let mut ev = EvaluativeLearning::new(
            &env_id,
            rule,
            BetaSchedule::Constant {
                initial: env_f("BETA", 1.0) as f32,
            },
        );
        ev.h.steps = env_f("HSTEPS", 300.0) as usize;
        ev.h.hidden = env_f("HIDDEN", 64.0) as usize;
        ev.credit_from_s = env_f("FROM", 4.0) as f32;
        ev.use_env_reward = std::env::var_os("ENVREWARD").is_some();
        if std::env::var("GAMMA").is_ok_and(|v| !v.is_empty()) {
            ev.credit_shape = crate::config::CreditShape::Gamma {
                shape: 2.0,
                scale: 0.28,
            };
        }
        if std::env::var_os("SABL").is_some() {
            ev.silence = SilenceModel::Sabl;
        }
        cfg.evaluative = Some(ev);
        let fps = env_f("FPS", 50.0) as f32;
        let run = FeedbackRunConfig {
            presses: env_f("PRESSES", 400.0) as usize,
            pairs: env_f("PAIRS", 0.0) as usize,
            watch_steps: (env_f("WATCH", 8.0) * fps as f64) as usize,
            display_fps: fps,
            refit_every_presses: env_f("REFIT", 20.0) as usize,
            refit_every_pairs: 10,
            eval_episodes: 20,
            presses_first: false,
            late_presses: LatePresses::parse(&std::env::var("LATE").unwrap_or("lost".into()))
                .expect("LATE: lost, spill or spill-cut"),
        };
        let teacher = EvaluativeTeacher {
            interval_s: env_f("INTERVAL", 1.0) as f32,
            max_delay_s: env_f("MAXD", 4.0) as f32,
            ..EvaluativeTeacher::default()
        };
        let out = simulate_feedback(cfg, &run, &Teacher::Oracle, &teacher, Some(&expert)).unwrap();
        eprintln!(
            "RESULT mean {:.1} presses {} pairs {} trainer_s {:.0} steps {} refits {} fit {:?} wall {:.1}s",
            out.evaluation.mean_return,
            out.presses,
            out.pairs,
            out.trainer_seconds,
            out.env_steps,
            out.h_refits,
            out.last_h_fit,
            out.wall_seconds
        );
    }
}
