//! The reward ensemble of Christiano et al. (2017): Bradley–Terry over segment sums, bootstrap, adaptive L2.

use super::nets::{self, Activation, Mlp, HIDDEN_GAIN};
use super::segment::{Preference, Segment};
use crate::sim::ActionSpace;
use anyhow::{Context, Result};
#[cfg(test)]
use candle_core::Var;
use candle_core::{Device, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Gain of the predictors' output layer: small, so a fresh model predicts P̂ ≈ ½ instead of
/// saturating on 50-step sums (measured: gain 1 left the first fits stuck at losses above ln 2).
const REWARD_HEAD_GAIN: f64 = 0.01;

/// Segments scored in one forward pass: bounds the activations held at once (scoring every
/// labelled pair in one pass took hundreds of MB with a full label buffer).
const SEGMENTS_PER_PASS: usize = 256;
/// Steps scored in one forward pass of [`RewardEnsemble::member_raw`], for the same reason:
/// renormalising after a fit scores every step of a full label buffer (3,000 pairs of 50
/// steps: 300,000 rows), which in one pass held about 700 MB of activations.
const ROWS_PER_PASS: usize = 16_384;

/// Hyperparameters of the reward ensemble (REFERENCE §1).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct RewardConfig {
    /// Ensemble size (3 in the paper; 1 is the "no ensemble" ablation).
    pub members: usize,
    /// Width of each of the two hidden layers.
    pub hidden: usize,
    /// Negative slope of the leaky ReLUs.
    pub leaky_slope: f64,
    /// Probability the labeller answered uniformly at random (P = (1−ε)·P̂ + ε/2).
    pub label_noise: f32,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Pairs per gradient step.
    pub batch_pairs: usize,
    /// Passes over each member's bootstrap sample per fit (warm-started, so few are needed).
    pub epochs: usize,
    /// Lower bound on gradient steps per member per fit (small data sets need more epochs).
    pub min_steps: usize,
    /// Upper bound on gradient steps per member per fit: bounds the cost of a refit.
    pub max_steps: usize,
    /// Initial L2 coefficient (penalty `l2 · Σ‖W‖²` added to the mean pair loss).
    pub l2_init: f64,
    /// Adapt L2 after each fit to keep val/train loss within `[l2_ratio_low, l2_ratio_high]`.
    pub adapt_l2: bool,
    pub l2_ratio_low: f32,
    pub l2_ratio_high: f32,
    /// Fraction of preferences held out for validation (1/e in the paper).
    pub validation_fraction: f64,
    /// Only the most recent this many preferences are trained on.
    pub label_buffer: usize,
    /// Feed the action to the predictors (the paper's r̂(o, a)). When false the action
    /// columns are zeros, so r̂ depends on the observation only.
    pub use_actions: bool,
    /// Squash each member's per-step output with tanh (as B-Pref/PEBBLE's reward nets do):
    /// bounds r̂ on states far from the labelled ones. Without it, PPO on CartPole found
    /// states (cart at an end stop, pole spinning) where r̂ extrapolated to 6σ and its policy
    /// entropy collapsed within 15k steps. On by default: with 2 s feedback episodes and 100
    /// oracle labels, seeds 0-4 all reached 500 with it; without it seeds 0 and 1 stopped at
    /// 305 and 396.
    pub output_tanh: bool,
    /// Standardised inputs are clipped to ±this many standard deviations: r̂ on states beyond
    /// the labelled range is then that of the range's edge, not a linear extrapolation (PPO on
    /// CartPole otherwise found cart speeds of 6σ at the end stops where r̂ reached 4.5σ).
    pub input_clip: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            members: 3,
            hidden: 64,
            leaky_slope: 0.01,
            label_noise: 0.1,
            learning_rate: 1e-3,
            batch_pairs: 16,
            epochs: 8,
            min_steps: 60,
            max_steps: 150,
            l2_init: 1e-3,
            adapt_l2: true,
            l2_ratio_low: 1.1,
            l2_ratio_high: 1.5,
            validation_fraction: (-1.0f64).exp(),
            label_buffer: 3000,
            use_actions: true,
            output_tanh: true,
            input_clip: 3.0,
        }
    }
}

impl RewardConfig {
    /// These settings with `settings` (field names → JSON values) laid on, checked as
    /// [`RewardConfig::check`]; the message names an unknown setting or a wrong value.
    pub fn with_settings(
        &self,
        settings: &super::settings::Settings,
    ) -> Result<RewardConfig, String> {
        let cfg = super::settings::lay_settings(self, settings, "reward model")?;
        cfg.check()?;
        Ok(cfg)
    }

    /// Ranges the ensemble can fit with; the message names the setting.
    pub fn check(&self) -> Result<(), String> {
        use super::settings::{check_count, check_range};
        check_count("members", self.members, 1, 16)?;
        check_count("hidden", self.hidden, 1, 1024)?;
        check_range("leaky_slope", self.leaky_slope, 0.0, 1.0)?;
        check_range("label_noise", f64::from(self.label_noise), 0.0, 0.5)?;
        check_range("learning_rate", self.learning_rate, 1e-7, 1.0)?;
        check_count("batch_pairs", self.batch_pairs, 1, 4096)?;
        check_count("epochs", self.epochs, 1, 1000)?;
        check_count("max_steps", self.max_steps, 1, 100_000)?;
        check_count("min_steps", self.min_steps, 0, self.max_steps)?;
        check_range("l2_init", self.l2_init, 0.0, 100.0)?;
        check_range("l2_ratio_low", f64::from(self.l2_ratio_low), 0.0, 100.0)?;
        check_range(
            "l2_ratio_high",
            f64::from(self.l2_ratio_high),
            f64::from(self.l2_ratio_low),
            100.0,
        )?;
        // Some pairs must be held out, or adaptive L2 has no validation loss to compare.
        check_range("validation_fraction", self.validation_fraction, 0.05, 0.9)?;
        // The buffer holds each pair's steps in memory (3,000 pairs by default): 20,000 keep
        // a fit's working set within the server's memory budget.
        check_count("label_buffer", self.label_buffer, 1, 20_000)?;
        check_range("input_clip", f64::from(self.input_clip), 0.1, 1000.0)?;
        Ok(())
    }
}

