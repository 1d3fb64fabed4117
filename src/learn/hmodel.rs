//! Ĥ(s, a), TAMER's model of the trainer's reinforcement: an MLP fit by weighted regression on credited presses.

use super::nets::{self, Activation, Mlp, HIDDEN_GAIN};
use crate::sim::ActionSpace;
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Settings of the Ĥ network and its fits.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct HConfig {
    pub hidden: usize,
    pub learning_rate: f64,
    /// Gradient steps per refit (warm-started from the previous weights).
    pub steps: usize,
    pub batch: usize,
    /// L2 penalty on the weights: Ĥ should stay near 0 where nobody said anything.
    pub l2: f64,
    /// Credited samples kept (newest last); older ones are forgotten.
    pub max_samples: usize,
    /// Re-weighs each press's credit by how well Ĥ explains it (see [`credit_posterior`]),
    /// with this variance of a press's value around Ĥ; `None`: the credit stays as assigned.
    #[serde(default = "default_posterior_var")]
    pub credit_posterior_var: Option<f32>,
}

impl Default for HConfig {
    fn default() -> Self {
        HConfig {
            hidden: 64,
            learning_rate: 1e-3,
            steps: 300,
            batch: 256,
            // 1e-3, not 1e-4: a few hundred presses label a few hundred states; the stronger
            // pull towards 0 keeps Ĥ smooth between them (CartPole at 1 fps, seeds 0-2:
            // 464.8 / 500 / 176.5 against 266.5 / 68.0 / 299.9; mountaincar no worse, see
            // `learn::defaults`).
            l2: 1e-3,
            max_samples: 200_000,
            // 1.0 (in units of ±1 presses), measured on 20 CartPole seeds at 1 fps: 0.1 48.9,
            // 0.25 146.6, 0.5 275.6, 1 272.2, 2 267.0, off 244.5; MountainCar 1,000 presses,
            // seeds 0-2: −105.6 / −109.0 / −111.8 against −104.3 / −125.4 / −113.7 off.
            credit_posterior_var: default_posterior_var(),
        }
    }
}

fn default_posterior_var() -> Option<f32> {
    Some(1.0)
}

/// One (s, a) a press was credited to, with the press's value and the credit's weight.
#[derive(Clone, Debug, PartialEq)]
pub struct HSample {
    pub obs: Vec<f32>,
    /// As [`crate::sim::Action::to_stored`].
    pub action: Vec<f32>,
    pub target: f32,
    pub weight: f32,
    /// The press it was credited from (samples of one press share it); `None` for samples
    /// of no press, e.g. SABL's silence.
    pub press: Option<u64>,
}

/// The E-step of credit assignment: a press was about one of the (s, a) it is credited to,
/// with the credit's weights as the prior. Given Ĥ's predictions, each candidate's weight
/// becomes prior × exp(−(value − Ĥ)² / 2·var), renormalised so the press keeps its total
/// weight. Candidates are the runs of consecutive samples with the same `press`; samples of
/// no press keep their weight. Once the agent acts well its actions alternate from step to
/// step, and a press credited to two frames credits two opposite actions; this moves the
/// weight to the one Ĥ already finds consistent with the press.
pub fn credit_posterior(samples: &[&HSample], predictions: &[f32], var: f32) -> Vec<f32> {
    let mut weights: Vec<f32> = samples.iter().map(|s| s.weight).collect();
    let var = var.max(1e-6);
    let mut start = 0;
    while start < samples.len() {
        let press = samples[start].press;
        let mut end = start + 1;
        while press.is_some() && end < samples.len() && samples[end].press == press {
            end += 1;
        }
        if press.is_some() && end - start > 1 {
            let prior: f32 = weights[start..end].iter().sum();
            let posterior: Vec<f32> = (start..end)
                .map(|i| {
                    let gap = samples[i].target - predictions.get(i).copied().unwrap_or(0.0);
                    weights[i] * (-gap * gap / (2.0 * var)).exp()
                })
                .collect();
            let total: f32 = posterior.iter().sum();
            if total > 0.0 && total.is_finite() {
                for (w, p) in weights[start..end].iter_mut().zip(posterior) {
                    *w = p / total * prior;
                }
            }
        }
        start = end;
    }
    weights
}

