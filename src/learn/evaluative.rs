//! Evaluative feedback (TAMER family): delayed credit of presses, the combination rules, SABL's silence, and the simulated evaluative teacher.

use super::hmodel::HSample;
use crate::config::Combination;
use crate::sim::{Action, ActionSpace};
use rand::Rng;
use std::collections::HashMap;

/// A press credits the steps shown between `from_s` and `to_s` seconds before it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CreditWindow {
    pub from_s: f32,
    pub to_s: f32,
    pub shape: CreditShape,
}

pub use crate::config::CreditShape;

impl Default for CreditWindow {
    /// Deep TAMER's window (Warnell et al. 2018): 4.0 s to 0.2 s before the press, uniform.
    fn default() -> Self {
        CreditWindow {
            from_s: 4.0,
            to_s: 0.2,
            shape: CreditShape::Uniform,
        }
    }
}

/// Density of Gamma(k, θ) at `x`.
fn gamma_pdf(x: f32, k: f32, theta: f32) -> f32 {
    if x <= 0.0 {
        return 0.0;
    }
    // Γ(k) by Lanczos would be overkill: the weights are normalised, so constants cancel.
    x.powf(k - 1.0) * (-x / theta).exp()
}

impl CreditWindow {
    /// Frames credited by a press while frame `frame` was on screen at `display_fps`, each
    /// with its weight (summing to 1). Uniform: frame `j` is credited when it came on
    /// screen between `from_s` and `to_s` before frame `frame` did, i.e.
    /// `frame − from_s·fps ≤ j ≤ frame − to_s·fps`, all alike. Gamma: see
    /// [`CreditWindow::gamma_credit`]. Empty when the press came too early in the clip for
    /// any frame to qualify.
    pub fn credit(&self, frame: usize, display_fps: f32) -> Vec<(usize, f32)> {
        if let CreditShape::Gamma { shape, scale } = self.shape {
            return self.gamma_credit(frame, display_fps, shape, scale);
        }
        const EPS: f32 = 1e-4;
        let f = frame as f32;
        let first = (f - self.from_s * display_fps - EPS).ceil().max(0.0);
        let last = (f - self.to_s * display_fps + EPS).floor();
        if last.is_nan() || last < first {
            return Vec::new();
        }
        let (first, last) = (first as usize, last as usize);
        let n = (last - first + 1) as f32;
        (first..=last).map(|j| (j, 1.0 / n)).collect()
    }

    /// Gamma credit: frame `j`'s weight is the probability that a judgement made while `j`
    /// was on screen, followed by a Gamma(`shape`, `scale`) reaction delay within the
    /// window, lands while `frame` is on screen (both instants uniform within their frames,
    /// integrated on an 8 × 8 grid). At real time this is the density at each frame's
    /// delay; played slowly, the frame on screen at the press gets its share too (with
    /// 1 s frames a delay of 0.2–1 s often ends in the frame it began in).
    fn gamma_credit(
        &self,
        frame: usize,
        display_fps: f32,
        shape: f32,
        scale: f32,
    ) -> Vec<(usize, f32)> {
        const GRID: usize = 8;
        let f = frame as f32;
        let first = (f - self.from_s * display_fps - 1.0).floor().max(0.0) as usize;
        let offsets: Vec<f32> = (0..GRID).map(|i| (i as f32 + 0.5) / GRID as f32).collect();
        let mut out: Vec<(usize, f32)> = (first..=frame)
            .filter_map(|j| {
                let mut w = 0.0;
                for a in &offsets {
                    let press = (f + a) / display_fps;
                    for b in &offsets {
                        let delay = press - (j as f32 + b) / display_fps;
                        if (self.to_s..=self.from_s).contains(&delay) {
                            w += gamma_pdf(delay, shape, scale);
                        }
                    }
                }
                (w > 0.0).then_some((j, w))
            })
            .collect();
        let total: f32 = out.iter().map(|(_, w)| w).sum();
        if total <= 0.0 || !total.is_finite() {
            return Vec::new();
        }
        out.iter_mut().for_each(|(_, w)| *w /= total);
        out
    }
}

/// A frame a press credits, and its share of the press's weight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CreditedFrame {
    /// True when the frame is the clip's that played to its end right before the pressed
    /// clip came on screen (the window reached back past the pressed clip's first frame).
    pub before: bool,
    /// The frame's index in its own clip.
    pub frame: usize,
    pub weight: f32,
}

impl CreditWindow {
    /// As [`CreditWindow::credit`], for a press on frame `frame` of a clip that came on
    /// screen right after `lead` frames of another played to their end (0: none): a window
    /// reaching back past the clip's first frame goes on into that clip's last frames, as
    /// the trainer saw them, and is not cut short. The one rule the worker credits by and
    /// the presses API reports to clients.
    pub fn credit_after(&self, lead: usize, frame: usize, display_fps: f32) -> Vec<CreditedFrame> {
        self.credit(frame + lead, display_fps)
            .into_iter()
            .map(|(shown, weight)| CreditedFrame {
                before: shown < lead,
                frame: if shown < lead { shown } else { shown - lead },
                weight,
            })
            .collect()
    }
}

/// One press as the learner sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct PressEvent {
    /// Tells presses apart (the stored row's id): Ĥ's samples credited from one press share it.
    pub id: u64,
    /// Global frame index of the watched clip on screen at the key event.
    pub frame: usize,
    /// The word's value divided by the vocabulary's scale (see [`value_scale`]).
    pub value: f32,
    pub display_fps: f32,
}

