//! The KI-GAN generator: encoders → social pooling → noisy LSTM decoder.
//!
//! Split into [`KiGan::encode`] (everything that does not depend on the noise: run once
//! per scene) and [`KiGan::decode`] (the `K` samples of every scene as one decoder
//! batch of `K·B·A` rows), so that asking for more samples only grows the decoder.
//!
//! Decoder: an MLP over `[pool ; combined ; traffic]` gives `decoder_hidden −
//! noise_dim` features, the noise `z ~ N(0, 1)` (one vector per sample and agent, or
//! per sample and scene with [`NoiseMix::Scene`]) is appended, and the result is the
//! decoder LSTM's initial hidden state (cell state 0).
//! Each step feeds the embedding of the previous displacement (the last observed one
//! first), reads out the next displacement, and the displacements are summed onto the
//! last observed position. With `pool_every_step` the pooling is re-run after each
//! step on the predicted positions and decoder states, and an MLP merges it back into
//! the hidden state (Social-GAN's `pool_every_timestep`).
//!
//! Noise is an explicit argument (or drawn from a caller's seeded [`StdRng`] by
//! [`sample_noise`]), never from Burn's global RNG, so that a seed fixes the samples.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Int, Tensor, TensorData, backend::Backend};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use super::ModelError;
use super::batch::{HostBatch, SceneBatch};
use super::config::{KiGanConfig, NoiseMix};
use super::encoder::{AgentEncoder, AgentEncoderConfig, TrafficEncoder, TrafficEncoderConfig};
use super::kernels;
use super::nn::{
    FusedLstm, FusedLstmConfig, LstmCellState, Mlp, MlpConfig, affine, cpu_threads,
    lstm_cell_scaled, materialize, par_map, split_rows,
};
use super::pooling::{PoolInput, PoolingConfig, PoolingNet};
use super::precision::{Rhs, affine_prepared, linear, matmul, matmul_prepared};

/// The KI-GAN generator. Build it with [`KiGanConfig::init`].
#[derive(Module, Debug)]
pub struct KiGan<B: Backend> {
    /// Trajectory, motion and physical encoders.
    pub encoder: AgentEncoder<B>,
    /// Traffic-signal encoder (absent when `use_traffic` is off).
    pub traffic: Option<TrafficEncoder<B>>,
    /// Pooling after encoding, over the combined features (absent for `Pooling::None`).
    pub pool: Option<PoolingNet<B>>,
    /// `[pool ; combined ; traffic] → mlp_dim → decoder_hidden − noise_dim`.
    pub context: Mlp<B>,
    /// Embedding of the previous displacement fed to the decoder.
    pub dec_embed: Linear<B>,
    /// Decoder LSTM.
    pub dec_lstm: FusedLstm<B>,
    /// Decoder hidden state → displacement.
    pub dec_out: Linear<B>,
    /// Pooling at every decoder step over the decoder states (with `pool_every_step`).
    pub step_pool: Option<PoolingNet<B>>,
    /// `[h ; pooled] → mlp_dim → decoder_hidden` after each re-pooling.
    pub step_mlp: Option<Mlp<B>>,
    /// `P`.
    pub pred_len: usize,
    /// `Z`.
    pub noise_dim: usize,
    /// [`NoiseMix::Scene`]: the scene's agents share each sample's `z`.
    pub noise_per_scene: bool,
    /// Seconds per frame (velocity of predicted steps).
    pub dt: f64,
    /// Fold the linear read-out/embedding chain into the recurrence.
    pub fold_decoder: bool,
    /// [`KiGanConfig::cv_residual`]: the decoder's output corrects constant velocity.
    pub cv_residual: bool,
    /// [`KiGanConfig::cv_anchor`]: observed displacements the constant velocity averages.
    pub cv_anchor: usize,
    /// [`KiGanConfig::noise_scale`]: the noise's standard deviation in [`KiGan::decode`].
    pub noise_scale: f32,
    /// [`KiGanConfig::cv_sample`]: the last of `K ≥ 2` samples is constant velocity.
    pub cv_sample: bool,
    /// [`KiGanConfig::cpu_threads`]: 0 = as many as the process may use, 1 = one.
    pub cpu_threads: usize,
}

/// Fewest decoder rows (samples × agents) worth a thread of their own.
const MIN_ROWS_PER_THREAD: usize = 32;
/// Fewest agent rows (scenes × agents) for which the trajectory, motion and traffic
/// encoders run on threads of their own (below it one thread is faster; see the pooling's
/// `MIN_QUERIES_PER_THREAD`).
const MIN_ROWS_FOR_THREADED_ENCODERS: usize = 16;

/// Everything the decoder needs about a batch of scenes, independent of the noise.
#[derive(Debug, Clone)]
pub struct EncodedScene<B: Backend> {
    /// `[B, A, decoder_hidden − Z]` output of the context MLP.
    pub context: Tensor<B, 3>,
    /// `[B, A, 2]` last observed positions.
    pub last_pos: Tensor<B, 3>,
    /// `[B, A, 2]` last observed displacements.
    pub last_disp: Tensor<B, 3>,
    /// `[B, A, 2]` the displacement constant velocity extrapolates: the mean of the last
    /// `cv_anchor` observed ones (`last_disp` when that is 1 or the decoder does not
    /// correct constant velocity).
    pub cv_disp: Tensor<B, 3>,
    /// `[B, A]` agent mask.
    pub mask: Tensor<B, 2>,
    /// `[B, A, A]` VAP-Net attention of the initial pooling, if any.
    pub attention: Option<Tensor<B, 3>>,
}

/// Generator output.
#[derive(Debug, Clone)]
pub struct GeneratorOutput<B: Backend> {
    /// `[K, B, A, P, 2]` absolute future positions (m); zeros for padding slots.
    pub positions: Tensor<B, 5>,
    /// `[B, A, A]` attention weights of the initial VAP-Net pooling (tests, plots).
    pub attention: Option<Tensor<B, 3>>,
}

impl KiGanConfig {
    /// Builds the generator after validating the configuration.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Result<KiGan<B>, ModelError> {
        self.validate()?;
        let (e, h_dec) = (self.embedding_dim, self.decoder_hidden);
        let encoder = AgentEncoderConfig::new(e, self.encoder_hidden)
            .with_use_motion(self.use_motion)
            .with_use_physical(self.use_physical)
            .init(device);
        let traffic = self
            .use_traffic
            .then(|| TrafficEncoderConfig::new(e, self.encoder_hidden).init(device));
        let pool = PoolingConfig::from_model(self, self.combined_dim()).init(device);
        let context = MlpConfig::new(vec![
            self.context_dim(),
            self.mlp_dim,
            h_dec - self.noise_dim,
        ])
        .init(device);
        let (step_pool, step_mlp) = if self.pool_every_step {
            let step_pool = PoolingConfig::from_model(self, h_dec).init(device);
            let step_mlp = step_pool.as_ref().map(|_| {
                MlpConfig::new(vec![h_dec + self.bottleneck_dim, self.mlp_dim, h_dec]).init(device)
            });
            (step_pool, step_mlp)
        } else {
            (None, None)
        };
        Ok(materialize(KiGan {
            encoder,
            traffic,
            pool,
            context,
            dec_embed: LinearConfig::new(2, e).init(device),
            dec_lstm: FusedLstmConfig::new(e, h_dec).init(device),
            dec_out: LinearConfig::new(h_dec, 2).init(device),
            step_pool,
            step_mlp,
            pred_len: self.pred_len,
            noise_dim: self.noise_dim,
            noise_per_scene: self.noise_mix == NoiseMix::Scene,
            dt: self.dt,
            fold_decoder: self.fold_decoder,
            cv_residual: self.cv_residual,
            cv_anchor: self.cv_anchor,
            noise_scale: self.noise_scale as f32,
            cv_sample: self.cv_sample,
            cpu_threads: self.cpu_threads,
        }))
    }
}

