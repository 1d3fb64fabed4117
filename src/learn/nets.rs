//! Multilayer perceptrons on candle-nn with CleanRL's orthogonal `layer_init`, and safetensors helpers.

use anyhow::{anyhow, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Linear, Module, VarMap};
use rand::Rng;
use rand_distr::StandardNormal;
use std::collections::HashMap;

/// CleanRL's gain for hidden layers.
pub const HIDDEN_GAIN: f64 = std::f64::consts::SQRT_2;
/// CleanRL's gain for the actor's output layer: near-uniform initial policy.
pub const ACTOR_HEAD_GAIN: f64 = 0.01;
/// CleanRL's gain for the critic's output layer.
pub const CRITIC_HEAD_GAIN: f64 = 1.0;

/// Nonlinearity between layers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    Tanh,
    /// Leaky ReLU with this negative slope.
    LeakyRelu(f64),
}

/// A stack of linear layers with an activation after every layer but the last.
///
/// Each layer is one `[out, in + 1]` variable: the weight matrix with the bias as its last
/// column, applied to the input with a column of ones appended. One variable a layer
/// instead of two halves the optimiser's work (candle's AdamW runs ~14 tensor ops per
/// variable, most of a PPO minibatch step on networks this small).
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Tensor>,
    activation: Activation,
}

/// A `[rows, cols]` matrix with orthonormal rows or columns (whichever are fewer), times `gain`,
/// from Gram–Schmidt on a Gaussian matrix — as `torch.nn.init.orthogonal_`.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut impl Rng) -> Vec<f32> {
    let (long, short) = (rows.max(cols), rows.min(cols));
    // `short` vectors of length `long`, made orthonormal.
    let mut basis: Vec<Vec<f64>> = Vec::with_capacity(short);
    while basis.len() < short {
        let mut v: Vec<f64> = (0..long).map(|_| rng.sample(StandardNormal)).collect();
        for b in &basis {
            let dot: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
            v.iter_mut().zip(b).for_each(|(x, y)| *x -= dot * y);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-6 {
            v.iter_mut().for_each(|x| *x /= norm);
            basis.push(v);
        }
    }
    let mut out = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let x = if rows >= cols {
                basis[c][r]
            } else {
                basis[r][c]
            };
            out[r * cols + c] = (x * gain) as f32;
        }
    }
    out
}

/// Per-column mean and standard deviation of `[n, d]` rows (population; a column without
/// spread gets std 1), for standardising network inputs.
pub fn column_mean_std(rows: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let d = d.max(1);
    let n = (rows.len() / d).max(1) as f32;
    let mut mean = vec![0f32; d];
    for row in rows.chunks_exact(d) {
        mean.iter_mut().zip(row).for_each(|(m, x)| *m += x / n);
    }
    let mut var = vec![0f32; d];
    for row in rows.chunks_exact(d) {
        var.iter_mut()
            .zip(row.iter().zip(&mean))
            .for_each(|(v, (x, m))| *v += (x - m).powi(2) / n);
    }
    let std = var
        .into_iter()
        .map(|v| if v.sqrt() > 1e-6 { v.sqrt() } else { 1.0 })
        .collect();
    (mean, std)
}

/// Inserts a new trainable variable into `varmap` and returns its tensor.
pub fn new_var(varmap: &VarMap, name: &str, data: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    let tensor = Tensor::from_vec(data, shape, &Device::Cpu)?;
    let var = Var::from_tensor(&tensor)?;
    let out = var.as_tensor().clone();
    varmap
        .data()
        .lock()
        .map_err(|_| anyhow!("variable map lock poisoned"))?
        .insert(name.to_string(), var);
    Ok(out)
}