/// The unit of a vocabulary's values: its smallest nonzero |value| (good / bad → 1; the graded
/// words' Good +5 → 5, so Excellent is 2 and Goal 20 in Ĥ's units).
pub fn value_scale(values: impl IntoIterator<Item = f32>) -> f32 {
    values
        .into_iter()
        .map(f32::abs)
        .filter(|v| *v > 0.0)
        .fold(f32::INFINITY, f32::min)
        .clamp(1e-6, 1e6)
}

/// Largest |target| Ĥ regresses on, in units of [`value_scale`]: a Goal of +100 among ±5
/// words would otherwise dominate the squared error.
pub const MAX_TARGET: f32 = 10.0;

/// The (s, a) pairs credited by `presses` on a clip whose steps are `observations` /
/// `actions` (step `i` shown on frame `i / steps_per_frame`), as Ĥ training samples.
/// Returns the samples and how many presses credited nothing (too early in the clip).
pub fn credited_samples(
    observations: &[Vec<f32>],
    actions: &[Vec<f32>],
    steps_per_frame: usize,
    presses: &[PressEvent],
    window: CreditWindow,
) -> (Vec<HSample>, usize) {
    credited_samples_after(
        None,
        observations,
        actions,
        steps_per_frame,
        presses,
        window,
    )
}

/// The observations and actions of a clip's steps.
pub type ClipSteps<'a> = (&'a [Vec<f32>], &'a [Vec<f32>]);

/// As [`credited_samples`], for presses on a clip that came on screen right after the clip
/// `before` (same steps per frame) played to its end: a window reaching back past the
/// clip's first frame goes on into `before`'s last frames, as the trainer saw them, and is
/// not cut short.
pub fn credited_samples_after(
    before: Option<ClipSteps<'_>>,
    observations: &[Vec<f32>],
    actions: &[Vec<f32>],
    steps_per_frame: usize,
    presses: &[PressEvent],
    window: CreditWindow,
) -> (Vec<HSample>, usize) {
    let spf = steps_per_frame.max(1);
    let (lead_obs, lead_actions): ClipSteps<'_> = before.unwrap_or((&[], &[]));
    // Frames of `before` on screen ahead of this clip's frame 0: the window runs over both.
    let lead = lead_obs.len().min(lead_actions.len()).div_ceil(spf);
    let mut out = Vec::new();
    let mut dropped = 0;
    for p in presses {
        let before = out.len();
        for shown in window.credit_after(lead, p.frame, p.display_fps) {
            let (observations, actions) = if shown.before {
                (lead_obs, lead_actions)
            } else {
                (observations, actions)
            };
            let (frame, w) = (shown.frame, shown.weight);
            for step in frame * spf..(frame + 1) * spf {
                if let (Some(o), Some(a)) = (observations.get(step), actions.get(step)) {
                    out.push(HSample {
                        obs: o.clone(),
                        action: a.clone(),
                        target: p.value.clamp(-MAX_TARGET, MAX_TARGET),
                        weight: w / spf as f32,
                        press: Some(p.id),
                    });
                }
            }
        }
        if out.len() == before {
            dropped += 1;
        }
    }
    (out, dropped)
}

/// Which steps of a clip some press credited, per sign: `(positive, negative)`.
pub fn covered_steps(
    steps: usize,
    steps_per_frame: usize,
    presses: &[PressEvent],
    window: CreditWindow,
) -> (Vec<bool>, Vec<bool>) {
    let spf = steps_per_frame.max(1);
    let (mut pos, mut neg) = (vec![false; steps], vec![false; steps]);
    for p in presses {
        let marks = if p.value > 0.0 {
            &mut pos
        } else if p.value < 0.0 {
            &mut neg
        } else {
            continue;
        };
        for (frame, _) in window.credit(p.frame, p.display_fps) {
            let (lo, hi) = ((frame * spf).min(steps), ((frame + 1) * spf).min(steps));
            marks[lo..hi].iter_mut().for_each(|m| *m = true);
        }
    }
    (pos, neg)
}

/// SABL's feedback rates of one trainer (Loftin et al. 2015): μ⁺ = P(reward | right action),
/// μ⁻ = P(punish | wrong action), per step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FeedbackRates {
    pub mu_plus: f32,
    pub mu_minus: f32,
}

/// A trainer's running tallies behind [`FeedbackRates`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FeedbackTally {
    pub right: f32,
    pub wrong: f32,
    pub rewarded_right: f32,
    pub punished_wrong: f32,
}

impl FeedbackTally {
    /// Adds the steps of one watched clip: which the current Ĥ calls right (Ĥ > 0), and
    /// which a positive / negative press of this trainer credited.
    pub fn add(&mut self, right: &[bool], rewarded: &[bool], punished: &[bool]) {
        for ((r, p), m) in right.iter().zip(rewarded).zip(punished) {
            if *r {
                self.right += 1.0;
                if *p {
                    self.rewarded_right += 1.0;
                }
            } else {
                self.wrong += 1.0;
                if *m {
                    self.punished_wrong += 1.0;
                }
            }
        }
    }

    /// Beta(1, 1)-smoothed rates, so a trainer with little data starts at ½.
    pub fn rates(&self) -> FeedbackRates {
        FeedbackRates {
            mu_plus: (self.rewarded_right + 1.0) / (self.right + 2.0),
            mu_minus: (self.punished_wrong + 1.0) / (self.wrong + 2.0),
        }
    }
}