/// How a refit went.
#[derive(Clone, Debug, serde::Serialize)]
pub struct HFitReport {
    /// Weighted mean squared error on the samples after the fit.
    pub loss: f32,
    pub samples: usize,
}

/// Ĥ: the reinforcement a trainer would give. Discrete actions: observation → one output per
/// action (Deep TAMER's heads), trained only on the action taken, so "bad" for one action does
/// not drag down the others; continuous: (observation ++ action) → one output.
pub struct HModel {
    obs_dim: usize,
    action_space: ActionSpace,
    cfg: HConfig,
    varmap: VarMap,
    mlp: Mlp,
    opt: AdamW,
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    rng: ChaCha8Rng,
}

const INPUT_CLIP: f32 = 5.0;

fn input_dim(obs_dim: usize, space: &ActionSpace) -> usize {
    match space {
        ActionSpace::Discrete(_) => obs_dim,
        ActionSpace::Continuous { low, .. } => obs_dim + low.len(),
    }
}

fn heads(space: &ActionSpace) -> usize {
    match space {
        ActionSpace::Discrete(k) => (*k).max(1),
        ActionSpace::Continuous { .. } => 1,
    }
}
/// Small output gain: Ĥ starts near 0 everywhere (no opinion).
const H_HEAD_GAIN: f64 = 0.1;