/// `[1, 2, …, P]`: the step counts of a constant-velocity extrapolation.
fn step_counts<B: Backend>(p: usize, device: &B::Device) -> Tensor<B, 1> {
    Tensor::<B, 1, Int>::arange(1..p as i64 + 1, device).float()
}

/// Draws `z ~ N(0, 1)` of shape `[K, B, A, Z]` on the host from `rng` (row-major, so a
/// seed fixes every sample) and uploads it.
pub fn sample_noise<B: Backend>(
    shape: [usize; 4],
    rng: &mut StdRng,
    device: &B::Device,
) -> Tensor<B, 4> {
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// The per-call constants of the folded decoder recurrence.
struct FoldedDecoder<'a, B: Backend> {
    /// `[1, 4H]` gate activation scale for step 0.
    scale0: &'a Tensor<B, 2>,
    /// `[H, 4H]` folded recurrent matrix (scaled), prepared for the matmul precision.
    w_rec: &'a Rhs<B, 2>,
    /// `[1, 4H]` folded bias (scaled).
    b_rec: &'a Tensor<B, 2>,
    /// `[H, 2]` read-out, prepared.
    wo: &'a Rhs<B, 2>,
    /// `[2]` read-out bias.
    bo: Option<&'a Tensor<B, 1>>,
    /// `P`.
    steps: usize,
    /// `H`.
    hidden: usize,
}

/// Runs the folded decoder recurrence on a block of rows.
///
/// # Shapes
/// - `gates0`: `[n, 4H]` unscaled step-0 gate pre-activations, `pos`: `[n, 2]`
/// - output: `[n, P, 2]` absolute positions
fn folded_rows<B: Backend>(
    gates0: Tensor<B, 2>,
    pos: Tensor<B, 2>,
    c: FoldedDecoder<'_, B>,
) -> Tensor<B, 3> {
    let [n, _] = gates0.dims();
    let cell0 = Tensor::zeros([n, c.hidden], &gates0.device());
    let mut state = lstm_cell_scaled(gates0 * c.scale0.clone(), cell0, c.hidden);
    let mut hiddens = Vec::with_capacity(c.steps);
    hiddens.push(state.hidden.clone());
    for _ in 1..c.steps {
        let recurrent = matmul_prepared(state.hidden.clone(), c.w_rec); // [n,4H]
        state = match kernels::lstm_cell_sum(&recurrent, c.b_rec, &state.cell, c.hidden, true) {
            Some(next) => next, // one launch for the bias, the activations and the update
            None => lstm_cell_scaled(recurrent + c.b_rec.clone(), state.cell, c.hidden),
        };
        hiddens.push(state.hidden.clone());
    }
    // One read-out for all steps: [n,P,H]·[H,2] → [n,P,2], then cumulative sum.
    let steps = affine_prepared(Tensor::stack::<3>(hiddens, 1), c.wo, c.bo.cloned());
    steps.cumsum(1) + pos.unsqueeze_dim::<3>(1) // [n,P,2]
}

/// SplitMix64's finaliser: a bijective mix of 64 bits.
fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Noise `[K, B, A, Z]` (row-major) that depends only on `seed`, each scene's
/// [`HostBatch::noise_keys`] entry and each agent's rank among the scene's real agents,
/// never on the batch around it: real agent `j` of a scene with key `key` gets its
/// `K × Z` values from `StdRng::seed_from_u64(mix(seed, key, j))`, and padding slots get
/// zeros. So a scene gets the same samples alone, in any batch, padded to any width, and
/// the first `K` samples of a larger `K` equal those of the smaller one. With
/// [`NoiseMix::Scene`] every real agent of a scene gets the values of rank 0.
pub fn keyed_noise(
    batch: &HostBatch,
    k: usize,
    noise_dim: usize,
    mix: NoiseMix,
    seed: u64,
) -> Vec<f32> {
    let (b, a, z) = (batch.scenes, batch.agents, noise_dim);
    let mut out = vec![0.0f32; k * b * a * z];
    if z == 0 {
        return out;
    }
    let mut shared = vec![0.0f32; k * z];
    for bi in 0..b {
        let scene = mix64(seed ^ mix64(batch.noise_keys[bi]));
        let rng_of = |rank: u64| StdRng::seed_from_u64(mix64(scene ^ mix64(rank.wrapping_add(1))));
        if mix == NoiseMix::Scene {
            let mut rng = rng_of(0);
            shared
                .iter_mut()
                .for_each(|v| *v = StandardNormal.sample(&mut rng));
        }
        let mut rank = 0u64;
        for ai in 0..a {
            if batch.mask[bi * a + ai] == 0.0 {
                continue;
            }
            // Per agent: its own stream; per scene: the block drawn above.
            let mut rng = (mix == NoiseMix::Agent).then(|| rng_of(rank));
            rank += 1;
            for kk in 0..k {
                let i = ((kk * b + bi) * a + ai) * z;
                let dst = &mut out[i..i + z];
                match &mut rng {
                    Some(rng) => dst.iter_mut().for_each(|v| *v = StandardNormal.sample(rng)),
                    None => dst.copy_from_slice(&shared[kk * z..(kk + 1) * z]),
                }
            }
        }
    }
    out
}

impl<B: Backend> KiGan<B> {
    /// Runs the encoders, the initial pooling and the context MLP (once per scene).
    ///
    /// # Shapes
    /// - `batch`: `B` scenes × `A` agents × `T` frames (see [`SceneBatch`])
    /// - output: `context [B,A,H_dec−Z]`, `last_pos`/`last_disp [B,A,2]`, `mask [B,A]`,
    ///   `attention [B,A,A]`
    pub fn encode(&self, batch: &SceneBatch<B>) -> EncodedScene<B> {
        let (b, a, _) = batch.dims();
        // The encoders run side by side only where they have rows enough to pay for it.
        let threads = if b * a < MIN_ROWS_FOR_THREADED_ENCODERS {
            1
        } else {
            cpu_threads::<B>(self.cpu_threads, &batch.mask.device())
        };
        let disp = batch.displacements(); // [B,A,T-1,2]
        let [_, _, l, _] = disp.dims();
        let last_disp = disp.clone().narrow(2, l - 1, 1).reshape([b, a, 2]);
        // Only the correcting decoder extrapolates it.
        let n = self.cv_anchor.clamp(1, l);
        let cv_disp = if n == 1 || !self.cv_residual {
            last_disp.clone()
        } else {
            disp.clone()
                .narrow(2, l - n, n)
                .sum_dim(2)
                .reshape([b, a, 2])
                / n as f32
        }; // [B,A,2]
        let encode_agents = |disp| {
            self.encoder.forward_threaded(
                disp,
                batch.obs_motion.clone(),
                batch.class.clone(),
                batch.size.clone(),
                threads,
            ) // [B,A,C]
        };
        let (combined, traffic) = match &self.traffic {
            // The scene's signal encoder runs beside the agent encoders.
            Some(traffic) if threads > 1 => std::thread::scope(|scope| {
                let phase = batch.phase.clone();
                let handle = scope.spawn(move || traffic.forward(phase));
                let combined = encode_agents(disp);
                match handle.join() {
                    Ok(t) => (combined, Some(t)),
                    Err(panic) => std::panic::resume_unwind(panic),
                }
            }),
            traffic => (
                encode_agents(disp),
                traffic.as_ref().map(|t| t.forward(batch.phase.clone())),
            ),
        };
        let last_pos = batch.last_xy(); // [B,A,2]

        let mut parts = Vec::with_capacity(3);
        let mut attention = None;
        if let Some(pool) = &self.pool {
            let out = pool.forward(PoolInput {
                pos: last_pos.clone(),
                vel: batch.last_velocity(),
                hidden: combined.clone(),
                mask: batch.mask.clone(),
            });
            parts.push(out.pooled); // [B,A,D_b]
            attention = out.attention;
        }
        parts.push(combined);
        if let Some(t) = traffic {
            // [B,H]
            let [_, h] = t.dims();
            parts.push(t.unsqueeze_dim::<3>(1).expand([b, a, h])); // [B,A,H]
        }
        let context = self.context.forward(Tensor::cat(parts, 2)); // [B,A,H_dec−Z]
        EncodedScene {
            context,
            last_pos,
            last_disp,
            cv_disp,
            mask: batch.mask.clone(),
            attention,
        }
    }