/// The most rows one matrix product in [`Mlp::forward`] takes. A weight's gradient is a sum
/// over the batch's rows, and gemm adds them up in blocks whose length it picks from the
/// CPU's L1 cache at run time: 512 rows on a 32 KiB 8-way L1 (AMD Zen), 1,024 on a 48 KiB
/// 12-way one (recent Intel). Float addition is not associative and a run learning from r̂
/// is chaotic, so the reward model's 1,600-row batches made one seed give other figures on
/// another machine (CartPole, 50 pairs, seed 2: 8.55 or 9.05, reproduced on one machine by
/// forcing either cache shape into gemm). 512 is the shortest block gemm picks anywhere: a
/// product of at most 512 rows is one block on every machine, and candle adds the chunks'
/// gradients in a fixed order.
pub const ROWS_PER_MATMUL: usize = 512;

impl Mlp {
    /// Layers `sizes[0] → sizes[1] → … → sizes.last()`, named `{prefix}.{i}.weight|bias` in
    /// `varmap`; weights orthogonal with `hidden_gain` (last layer `output_gain`), biases 0.
    pub fn new(
        varmap: &VarMap,
        prefix: &str,
        sizes: &[usize],
        activation: Activation,
        hidden_gain: f64,
        output_gain: f64,
        rng: &mut impl Rng,
    ) -> Result<Mlp> {
        if sizes.len() < 2 {
            anyhow::bail!("an MLP needs at least an input and an output size, got {sizes:?}");
        }
        let mut layers = Vec::with_capacity(sizes.len() - 1);
        for (i, pair) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let gain = if i + 2 == sizes.len() {
                output_gain
            } else {
                hidden_gain
            };
            let w = orthogonal(fan_out, fan_in, gain, rng);
            // Each row: the weights into one unit, then its bias (0).
            let mut augmented = Vec::with_capacity(fan_out * (fan_in + 1));
            for row in w.chunks_exact(fan_in.max(1)) {
                augmented.extend_from_slice(row);
                augmented.push(0.0);
            }
            let layer = new_var(
                varmap,
                &format!("{prefix}.{i}.weight"),
                augmented,
                &[fan_out, fan_in + 1],
            )?;
            layers.push(layer);
        }
        Ok(Mlp { layers, activation })
    }

    /// `[batch, sizes[0]] → [batch, sizes.last()]`.
    ///
    /// Each layer is `[h, 1] · Wᵀ` on the augmented weights; leaky ReLU is computed as
    /// `s·x + (1−s)·relu(x)`: candle's backward passes of a broadcast add (a strided sum over
    /// the batch) and of `maximum`/`minimum` were measured to cost several times the matmuls
    /// on the reward model's 3000-row batches.
    ///
    /// A batch of more than [`ROWS_PER_MATMUL`] rows goes through in chunks of that many.
    pub fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let rows = xs.dim(0)?;
        if rows <= ROWS_PER_MATMUL {
            return self.forward_rows(xs);
        }
        let chunks = (0..rows)
            .step_by(ROWS_PER_MATMUL)
            .map(|at| self.forward_rows(&xs.narrow(0, at, ROWS_PER_MATMUL.min(rows - at))?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::cat(&chunks, 0)
    }

    /// [`Mlp::forward`] without autograd, for scoring and acting: on detached weights no
    /// operation is recorded, so each chunk's activations are freed as the next is computed.
    /// (With the trainable weights, the output kept every chunk's intermediates alive until
    /// it was dropped: scoring 16,384 rows of a reward member held ~75 MB at once.) The
    /// numbers are the same.
    pub fn predict(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let detached = Mlp {
            layers: self.layers.iter().map(Tensor::detach).collect(),
            activation: self.activation,
        };
        detached.forward(xs)
    }

    fn forward_rows(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let rows = xs.dim(0)?;
        let ones = Tensor::ones((rows, 1), xs.dtype(), xs.device())?;
        let mut h = xs.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = Tensor::cat(&[&h, &ones], 1)?.matmul(&layer.t()?)?;
            if i < last {
                h = match self.activation {
                    Activation::Tanh => h.apply_op1(FastTanh)?,
                    Activation::LeakyRelu(slope) => ((&h * slope)? + (h.relu()? * (1.0 - slope))?)?,
                };
            }
        }
        Ok(h)
    }

    /// The plain `candle_nn::Linear` forward with libm's tanh, kept to check
    /// [`Mlp::forward`] against.
    pub fn forward_reference(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = xs.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let fan_in = layer.dim(1)? - 1;
            let weight = layer.narrow(1, 0, fan_in)?;
            let bias = layer.narrow(1, fan_in, 1)?.squeeze(1)?;
            h = Linear::new(weight, Some(bias)).forward(&h)?;
            if i < last {
                h = match self.activation {
                    Activation::Tanh => h.tanh()?,
                    Activation::LeakyRelu(slope) => candle_nn::ops::leaky_relu(&h, slope)?,
                };
            }
        }
        Ok(h)
    }

    /// The weight matrices without their bias columns, for an L2 penalty.
    pub fn weights(&self) -> candle_core::Result<Vec<Tensor>> {
        self.layers
            .iter()
            .map(|layer| layer.narrow(1, 0, layer.dim(1)? - 1))
            .collect()
    }
}