impl HModel {
    pub fn new(
        obs_dim: usize,
        action_space: &ActionSpace,
        cfg: HConfig,
        seed: u64,
    ) -> Result<Self> {
        super::pin_compute_threads();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let in_dim = input_dim(obs_dim, action_space);
        let varmap = VarMap::new();
        let mlp = Mlp::new(
            &varmap,
            "h",
            &[in_dim, cfg.hidden, cfg.hidden, heads(action_space)],
            Activation::Tanh,
            HIDDEN_GAIN,
            H_HEAD_GAIN,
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
        Ok(HModel {
            obs_dim,
            action_space: action_space.clone(),
            cfg,
            varmap,
            mlp,
            opt,
            input_mean: Vec::new(),
            input_std: Vec::new(),
            rng,
        })
    }

    pub fn config(&self) -> &HConfig {
        &self.cfg
    }

    fn in_dim(&self) -> usize {
        input_dim(self.obs_dim, &self.action_space)
    }

    /// The network's input row for (obs, action), and which head holds its value.
    fn encode(&self, obs: &[f32], action: &[f32], out: &mut Vec<f32>) -> usize {
        out.extend_from_slice(obs);
        match self.action_space {
            ActionSpace::Discrete(k) => {
                (action.first().copied().unwrap_or(0.0).max(0.0) as usize).min(k.saturating_sub(1))
            }
            ActionSpace::Continuous { .. } => {
                out.extend_from_slice(action);
                0
            }
        }
    }

    fn standardise(&self, rows: &mut [f32]) {
        if self.input_mean.len() != self.in_dim() {
            return;
        }
        for row in rows.chunks_exact_mut(self.in_dim()) {
            for ((x, m), s) in row.iter_mut().zip(&self.input_mean).zip(&self.input_std) {
                *x = ((*x - m) / s).clamp(-INPUT_CLIP, INPUT_CLIP);
            }
        }
    }

    /// `[n][heads]` outputs for raw input rows.
    fn forward_rows(&self, mut rows: Vec<f32>) -> Result<Vec<Vec<f32>>> {
        let n = rows.len() / self.in_dim().max(1);
        if n == 0 {
            return Ok(Vec::new());
        }
        self.standardise(&mut rows);
        let x = Tensor::from_vec(rows, (n, self.in_dim()), &Device::Cpu)?;
        Ok(self.mlp.predict(&x)?.to_vec2::<f32>()?)
    }

    /// Refits on `samples` (the newest `max_samples`), warm-started from the current weights.
    pub fn fit(&mut self, samples: &[HSample]) -> Result<HFitReport> {
        let samples = &samples[samples.len().saturating_sub(self.cfg.max_samples)..];
        let samples: Vec<&HSample> = samples.iter().filter(|s| s.weight > 0.0).collect();
        anyhow::ensure!(!samples.is_empty(), "no credited presses to fit Ĥ on");
        let d = self.in_dim();
        let mut rows = Vec::with_capacity(samples.len() * d);
        let mut head_of = Vec::with_capacity(samples.len());
        for s in &samples {
            head_of.push(self.encode(&s.obs, &s.action, &mut rows) as u32);
        }
        // Input scale from the states people have seen (fixed at the first fit, so the
        // warm-started weights keep meaning the same thing).
        let first_fit = self.input_mean.is_empty();
        if first_fit {
            (self.input_mean, self.input_std) = nets::column_mean_std(&rows, d);
        }
        self.standardise(&mut rows);
        let targets: Vec<f32> = samples.iter().map(|s| s.target).collect();
        let weights: Vec<f32> = match self.cfg.credit_posterior_var {
            // The first fit has no Ĥ to judge by: the credit stays as assigned.
            Some(var) if !first_fit => {
                let predictions = self.predict_rows(&rows, &head_of)?;
                credit_posterior(&samples, &predictions, var)
            }
            _ => samples.iter().map(|s| s.weight).collect(),
        };
        let mut order: Vec<usize> = (0..samples.len()).collect();
        let batch = self.cfg.batch.max(1).min(samples.len());
        let mut cursor = order.len();
        for _ in 0..self.cfg.steps {
            let mut idx = Vec::with_capacity(batch);
            while idx.len() < batch {
                if cursor == order.len() {
                    order.shuffle(&mut self.rng);
                    cursor = 0;
                }
                idx.push(order[cursor]);
                cursor += 1;
            }
            let loss = self.batch_loss(&rows, &head_of, &targets, &weights, &idx)?;
            let loss = if self.cfg.l2 > 0.0 {
                let mut penalty = Tensor::zeros((), candle_core::DType::F32, &Device::Cpu)?;
                for w in self.mlp.weights()? {
                    penalty = (penalty + w.sqr()?.sum_all()?)?;
                }
                (loss + (penalty * self.cfg.l2)?)?
            } else {
                loss
            };
            self.opt.backward_step(&loss)?;
        }
        let all: Vec<usize> = (0..samples.len()).collect();
        let mut total = 0.0;
        let mut weight = 0.0;
        for chunk in all.chunks(4096) {
            let w: f32 = chunk.iter().map(|&i| weights[i]).sum();
            total += self
                .batch_loss(&rows, &head_of, &targets, &weights, chunk)?
                .to_scalar::<f32>()?
                * w;
            weight += w;
        }
        Ok(HFitReport {
            loss: total / weight.max(1e-12),
            samples: samples.len(),
        })
    }

    /// Ĥ of standardised `rows`, each on its head.
    fn predict_rows(&self, rows: &[f32], head_of: &[u32]) -> Result<Vec<f32>> {
        let d = self.in_dim();
        let mut out = Vec::with_capacity(head_of.len());
        for (chunk, heads) in rows.chunks((4096 * d).max(1)).zip(head_of.chunks(4096)) {
            let x = Tensor::from_vec(chunk.to_vec(), (heads.len(), d), &Device::Cpu)?;
            let heads = Tensor::from_vec(heads.to_vec(), (heads.len(), 1), &Device::Cpu)?;
            out.extend(
                self.mlp
                    .predict(&x)?
                    .gather(&heads, 1)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
        }
        Ok(out)
    }

    /// Σ wᵢ (Ĥᵢ − yᵢ)² / Σ wᵢ over the rows `idx` of standardised `rows`, each on its head.
    fn batch_loss(
        &self,
        rows: &[f32],
        head_of: &[u32],
        targets: &[f32],
        weights: &[f32],
        idx: &[usize],
    ) -> Result<Tensor> {
        let d = self.in_dim();
        let mut x = Vec::with_capacity(idx.len() * d);
        for &i in idx {
            x.extend_from_slice(&rows[i * d..(i + 1) * d]);
        }
        let y: Vec<f32> = idx.iter().map(|&i| targets[i]).collect();
        let w: Vec<f32> = idx.iter().map(|&i| weights[i]).collect();
        let total: f32 = w.iter().sum::<f32>().max(1e-12);
        let x = Tensor::from_vec(x, (idx.len(), d), &Device::Cpu)?;
        let y = Tensor::from_vec(y, idx.len(), &Device::Cpu)?;
        let w = Tensor::from_vec(w, idx.len(), &Device::Cpu)?;
        let heads: Vec<u32> = idx.iter().map(|&i| head_of[i]).collect();
        let heads = Tensor::from_vec(heads, (idx.len(), 1), &Device::Cpu)?;
        let pred = self.mlp.forward(&x)?.gather(&heads, 1)?.flatten_all()?;
        Ok(((pred - y)?.sqr()? * w)?
            .sum_all()?
            .affine(1.0 / total as f64, 0.0)?)
    }

    /// Ĥ(s, a) for `n` steps: `observations` is `[n * obs_dim]`, `actions` stored actions.
    pub fn predict(&self, observations: &[f32], actions: &[Vec<f32>]) -> Result<Vec<f32>> {
        anyhow::ensure!(
            observations.len() == actions.len() * self.obs_dim,
            "{} observation values for {} actions of obs_dim {}",
            observations.len(),
            actions.len(),
            self.obs_dim
        );
        let mut rows = Vec::with_capacity(actions.len() * self.in_dim());
        let mut head_of = Vec::with_capacity(actions.len());
        for (o, a) in observations.chunks_exact(self.obs_dim.max(1)).zip(actions) {
            head_of.push(self.encode(o, a, &mut rows) as u32);
        }
        self.standardise(&mut rows);
        self.predict_rows(&rows, &head_of)
    }

    /// Discrete actions: `[n][actions]` Ĥ of every action in each of the `n` observations.
    pub fn predict_all(&self, observations: &[f32]) -> Result<Vec<Vec<f32>>> {
        anyhow::ensure!(
            matches!(self.action_space, ActionSpace::Discrete(_)),
            "Ĥ of every action needs a discrete action space"
        );
        self.forward_rows(observations.to_vec())
    }

    /// Weights and input scale as safetensors.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut tensors = nets::varmap_tensors(&self.varmap, "")?;
        let d = self.input_mean.len();
        tensors.push((
            "input_mean".into(),
            Tensor::from_vec(self.input_mean.clone(), d, &Device::Cpu)?,
        ));
        tensors.push((
            "input_std".into(),
            Tensor::from_vec(self.input_std.clone(), d, &Device::Cpu)?,
        ));
        nets::tensors_to_bytes(&tensors)
    }

    /// Rebuilds a model saved by [`HModel::to_bytes`] (optimiser state starts fresh).
    pub fn from_bytes(
        obs_dim: usize,
        action_space: &ActionSpace,
        cfg: HConfig,
        bytes: &[u8],
    ) -> Result<Self> {
        let mut model = HModel::new(obs_dim, action_space, cfg, 0)?;
        let tensors = nets::tensors_from_bytes(bytes)?;
        nets::load_varmap(&model.varmap, "", &tensors)?;
        model.input_mean = tensors
            .get("input_mean")
            .context("missing input_mean")?
            .to_vec1::<f32>()?;
        model.input_std = tensors
            .get("input_std")
            .context("missing input_std")?
            .to_vec1::<f32>()?;
        Ok(model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(press: Option<u64>, target: f32, weight: f32) -> HSample {
        HSample {
            obs: vec![0.0],
            action: vec![0.0],
            target,
            weight,
            press,
        }
    }

    /// A "good" (+1) credited ½ / ½ to two frames whose Ĥ is +1 and −1: with var 1 the
    /// likelihoods are e⁰ = 1 and e⁻² ≈ 0.1353, so the weights become 1 / 1.1353 and
    /// 0.1353 / 1.1353 of the press's total 1.0, i.e. 0.8808 and 0.1192.
    #[test]
    fn credit_moves_to_the_candidate_h_finds_consistent_with_the_press() {
        let samples = [
            sample(Some(7), 1.0, 0.5),
            sample(Some(7), 1.0, 0.5),
            // Another press (−1, weights 0.3 / 0.1) where Ĥ agrees with neither equally:
            // gaps 0 and −2 → 0.3 × 1 and 0.1 × e⁻² of a total 0.4: 0.3827 and 0.0173.
            sample(Some(8), -1.0, 0.3),
            sample(Some(8), -1.0, 0.1),
            // A lone candidate and a sample of no press keep their weight.
            sample(Some(9), 1.0, 0.25),
            sample(None, 0.2, 0.05),
            sample(None, 0.2, 0.05),
        ];
        let refs: Vec<&HSample> = samples.iter().collect();
        let predictions = [1.0, -1.0, -1.0, 1.0, -3.0, 0.0, 5.0];
        let w = credit_posterior(&refs, &predictions, 1.0);
        let e2 = (-2.0f32).exp();
        let expected = [
            1.0 / (1.0 + e2),
            e2 / (1.0 + e2),
            0.4 * 0.3 / (0.3 + 0.1 * e2),
            0.4 * 0.1 * e2 / (0.3 + 0.1 * e2),
            0.25,
            0.05,
            0.05,
        ];
        for (got, want) in w.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{w:?} vs {expected:?}");
        }
        assert!((w[0] - 0.8808).abs() < 1e-4 && (w[2] - 0.3827).abs() < 1e-4);
        // Each press keeps its total weight.
        assert!((w[0] + w[1] - 1.0).abs() < 1e-6 && (w[2] + w[3] - 0.4).abs() < 1e-6);
        // A wide variance leaves the prior nearly as it was.
        let flat = credit_posterior(&refs, &predictions, 1e6);
        assert!((flat[0] - 0.5).abs() < 1e-5 && (flat[3] - 0.1).abs() < 1e-5);
    }

    /// Ĥ learns which action a trainer rewards where: +1 for action 1 when x > 0, −1 for
    /// action 0 there, the mirror image for x < 0.
    #[test]
    fn h_regresses_onto_the_credited_values_and_survives_a_round_trip() {
        let space = ActionSpace::Discrete(2);
        let mut h = HModel::new(1, &space, HConfig::default(), 0).unwrap();
        let mut samples = Vec::new();
        for i in 0..200 {
            let x = (i as f32 / 100.0) - 1.0;
            let right = if x > 0.0 { 1.0 } else { 0.0 };
            samples.push(HSample {
                obs: vec![x],
                action: vec![right],
                target: 1.0,
                weight: 1.0,
                press: None,
            });
            samples.push(HSample {
                obs: vec![x],
                action: vec![1.0 - right],
                target: -1.0,
                weight: 1.0,
                press: None,
            });
        }
        let report = h.fit(&samples).unwrap();
        let report = {
            let _ = report;
            h.fit(&samples).unwrap()
        };
        assert!(report.loss < 0.2, "{report:?}");
        let all = h.predict_all(&[0.8, -0.8]).unwrap();
        assert!(all[0][1] > 0.5 && all[0][0] < -0.5, "{all:?}");
        assert!(all[1][0] > 0.5 && all[1][1] < -0.5, "{all:?}");
        let restored =
            HModel::from_bytes(1, &space, HConfig::default(), &h.to_bytes().unwrap()).unwrap();
        assert_eq!(
            restored.predict_all(&[0.3]).unwrap(),
            h.predict_all(&[0.3]).unwrap()
        );
        // Zero-weight samples are ignored; no samples at all is an error.
        assert!(h
            .fit(&[HSample {
                obs: vec![0.0],
                action: vec![0.0],
                target: 1.0,
                weight: 0.0,
                press: None,
            }])
            .is_err());
    }
}