    /// Decodes `K` samples per agent; `noise` is `[K, B, A, Z]`. With
    /// [`KiGan::cv_sample`] and `K ≥ 2` the decoder runs for the first `K − 1` noise
    /// vectors only and the last sample is constant velocity.
    ///
    /// # Shapes
    /// - `encoded`: from [`KiGan::encode`] on `B` scenes of `A` agents
    /// - `noise`: `[K, B, A, Z]`
    /// - output: `positions [K, B, A, P, 2]`
    pub fn decode(
        &self,
        encoded: &EncodedScene<B>,
        noise: Tensor<B, 4>,
    ) -> Result<GeneratorOutput<B>, ModelError> {
        let [b, a, _] = encoded.context.dims();
        let [k, nb, na, z] = noise.dims();
        if (nb, na, z) != (b, a, self.noise_dim) || k == 0 {
            return Err(ModelError::Shape {
                what: "noise",
                expected: vec![k.max(1), b, a, self.noise_dim],
                got: vec![k, nb, na, z],
            });
        }
        if !(self.cv_sample && k >= 2) {
            return Ok(self.decode_checked(encoded, noise));
        }
        let out = self.decode_checked(encoded, noise.narrow(0, 0, k - 1));
        let p = self.pred_len;
        let cv = encoded.last_pos.clone().unsqueeze_dim::<4>(2)
            + encoded.last_disp.clone().unsqueeze_dim::<4>(2)
                * step_counts::<B>(p, &encoded.mask.device()).reshape([1, 1, p, 1]); // [B,A,P,2]
        let mask = encoded.mask.clone().reshape([b, a, 1, 1]);
        Ok(GeneratorOutput {
            positions: Tensor::cat(vec![out.positions, (cv * mask).unsqueeze_dim::<5>(0)], 0),
            attention: out.attention,
        })
    }

    /// [`KiGan::decode`] of every noise vector, its shapes checked.
    fn decode_checked(&self, encoded: &EncodedScene<B>, noise: Tensor<B, 4>) -> GeneratorOutput<B> {
        let [b, a, hc] = encoded.context.dims();
        let [k, _, _, z] = noise.dims();
        let n = k * b * a;
        let p = self.pred_len;
        let h_dec = self.dec_lstm.d_hidden;
        let rep = |x: &Tensor<B, 3>| {
            let [_, _, d] = x.dims();
            x.clone()
                .unsqueeze_dim::<4>(0)
                .expand([k, b, a, d])
                .reshape([n, d]) // [N,d]
        };
        let noise_flat = (z > 0).then(|| {
            let nf = noise.reshape([n, z]); // [N,Z]
            if self.noise_scale == 1.0 {
                nf
            } else {
                nf * self.noise_scale
            }
        });
        let device = encoded.context.device();
        let pos = rep(&encoded.last_pos); // [N,2]

        if self.fold_decoder && self.step_pool.is_none() {
            // disp_t = h_t·W_o + b_o and gates_x(t+1) = (disp_t·W_e + b_e)·W_x + b_x, so
            // gates(t+1) = h_t·(W_h + W_o·W_e·W_x) + (b_o·W_e·W_x + b_e·W_x + b_x).
            let wx = self.dec_lstm.input.weight.val(); // [E,4H]
            let we = self.dec_embed.weight.val(); // [2,E]
            let wo = self.dec_out.weight.val(); // [H,2]
            let bo = self
                .dec_out
                .bias
                .as_ref()
                .map(|b| b.val().unsqueeze_dim::<2>(0)); // [1,2]
            let be = self
                .dec_embed
                .bias
                .as_ref()
                .map(|b| b.val().unsqueeze_dim::<2>(0)); // [1,E]
            let bx = self
                .dec_lstm
                .input
                .bias
                .as_ref()
                .map(|b| b.val().unsqueeze_dim::<2>(0)); // [1,4H]
            let we_wx = matmul(we, wx.clone()); // [2,4H]
            let w_rec = self.dec_lstm.hidden.weight.val() + matmul(wo.clone(), we_wx.clone()); // [H,4H]
            let mut b_rec: Tensor<B, 2> = Tensor::zeros([1, 4 * h_dec], &device);
            if let Some(bo) = bo.clone() {
                b_rec = b_rec + matmul(bo, we_wx.clone());
            }
            if let Some(be) = be {
                b_rec = b_rec + matmul(be, wx);
            }
            if let Some(bx) = bx {
                b_rec = b_rec + bx;
            }
            // The activation's column scale goes into the matrices too (one pass less per step).
            let scale = self.dec_lstm.gate_scale(&device).unsqueeze_dim::<2>(0); // [1,4H]
            let (w_rec, b_rec) = (w_rec * scale.clone(), b_rec * scale);
            // Split once per call (not per step) under exact matmul precision.
            let (w_rec, wo) = (Rhs::new(w_rec), Rhs::new(wo));
            // Step 0 from the last observed displacement. Everything but the noise is the
            // same for the K samples of an agent, so the step-0 gates are computed per
            // agent and only `z·W_h[z rows]` per sample:
            // gates(0) = emb(d_T)·W_x + b_x + ctx·W_h[ctx rows] + z·W_h[z rows].
            let wh = self.dec_lstm.hidden.weight.val(); // [H,4H]
            let per_agent = self
                .dec_lstm
                .input_gates(linear(&self.dec_embed, encoded.last_disp.clone())) // [B,A,4H]
                + affine(encoded.context.clone(), wh.clone().narrow(0, 0, hc), None); // [B,A,4H]
            let mut gates0 = rep(&per_agent); // [N,4H]
            if let Some(nf) = &noise_flat {
                gates0 = gates0 + matmul(nf.clone(), wh.narrow(0, hc, z)); // [N,Z]·[Z,4H]
            }
            let scale0 = self.dec_lstm.gate_scale(&device).unsqueeze_dim::<2>(0); // [1,4H]
            let bo = bo.map(|b| b.squeeze_dim::<1>(0)); // [2]
            // Rows are independent: on a CPU backend, blocks of rows run on their own
            // threads, each exactly as the whole batch would on one.
            let threads = cpu_threads::<B>(self.cpu_threads, &device);
            let blocks = split_rows(n, threads, MIN_ROWS_PER_THREAD);
            let run = |(start, len): (usize, usize)| {
                let (g0, pos) = if blocks.len() == 1 {
                    (gates0.clone(), pos.clone())
                } else {
                    (
                        gates0.clone().narrow(0, start, len),
                        pos.clone().narrow(0, start, len),
                    )
                };
                folded_rows(
                    g0,
                    pos,
                    FoldedDecoder {
                        scale0: &scale0,
                        w_rec: &w_rec,
                        b_rec: &b_rec,
                        wo: &wo,
                        bo: bo.as_ref(),
                        steps: p,
                        hidden: h_dec,
                    },
                )
            };
            let mut parts = par_map(blocks.clone(), run);
            let mut abs = if parts.len() == 1 {
                parts.pop().expect("one block")
            } else {
                Tensor::cat(parts, 0)
            }; // [N,P,2]
            if self.cv_residual {
                // + t·d̄ for t = 1..=P (d̄: the mean of the last `cv_anchor` displacements).
                let steps = step_counts::<B>(p, &device).reshape([1, p, 1]); // [1,P,1]
                abs = abs + rep(&encoded.cv_disp).unsqueeze_dim::<3>(1) * steps; // [N,P,2]
            }
            return self.finish(abs, encoded, k);
        }

        // Reference path (and the one that can re-pool): h0 = [context ; z], c0 = 0.
        let ctx = rep(&encoded.context); // [N,H_dec−Z]
        let h0 = match noise_flat {
            Some(nf) => Tensor::cat(vec![ctx, nf], 1),
            None => ctx,
        }; // [N,H_dec]
        let mut state = LstmCellState {
            hidden: h0,
            cell: Tensor::zeros([n, h_dec], &device),
        };
        let mut pos = pos;
        let mut disp = rep(&encoded.last_disp); // [N,2]
        // The constant-velocity part of each step (zero unless `cv_residual`).
        let cv_step = self.cv_residual.then(|| rep(&encoded.cv_disp)); // [N,2]
        let mut positions = Vec::with_capacity(p);
        let step_mask = encoded
            .mask
            .clone()
            .unsqueeze_dim::<3>(0)
            .expand([k, b, a])
            .reshape([k * b, a]); // [K·B,A]
        // Weights prepared once for all steps (split under exact matmul precision).
        let bias = |l: &Linear<B>| l.bias.as_ref().map(|b| b.val());
        let w_embed = Rhs::new(self.dec_embed.weight.val());
        let w_x = Rhs::new(self.dec_lstm.input.weight.val());
        let w_h = self.dec_lstm.recurrent_weight();
        let w_out = Rhs::new(self.dec_out.weight.val());
        for _ in 0..p {
            let emb = affine_prepared(disp, &w_embed, bias(&self.dec_embed)); // [N,E]
            let gx = affine_prepared(emb, &w_x, bias(&self.dec_lstm.input)); // [N,4H]
            state = self.dec_lstm.step_prepared(gx, Some(state), &w_h);
            disp = affine_prepared(state.hidden.clone(), &w_out, bias(&self.dec_out)); // [N,2]
            let step = match &cv_step {
                Some(cv) => disp.clone() + cv.clone(),
                None => disp.clone(),
            }; // [N,2]
            pos = pos + step.clone();
            positions.push(pos.clone());
            if let (Some(pool), Some(mlp)) = (&self.step_pool, &self.step_mlp) {
                let out = pool.forward(PoolInput {
                    pos: pos.clone().reshape([k * b, a, 2]),
                    vel: step.div_scalar(self.dt).reshape([k * b, a, 2]),
                    hidden: state.hidden.clone().reshape([k * b, a, h_dec]),
                    mask: step_mask.clone(),
                });
                let [_, _, db] = out.pooled.dims();
                let merged = Tensor::cat(vec![state.hidden, out.pooled.reshape([n, db])], 1); // [N,H_dec+D_b]
                state.hidden = mlp.forward(merged); // [N,H_dec]
            }
        }
        let abs = Tensor::stack::<3>(positions, 1); // [N,P,2]
        self.finish(abs, encoded, k)
    }