/// SABL's weak labels for the steps of a clip no press credited: each gets the trainer's
/// [`FeedbackRates::silence_label`] at `weight` (that of one credited step).
pub fn silence_samples(
    observations: &[Vec<f32>],
    actions: &[Vec<f32>],
    rewarded: &[bool],
    punished: &[bool],
    rates: FeedbackRates,
    weight: f32,
) -> Vec<HSample> {
    let label = rates.silence_label();
    if label == 0.0 {
        return Vec::new();
    }
    observations
        .iter()
        .zip(actions)
        .zip(rewarded.iter().zip(punished))
        .filter(|(_, (p, m))| !**p && !**m)
        .map(|((o, a), _)| HSample {
            obs: o.clone(),
            action: a.clone(),
            target: label,
            weight,
            press: None,
        })
        .collect()
}

impl FeedbackRates {
    /// "Infer neutral" from one clip's steps (see [`FeedbackTally::add`]).
    pub fn estimate(right: &[bool], rewarded: &[bool], punished: &[bool]) -> FeedbackRates {
        let mut tally = FeedbackTally::default();
        tally.add(right, rewarded, punished);
        tally.rates()
    }

    /// What silence says, as an expected ±1 label: with a prior of ½ on right,
    /// P(right | silent) = (1 − μ⁺) / ((1 − μ⁺) + (1 − μ⁻)), so
    /// E[label | silent] = (μ⁻ − μ⁺) / (2 − μ⁺ − μ⁻). A trainer who never punishes (μ⁻ → 0)
    /// makes silence mean "bad"; one who rewards and punishes alike makes it mean nothing.
    pub fn silence_label(&self) -> f32 {
        let denom = 2.0 - self.mu_plus - self.mu_minus;
        if denom <= 1e-6 {
            return 0.0;
        }
        ((self.mu_minus - self.mu_plus) / denom).clamp(-1.0, 1.0)
    }
}

/// TAMER+RL reward shaping: R'(s, a) = R(s, a) + β·Ĥ(s, a).
pub fn shaped_reward(reward: f32, h: f32, beta: f32) -> f32 {
    reward + beta * h
}

/// TAMER+RL action biasing: the policy's logits plus β·Ĥ, used only to choose actions.
pub fn biased_logits(logits: &[f32], h: &[f32], beta: f32) -> Vec<f32> {
    logits.iter().zip(h).map(|(l, x)| l + beta * x).collect()
}

/// TAMER+RL Q augmentation's term in an actor-critic's advantage for action `taken`:
/// β·(Ĥ(s, taken) − the mean of Ĥ(s, ·)). The mean is a state baseline, so in expectation the
/// term's policy gradient is that of β·E_π[Ĥ(s, ·)], whatever the baseline.
pub fn augmented_advantage(h: &[f32], taken: usize, beta: f32) -> f32 {
    let mean = h.iter().sum::<f32>() / h.len().max(1) as f32;
    beta * (h.get(taken).copied().unwrap_or(mean) - mean)
}

/// TAMER+RL control sharing: the probability of taking argmaxₐ Ĥ instead of the agent's choice.
pub fn control_sharing_probability(beta: f32) -> f32 {
    beta.clamp(0.0, 1.0)
}

/// Policy shaping's P(a is optimal) from feedback: C^Δ / (C^Δ + (1 − C)^Δ), Δ = #right − #wrong.
pub fn feedback_optimality(delta: f32, consistency: f32) -> f32 {
    // Divided through by C^Δ for stability: 1 / (1 + ((1 − C) / C)^Δ).
    let ratio = ((1.0 - consistency) / consistency).powf(delta);
    1.0 / (1.0 + ratio)
}

/// Policy shaping's combination: P_q(a)·P_c(a) / Σ P_q·P_c.
pub fn shaped_policy(policy: &[f32], deltas: &[f32], consistency: f32) -> Vec<f32> {
    let product: Vec<f32> = policy
        .iter()
        .zip(deltas)
        .map(|(p, d)| p * feedback_optimality(*d, consistency))
        .collect();
    let total: f32 = product.iter().sum();
    if total <= 0.0 || !total.is_finite() {
        return policy.to_vec();
    }
    product.iter().map(|p| p / total).collect()
}

/// TAMER's own action choice: greedy on Ĥ at temperature 0, else softmax(Ĥ / T).
pub fn tamer_distribution(h: &[f32], temperature: f32) -> Vec<f32> {
    if temperature <= 0.0 {
        let best = argmax(h);
        return (0..h.len())
            .map(|i| if i == best { 1.0 } else { 0.0 })
            .collect();
    }
    // The largest taken off before dividing: Ĥ / T overflows to ±∞ for a tiny T (1e-45),
    // and ∞ − ∞ made every probability NaN, so the sampler always took the last action.
    let max = h.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    softmax(
        &h.iter()
            .map(|x| (x - max) / temperature)
            .collect::<Vec<_>>(),
    )
}

pub fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exp: Vec<f32> = logits.iter().map(|l| (l - max).exp()).collect();
    let z: f32 = exp.iter().sum();
    exp.iter().map(|e| e / z).collect()
}

/// Index of the largest value (the first of ties).
pub fn argmax(values: &[f32]) -> usize {
    values
        .iter()
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |b, (i, &v)| if v > b.1 { (i, v) } else { b },
        )
        .0
}