/// What one fit measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FitReport {
    /// Mean cross-entropy (with the noise term, no penalty) on the training split, over members.
    pub train_loss: f32,
    /// The same on the validation split (NaN when it is empty).
    pub val_loss: f32,
    /// Fraction of non-equal validation pairs whose preferred side r̂ ranks higher (NaN if none).
    pub val_accuracy: f32,
    /// L2 coefficient to be used by the next fit.
    pub l2: f64,
    /// Preferences used (after the label-buffer cap).
    pub pairs: usize,
}

struct Member {
    varmap: VarMap,
    mlp: Mlp,
    opt: AdamW,
    /// Normalisation: r̂ᵢ = (raw − mean) / std.
    mean: f32,
    std: f32,
}

/// An ensemble of reward predictors r̂(o, a), each normalised; r̂ is their mean.
pub struct RewardEnsemble {
    obs_dim: usize,
    action_space: ActionSpace,
    cfg: RewardConfig,
    members: Vec<Member>,
    l2: f64,
    /// `[in_dim]` input standardisation, fixed at the first fit from its training states
    /// (observations such as angular velocities reach tens; unscaled they made the fits
    /// extrapolate wildly between hanging-pole states).
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    rng: ChaCha8Rng,
}

/// Bradley–Terry cross-entropy with a uniform-answer noise term, averaged over pairs.
///
/// `sum_left`, `sum_right`, `mu_left`: `[pairs]`; P̂ = σ(Σ_left − Σ_right), P = (1−ε)P̂ + ε/2,
/// loss = −(μ ln P + (1−μ) ln(1−P)).
pub fn bradley_terry_loss(
    sum_left: &Tensor,
    sum_right: &Tensor,
    mu_left: &Tensor,
    noise: f32,
) -> candle_core::Result<Tensor> {
    let diff = (sum_left - sum_right)?;
    let keep = 1.0 - noise as f64;
    let floor = noise as f64 / 2.0;
    let mut p_left = ((candle_nn::ops::sigmoid(&diff)? * keep)? + floor)?;
    let mut p_right = ((candle_nn::ops::sigmoid(&diff.neg()?)? * keep)? + floor)?;
    if floor < 1e-7 {
        // Without the noise term a difference past ~88 makes σ exactly 0, and 0 · ln 0 NaN.
        p_left = p_left.clamp(1e-7, 1.0)?;
        p_right = p_right.clamp(1e-7, 1.0)?;
    }
    let mu_right = (mu_left.ones_like()? - mu_left)?;
    let ll = ((mu_left * p_left.log()?)? + (mu_right * p_right.log()?)?)?;
    ll.mean_all()?.neg()
}

/// The same loss with a noise rate per pair (`noise`: `[pairs]`), for labels weighted by
/// their trainer's reliability: a trainer who answers at random (ε = 1) adds a constant,
/// so no gradient; a careful one (ε → 0) counts fully.
pub fn bradley_terry_loss_per_pair(
    sum_left: &Tensor,
    sum_right: &Tensor,
    mu_left: &Tensor,
    noise: &Tensor,
) -> candle_core::Result<Tensor> {
    let diff = (sum_left - sum_right)?;
    let keep = (noise.ones_like()? - noise)?;
    let floor = (noise * 0.5)?;
    let p_left = ((candle_nn::ops::sigmoid(&diff)? * &keep)? + &floor)?;
    let p_right = ((candle_nn::ops::sigmoid(&diff.neg()?)? * &keep)? + &floor)?;
    let mu_right = (mu_left.ones_like()? - mu_left)?;
    let ll = ((mu_left * p_left.log()?)? + (mu_right * p_right.log()?)?)?;
    ll.mean_all()?.neg()
}

/// A trainer's noise rate ε (chance of answering at random) from their gold record.
///
/// Under the noise model P = (1−ε)·σ + ε/2, someone who follows the true reward on clear-cut
/// gold pairs is right with probability 1 − ε/2, so ε = 2(1 − accuracy). The accuracy is
/// smoothed towards the default noise rate (`prior_noise`, worth 4 gold answers), so a
/// trainer with no or few gold answers keeps about the default.
pub fn noise_rate_from_gold(answered: i64, correct: i64, prior_noise: f32) -> f32 {
    const PRIOR_WEIGHT: f64 = 4.0;
    let prior_accuracy = 1.0 - prior_noise as f64 / 2.0;
    let accuracy = (correct.max(0) as f64 + PRIOR_WEIGHT * prior_accuracy)
        / (answered.max(0) as f64 + PRIOR_WEIGHT);
    (2.0 * (1.0 - accuracy)).clamp(0.02, 1.0) as f32
}

/// Appends one row of (observation ++ encoded action); zeros for the action unless `use_actions`.
fn encode_row(o: &[f32], a: &[f32], space: &ActionSpace, use_actions: bool, out: &mut Vec<f32>) {
    out.extend_from_slice(o);
    if use_actions {
        space.encode_stored(a, out);
    } else {
        out.extend(std::iter::repeat_n(0.0, space.encoded_dim()));
    }
}