/// tanh as a vectorisable rational function (the minimax approximation Eigen and XLA use,
/// within a few ulp of `f32::tanh`), with candle's backward `(1 − y²)·g`.
///
/// Measured on `bench rl` (cartpole): libm's scalar `tanhf` took 38 % of PPO's time; this
/// loop compiles to SIMD and all but disappears from the profile.
#[derive(Clone, Copy, Debug)]
pub struct FastTanh;

/// Beyond this |x|, tanh(x) rounds to ±1 in f32.
const TANH_CLAMP: f32 = 7.905_311;
/// Below this |x|, tanh(x) = x in f32.
const TANH_TINY: f32 = 0.0004;
/// Odd numerator coefficients α₁ … α₁₃.
const TANH_ALPHA: [f32; 7] = [
    4.893_524_6e-3,
    6.372_619_3e-4,
    1.485_722_4e-5,
    5.122_297e-8,
    -8.604_672e-11,
    2.000_188e-13,
    -2.760_768_5e-16,
];
/// Even denominator coefficients β₀ … β₆.
const TANH_BETA: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347e-4, 1.198_258_4e-6];

/// The rational approximation of tanh for one value.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    let c = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let x2 = c * c;
    let [a1, a3, a5, a7, a9, a11, a13] = TANH_ALPHA;
    let p = c * (a1 + x2 * (a3 + x2 * (a5 + x2 * (a7 + x2 * (a9 + x2 * (a11 + x2 * a13))))));
    let [b0, b2, b4, b6] = TANH_BETA;
    let q = b0 + x2 * (b2 + x2 * (b4 + x2 * b6));
    if x.abs() < TANH_TINY {
        x
    } else {
        p / q
    }
}

impl candle_core::CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "fast-tanh"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let candle_core::CpuStorage::F32(data) = storage else {
            return Err(candle_core::Error::Msg(
                "fast-tanh takes f32 tensors".into(),
            ));
        };
        let out: Vec<f32> = match layout.contiguous_offsets() {
            Some((start, end)) => data[start..end].iter().map(|&x| fast_tanh(x)).collect(),
            None => {
                return Err(candle_core::Error::Msg(
                    "fast-tanh takes contiguous tensors".into(),
                ))
            }
        };
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let slope = res.sqr()?.affine(-1.0, 1.0)?;
        Ok(Some(grad_res.mul(&slope)?))
    }
}

/// Serialises named f32 tensors to safetensors bytes.
pub fn tensors_to_bytes(tensors: &[(String, Tensor)]) -> Result<Vec<u8>> {
    let mut raw: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let values = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        raw.push((name.clone(), t.dims().to_vec(), bytes));
    }
    let views = raw
        .iter()
        .map(|(name, shape, bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok(safetensors::tensor::serialize(views, None)?)
}

/// Parses safetensors bytes of f32 tensors.
pub fn tensors_from_bytes(bytes: &[u8]) -> Result<HashMap<String, Tensor>> {
    let st = safetensors::SafeTensors::deserialize(bytes).context("not a safetensors buffer")?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            anyhow::bail!("tensor {name} is {:?}, expected F32", view.dtype());
        }
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name, Tensor::from_vec(values, view.shape(), &Device::Cpu)?);
    }
    Ok(out)
}