/// Samples an index from a distribution.
pub fn sample_index(probs: &[f32], rng: &mut impl Rng) -> usize {
    let u: f32 = rng.gen();
    let mut acc = 0.0;
    for (i, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len().saturating_sub(1)
}

/// Policy shaping's Δ(s, a) = #right − #wrong labels, over a grid on the standardised state
/// (Griffith et al. count per state; continuous states share a cell of `cell` std-devs).
/// Every step a press credits counts as one label of the press's sign.
#[derive(Clone, Debug, Default)]
pub struct FeedbackCounts {
    cell: f32,
    mean: Vec<f32>,
    std: Vec<f32>,
    deltas: HashMap<(Vec<i32>, usize), f32>,
}

impl FeedbackCounts {
    /// Counts from credited samples (discrete actions), on a grid of `cell` std-devs.
    pub fn from_samples(samples: &[HSample], cell: f32) -> FeedbackCounts {
        let mut counts = FeedbackCounts {
            cell: cell.max(1e-3),
            ..FeedbackCounts::default()
        };
        let Some(first) = samples.first() else {
            return counts;
        };
        let flat: Vec<f32> = samples.iter().flat_map(|s| s.obs.iter().copied()).collect();
        (counts.mean, counts.std) = super::nets::column_mean_std(&flat, first.obs.len());
        for s in samples {
            let sign = s.target.signum();
            if sign == 0.0 {
                continue;
            }
            let key = (
                counts.cell_of(&s.obs),
                s.action.first().copied().unwrap_or(0.0) as usize,
            );
            // Δ counts labels: a press credits many steps, each with its share of the
            // press's weight, so one press adds ±1 in all, not ±1 a credited step.
            *counts.deltas.entry(key).or_insert(0.0) += sign * s.weight;
        }
        counts
    }

    fn cell_of(&self, obs: &[f32]) -> Vec<i32> {
        obs.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(x, (m, s))| ((x - m) / s / self.cell).floor() as i32)
            .collect()
    }

    /// Δ(s, a) for each of `actions` actions in `obs`.
    pub fn deltas(&self, obs: &[f32], actions: usize) -> Vec<f32> {
        if self.deltas.is_empty() {
            return vec![0.0; actions];
        }
        let cell = self.cell_of(obs);
        (0..actions)
            .map(|a| self.deltas.get(&(cell.clone(), a)).copied().unwrap_or(0.0))
            .collect()
    }
}

/// The action distribution a combination rule acts with in one state (discrete actions).
/// `policy_logits`: the RL agent's; `h`: Ĥ of each action; `deltas`: policy shaping's counts.
pub fn combined_distribution(
    rule: Combination,
    beta: f32,
    policy_logits: &[f32],
    h: &[f32],
    deltas: &[f32],
) -> Vec<f32> {
    match rule {
        Combination::Tamer { temperature } => tamer_distribution(h, temperature),
        Combination::RewardShaping | Combination::QAugmentation => softmax(policy_logits),
        Combination::ActionBiasing => softmax(&biased_logits(policy_logits, h, beta)),
        Combination::ControlSharing => {
            let p = control_sharing_probability(beta);
            let best = argmax(h);
            softmax(policy_logits)
                .into_iter()
                .enumerate()
                .map(|(i, q)| (1.0 - p) * q + if i == best { p } else { 0.0 })
                .collect()
        }
        Combination::PolicyShaping { consistency } => {
            shaped_policy(&softmax(policy_logits), deltas, consistency)
        }
    }
}

/// A simulated evaluative teacher (REFERENCE §3): while a clip plays it judges the action on
/// screen every `interval_s` seconds against an expert, stays silent with probability
/// `silence`, errs with probability `error`, and presses after a human-like delay.
#[derive(Clone, Debug, PartialEq)]
pub struct EvaluativeTeacher {
    /// Seconds of playback between judgements (jittered ±50 %).
    pub interval_s: f32,
    pub silence: f32,
    pub error: f32,
    /// Reaction delay bounds, seconds.
    pub min_delay_s: f32,
    pub max_delay_s: f32,
    /// Press "bad" (not only "good"): a trainer who never punishes has this false.
    pub punishes: bool,
}

impl Default for EvaluativeTeacher {
    fn default() -> Self {
        EvaluativeTeacher {
            interval_s: 1.0,
            silence: 0.1,
            error: 0.05,
            min_delay_s: 0.2,
            max_delay_s: 4.0,
            punishes: true,
        }
    }
}

/// A press of the simulated teacher.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimulatedPress {
    pub frame: usize,
    /// +1 good, −1 bad.
    pub value: f32,
}

impl EvaluativeTeacher {
    /// A reaction delay in `[min_delay_s, max_delay_s]`: Gamma(2, 0.28 s), the fit of human
    /// reaction delays behind classic TAMER's credit (Knox & Stone 2009; mode 0.28 s, a long
    /// right tail), redrawn outside the bounds.
    pub fn delay(&self, rng: &mut impl Rng) -> f32 {
        for _ in 0..64 {
            // Gamma(2, θ) is the sum of two exponentials.
            let g: f32 =
                -0.28 * (rng.gen::<f32>().max(1e-9).ln() + rng.gen::<f32>().max(1e-9).ln());
            if (self.min_delay_s..=self.max_delay_s).contains(&g) {
                return g;
            }
        }
        self.min_delay_s
    }

    /// Watches a clip of `frames` frames at `display_fps`; `agrees(frame)` says whether the
    /// action on screen at that frame is the expert's. Presses later than the clip's end are
    /// lost (see [`EvaluativeTeacher::watch_on`] to keep them).
    pub fn watch(
        &self,
        frames: usize,
        display_fps: f32,
        agrees: impl FnMut(usize) -> bool,
        rng: &mut impl Rng,
    ) -> Vec<SimulatedPress> {
        let mut presses = self.watch_on(frames, display_fps, agrees, rng);
        presses.retain(|p| p.frame < frames);
        presses
    }