    /// `[N,P,2]` → `[K,B,A,P,2]`, padding slots zeroed.
    fn finish(&self, abs: Tensor<B, 3>, encoded: &EncodedScene<B>, k: usize) -> GeneratorOutput<B> {
        let [b, a] = encoded.mask.dims();
        let p = self.pred_len;
        let mask = encoded.mask.clone().reshape([1, b, a, 1, 1]);
        GeneratorOutput {
            positions: abs.reshape([k, b, a, p, 2]) * mask,
            attention: encoded.attention.clone(),
        }
    }

    /// Pools over each agent's `k` nearest agents (0 = all), at encoding and at every
    /// decoder step: a served neighbourhood for a model trained with any (see
    /// [`KiGanConfig::pool_neighbours`]). A model without pooling is unchanged.
    pub fn set_pool_neighbours(&mut self, k: usize) -> Result<(), ModelError> {
        for pool in [&mut self.pool, &mut self.step_pool].into_iter().flatten() {
            pool.set_neighbours(k)?;
        }
        Ok(())
    }

    /// `encode` then `decode`.
    ///
    /// # Shapes
    /// - `batch`: `B × A × T`; `noise`: `[K, B, A, Z]`
    /// - output: `positions [K, B, A, P, 2]`, `attention [B, A, A]`
    pub fn forward(
        &self,
        batch: &SceneBatch<B>,
        noise: Tensor<B, 4>,
    ) -> Result<GeneratorOutput<B>, ModelError> {
        let encoded = self.encode(batch);
        self.decode(&encoded, noise)
    }

    /// `forward` with `K` noise samples drawn from `rng` by [`sample_noise`]: `[K, B, A,
    /// Z]`, or `[K, B, 1, Z]` broadcast over the agents when the noise is per scene.
    ///
    /// # Shapes
    /// - output: `positions [K, B, A, P, 2]`
    pub fn sample(
        &self,
        batch: &SceneBatch<B>,
        k: usize,
        rng: &mut StdRng,
    ) -> Result<GeneratorOutput<B>, ModelError> {
        let (b, a, _) = batch.dims();
        let z = self.noise_dim;
        let device = batch.mask.device();
        let noise = if self.noise_per_scene {
            sample_noise([k, b, 1, z], rng, &device).expand([k, b, a, z])
        } else {
            sample_noise([k, b, a, z], rng, &device)
        };
        self.forward(batch, noise)
    }