/// Stable hash of a pair's identity, so a preference stays in the same split across refits.
fn pair_key(p: &Preference) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
    for x in [
        p.left.env_seed,
        p.left.start_step as u64,
        p.left.policy_version as u64,
        p.right.env_seed,
        p.right.start_step as u64,
        p.right.policy_version as u64,
    ] {
        h = splitmix64(h ^ x);
    }
    h
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A preference with both segments encoded once per fit.
struct EncodedPair {
    left: Vec<f32>,
    right: Vec<f32>,
    left_len: usize,
    right_len: usize,
    mu: f32,
    noise: f32,
}

impl RewardEnsemble {
    pub fn new(
        obs_dim: usize,
        action_space: &ActionSpace,
        cfg: RewardConfig,
        seed: u64,
    ) -> Result<Self> {
        super::pin_compute_threads();
        if cfg.members == 0 {
            anyhow::bail!("a reward ensemble needs at least one member");
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let in_dim = obs_dim + action_space.encoded_dim();
        let mut members = Vec::with_capacity(cfg.members);
        for i in 0..cfg.members {
            let varmap = VarMap::new();
            let mlp = Mlp::new(
                &varmap,
                &format!("r{i}"),
                &[in_dim, cfg.hidden, cfg.hidden, 1],
                Activation::LeakyRelu(cfg.leaky_slope),
                HIDDEN_GAIN,
                REWARD_HEAD_GAIN,
                &mut rng,
            )?;
            let opt = AdamW::new(
                nets::sorted_vars(&varmap)?,
                ParamsAdamW {
                    lr: cfg.learning_rate,
                    weight_decay: 0.0,
                    ..ParamsAdamW::default()
                },
            )?;
            members.push(Member {
                varmap,
                mlp,
                opt,
                mean: 0.0,
                std: 1.0,
            });
        }
        Ok(RewardEnsemble {
            obs_dim,
            action_space: action_space.clone(),
            l2: cfg.l2_init,
            cfg,
            members,
            input_mean: Vec::new(),
            input_std: Vec::new(),
            rng,
        })
    }

    pub fn config(&self) -> &RewardConfig {
        &self.cfg
    }

    /// Current L2 coefficient.
    pub fn l2(&self) -> f64 {
        self.l2
    }

    fn in_dim(&self) -> usize {
        self.obs_dim + self.action_space.encoded_dim()
    }

    /// Per-step raw output of one member, `[rows, 1]`.
    fn member_forward(&self, m: &Member, x: &Tensor) -> candle_core::Result<Tensor> {
        let out = m.mlp.forward(x)?;
        if self.cfg.output_tanh {
            out.tanh()
        } else {
            Ok(out)
        }
    }

    /// Rows of (observation ++ encoded action) of a segment, `[len, in_dim]` flattened.
    fn encode_segment(&self, seg: &Segment, out: &mut Vec<f32>) {
        for (o, a) in seg.observations.iter().zip(&seg.actions) {
            encode_row(o, a, &self.action_space, self.cfg.use_actions, out);
        }
    }

    /// Standardises rows of `[n, in_dim]` in place (identity before the first fit).
    fn standardise(&self, rows: &mut [f32]) {
        if self.input_mean.len() != self.in_dim() {
            return;
        }
        for row in rows.chunks_exact_mut(self.in_dim()) {
            for ((x, m), s) in row.iter_mut().zip(&self.input_mean).zip(&self.input_std) {
                *x = ((*x - m) / s).clamp(-self.cfg.input_clip, self.cfg.input_clip);
            }
        }
    }

    /// Fixes the input standardisation from `[n, in_dim]` rows.
    fn fit_input_scale(&mut self, rows: &[f32]) {
        (self.input_mean, self.input_std) = nets::column_mean_std(rows, self.in_dim());
    }

    /// Raw per-step outputs of one member, `[rows]`.
    fn member_raw(&self, m: &Member, rows: &[f32]) -> Result<Vec<f32>> {
        let in_dim = self.in_dim();
        let n = rows.len() / in_dim;
        let mut out = Vec::with_capacity(n);
        for chunk in rows[..n * in_dim].chunks(ROWS_PER_PASS * in_dim) {
            let steps = chunk.len() / in_dim;
            let mut chunk = chunk.to_vec();
            self.standardise(&mut chunk);
            let x = Tensor::from_vec(chunk, (steps, in_dim), &Device::Cpu)?;
            let raw = m.mlp.predict(&x)?;
            let raw = if self.cfg.output_tanh {
                raw.tanh()?
            } else {
                raw
            };
            out.extend(raw.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Per-pair segment sums `[pairs, 2]` of one member (with autograd).
    fn batch_sums(&self, m: &Member, batch: &[&EncodedPair]) -> candle_core::Result<Tensor> {
        let in_dim = self.in_dim();
        let max_len = batch
            .iter()
            .map(|p| p.left_len.max(p.right_len))
            .max()
            .unwrap_or(0)
            .max(1);
        let mut x = vec![0f32; batch.len() * 2 * max_len * in_dim]; // [pairs, 2, max_len, in_dim]
        let mut mask = vec![0f32; batch.len() * 2 * max_len]; // [pairs, 2, max_len]
        for (i, p) in batch.iter().enumerate() {
            for (side, (data, len)) in [(&p.left, p.left_len), (&p.right, p.right_len)]
                .into_iter()
                .enumerate()
            {
                let row = (i * 2 + side) * max_len;
                x[row * in_dim..(row + len) * in_dim].copy_from_slice(data);
                mask[row..row + len].iter_mut().for_each(|v| *v = 1.0);
            }
        }
        self.standardise(&mut x);
        let x = Tensor::from_vec(x, (batch.len() * 2 * max_len, in_dim), &Device::Cpu)?;
        let mask = Tensor::from_vec(mask, (batch.len(), 2, max_len), &Device::Cpu)?;
        let r = self
            .member_forward(m, &x)?
            .reshape((batch.len(), 2, max_len))?;
        (r * mask)?.sum(D::Minus1)
    }

    fn pair_loss(&self, m: &Member, batch: &[&EncodedPair]) -> candle_core::Result<Tensor> {
        let sums = self.batch_sums(m, batch)?;
        let mu: Vec<f32> = batch.iter().map(|p| p.mu).collect();
        let mu = Tensor::from_vec(mu, batch.len(), &Device::Cpu)?;
        let (left, right) = (
            sums.narrow(1, 0, 1)?.squeeze(1)?,
            sums.narrow(1, 1, 1)?.squeeze(1)?,
        );
        if batch.iter().all(|p| p.noise == self.cfg.label_noise) {
            return bradley_terry_loss(&left, &right, &mu, self.cfg.label_noise);
        }
        // ε = 1 would make P exactly ½ everywhere: fine for the loss, and log stays finite.
        let noise: Vec<f32> = batch.iter().map(|p| p.noise).collect();
        let noise = Tensor::from_vec(noise, batch.len(), &Device::Cpu)?;
        bradley_terry_loss_per_pair(&left, &right, &mu, &noise)
    }

    /// Mean loss of one member over `pairs`, in chunks, without gradients.
    fn eval_loss(&self, m: &Member, pairs: &[&EncodedPair]) -> Result<f32> {
        if pairs.is_empty() {
            return Ok(f32::NAN);
        }
        let mut total = 0.0;
        for chunk in pairs.chunks(self.cfg.batch_pairs.max(1) * 4) {
            total += self.pair_loss(m, chunk)?.detach().to_scalar::<f32>()? * chunk.len() as f32;
        }
        Ok(total / pairs.len() as f32)
    }

    /// Refits every member on its own bootstrap resample of the training split, warm-started
    /// from the current weights; then renormalises and adapts the L2 coefficient.
    pub fn fit(&mut self, prefs: &[Preference]) -> Result<FitReport> {
        let prefs = &prefs[prefs.len().saturating_sub(self.cfg.label_buffer)..];
        let encode = |p: &Preference| {
            let (mut left, mut right) = (Vec::new(), Vec::new());
            self.encode_segment(&p.left, &mut left);
            self.encode_segment(&p.right, &mut right);
            EncodedPair {
                left,
                right,
                left_len: p.left.len(),
                right_len: p.right.len(),
                mu: p.mu_left,
                noise: p.noise.unwrap_or(self.cfg.label_noise).clamp(0.0, 1.0),
            }
        };
        let threshold = (self.cfg.validation_fraction * u64::MAX as f64) as u64;
        let mut train: Vec<EncodedPair> = Vec::new();
        let mut val: Vec<EncodedPair> = Vec::new();
        let mut val_prefs: Vec<&Preference> = Vec::new();
        for p in prefs {
            // Keep at least one training pair so the first fits have data.
            if pair_key(p) < threshold && prefs.len() > 2 {
                val.push(encode(p));
                val_prefs.push(p);
            } else {
                train.push(encode(p));
            }
        }
        // The split may take every pair (labels of one task share its key): then this fit
        // trains on all and validates on none, rather than failing the experiment.
        if train.is_empty() {
            train = std::mem::take(&mut val);
            val_prefs.clear();
        }
        if train.is_empty() {
            anyhow::bail!("no preferences to fit the reward model on");
        }
        if self.input_mean.is_empty() {
            let mut rows = Vec::new();
            for p in &train {
                rows.extend_from_slice(&p.left);
                rows.extend_from_slice(&p.right);
            }
            self.fit_input_scale(&rows);
        }
        let val_refs: Vec<&EncodedPair> = val.iter().collect();
        let batch = self.cfg.batch_pairs.max(1);
        let steps = (self.cfg.epochs * train.len().div_ceil(batch)).clamp(
            self.cfg.min_steps,
            self.cfg.max_steps.max(self.cfg.min_steps),
        );
        let l2 = self.l2;
        let mut members = std::mem::take(&mut self.members);
        let result = (|| -> Result<(f32, f32)> {
            let (mut train_loss, mut val_loss) = (0.0, 0.0);
            for m in members.iter_mut() {
                let sample: Vec<usize> = (0..train.len())
                    .map(|_| self.rng.gen_range(0..train.len()))
                    .collect();
                let mut order = sample.clone();
                let mut cursor = order.len();
                for _ in 0..steps {
                    let mut mb: Vec<&EncodedPair> = Vec::with_capacity(batch);
                    while mb.len() < batch.min(sample.len()) {
                        if cursor == order.len() {
                            order.shuffle(&mut self.rng);
                            cursor = 0;
                        }
                        mb.push(&train[order[cursor]]);
                        cursor += 1;
                    }
                    let mut loss = self.pair_loss(m, &mb)?;
                    if l2 > 0.0 {
                        let mut penalty = Tensor::zeros((), candle_core::DType::F32, &Device::Cpu)?;
                        for w in m.mlp.weights()? {
                            penalty = (penalty + w.sqr()?.sum_all()?)?;
                        }
                        loss = (loss + (penalty * l2)?)?;
                    }
                    m.opt.backward_step(&loss)?;
                }
                // Training loss on what this member was trained on (its distinct in-bag pairs).
                let mut in_bag = sample.clone();
                in_bag.sort_unstable();
                in_bag.dedup();
                let in_bag: Vec<&EncodedPair> = in_bag.into_iter().map(|i| &train[i]).collect();
                train_loss += self.eval_loss(m, &in_bag)?;
                val_loss += self.eval_loss(m, &val_refs)?;
                // Normalise over the states of the training segments.
                let mut rows = Vec::new();
                for p in &train {
                    rows.extend_from_slice(&p.left);
                    rows.extend_from_slice(&p.right);
                }
                let raw = self.member_raw(m, &rows)?;
                let n = raw.len().max(1) as f32;
                let mean = raw.iter().sum::<f32>() / n;
                let var = raw.iter().map(|r| (r - mean).powi(2)).sum::<f32>() / n;
                m.mean = mean;
                m.std = var.sqrt().max(1e-6);
            }
            let k = members.len() as f32;
            Ok((train_loss / k, val_loss / k))
        })();
        self.members = members;
        let (train_loss, val_loss) = result?;
        if self.cfg.adapt_l2 && val_loss.is_finite() && train_loss > 0.0 {
            let ratio = val_loss / train_loss;
            if ratio > self.cfg.l2_ratio_high {
                self.l2 = (self.l2 * 2.0).min(1.0);
            } else if ratio < self.cfg.l2_ratio_low {
                self.l2 = (self.l2 / 2.0).max(1e-7);
            }
        }
        let val_pairs: Vec<(&Segment, &Segment, f32)> = val_prefs
            .iter()
            .filter(|p| p.mu_left != 0.5)
            .map(|p| (p.left.as_ref(), p.right.as_ref(), p.mu_left))
            .collect();
        let val_accuracy = if val_pairs.is_empty() {
            f32::NAN
        } else {
            let segs: Vec<&Segment> = val_pairs.iter().flat_map(|(l, r, _)| [*l, *r]).collect();
            let sums = self.segment_returns(&segs)?;
            let correct = val_pairs
                .iter()
                .enumerate()
                .filter(|(i, (_, _, mu))| (sums[2 * i] > sums[2 * i + 1]) == (*mu > 0.5))
                .count();
            correct as f32 / val_pairs.len() as f32
        };
        Ok(FitReport {
            train_loss,
            val_loss,
            val_accuracy,
            l2: self.l2,
            pairs: prefs.len(),
        })
    }

    /// r̂ for `n` steps: `observations` is `[n * obs_dim]`, `actions` `[n]` stored actions.
    pub fn predict_rows(&self, observations: &[f32], actions: &[Vec<f32>]) -> Result<Vec<f32>> {
        let n = actions.len();
        if observations.len() != n * self.obs_dim {
            anyhow::bail!(
                "{} observation values for {n} actions of obs_dim {}",
                observations.len(),
                self.obs_dim
            );
        }
        let mut rows = Vec::with_capacity(n * self.in_dim());
        for (o, a) in observations.chunks_exact(self.obs_dim.max(1)).zip(actions) {
            encode_row(o, a, &self.action_space, self.cfg.use_actions, &mut rows);
        }
        self.predict_encoded(&rows)
    }

    fn predict_encoded(&self, rows: &[f32]) -> Result<Vec<f32>> {
        let mut out = vec![0f32; rows.len() / self.in_dim()];
        let k = self.members.len() as f32;
        for m in &self.members {
            for (o, r) in out.iter_mut().zip(self.member_raw(m, rows)?) {
                *o += (r - m.mean) / m.std / k;
            }
        }
        Ok(out)
    }

    /// r̂ of each step of a segment.
    pub fn predict_segment(&self, seg: &Segment) -> Result<Vec<f32>> {
        let mut rows = Vec::new();
        self.encode_segment(seg, &mut rows);
        self.predict_encoded(&rows)
    }

    /// Σ r̂ (normalised ensemble mean) of each segment, in one batched pass.
    pub fn segment_returns(&self, segs: &[&Segment]) -> Result<Vec<f32>> {
        let per_member = self.member_segment_returns(segs)?;
        let k = self.members.len() as f32;
        Ok((0..segs.len())
            .map(|j| {
                per_member
                    .iter()
                    .zip(&self.members)
                    .map(|(sums, m)| (sums[j] - m.mean * segs[j].len() as f32) / m.std / k)
                    .sum()
            })
            .collect())
    }

    /// `[member][segment]`: raw (unnormalised) Σ r̂ᵢ of each segment, in batched passes of
    /// [`SEGMENTS_PER_PASS`] segments per member.
    pub fn member_segment_returns(&self, segs: &[&Segment]) -> Result<Vec<Vec<f32>>> {
        let mut out = vec![Vec::with_capacity(segs.len()); self.members.len()];
        let mut rows = Vec::new();
        for chunk in segs.chunks(SEGMENTS_PER_PASS) {
            rows.clear();
            for s in chunk {
                self.encode_segment(s, &mut rows);
            }
            for (m, sums) in self.members.iter().zip(out.iter_mut()) {
                let raw = self.member_raw(m, &rows)?;
                let mut at = 0;
                for s in chunk {
                    sums.push(raw[at..at + s.len()].iter().sum());
                    at += s.len();
                }
            }
        }
        Ok(out)
    }

    /// Variance across members of P̂[a ≻ b] (each member's own Bradley–Terry model).
    pub fn preference_variance(&self, a: &Segment, b: &Segment) -> Result<f32> {
        let sums = self.member_segment_returns(&[a, b])?;
        Ok(variance_of_preferences(sums.iter().map(|s| s[0] - s[1])))
    }

    /// Fraction of pairs where the sign of Σr̂ difference matches the true return difference
    /// (true ties excluded; NaN when every pair ties).
    pub fn accuracy_against_truth(&self, pairs: &[(&Segment, &Segment)]) -> Result<f32> {
        let segs: Vec<&Segment> = pairs.iter().flat_map(|(a, b)| [*a, *b]).collect();
        let sums = self.segment_returns(&segs)?;
        let (mut counted, mut correct) = (0usize, 0usize);
        for (i, (a, b)) in pairs.iter().enumerate() {
            let truth = a.true_return() - b.true_return();
            if truth == 0.0 {
                continue;
            }
            counted += 1;
            if (sums[2 * i] - sums[2 * i + 1] > 0.0) == (truth > 0.0) {
                correct += 1;
            }
        }
        Ok(if counted == 0 {
            f32::NAN
        } else {
            correct as f32 / counted as f32
        })
    }

    /// Weights of every member plus normalisation constants and the L2 coefficient, as safetensors.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut tensors = Vec::new();
        for (i, m) in self.members.iter().enumerate() {
            tensors.extend(nets::varmap_tensors(&m.varmap, &format!("member{i}."))?);
        }
        let means: Vec<f32> = self.members.iter().map(|m| m.mean).collect();
        let stds: Vec<f32> = self.members.iter().map(|m| m.std).collect();
        let k = self.members.len();
        tensors.push((
            "norm_mean".into(),
            Tensor::from_vec(means, k, &Device::Cpu)?,
        ));
        tensors.push(("norm_std".into(), Tensor::from_vec(stds, k, &Device::Cpu)?));
        let d = self.input_mean.len();
        tensors.push((
            "input_mean".into(),
            Tensor::from_vec(self.input_mean.clone(), d, &Device::Cpu)?,
        ));
        tensors.push((
            "input_std".into(),
            Tensor::from_vec(self.input_std.clone(), d, &Device::Cpu)?,
        ));
        tensors.push((
            "l2".into(),
            Tensor::from_vec(vec![self.l2 as f32], 1, &Device::Cpu)?,
        ));
        nets::tensors_to_bytes(&tensors)
    }

    /// Rebuilds an ensemble saved by [`RewardEnsemble::to_bytes`] (optimiser state starts fresh).
    pub fn from_bytes(
        obs_dim: usize,
        action_space: &ActionSpace,
        cfg: RewardConfig,
        bytes: &[u8],
    ) -> Result<Self> {
        let mut ensemble = RewardEnsemble::new(obs_dim, action_space, cfg, 0)?;
        let tensors = nets::tensors_from_bytes(bytes)?;
        for (i, m) in ensemble.members.iter().enumerate() {
            nets::load_varmap(&m.varmap, &format!("member{i}."), &tensors)?;
        }
        let means = tensors
            .get("norm_mean")
            .context("missing norm_mean")?
            .to_vec1::<f32>()?;
        let stds = tensors
            .get("norm_std")
            .context("missing norm_std")?
            .to_vec1::<f32>()?;
        if means.len() != ensemble.members.len() || stds.len() != ensemble.members.len() {
            anyhow::bail!(
                "saved ensemble has {} members, config wants {}",
                means.len(),
                ensemble.members.len()
            );
        }
        for (m, (mean, std)) in ensemble.members.iter_mut().zip(means.into_iter().zip(stds)) {
            m.mean = mean;
            m.std = std;
        }
        ensemble.input_mean = tensors
            .get("input_mean")
            .context("missing input_mean")?
            .to_vec1::<f32>()?;
        ensemble.input_std = tensors
            .get("input_std")
            .context("missing input_std")?
            .to_vec1::<f32>()?;
        let l2 = tensors.get("l2").context("missing l2")?.to_vec1::<f32>()?;
        ensemble.l2 = l2.first().copied().context("empty l2")? as f64;
        Ok(ensemble)
    }
}

/// Population variance of σ(dᵢ) over members' segment-sum differences dᵢ.
fn variance_of_preferences(diffs: impl Iterator<Item = f32>) -> f32 {
    let p: Vec<f32> = diffs.map(|d| 1.0 / (1.0 + (-d).exp())).collect();
    let n = p.len().max(1) as f32;
    let mean = p.iter().sum::<f32>() / n;
    p.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n
}

/// Variance of P̂ across members for pairs given by per-member segment sums `[member][segment]`.
pub fn pair_variance(member_sums: &[Vec<f32>], a: usize, b: usize) -> f32 {
    variance_of_preferences(member_sums.iter().map(|s| s[a] - s[b]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn reward_settings_lay_on_by_name_and_refuse_what_cannot_fit() {
        let base = RewardConfig::default();
        let one = |pair: &str| {
            base.with_settings(
                &crate::learn::settings::parse_settings(&[pair.to_string()]).unwrap(),
            )
        };
        let tuned = one("use_actions=false").unwrap();
        assert!(!tuned.use_actions);
        assert_eq!(tuned.members, base.members);
        assert!(one("members=0")
            .unwrap_err()
            .contains("members must be 1-16"));
        assert!(one("min_steps=1000").unwrap_err().contains("min_steps"));
        assert!(one("label_buffer=1000000")
            .unwrap_err()
            .contains("label_buffer must be 1-20000"));
        assert!(one("validation_fraction=0")
            .unwrap_err()
            .contains("validation_fraction"));
        assert!(one("use_action=false")
            .unwrap_err()
            .contains("unknown reward model setting"));
        assert!(one("label_noise=yes").unwrap_err().contains("wrong type"));
    }

    #[test]
    fn the_bradley_terry_loss_with_noise_matches_a_hand_computation() {
        let dev = Device::Cpu;
        // Pair 1: sums 2 vs 1, left preferred. P̂ = σ(1) = 0.731059; P = 0.9·P̂ + 0.05 = 0.707953.
        // Pair 2: sums 0 vs 0, equal. P = 0.5 both ways; loss = ln 2 = 0.693147.
        let left = Tensor::new(&[2.0f32, 0.0], &dev).unwrap();
        let right = Tensor::new(&[1.0f32, 0.0], &dev).unwrap();
        let mu = Tensor::new(&[1.0f32, 0.5], &dev).unwrap();
        let loss = bradley_terry_loss(&left, &right, &mu, 0.1)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let want = (-(0.707_953f32).ln() + std::f32::consts::LN_2) / 2.0;
        assert!((loss - want).abs() < 1e-5, "{loss} vs {want}");
        // Without noise, pair 1 alone: −ln σ(1) = 0.313262.
        let one = bradley_terry_loss(
            &left.narrow(0, 0, 1).unwrap(),
            &right.narrow(0, 0, 1).unwrap(),
            &mu.narrow(0, 0, 1).unwrap(),
            0.0,
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        assert!((one - 0.313_262).abs() < 1e-5, "{one}");
        // Without noise, a difference of 100 agreeing with the label costs nothing, not NaN.
        let far = |l: f32, mu: f32| {
            bradley_terry_loss(
                &Tensor::new(&[l], &dev).unwrap(),
                &Tensor::new(&[0.0f32], &dev).unwrap(),
                &Tensor::new(&[mu], &dev).unwrap(),
                0.0,
            )
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
        };
        assert!(far(100.0, 1.0).abs() < 1e-5, "{}", far(100.0, 1.0));
        assert!(far(100.0, 0.0).is_finite(), "{}", far(100.0, 0.0));
    }

    fn segment(
        seed: u64,
        obs: impl Fn(usize) -> Vec<f32>,
        reward: impl Fn(&[f32]) -> f32,
    ) -> Segment {
        let observations: Vec<Vec<f32>> = (0..10).map(obs).collect();
        Segment {
            env_seed: seed,
            start_step: 0,
            policy_version: 0,
            true_rewards: observations.iter().map(|o| reward(o)).collect(),
            actions: vec![vec![0.0]; 10],
            render_states: vec![vec![]; 10],
            observations,
        }
    }

    #[test]
    fn three_labels_of_one_pair_the_validation_split_would_take_are_fitted_not_refused() {
        // Labels of one task share its key: find a pair whose key the 1/e split takes, so
        // all three of its labels would go to validation and none to training.
        let cfg = RewardConfig::default();
        let threshold = (cfg.validation_fraction * u64::MAX as f64) as u64;
        let reward = |o: &[f32]| o[0];
        let pref = (0..1000)
            .map(|k| Preference {
                left: Arc::new(segment(k, |t| vec![t as f32 * 0.1], reward)),
                right: Arc::new(segment(k + 1000, |t| vec![-(t as f32) * 0.1], reward)),
                mu_left: 1.0,
                noise: None,
            })
            .find(|p| pair_key(p) < threshold)
            .expect("some key falls in the split");
        let space = ActionSpace::Discrete(2);
        let mut ensemble = RewardEnsemble::new(1, &space, cfg, 0).unwrap();
        let report = ensemble
            .fit(&[pref.clone(), pref.clone(), pref])
            .expect("fits on all three rather than none");
        assert_eq!(report.pairs, 3);
        assert!(report.val_accuracy.is_nan(), "nothing left to validate on");
    }

    #[test]
    fn the_ensemble_learns_which_half_of_the_line_is_good_and_round_trips() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let reward = |o: &[f32]| if o[0] > 0.0 { 1.0 } else { 0.0 };
        let segs: Vec<Arc<Segment>> = (0..60)
            .map(|i| {
                let c: f32 = rng.gen_range(-1.0..1.0);
                Arc::new(segment(i, |t| vec![c + 0.05 * t as f32 - 0.25], reward))
            })
            .collect();
        let prefs: Vec<Preference> = (0..60)
            .map(|i| {
                let (l, r) = (segs[i].clone(), segs[(i * 7 + 1) % 60].clone());
                let d = l.true_return() - r.true_return();
                let mu_left = if d > 0.0 {
                    1.0
                } else if d < 0.0 {
                    0.0
                } else {
                    0.5
                };
                Preference {
                    left: l,
                    right: r,
                    mu_left,
                    noise: None,
                }
            })
            .collect();
        let space = ActionSpace::Discrete(2);
        let mut ensemble = RewardEnsemble::new(1, &space, RewardConfig::default(), 0).unwrap();
        for _ in 0..3 {
            ensemble.fit(&prefs).unwrap();
        }
        let pairs: Vec<(&Segment, &Segment)> = (0..59)
            .map(|i| (segs[i].as_ref(), segs[i + 1].as_ref()))
            .collect();
        let acc = ensemble.accuracy_against_truth(&pairs).unwrap();
        assert!(acc > 0.85, "accuracy {acc}");
        let restored = RewardEnsemble::from_bytes(
            1,
            &space,
            RewardConfig::default(),
            &ensemble.to_bytes().unwrap(),
        )
        .unwrap();
        let a = ensemble.predict_segment(&segs[0]).unwrap();
        let b = restored.predict_segment(&segs[0]).unwrap();
        assert_eq!(a, b);
        assert!(ensemble.preference_variance(&segs[0], &segs[1]).unwrap() >= 0.0);
    }
    #[test]
    fn noise_rates_from_gold_follow_accuracy_and_start_at_the_default() {
        assert!((noise_rate_from_gold(0, 0, 0.1) - 0.1).abs() < 1e-6);
        assert!(noise_rate_from_gold(20, 20, 0.1) < 0.05);
        assert_eq!(noise_rate_from_gold(20, 0, 0.1), 1.0);
        let middling = noise_rate_from_gold(20, 15, 0.1);
        assert!(middling > 0.3 && middling < 0.6, "{middling}");
    }

    #[test]
    fn weighting_labels_by_reliability_outvotes_an_adversarial_majority() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let reward = |o: &[f32]| if o[0] > 0.0 { 1.0 } else { 0.0 };
        let segs: Vec<Arc<Segment>> = (0..80)
            .map(|i| {
                let c: f32 = rng.gen_range(-1.0..1.0);
                Arc::new(segment(i, |t| vec![c + 0.05 * t as f32 - 0.25], reward))
            })
            .collect();
        // 40 pairs answered truthfully by a careful trainer, 80 answered backwards by one
        // who failed every gold task.
        let truthful = |l: &Arc<Segment>, r: &Arc<Segment>| {
            let d = l.true_return() - r.true_return();
            if d > 0.0 {
                1.0
            } else if d < 0.0 {
                0.0
            } else {
                0.5
            }
        };
        let (good_noise, bad_noise) = (
            noise_rate_from_gold(10, 10, 0.1),
            noise_rate_from_gold(10, 0, 0.1),
        );
        let prefs = |weighted: bool| -> Vec<Preference> {
            (0..120)
                .map(|i| {
                    let (l, r) = (segs[i % 80].clone(), segs[(i * 7 + 3) % 80].clone());
                    let careful = i < 40;
                    let mu = truthful(&l, &r);
                    Preference {
                        mu_left: if careful { mu } else { 1.0 - mu },
                        noise: weighted.then_some(if careful { good_noise } else { bad_noise }),
                        left: l,
                        right: r,
                    }
                })
                .collect()
        };
        let pairs: Vec<(&Segment, &Segment)> = (0..79)
            .map(|i| (segs[i].as_ref(), segs[i + 1].as_ref()))
            .collect();
        let space = ActionSpace::Discrete(2);
        let accuracy = |weighted: bool| {
            let mut ensemble = RewardEnsemble::new(1, &space, RewardConfig::default(), 0).unwrap();
            let prefs = prefs(weighted);
            for _ in 0..3 {
                ensemble.fit(&prefs).unwrap();
            }
            ensemble.accuracy_against_truth(&pairs).unwrap()
        };
        let (plain, weighted) = (accuracy(false), accuracy(true));
        eprintln!("reliability weighting: accuracy plain {plain:.3}, weighted {weighted:.3}");
        assert!(
            plain < 0.4,
            "the backwards majority wins unweighted: {plain}"
        );
        assert!(
            weighted > 0.8,
            "weighted by reliability: {weighted} (plain {plain})"
        );
    }
}

#[cfg(test)]
mod bench {
    use super::*;

    #[test]
    #[ignore]
    fn fit_step_cost() {
        crate::learn::pin_compute_threads();
        let varmap = VarMap::new();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mlp = Mlp::new(
            &varmap,
            "r",
            &[6, 64, 64, 1],
            Activation::LeakyRelu(0.01),
            HIDDEN_GAIN,
            1.0,
            &mut rng,
        )
        .unwrap();
        let mut opt = AdamW::new(
            nets::sorted_vars(&varmap).unwrap(),
            ParamsAdamW {
                lr: 1e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let x = Tensor::randn(0f32, 1.0, (3200, 6), &Device::Cpu).unwrap();
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let y = mlp.forward(&x).unwrap();
            let l = y.sqr().unwrap().mean_all().unwrap();
            opt.backward_step(&l).unwrap();
        }
        eprintln!(
            "fwd+bwd+adam: {:.2} ms/step",
            t.elapsed().as_secs_f64() * 50.0
        );
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let _ = mlp.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        }
        eprintln!("fwd: {:.2} ms/step", t.elapsed().as_secs_f64() * 50.0);
        let m2 = Mlp::new(
            &varmap,
            "q",
            &[6, 64, 64, 1],
            Activation::Tanh,
            HIDDEN_GAIN,
            1.0,
            &mut rng,
        )
        .unwrap();
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let y = m2.forward(&x).unwrap();
            let l = y.sqr().unwrap().mean_all().unwrap();
            let _ = l.backward().unwrap();
        }
        eprintln!(
            "tanh fwd+bwd: {:.2} ms/step",
            t.elapsed().as_secs_f64() * 50.0
        );
        let w1 = Var::randn(0f32, 0.3, (6, 64), &Device::Cpu).unwrap();
        let w2 = Var::randn(0f32, 0.1, (64, 64), &Device::Cpu).unwrap();
        let w3 = Var::randn(0f32, 0.1, (64, 1), &Device::Cpu).unwrap();
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let h = x.matmul(w1.as_tensor()).unwrap();
            let h = h.relu().unwrap();
            let h = h.matmul(w2.as_tensor()).unwrap().relu().unwrap();
            let y = h.matmul(w3.as_tensor()).unwrap();
            let l = y.sqr().unwrap().mean_all().unwrap();
            let _ = l.backward().unwrap();
        }
        eprintln!(
            "plain matmul relu fwd+bwd: {:.2} ms/step",
            t.elapsed().as_secs_f64() * 50.0
        );
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let h = x.matmul(w1.as_tensor()).unwrap();
            let h = h.matmul(w2.as_tensor()).unwrap();
            let y = h.matmul(w3.as_tensor()).unwrap();
            let l = y.sqr().unwrap().mean_all().unwrap();
            let _ = l.backward().unwrap();
        }
        eprintln!(
            "plain matmul linear fwd+bwd: {:.2} ms/step",
            t.elapsed().as_secs_f64() * 50.0
        );
        let g = Tensor::randn(0f32, 1.0, (3200, 64), &Device::Cpu).unwrap();
        let h = Tensor::randn(0f32, 1.0, (3200, 64), &Device::Cpu).unwrap();
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let _ = h.t().unwrap().matmul(&g).unwrap();
        }
        eprintln!("h^T g: {:.2} ms", t.elapsed().as_secs_f64() * 50.0);
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let _ = h.t().unwrap().contiguous().unwrap().matmul(&g).unwrap();
        }
        eprintln!("contig h^T g: {:.2} ms", t.elapsed().as_secs_f64() * 50.0);
        let t = std::time::Instant::now();
        for _ in 0..20 {
            let _ = g.sum_keepdim(0).unwrap();
        }
        eprintln!("sum0: {:.2} ms", t.elapsed().as_secs_f64() * 50.0);
    }
}