    /// Watches the next clip of a continuous watch: first the presses `carried` holds from
    /// the clip before that land within this one (marked `true`), then this clip's own, by
    /// frame. This clip's presses after its end go into `carried` for the next clip when
    /// `spill`, else they are lost.
    pub fn watch_next(
        &self,
        frames: usize,
        display_fps: f32,
        agrees: impl FnMut(usize) -> bool,
        carried: &mut Vec<SimulatedPress>,
        spill: bool,
        rng: &mut impl Rng,
    ) -> Vec<(SimulatedPress, bool)> {
        let judged = self.watch_on(frames, display_fps, agrees, rng);
        let mut presses: Vec<(SimulatedPress, bool)> = std::mem::take(carried)
            .into_iter()
            .filter(|p| p.frame < frames)
            .map(|p| (p, true))
            .collect();
        for p in judged {
            if p.frame < frames {
                presses.push((p, false));
            } else if spill {
                carried.push(SimulatedPress {
                    frame: p.frame - frames,
                    ..p
                });
            }
        }
        presses.sort_by_key(|(p, _)| p.frame);
        presses
    }

    /// As [`EvaluativeTeacher::watch`], keeping the presses that come after the clip's end
    /// (frame `frames` or more): a person's, reacting to its last frames, land on the next
    /// clip when it follows without a gap.
    pub fn watch_on(
        &self,
        frames: usize,
        display_fps: f32,
        mut agrees: impl FnMut(usize) -> bool,
        rng: &mut impl Rng,
    ) -> Vec<SimulatedPress> {
        let mut presses = Vec::new();
        let duration = frames as f32 / display_fps;
        let mut t = self.interval_s * rng.gen_range(0.5..1.5);
        while t < duration {
            let frame = (t * display_fps) as usize;
            let mut good = agrees(frame);
            if rng.gen::<f32>() < self.error {
                good = !good;
            }
            let silent = rng.gen::<f32>() < self.silence || (!good && !self.punishes);
            if !silent {
                let at = ((t + self.delay(rng)) * display_fps) as usize;
                presses.push(SimulatedPress {
                    frame: at,
                    value: if good { 1.0 } else { -1.0 },
                });
            }
            t += self.interval_s * rng.gen_range(0.5..1.5);
        }
        presses.sort_by_key(|p| p.frame);
        presses
    }
}