    /// Who shares a noise vector, as [`keyed_noise`] takes it.
    pub fn noise_mix(&self) -> NoiseMix {
        if self.noise_per_scene {
            NoiseMix::Scene
        } else {
            NoiseMix::Agent
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::batch::HostBatch;
    use crate::config::{Pooling, VelocitySource};
    use burn::backend::{Autodiff, NdArray};
    use rand::{Rng, SeedableRng};

    type B = NdArray;

    /// A deterministic synthetic batch: agents spread over an intersection-sized area,
    /// moving with assorted velocities, mixed classes and phases; `valid[b]` agents
    /// are real in scene `b`, the rest are padding.
    pub(crate) fn synthetic_batch(
        valid: &[usize],
        agents: usize,
        obs_len: usize,
        seed: u64,
    ) -> HostBatch {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut h = HostBatch::zeroed(valid.len(), agents, obs_len);
        for (b, &nv) in valid.iter().enumerate() {
            for t in 0..obs_len {
                h.phase[b * obs_len + t] = i64::from(1 + (t * 4 / obs_len) as u8 % 5);
            }
            for a in 0..nv {
                let slot = b * agents + a;
                let (x0, y0) = (
                    rng.random_range(-15.0..15.0f32),
                    rng.random_range(-15.0..15.0f32),
                );
                let (vx, vy) = (
                    rng.random_range(-8.0..8.0f32),
                    rng.random_range(-8.0..8.0f32),
                );
                let (ax, ay) = (
                    rng.random_range(-1.0..1.0f32),
                    rng.random_range(-1.0..1.0f32),
                );
                for t in 0..obs_len {
                    let s = t as f32 * 0.1;
                    let i = slot * obs_len + t;
                    h.obs_xy[i * 2] = x0 + vx * s + 0.5 * ax * s * s;
                    h.obs_xy[i * 2 + 1] = y0 + vy * s + 0.5 * ay * s * s;
                    h.obs_motion[i * 4..i * 4 + 4].copy_from_slice(&[
                        vx + ax * s,
                        vy + ay * s,
                        ax,
                        ay,
                    ]);
                }
                h.class[slot] = (a % 7) as i64;
                h.size[slot * 2..slot * 2 + 2]
                    .copy_from_slice(&[2.0 + a as f32 % 5.0, 1.0 + 0.1 * a as f32]);
                h.mask[slot] = 1.0;
            }
        }
        h
    }

    pub(crate) fn test_config() -> KiGanConfig {
        KiGanConfig::small().with_obs_len(6).with_pred_len(5)
    }

    fn to_vec<const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
        t.into_data().to_vec().expect("f32 tensor")
    }

    fn host_noise(shape: [usize; 4], seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..shape.iter().product::<usize>())
            .map(|_| StandardNormal.sample(&mut rng))
            .collect()
    }

    fn noise_tensor(values: Vec<f32>, shape: [usize; 4]) -> Tensor<B, 4> {
        Tensor::from_data(TensorData::new(values, shape), &Default::default())
    }

    /// Variants worth covering in the shape / invariance tests.
    pub(crate) fn variants() -> Vec<KiGanConfig> {
        let base = test_config();
        vec![
            base.clone(),
            base.clone().with_pool_every_step(true),
            base.clone().with_fold_decoder(false),
            base.clone().with_cv_residual(true),
            base.clone()
                .with_cv_residual(true)
                .with_pool_every_step(true),
            base.clone().with_pooling(Pooling::SocialGan),
            base.clone()
                .with_pooling(Pooling::SocialLstm)
                .with_pool_every_step(true),
            base.clone().with_pooling(Pooling::None),
            base.clone().with_noise_mix(NoiseMix::Scene),
            base.clone()
                .with_velocity_source(VelocitySource::Ego)
                .with_pool_include_self(false),
            base.with_use_traffic(false)
                .with_use_motion(false)
                .with_use_physical(false),
        ]
    }

    #[test]
    fn output_shapes() {
        let dev = Default::default();
        for cfg in variants() {
            let model = cfg.init::<B>(&dev).expect("valid config");
            let host = synthetic_batch(&[3, 5], 5, cfg.obs_len, 1);
            let batch = SceneBatch::from_host(&host, &dev).expect("valid batch");
            let mut rng = StdRng::seed_from_u64(0);
            let out = model.sample(&batch, 4, &mut rng).expect("forward");
            assert_eq!(out.positions.dims(), [4, 2, 5, cfg.pred_len, 2], "{cfg}");
            assert_eq!(out.attention.is_some(), cfg.pooling == Pooling::Vap);
            if let Some(att) = out.attention {
                assert_eq!(att.dims(), [2, 5, 5]);
            }
            let v = to_vec(out.positions);
            assert!(v.iter().all(|x| x.is_finite()));
            // Padding slots (scene 0, agents 3 and 4) are zero.
            let per_agent = cfg.pred_len * 2;
            for k in 0..4 {
                for a in 3..5 {
                    let off = ((k * 2) * 5 + a) * per_agent;
                    assert!(v[off..off + per_agent].iter().all(|x| *x == 0.0));
                }
            }
        }
    }

    #[test]
    fn wrong_noise_shape_is_an_error() {
        let dev = Default::default();
        let cfg = test_config();
        let model = cfg.init::<B>(&dev).expect("valid config");
        let batch =
            SceneBatch::from_host(&synthetic_batch(&[2], 2, cfg.obs_len, 1), &dev).expect("batch");
        let noise = Tensor::<B, 4>::zeros([1, 1, 2, cfg.noise_dim + 1], &dev);
        assert!(matches!(
            model.forward(&batch, noise),
            Err(ModelError::Shape { what: "noise", .. })
        ));
        assert!(
            KiGanConfig::new()
                .with_decoder_hidden(8)
                .init::<B>(&dev)
                .is_err()
        );
    }

    /// Extra padding slots (here interleaved with the real agents) leave the real
    /// agents' forecasts unchanged.
    #[test]
    fn padding_changes_nothing() {
        let dev = Default::default();
        for cfg in variants() {
            let model = cfg.init::<B>(&dev).expect("valid config");
            let (k, z, p) = (3, cfg.noise_dim, cfg.pred_len);
            let host = synthetic_batch(&[4], 4, cfg.obs_len, 2);
            let order = [Some(0), None, Some(1), Some(2), None, None, Some(3)];
            let padded = host.remap_agents(&order).expect("remap");
            let noise = host_noise([k, 1, 4, z], 5);
            let mut padded_noise = vec![0.0f32; k * 7 * z];
            for kk in 0..k {
                for (dst, src) in order.iter().enumerate() {
                    if let Some(src) = *src {
                        padded_noise[(kk * 7 + dst) * z..(kk * 7 + dst + 1) * z]
                            .copy_from_slice(&noise[(kk * 4 + src) * z..(kk * 4 + src + 1) * z]);
                    } else {
                        // Padding noise must not matter either.
                        for x in &mut padded_noise[(kk * 7 + dst) * z..(kk * 7 + dst + 1) * z] {
                            *x = 3.0;
                        }
                    }
                }
            }
            let out = to_vec(
                model
                    .forward(
                        &SceneBatch::from_host(&host, &dev).expect("b"),
                        noise_tensor(noise, [k, 1, 4, z]),
                    )
                    .expect("fwd")
                    .positions,
            );
            let out_p = to_vec(
                model
                    .forward(
                        &SceneBatch::from_host(&padded, &dev).expect("b"),
                        noise_tensor(padded_noise, [k, 1, 7, z]),
                    )
                    .expect("fwd")
                    .positions,
            );
            for kk in 0..k {
                for (dst, src) in order.iter().enumerate() {
                    let Some(src) = *src else { continue };
                    for e in 0..p * 2 {
                        let x = out[(kk * 4 + src) * p * 2 + e];
                        let y = out_p[(kk * 7 + dst) * p * 2 + e];
                        assert!((x - y).abs() < 1e-4 * (1.0 + x.abs()), "{cfg}: {x} vs {y}");
                    }
                }
            }
        }
    }