/// All variables of `varmap`, sorted by name. `VarMap::all_vars` follows a `HashMap`'s
/// per-process order, and sums over it (the gradient norm) then round differently from
/// run to run, so a seeded run would not repeat itself.
pub fn sorted_vars(varmap: &VarMap) -> Result<Vec<Var>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow!("variable map lock poisoned"))?;
    let mut named: Vec<(&String, &Var)> = data.iter().collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    Ok(named.into_iter().map(|(_, v)| v.clone()).collect())
}

/// All variables of `varmap`, sorted by name, for saving.
pub fn varmap_tensors(varmap: &VarMap, prefix: &str) -> Result<Vec<(String, Tensor)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow!("variable map lock poisoned"))?;
    let mut out: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| (format!("{prefix}{k}"), v.as_tensor().clone()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Overwrites every variable of `varmap` from `tensors[prefix + name]`; all must be present.
pub fn load_varmap(varmap: &VarMap, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow!("variable map lock poisoned"))?;
    for (name, var) in data.iter() {
        let key = format!("{prefix}{name}");
        let t = tensors
            .get(&key)
            .with_context(|| format!("missing tensor {key}"))?;
        var.set(t)
            .with_context(|| format!("tensor {key} has the wrong shape"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A small MLP named `m` with the gains the networks use.
    fn test_mlp(
        varmap: &VarMap,
        sizes: &[usize],
        activation: Activation,
        rng: &mut ChaCha8Rng,
    ) -> Mlp {
        Mlp::new(varmap, "m", sizes, activation, HIDDEN_GAIN, 1.0, rng).unwrap()
    }

    /// This process's peak resident set in KiB since the last reset, and a reset.
    fn peak_rss_kib(reset: bool) -> u64 {
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let peak = status
            .lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or(0);
        if reset {
            let _ = std::fs::write("/proc/self/clear_refs", "5");
        }
        peak
    }

    /// The measurement behind [`Mlp::predict`]: scoring 16,384 rows (a reward member's pass)
    /// with autograd held every chunk's activations at once; without, a chunk's worth.
    /// Prints both peaks; by hand: `cargo test --release --lib scoring_memory -- --ignored
    /// --nocapture` (alone: the peak is the process's).
    #[test]
    #[ignore = "a measurement of this process's peak memory; run alone, by hand"]
    fn scoring_memory_with_and_without_autograd() {
        let varmap = VarMap::new();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mlp = test_mlp(
            &varmap,
            &[6, 64, 64, 1],
            Activation::LeakyRelu(0.01),
            &mut rng,
        );
        let rows = 16_384;
        let x = Tensor::from_vec(vec![0.5f32; rows * 6], (rows, 6), &Device::Cpu).unwrap();
        let base = peak_rss_kib(true);
        let with = mlp.predict(&x).unwrap().to_vec2::<f32>().unwrap();
        let predict_peak = peak_rss_kib(true);
        let tracked = mlp.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let forward_peak = peak_rss_kib(false);
        assert_eq!(with, tracked, "the same numbers");
        println!(
            "peak above the start: predict {} KiB, forward with autograd {} KiB",
            predict_peak.saturating_sub(base),
            forward_peak.saturating_sub(base)
        );
    }

    /// `var`'s gradient, flat.
    fn flat(grads: &candle_core::backprop::GradStore, var: &Tensor) -> Vec<f32> {
        grads
            .get(var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    #[test]
    fn fast_tanh_matches_libm_and_its_gradient_is_one_minus_the_square() {
        let mut worst = 0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((fast_tanh(x) - x.tanh()).abs());
        }
        assert!(worst < 1e-6, "largest error {worst}");
        assert_eq!(fast_tanh(50.0), 1.0);
        assert_eq!(fast_tanh(-50.0), -1.0);
        let x = Var::new(&[-2.0f32, -0.3, 0.0, 0.7, 3.0], &Device::Cpu).unwrap();
        let y = x.as_tensor().apply_op1(FastTanh).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        let g = grads.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (x, g) in [-2.0f32, -0.3, 0.0, 0.7, 3.0].iter().zip(g) {
            let want = 1.0 - x.tanh().powi(2);
            assert!((g - want).abs() < 1e-6, "d tanh({x}) = {g}, want {want}");
        }
    }

    #[test]
    fn orthogonal_matrices_have_orthonormal_rows_times_gain() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (rows, cols) = (3, 8);
        let m = orthogonal(rows, cols, 2.0, &mut rng);
        for i in 0..rows {
            for j in 0..rows {
                let dot: f32 = (0..cols).map(|c| m[i * cols + c] * m[j * cols + c]).sum();
                let want = if i == j { 4.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-4, "{i},{j}: {dot}");
            }
        }
    }

    #[test]
    fn the_fast_forward_matches_candle_linear() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let varmap = VarMap::new();
        let mlp = test_mlp(&varmap, &[3, 8, 2], Activation::LeakyRelu(0.01), &mut rng);
        // A non-zero bias column, as after training.
        let w0 = &varmap.data().lock().unwrap()["m.0.weight"];
        let mut rows = w0.as_tensor().to_vec2::<f32>().unwrap();
        rows.iter_mut().for_each(|r| r[3] = 0.3);
        w0.set(&Tensor::new(rows, &Device::Cpu).unwrap()).unwrap();
        let x = Tensor::new(&[[0.1f32, -0.9, 0.3], [1.0, 0.5, -2.0]], &Device::Cpu).unwrap();
        let a = mlp.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let b = mlp.forward_reference(&x).unwrap().to_vec2::<f32>().unwrap();
        for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn a_batch_of_many_rows_goes_through_in_chunks_with_the_same_outputs_and_gradients() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let varmap = VarMap::new();
        let mlp = test_mlp(&varmap, &[3, 16, 2], Activation::Tanh, &mut rng);
        // Two full chunks and a partial one.
        let rows = 2 * ROWS_PER_MATMUL + 37;
        let data: Vec<f32> = (0..rows * 3)
            .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
            .collect();
        let x = Tensor::from_vec(data, (rows, 3), &Device::Cpu).unwrap();
        let chunked = mlp.forward(&x).unwrap();
        let whole = mlp.forward_rows(&x).unwrap();
        assert_eq!(chunked.dims(), &[rows, 2]);
        // The same outputs up to rounding (gemm's kernel for a block's last rows rounds a
        // little differently).
        let (a, b) = (
            chunked.to_vec2::<f32>().unwrap(),
            whole.to_vec2::<f32>().unwrap(),
        );
        for (a, b) in a.iter().flatten().zip(b.iter().flatten()) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let loss = |y: &Tensor| y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let (g_chunked, g_whole) = (loss(&chunked), loss(&whole));
        for layer in &mlp.layers {
            let (a, b) = (flat(&g_chunked, layer), flat(&g_whole, layer));
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 1.0, "a gradient worth comparing: {scale}");
            for (a, b) in a.iter().zip(&b) {
                assert!((a - b).abs() <= 1e-4 * scale, "{a} vs {b}");
            }
        }
    }

    #[test]
    fn an_mlp_round_trips_through_safetensors() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let varmap = VarMap::new();
        let mlp = test_mlp(&varmap, &[3, 5, 2], Activation::Tanh, &mut rng);
        let x = Tensor::new(&[[0.1f32, -0.2, 0.3]], &Device::Cpu).unwrap();
        let y = mlp.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let bytes = tensors_to_bytes(&varmap_tensors(&varmap, "p.").unwrap()).unwrap();
        let other = VarMap::new();
        let mlp2 = test_mlp(&other, &[3, 5, 2], Activation::Tanh, &mut rng);
        load_varmap(&other, "p.", &tensors_from_bytes(&bytes).unwrap()).unwrap();
        assert_eq!(mlp2.forward(&x).unwrap().to_vec2::<f32>().unwrap(), y);
    }
}