/// Whether `action` is what `expert` would do: the same index for discrete actions; within
/// a quarter of the box's width (mean over dimensions) for continuous ones.
pub fn agrees_with(space: &ActionSpace, action: &[f32], expert: &Action) -> bool {
    match (space, expert) {
        (ActionSpace::Discrete(_), Action::Discrete(e)) => {
            action.first().map(|a| *a as usize) == Some(*e)
        }
        (ActionSpace::Continuous { low, high }, Action::Continuous(e)) => {
            let n = low.len().max(1) as f32;
            let gap: f32 = action
                .iter()
                .zip(e)
                .zip(low.iter().zip(high))
                .map(|((a, b), (lo, hi))| (a - b).abs() / (hi - lo).max(1e-6))
                .sum::<f32>()
                / n;
            gap < 0.25
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn a_press_credits_the_frames_shown_4_to_0_2_s_before_it_uniformly() {
        let w = CreditWindow::default();
        // 10 fps, press on frame 50 (t = 5.0 s): frames on screen from 1.0 s to 4.8 s,
        // i.e. frames 10..=48, 39 of them at 1/39 each.
        let c = w.credit(50, 10.0);
        assert_eq!(c.first().map(|x| x.0), Some(10));
        assert_eq!(c.last().map(|x| x.0), Some(48));
        assert_eq!(c.len(), 39);
        assert!(c.iter().all(|(_, wt)| (wt - 1.0 / 39.0).abs() < 1e-7));
        // Early in the clip the window is cut at frame 0; frame 1 at 10 fps credits nothing
        // (0.2 s before it is before the clip started).
        let early = w.credit(12, 10.0);
        assert_eq!(
            early.iter().map(|x| x.0).collect::<Vec<_>>(),
            (0..=10).collect::<Vec<_>>()
        );
        assert!(w.credit(1, 10.0).is_empty());
        // Slowed to half speed (5 frames/s on screen) the same 3.8 s spans half the frames.
        let slow = w.credit(50, 5.0);
        assert_eq!(
            (slow[0].0, slow.last().unwrap().0, slow.len()),
            (30, 49, 20)
        );
        // A configured window of 1.0-0.5 s at 50 fps: frames 50 − 50 = 0 to 50 − 25 = 25.
        let narrow = CreditWindow {
            from_s: 1.0,
            to_s: 0.5,
            shape: CreditShape::Uniform,
        };
        let n = narrow.credit(50, 50.0);
        assert_eq!((n[0].0, n.last().unwrap().0, n.len()), (0, 25, 26));
    }

    #[test]
    fn credit_after_another_clip_reaches_into_its_last_frames() {
        // 1 frame/s, 4.0-0.2 s: frame 1 after a 5-frame clip is frame 6 of the 6 seen in a
        // row, crediting 2-5 of them: the clip before's frames 2, 3 and 4, and its own 0.
        let credit = CreditWindow::default().credit_after(5, 1, 1.0);
        let got: Vec<(bool, usize)> = credit.iter().map(|c| (c.before, c.frame)).collect();
        assert_eq!(got, [(true, 2), (true, 3), (true, 4), (false, 0)]);
        assert!(credit.iter().all(|c| (c.weight - 0.25).abs() < 1e-6));
        // With nothing before it, the same press credits its own frame 0 alone.
        let alone = CreditWindow::default().credit_after(0, 1, 1.0);
        assert_eq!(
            alone,
            [CreditedFrame {
                before: false,
                frame: 0,
                weight: 1.0
            }]
        );
    }

    #[test]
    fn gamma_credit_is_where_a_judgement_before_the_press_began_on_screen() {
        let w = CreditWindow {
            shape: CreditShape::Gamma {
                shape: 2.0,
                scale: 0.28,
            },
            ..CreditWindow::default()
        };
        // Real time (50 fps): the weight peaks at the mode, 0.28 s (14 frames) before the
        // press, and nothing is credited much inside the 0.2 s (10 frames) before it.
        let fast = w.credit(300, 50.0);
        let total: f32 = fast.iter().map(|(_, x)| x).sum();
        assert!((total - 1.0).abs() < 1e-4, "{total}");
        let peak = fast
            .iter()
            .fold((0, 0.0), |b, &(j, x)| if x > b.1 { (j, x) } else { b });
        assert!((300 - 15..=300 - 13).contains(&peak.0), "{fast:?}");
        assert!(fast
            .iter()
            .all(|&(j, _)| (300 - 201..=300 - 9).contains(&j)));
        // 1 frame/s: a delay of 0.2-1 s often ends in the frame it began in, so the frame
        // on screen at the press shares the credit with the one before it.
        let slow = w.credit(5, 1.0);
        let of = |j: usize| slow.iter().find(|x| x.0 == j).map_or(0.0, |x| x.1);
        assert!(of(5) > 0.3 && of(4) > 0.3, "{slow:?}");
        assert!(of(5) + of(4) > 0.9, "{slow:?}");
        assert!(w.credit(0, 50.0).is_empty());
    }

    #[test]
    fn credited_samples_carry_the_press_value_split_over_the_steps_of_each_frame() {
        // 6 steps, 2 steps per frame (frames 0-2), at 1 frame/s; a press at frame 2 with a
        // window of 2.0-1.0 s credits frames 0 and 1 (½ each), i.e. steps 0-3 at ¼ each.
        let obs: Vec<Vec<f32>> = (0..6).map(|i| vec![i as f32]).collect();
        let act: Vec<Vec<f32>> = (0..6).map(|i| vec![(i % 2) as f32]).collect();
        let window = CreditWindow {
            from_s: 2.0,
            to_s: 1.0,
            shape: CreditShape::Uniform,
        };
        let presses = [
            PressEvent {
                id: 1,
                frame: 2,
                value: -1.0,
                display_fps: 1.0,
            },
            PressEvent {
                id: 2,
                frame: 0,
                value: 1.0,
                display_fps: 1.0,
            },
        ];
        let (samples, dropped) = credited_samples(&obs, &act, 2, &presses, window);
        assert_eq!(dropped, 1, "the press on frame 0 has nothing before it");
        let steps: Vec<f32> = samples.iter().map(|s| s.obs[0]).collect();
        assert_eq!(steps, vec![0.0, 1.0, 2.0, 3.0]);
        assert!(samples
            .iter()
            .all(|s| s.target == -1.0 && (s.weight - 0.25).abs() < 1e-7));
        assert_eq!(samples[1].action, vec![1.0]);
        let (pos, neg) = covered_steps(6, 2, &presses, window);
        assert_eq!(neg, vec![true, true, true, true, false, false]);
        assert!(pos.iter().all(|p| !p));
        // Values beyond ±10 units (a Goal among ±5 words is +20) are clipped.
        let goal = [PressEvent {
            id: 3,
            frame: 2,
            value: 20.0,
            display_fps: 1.0,
        }];
        assert_eq!(
            credited_samples(&obs, &act, 2, &goal, window).0[0].target,
            10.0
        );
        assert_eq!(value_scale([10.0, 5.0, -5.0, -10.0, 100.0]), 5.0);
        assert_eq!(value_scale([1.0, -1.0]), 1.0);
    }

    #[test]
    fn a_press_early_in_a_clip_credits_the_end_of_the_clip_shown_before_it() {
        // At 10 fps, a press on frame 5 (0.5 s into the clip) with the 4.0-0.2 s window
        // credits what was on screen 3.5 s before the clip began to 0.3 s into it.
        let window = CreditWindow::default();
        let press = [PressEvent {
            id: 1,
            frame: 5,
            value: 1.0,
            display_fps: 10.0,
        }];
        // The clip before: 50 steps, 2 per frame (25 frames, 2.5 s); this one: 20 steps.
        let before_obs: Vec<Vec<f32>> = (0..50).map(|i| vec![-(i as f32) - 1.0]).collect();
        let before_act: Vec<Vec<f32>> = (0..50).map(|_| vec![0.0]).collect();
        let obs: Vec<Vec<f32>> = (0..20).map(|i| vec![i as f32]).collect();
        let act: Vec<Vec<f32>> = (0..20).map(|_| vec![1.0]).collect();
        let (alone, _) = credited_samples(&obs, &act, 2, &press, window);
        // Alone, the window is cut at frame 0: frames 0-3, steps 0-7, at 1/8 each.
        assert_eq!(alone.len(), 8);
        assert!(alone.iter().all(|s| (s.weight - 1.0 / 8.0).abs() < 1e-7));
        let (after, dropped) = credited_samples_after(
            Some((&before_obs, &before_act)),
            &obs,
            &act,
            2,
            &press,
            window,
        );
        assert_eq!(dropped, 0);
        // After the 25 frames before it, the press is at frame 30 of the two: frames 0-28
        // (29 frames) — all 25 of the clip before and frames 0-3 of this one — at 1/29 a
        // frame, 1/58 a step.
        assert_eq!(after.len(), 58);
        assert!(after.iter().all(|s| (s.weight - 1.0 / 58.0).abs() < 1e-7));
        let from_before = after.iter().filter(|s| s.obs[0] < 0.0).count();
        assert_eq!(from_before, 50);
        assert_eq!(
            after[0].obs,
            vec![-1.0],
            "the clip before, from its first step"
        );
        assert_eq!(after[49].obs, vec![-50.0]);
        assert_eq!(after[50].obs, vec![0.0], "then this clip's");
        assert_eq!(after[57].obs, vec![7.0]);
        assert_eq!(after[0].action, vec![0.0]);
        // A press on frame 1 credits nothing alone, and the clip before's last frame after it.
        let first = [PressEvent {
            frame: 1,
            ..press[0]
        }];
        assert_eq!(credited_samples(&obs, &act, 2, &first, window).1, 1);
        let (tail, _) = credited_samples_after(
            Some((&before_obs, &before_act)),
            &obs,
            &act,
            2,
            &first,
            window,
        );
        let frames: Vec<f32> = tail.iter().map(|s| s.obs[0]).collect();
        // Window of frames 26 − 40 → 0 to 26 − 2 = 24: every frame of the clip before.
        assert_eq!(frames.len(), 50);
        assert_eq!(frames.last(), Some(&-50.0));
    }

    #[test]
    fn each_combination_rule_matches_a_hand_computation() {
        let logits = [0.0f32, (2.0f32).ln()]; // policy 1/3, 2/3
        let h = [1.0f32, -1.0];
        // Reward shaping: 0.5 + 2·(−1) = −1.5.
        assert_eq!(shaped_reward(0.5, -1.0, 2.0), -1.5);
        // Action biasing with β = ln 2: logits (ln 2, 0) → (2/3, 1/3).
        let p = combined_distribution(Combination::ActionBiasing, (2.0f32).ln(), &logits, &h, &[]);
        assert!(
            (p[0] - 2.0 / 3.0).abs() < 1e-6 && (p[1] - 1.0 / 3.0).abs() < 1e-6,
            "{p:?}"
        );
        // Control sharing with β = 0.25: argmax Ĥ = 0 with 0.25, else the policy:
        // P(0) = 0.25 + 0.75/3 = 0.5.
        let p = combined_distribution(Combination::ControlSharing, 0.25, &logits, &h, &[]);
        assert!(
            (p[0] - 0.5).abs() < 1e-6 && (p[1] - 0.5).abs() < 1e-6,
            "{p:?}"
        );
        // β ≥ 1 always takes argmax Ĥ.
        assert_eq!(control_sharing_probability(3.0), 1.0);
        // Policy shaping, C = 0.8, Δ = (2, −1): P_c = 0.64/0.68 = 0.941176 and
        // 0.2⁻¹/(0.8⁻¹ + 0.2⁻¹) = 5/6.25 = 0.2; product with (1/3, 2/3) → 0.313725 : 0.133333,
        // normalised 0.701754 / 0.298246.
        let pc = feedback_optimality(2.0, 0.8);
        assert!((pc - 0.941_176).abs() < 1e-5, "{pc}");
        assert!((feedback_optimality(-1.0, 0.8) - 0.2).abs() < 1e-6);
        assert_eq!(feedback_optimality(0.0, 0.8), 0.5);
        let p = combined_distribution(
            Combination::PolicyShaping { consistency: 0.8 },
            1.0,
            &logits,
            &h,
            &[2.0, -1.0],
        );
        assert!(
            (p[0] - 0.701_754).abs() < 1e-5 && (p[1] - 0.298_246).abs() < 1e-5,
            "{p:?}"
        );
        // TAMER: greedy on Ĥ, or softmax(Ĥ / T): T = 1 → σ(2) = 0.880797.
        assert_eq!(
            combined_distribution(
                Combination::Tamer { temperature: 0.0 },
                1.0,
                &logits,
                &h,
                &[]
            ),
            vec![1.0, 0.0]
        );
        let p = combined_distribution(
            Combination::Tamer { temperature: 1.0 },
            1.0,
            &logits,
            &h,
            &[],
        );
        assert!((p[0] - 0.880_797).abs() < 1e-5, "{p:?}");
        // A temperature so small that Ĥ / T overflows is greedy, not NaN (which the
        // sampler read as the last action).
        for tiny in [1e-45, 1e-30] {
            let p = tamer_distribution(&[1.0, -0.5, 0.5], tiny);
            assert_eq!(p, vec![1.0, 0.0, 0.0], "T = {tiny}");
        }
        // Reward shaping acts with the policy itself.
        let p = combined_distribution(Combination::RewardShaping, 5.0, &logits, &h, &[]);
        assert!((p[1] - 2.0 / 3.0).abs() < 1e-6);
        // Q augmentation acts with the policy too, and adds β·(Ĥ(s, a) − mean Ĥ(s, ·)) to the
        // advantage: β = 2, Ĥ = (1, −0.5, 0.5), mean 1/3 → 4/3 for action 0, −5/3 for action 1.
        let p = combined_distribution(Combination::QAugmentation, 5.0, &logits, &h, &[]);
        assert!((p[1] - 2.0 / 3.0).abs() < 1e-6);
        let h3 = [1.0f32, -0.5, 0.5];
        assert!((augmented_advantage(&h3, 0, 2.0) - 4.0 / 3.0).abs() < 1e-6);
        assert!((augmented_advantage(&h3, 1, 2.0) + 5.0 / 3.0).abs() < 1e-6);
        assert_eq!(augmented_advantage(&h, 0, 0.0), 0.0);
    }

    #[test]
    fn sabl_silence_means_bad_for_a_trainer_who_never_punishes() {
        // Ĥ calls steps 0-5 right, 6-9 wrong. The trainer rewarded 4 of the 6 right steps and
        // punished none of the wrong ones: μ⁺ = (4+1)/(6+2) = 0.625, μ⁻ = (0+1)/(4+2) = 1/6.
        let right = [
            true, true, true, true, true, true, false, false, false, false,
        ];
        let rewarded = [
            true, true, true, true, false, false, false, false, false, false,
        ];
        let punished = [false; 10];
        let r = FeedbackRates::estimate(&right, &rewarded, &punished);
        assert!((r.mu_plus - 0.625).abs() < 1e-6 && (r.mu_minus - 1.0 / 6.0).abs() < 1e-6);
        // (1/6 − 0.625) / (2 − 0.625 − 1/6) = −0.458333 / 1.208333 = −0.379310.
        assert!(
            (r.silence_label() + 0.379_310).abs() < 1e-5,
            "{}",
            r.silence_label()
        );
        // A trainer as quick to punish as to reward: silence carries nothing.
        let even = FeedbackRates {
            mu_plus: 0.3,
            mu_minus: 0.3,
        };
        assert_eq!(even.silence_label(), 0.0);
        // Silent steps (6-9 here, and 4-5) get that label at the given weight; no silence
        // samples when silence says nothing.
        let obs: Vec<Vec<f32>> = (0..10).map(|i| vec![i as f32]).collect();
        let act = vec![vec![0.0]; 10];
        let quiet = silence_samples(&obs, &act, &rewarded, &punished, r, 0.1);
        assert_eq!(
            quiet.iter().map(|s| s.obs[0] as usize).collect::<Vec<_>>(),
            vec![4, 5, 6, 7, 8, 9]
        );
        assert!(quiet
            .iter()
            .all(|s| s.target == r.silence_label() && s.weight == 0.1));
        assert!(silence_samples(&obs, &act, &rewarded, &punished, even, 0.1).is_empty());
    }

    #[test]
    fn feedback_counts_are_per_state_cell_and_action() {
        let s = |x: f32, a: f32, t: f32, weight: f32| HSample {
            obs: vec![x],
            action: vec![a],
            target: t,
            weight,
            press: Some(0),
        };
        // Standardised: mean 0, std 1 over {−1, −1, 1, 1}; cells of 1 std: −1 → cell −1, 1 → cell 1.
        // Δ counts labels: one "good" credited to two steps of one cell (half each) is one
        // label there, not two; a quarter of a press's credit is a quarter of a label.
        let samples = [
            s(-1.0, 0.0, 1.0, 0.5),
            s(-1.0, 0.0, 1.0, 0.5),
            s(1.0, 1.0, -1.0, 1.0),
            s(1.0, 0.0, 1.0, 0.25),
        ];
        let c = FeedbackCounts::from_samples(&samples, 1.0);
        assert_eq!(c.deltas(&[-1.0], 2), vec![1.0, 0.0]);
        assert_eq!(c.deltas(&[1.0], 2), vec![0.25, -1.0]);
        assert_eq!(c.deltas(&[0.2], 2), vec![0.0, 0.0]);
        assert_eq!(FeedbackCounts::default().deltas(&[0.0], 3), vec![0.0; 3]);
    }

    #[test]
    fn the_simulated_teacher_presses_late_errs_and_stays_silent_at_its_rates() {
        let teacher = EvaluativeTeacher {
            interval_s: 0.5,
            silence: 0.2,
            error: 0.1,
            ..EvaluativeTeacher::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let delays: Vec<f32> = (0..5000).map(|_| teacher.delay(&mut rng)).collect();
        assert!(delays.iter().all(|d| (0.2..=4.0).contains(d)));
        // Gamma(2, 0.28) within 0.2-4 s has mean ≈ 0.644 s.
        let mean = delays.iter().sum::<f32>() / delays.len() as f32;
        assert!((mean - 0.644).abs() < 0.03, "{mean}");
        // An agent always right: presses are +1 except the 10 % mistakes; ~80 % of the
        // judgements (every 0.5 s of 1000 s at 10 fps) are pressed, minus the last 4 s.
        let presses = teacher.watch(10_000, 10.0, |_| true, &mut rng);
        let n = presses.len() as f32;
        assert!((n / 2000.0 - 0.8).abs() < 0.04, "{n}");
        let wrong = presses.iter().filter(|p| p.value < 0.0).count() as f32 / n;
        assert!((wrong - 0.1).abs() < 0.02, "{wrong}");
        // A teacher who never punishes stays silent on wrong actions.
        let kind = EvaluativeTeacher {
            punishes: false,
            error: 0.0,
            ..teacher.clone()
        };
        assert!(kind.watch(1000, 10.0, |_| false, &mut rng).is_empty());
        // Watching on past a short clip's end keeps the late presses; `watch` drops just
        // those, from the same draws.
        let (mut a, mut b) = (
            rand_chacha::ChaCha8Rng::seed_from_u64(2),
            rand_chacha::ChaCha8Rng::seed_from_u64(2),
        );
        let (mut lost, mut late) = (0, 0);
        for _ in 0..200 {
            let on = teacher.watch_on(20, 10.0, |_| true, &mut a);
            let cut = teacher.watch(20, 10.0, |_| true, &mut b);
            let kept: Vec<_> = on.iter().copied().filter(|p| p.frame < 20).collect();
            assert_eq!(cut, kept);
            late += on.len() - kept.len();
            lost += on.iter().filter(|p| p.frame >= 20 + 40).count();
        }
        assert!(late > 50, "{late} presses after a 2 s clip's end");
        assert_eq!(lost, 0, "none more than 4 s after the end");
        assert!(agrees_with(
            &ActionSpace::Discrete(3),
            &[2.0],
            &Action::Discrete(2)
        ));
        let boxed = ActionSpace::Continuous {
            low: vec![-1.0],
            high: vec![1.0],
        };
        assert!(agrees_with(&boxed, &[0.3], &Action::Continuous(vec![0.6])));
        assert!(!agrees_with(
            &boxed,
            &[-0.3],
            &Action::Continuous(vec![0.6])
        ));
    }
}