    /// Permuting the agents of a scene permutes the forecasts the same way.
    #[test]
    fn permutation_equivariance() {
        let dev = Default::default();
        for cfg in variants() {
            let model = cfg.init::<B>(&dev).expect("valid config");
            let (k, z, p, a) = (2, cfg.noise_dim, cfg.pred_len, 5);
            let host = synthetic_batch(&[5], a, cfg.obs_len, 3);
            let perm = [3usize, 0, 4, 1, 2];
            let permuted = host.remap_agents(&perm.map(Some)).expect("remap");
            let noise = host_noise([k, 1, a, z], 9);
            let mut pnoise = vec![0.0f32; noise.len()];
            for kk in 0..k {
                for (dst, &src) in perm.iter().enumerate() {
                    pnoise[(kk * a + dst) * z..(kk * a + dst + 1) * z]
                        .copy_from_slice(&noise[(kk * a + src) * z..(kk * a + src + 1) * z]);
                }
            }
            let fwd = |h: &HostBatch, n: Vec<f32>| {
                let out = model
                    .forward(
                        &SceneBatch::from_host(h, &dev).expect("b"),
                        noise_tensor(n, [k, 1, a, z]),
                    )
                    .expect("fwd");
                (to_vec(out.positions), out.attention.map(to_vec))
            };
            let (out, att) = fwd(&host, noise);
            let (out_p, att_p) = fwd(&permuted, pnoise);
            for kk in 0..k {
                for (dst, &src) in perm.iter().enumerate() {
                    for e in 0..p * 2 {
                        let x = out[(kk * a + src) * p * 2 + e];
                        let y = out_p[(kk * a + dst) * p * 2 + e];
                        assert!((x - y).abs() < 1e-4 * (1.0 + x.abs()), "{cfg}: {x} vs {y}");
                    }
                }
            }
            if let (Some(w), Some(wp)) = (att, att_p) {
                for (di, &si) in perm.iter().enumerate() {
                    for (dj, &sj) in perm.iter().enumerate() {
                        assert!((w[si * a + sj] - wp[di * a + dj]).abs() < 1e-5);
                    }
                }
            }
        }
    }

    /// A fixed seed gives identical samples; other noise gives other samples, both
    /// across seeds and across the K samples of one call.
    #[test]
    fn seeded_sampling_is_reproducible() {
        let dev = Default::default();
        let cfg = test_config();
        let model = cfg.init::<B>(&dev).expect("valid config");
        let batch =
            SceneBatch::from_host(&synthetic_batch(&[3], 3, cfg.obs_len, 4), &dev).expect("b");
        let draw = |seed| {
            to_vec(
                model
                    .sample(&batch, 2, &mut StdRng::seed_from_u64(seed))
                    .expect("fwd")
                    .positions,
            )
        };
        let (a1, a2, b1) = (draw(11), draw(11), draw(12));
        assert_eq!(a1, a2);
        let diff = a1
            .iter()
            .zip(&b1)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(diff > 1e-4, "different seeds gave the same samples");
        let half = a1.len() / 2;
        let diff_k = a1[..half]
            .iter()
            .zip(&a1[half..])
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(diff_k > 1e-4, "the K samples are identical");
    }

    /// Folding the decoder's linear chain into the recurrence is exact algebra.
    #[test]
    fn folded_decoder_matches_unfolded() {
        let dev = Default::default();
        let cfg = test_config();
        let folded = cfg.init::<B>(&dev).expect("valid config");
        let mut unfolded = folded.clone();
        unfolded.fold_decoder = false;
        let batch =
            SceneBatch::from_host(&synthetic_batch(&[4, 2], 4, cfg.obs_len, 6), &dev).expect("b");
        let noise = noise_tensor(
            host_noise([3, 2, 4, cfg.noise_dim], 1),
            [3, 2, 4, cfg.noise_dim],
        );
        let x = to_vec(
            folded
                .forward(&batch, noise.clone())
                .expect("fwd")
                .positions,
        );
        let y = to_vec(unfolded.forward(&batch, noise).expect("fwd").positions);
        for (x, y) in x.iter().zip(&y) {
            assert!((x - y).abs() < 1e-4 * (1.0 + x.abs()), "{x} vs {y}");
        }
    }

    /// With `cv_residual` the decoder's output corrects constant velocity: the same
    /// weights give the plain forecast plus `t·d̄` (folded and unfolded alike), and a
    /// read-out of zero gives constant velocity itself, `p_T + t·(p_T − p_{T−n})/n`,
    /// computed here by hand from the batch, for anchors of `n` = 1 and 3 frames.
    #[test]
    fn cv_residual_adds_constant_velocity() {
        let dev = Default::default();
        let cfg = test_config();
        let (obs, pred) = (cfg.obs_len, cfg.pred_len);
        let host = synthetic_batch(&[3, 1], 3, obs, 9);
        let batch = SceneBatch::from_host(&host, &dev).expect("batch");
        let shape = [2, 2, 3, cfg.noise_dim];
        let noise = || noise_tensor(host_noise(shape, 4), shape);
        let plain = cfg.init::<B>(&dev).expect("valid config");
        let run = |m: &KiGan<B>| to_vec(m.forward(&batch, noise()).expect("fwd").positions);
        // The CV step t·d̄ of slot (b, a), step t (1-based), coordinate c, anchor n.
        let cv = |slot: usize, t: usize, c: usize, n: usize| {
            let last = (slot * obs + obs - 1) * 2 + c;
            let d = (host.obs_xy[last] - host.obs_xy[last - 2 * n]) / n as f32;
            (host.obs_xy[last], t as f32 * d)
        };
        for (fold, n) in [(true, 1), (false, 1), (true, 3), (false, 3)] {
            let mut base = plain.clone();
            base.fold_decoder = fold;
            let mut residual = base.clone();
            residual.cv_residual = true;
            residual.cv_anchor = n;
            let (x, y) = (run(&base), run(&residual));
            for (i, (x, y)) in x.iter().zip(&y).enumerate() {
                let (c, t, slot) = (i % 2, i / 2 % pred + 1, i / (2 * pred) % 6);
                let want = if host.mask[slot] == 1.0 {
                    cv(slot, t, c, n).1
                } else {
                    0.0
                };
                assert!(
                    (y - x - want).abs() < 1e-4 * (1.0 + x.abs()),
                    "fold {fold} anchor {n} {i}: {y} − {x} ≠ {want}"
                );
            }
            // Zero read-out: exactly constant velocity.
            let mut zero = residual.clone();
            zero.dec_out = LinearConfig::new(cfg.decoder_hidden, 2)
                .with_initializer(burn::nn::Initializer::Zeros)
                .init(&dev);
            for (i, y) in run(&zero).iter().enumerate() {
                let (c, t, slot) = (i % 2, i / 2 % pred + 1, i / (2 * pred) % 6);
                let want = if host.mask[slot] == 1.0 {
                    let (p, d) = cv(slot, t, c, n);
                    p + d
                } else {
                    0.0
                };
                assert!(
                    (y - want).abs() < 1e-4 * (1.0 + want.abs()),
                    "fold {fold} anchor {n} {i}: {y} ≠ CV {want}"
                );
            }
        }
    }

    /// With `cv_sample` the last of `K` samples is constant velocity from the last
    /// observed displacement, `p_T + t·(p_T − p_{T−1})`, computed here by hand (whatever
    /// the decoder and its anchor), padding slots zero; the other samples are the model's
    /// unchanged, and a single sample is never replaced.
    #[test]
    fn cv_sample_makes_the_last_sample_constant_velocity() {
        let dev = Default::default();
        let cfg = test_config();
        let (obs, pred) = (cfg.obs_len, cfg.pred_len);
        let host = synthetic_batch(&[3, 1], 3, obs, 11);
        let batch = SceneBatch::from_host(&host, &dev).expect("batch");
        let plain = cfg.init::<B>(&dev).expect("valid config");
        for (fold, residual, anchor) in [(true, false, 1), (false, true, 3), (true, true, 3)] {
            let mut base = plain.clone();
            base.fold_decoder = fold;
            base.cv_residual = residual;
            base.cv_anchor = anchor;
            let mut with = base.clone();
            with.cv_sample = true;
            for k in [1, 3] {
                let shape = [k, 2, 3, cfg.noise_dim];
                let run = |m: &KiGan<B>| {
                    to_vec(
                        m.forward(&batch, noise_tensor(host_noise(shape, 6), shape))
                            .expect("fwd")
                            .positions,
                    )
                };
                let (x, y) = (run(&base), run(&with));
                let per_sample = x.len() / k;
                let kept = if k == 1 { k } else { k - 1 };
                assert_eq!(
                    x[..kept * per_sample],
                    y[..kept * per_sample],
                    "fold {fold} K {k}"
                );
                if k == 1 {
                    continue;
                }
                for (i, got) in y[kept * per_sample..].iter().enumerate() {
                    let (c, t, slot) = (i % 2, i / 2 % pred + 1, i / (2 * pred));
                    let want = if host.mask[slot] == 1.0 {
                        let last = (slot * obs + obs - 1) * 2 + c;
                        host.obs_xy[last] + t as f32 * (host.obs_xy[last] - host.obs_xy[last - 2])
                    } else {
                        0.0
                    };
                    assert!(
                        (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                        "fold {fold} residual {residual} {i}: {got} ≠ CV {want}"
                    );
                }
            }
        }
    }

    /// A noise scale `s` is the same as noise `s·z` at scale 1 (folded and unfolded);
    /// at 0 every sample is the same.
    #[test]
    fn noise_scale_multiplies_the_noise() {
        let dev = Default::default();
        let cfg = test_config();
        let host = synthetic_batch(&[3, 2], 3, cfg.obs_len, 5);
        let batch = SceneBatch::from_host(&host, &dev).expect("batch");
        let shape = [3, 2, 3, cfg.noise_dim];
        let z = host_noise(shape, 8);
        let plain = cfg.init::<B>(&dev).expect("valid config");
        for fold in [true, false] {
            let mut one = plain.clone();
            one.fold_decoder = fold;
            let mut scaled = one.clone();
            scaled.noise_scale = 1.5;
            let zs: Vec<f32> = z.iter().map(|v| v * 1.5).collect();
            let want = to_vec(
                one.forward(&batch, noise_tensor(zs, shape))
                    .expect("fwd")
                    .positions,
            );
            let got = to_vec(
                scaled
                    .forward(&batch, noise_tensor(z.clone(), shape))
                    .expect("fwd")
                    .positions,
            );
            for (x, y) in want.iter().zip(&got) {
                assert!(
                    (x - y).abs() < 1e-5 * (1.0 + x.abs()),
                    "fold {fold}: {x} vs {y}"
                );
            }
            scaled.noise_scale = 0.0;
            let out = to_vec(
                scaled
                    .forward(&batch, noise_tensor(z.clone(), shape))
                    .expect("fwd")
                    .positions,
            );
            let per_sample = out.len() / shape[0];
            for k in 1..shape[0] {
                assert_eq!(
                    out[..per_sample],
                    out[k * per_sample..(k + 1) * per_sample],
                    "fold {fold}"
                );
            }
        }
    }

    /// The multi-threaded CPU path (decoder rows, pooling chunks and encoders on worker
    /// threads) computes what the single-threaded one does, to 1e-5 relative, and both
    /// agree with the plain reference path (direct pairwise terms, unfolded decoder, one
    /// thread) to the tolerance of the other reorganisation tests; with padding, several
    /// scenes, pooling once and at every step, on random weights and inputs.
    #[test]
    fn threaded_path_matches_single_threaded_and_reference() {
        let dev = Default::default();
        let mid = KiGanConfig::new()
            .with_embedding_dim(24)
            .with_encoder_hidden(24)
            .with_decoder_hidden(48)
            .with_mlp_dim(96)
            .with_bottleneck_dim(80)
            .with_pool_hidden(40)
            .with_obs_len(8)
            .with_pred_len(6);
        for cfg in [
            mid.clone(),
            mid.clone().with_pool_every_step(true),
            mid.clone().with_pooling(Pooling::SocialGan),
            mid.clone().with_pool_include_self(false),
        ] {
            let threaded = cfg
                .clone()
                .with_cpu_threads(3)
                .init::<B>(&dev)
                .expect("cfg");
            assert_eq!(cpu_threads::<B>(3, &dev), 3, "worker threads");
            let mut single = threaded.clone();
            single.cpu_threads = 1;
            for pool in [&mut single.pool, &mut single.step_pool]
                .into_iter()
                .flatten()
            {
                match pool {
                    PoolingNet::Vap(v) => v.opts.threads = 1,
                    PoolingNet::SocialGan(v) => v.opts.threads = 1,
                    PoolingNet::SocialLstm(_) => {}
                }
            }
            let mut reference = single.clone();
            reference.fold_decoder = false;
            for pool in [&mut reference.pool, &mut reference.step_pool]
                .into_iter()
                .flatten()
            {
                match pool {
                    PoolingNet::Vap(v) => v.opts.pairwise = crate::PairwiseMode::Direct,
                    PoolingNet::SocialGan(v) => v.opts.pairwise = crate::PairwiseMode::Direct,
                    PoolingNet::SocialLstm(_) => {}
                }
            }
            let (k, a) = (7, 23);
            let host = synthetic_batch(&[23, 17], a, cfg.obs_len, 21);
            let batch = SceneBatch::from_host(&host, &dev).expect("b");
            let shape = [k, 2, a, cfg.noise_dim];
            let noise = noise_tensor(host_noise(shape, 4), shape);
            let run = |m: &KiGan<B>| {
                let out = m.forward(&batch, noise.clone()).expect("fwd");
                (to_vec(out.positions), out.attention.map(to_vec))
            };
            let (x, att_x) = run(&threaded);
            let (y, att_y) = run(&single);
            let (r, att_r) = run(&reference);
            assert_eq!(x.len(), k * 2 * a * cfg.pred_len * 2);
            for ((x, y), r) in x.iter().zip(&y).zip(&r) {
                assert!(
                    (x - y).abs() <= 1e-5 * x.abs().max(1.0),
                    "{cfg}: {x} vs {y}"
                );
                assert!(
                    (x - r).abs() < 1e-4 * (1.0 + x.abs()),
                    "{cfg}: {x} vs ref {r}"
                );
            }
            if let (Some(p), Some(q), Some(rr)) = (att_x, att_y, att_r) {
                for ((p, q), rr) in p.iter().zip(&q).zip(&rr) {
                    assert!((p - q).abs() <= 1e-6, "{cfg}: attention {p} vs {q}");
                    assert!((p - rr).abs() <= 1e-5, "{cfg}: attention {p} vs ref {rr}");
                }
            }
        }
    }

    /// Collects `(path, has non-zero gradient)` for every float parameter.
    struct GradCheck<'a, AB: burn::tensor::backend::AutodiffBackend> {
        grads: &'a AB::Gradients,
        path: Vec<String>,
        missing: Vec<String>,
        count: usize,
    }

    impl<AB: burn::tensor::backend::AutodiffBackend> burn::module::ModuleVisitor<AB>
        for GradCheck<'_, AB>
    {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<AB, D>>) {
            self.count += 1;
            let nonzero = param
                .val()
                .grad(self.grads)
                .map(|g| g.abs().max().into_scalar().elem::<f32>() > 0.0)
                .unwrap_or(false);
            if !nonzero {
                self.missing
                    .push(format!("{} {:?}", self.path.join("."), param.val().dims()));
            }
        }
    }

    pub(crate) fn params_without_grad<AB: burn::tensor::backend::AutodiffBackend, M: Module<AB>>(
        module: &M,
        grads: &AB::Gradients,
    ) -> (usize, Vec<String>) {
        let mut v = GradCheck::<AB> {
            grads,
            path: Vec::new(),
            missing: Vec::new(),
            count: 0,
        };
        module.visit(&mut v);
        (v.count, v.missing)
    }

    use burn::tensor::ElementConversion;

    /// Every generator parameter receives a non-zero gradient from the variety loss,
    /// for the default pooling and for each alternative (with and without re-pooling).
    #[test]
    fn every_parameter_gets_a_gradient() {
        type AB = Autodiff<NdArray>;
        let dev = Default::default();
        let base = test_config();
        for cfg in [
            base.clone(),
            base.clone()
                .with_pool_every_step(true)
                .with_fold_decoder(false),
            base.clone()
                .with_pooling(Pooling::SocialGan)
                .with_pool_every_step(true),
            base.clone()
                .with_pooling(Pooling::SocialLstm)
                .with_pool_every_step(true),
        ] {
            let model = cfg.init::<AB>(&dev).expect("valid config");
            // Dense scene so that the occupancy grid has neighbours in its cells.
            let mut host = synthetic_batch(&[6, 4], 6, cfg.obs_len, 8);
            for v in host.obs_xy.iter_mut() {
                *v *= 0.1;
            }
            let batch = SceneBatch::<AB>::from_host(&host, &dev).expect("b");
            let noise = sample_noise(
                [2, 2, 6, cfg.noise_dim],
                &mut StdRng::seed_from_u64(3),
                &dev,
            );
            let out = model.forward(&batch, noise).expect("fwd");
            let truth = Tensor::<AB, 4>::random(
                [2, 6, cfg.pred_len, 2],
                burn::tensor::Distribution::Normal(0.0, 3.0),
                &dev,
            );
            let loss = crate::loss::variety_loss(out.positions, truth, batch.mask.clone());
            let grads = loss.backward();
            let (count, missing) = params_without_grad(&model, &grads);
            assert!(count > 20, "only {count} parameters visited");
            assert!(missing.is_empty(), "{cfg}: no gradient for {missing:?}");
        }
    }

    /// A batch whose scene 0 has two agents with identical inputs (agent 1 a copy of
    /// agent 0), in slots 0 and 1 of 4.
    fn twin_batch(obs_len: usize) -> HostBatch {
        let mut h = synthetic_batch(&[3, 2], 4, obs_len, 21);
        let t = obs_len;
        let (xy, mo) = (h.obs_xy[..t * 2].to_vec(), h.obs_motion[..t * 4].to_vec());
        h.obs_xy[t * 2..t * 4].copy_from_slice(&xy);
        h.obs_motion[t * 4..t * 8].copy_from_slice(&mo);
        h.class[1] = h.class[0];
        let size = [h.size[0], h.size[1]];
        h.size[2..4].copy_from_slice(&size);
        h.noise_keys = vec![3, 4];
        h
    }

    /// Per-scene noise: twins in one scene get the same samples (they see the same
    /// inputs and, without pooling, nothing of each other), per-agent noise gives them
    /// different ones; in both modes the samples of different scenes differ.
    #[test]
    fn scene_noise_is_shared_by_a_scenes_agents() {
        let dev = Default::default();
        let base = test_config().with_pooling(Pooling::None);
        let host = twin_batch(base.obs_len);
        let batch = SceneBatch::<B>::from_host(&host, &dev).expect("valid batch");
        let per = base.pred_len * 2;
        for mix in [NoiseMix::Agent, NoiseMix::Scene] {
            let model = base.clone().with_noise_mix(mix).init::<B>(&dev).unwrap();
            assert_eq!(model.noise_mix(), mix);
            let (k, b, a) = (3, 2, 4);
            let sampled = to_vec(
                model
                    .sample(&batch, k, &mut StdRng::seed_from_u64(5))
                    .unwrap()
                    .positions,
            );
            let keyed = {
                let noise = keyed_noise(&host, k, model.noise_dim, mix, 9);
                let t = noise_tensor(noise, [k, b, a, model.noise_dim]);
                to_vec(model.forward(&batch, t).unwrap().positions)
            };
            for v in [&sampled, &keyed] {
                for kk in 0..k {
                    let at = |bi: usize, ai: usize| {
                        let o = ((kk * b + bi) * a + ai) * per;
                        v[o..o + per].to_vec()
                    };
                    let twins_equal = at(0, 0) == at(0, 1);
                    assert_eq!(twins_equal, mix == NoiseMix::Scene, "{mix:?} sample {kk}");
                    assert_ne!(at(0, 0), at(1, 0));
                }
            }
        }
    }

    /// Keyed scene noise: one `K × Z` block per scene, the same for each of its real
    /// agents wherever they sit, zeros in padding, the same alone as in a batch, and
    /// other than its per-agent draw only for agents after the first.
    #[test]
    fn keyed_scene_noise_is_one_block_per_scene() {
        let (k, z) = (4, 3);
        let mut h = synthetic_batch(&[2, 3], 5, 6, 1);
        // Scene 1's real agents at slots 0, 2 and 4.
        h.mask[5..10].copy_from_slice(&[1.0, 0.0, 1.0, 0.0, 1.0]);
        h.noise_keys = vec![7, 8];
        let noise = keyed_noise(&h, k, z, NoiseMix::Scene, 11);
        let agent = keyed_noise(&h, k, z, NoiseMix::Agent, 11);
        let at = |v: &[f32], kk: usize, bi: usize, ai: usize| {
            let i = ((kk * 2 + bi) * 5 + ai) * z;
            v[i..i + z].to_vec()
        };
        for kk in 0..k {
            assert_eq!(at(&noise, kk, 0, 0), at(&noise, kk, 0, 1));
            assert_eq!(at(&noise, kk, 1, 0), at(&noise, kk, 1, 2));
            assert_eq!(at(&noise, kk, 1, 0), at(&noise, kk, 1, 4));
            assert_ne!(at(&noise, kk, 0, 0), at(&noise, kk, 1, 0));
            assert_eq!(at(&noise, kk, 1, 1), vec![0.0; z]);
            assert_eq!(at(&noise, kk, 0, 4), vec![0.0; z]);
            assert_eq!(at(&noise, kk, 1, 0), at(&agent, kk, 1, 0));
            assert_ne!(at(&noise, kk, 1, 2), at(&agent, kk, 1, 2));
        }
        // Scene 1 alone, in a batch of its own with no padding around.
        let mut alone = HostBatch::zeroed(1, 3, 6);
        alone.mask.fill(1.0);
        alone.noise_keys[0] = h.noise_keys[1];
        let solo = keyed_noise(&alone, k, z, NoiseMix::Scene, 11);
        for kk in 0..k {
            assert_eq!(
                solo[(kk * 3) * z..(kk * 3 + 1) * z],
                at(&noise, kk, 1, 0)[..]
            );
        }
    }
}
