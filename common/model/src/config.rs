//! The one configuration object of the KI-GAN model.
//!
//! Everything that fixes the shape of a parameter lives here, so that a checkpoint's
//! `config.json` is enough to rebuild the exact module tree the weights were saved from.
//! Defaults follow the paper's public code (embedding 64, encoder hidden 64, decoder
//! hidden 128, MLP 1024, bottleneck 1024, noise 8, 12 observed / 12 predicted frames).

use burn::config::Config;

use super::ModelError;

/// Which social pooling the generator uses (the paper's Table 4).
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum Pooling {
    /// KI-GAN's velocity-aware attention pooling (VAP-Net).
    Vap,
    /// Social-GAN's PoolHiddenNet: relative position ⊕ neighbour state → MLP → max.
    SocialGan,
    /// Social-LSTM's occupancy-grid pooling of neighbour states.
    SocialLstm,
    /// No interaction module at all.
    None,
}

/// Whose velocity feeds VAP-Net's attention score `f_att([E_ij; V])`.
///
/// The paper writes `V_i` (the ego agent's velocity). With `Ego`, the velocity term is
/// the same for every neighbour `j` of `i`, so it can only modulate *how* geometry is
/// scored, not single out fast neighbours. `Neighbour` uses `V_j`, which is what the
/// paper's motivation ("faster vehicles are monitored more closely") needs.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum VelocitySource {
    /// `V_i`: the velocity of the agent doing the pooling (the paper's formula).
    Ego,
    /// `V_j`: the velocity of the neighbour being attended to (default).
    Neighbour,
}

/// How the pairwise `[A, A, ·]` terms of the spatial poolings are computed.
///
/// Both give the same numbers up to float rounding (a test checks it); they differ in cost.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum PairwiseMode {
    /// Build `p_j − p_i` as an `[A, A, 2]` tensor, embed it, concatenate and run the
    /// first layers on all `A²` pairs, as the equations read.
    Direct,
    /// Exploit that `f_spatial` and the first layer after it are affine: the first
    /// layer of every pairwise MLP becomes `U_j − U_i + c` with per-agent `U = p·W`,
    /// so only `[A, ·]` matmuls plus a broadcast are needed before the first ReLU.
    Factored,
}

/// Who shares a noise vector `z` in one sample.
///
/// Per-scene minADE (the public code's metric: one sample index for all of a scene's
/// agents) can only be good if sample `k` is a coherent guess for the whole scene. With
/// one `z` per agent the `K` samples of different agents are independent draws, so no
/// single index fits many agents at once; with one `z` per scene (Social-GAN's
/// `noise_mix_type = "global"`) the variety loss per scene can teach the decoder to
/// read `z` as a scene-wide mode. Each agent's own `K` samples have the same marginal
/// law either way, so per-agent minADE loses nothing in principle.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum NoiseMix {
    /// One `z` per sample and agent (older checkpoints).
    Agent,
    /// One `z` per sample and scene, shared by all of the scene's agents.
    Scene,
}

/// Configuration of the KI-GAN generator (and, through
/// [`KiGanConfig::discriminator`], of its discriminator).
#[derive(Config, Debug)]
pub struct KiGanConfig {
    /// Observed frames per agent (`T_obs`).
    #[config(default = 12)]
    pub obs_len: usize,
    /// Predicted frames per agent (`P`).
    #[config(default = 12)]
    pub pred_len: usize,
    /// Seconds between frames (0.1 s for SinD). Used to turn predicted displacements
    /// into velocities when pooling at every decoder step.
    #[config(default = 0.1)]
    pub dt: f64,
    /// Width of every input embedding (displacement, motion, phase, relative position,
    /// velocity).
    #[config(default = 64)]
    pub embedding_dim: usize,
    /// Hidden width of the encoder LSTMs (trajectory, motion, traffic) and of the
    /// physical-attribute encoder's output.
    #[config(default = 64)]
    pub encoder_hidden: usize,
    /// Hidden width of the decoder LSTM.
    #[config(default = 128)]
    pub decoder_hidden: usize,
    /// Hidden width of the decoder-context MLP and of the discriminator's classifier.
    #[config(default = 1024)]
    pub mlp_dim: usize,
    /// Output width of the pooling modules.
    #[config(default = 1024)]
    pub bottleneck_dim: usize,
    /// Hidden width of the pairwise MLP inside VAP-Net / PoolHiddenNet (512 as in
    /// Social-GAN's `mlp_pre_pool`, on which the public KI-GAN code builds). With the
    /// 1024-wide bottleneck this `[A², 512] · [512, 1024]` matmul is the largest single
    /// cost of a forward call on CPU.
    #[config(default = 512)]
    pub pool_hidden: usize,
    /// Size of the noise vector `z ~ N(0, 1)` appended to the decoder's initial state.
    #[config(default = 8)]
    pub noise_dim: usize,
    /// Who shares a noise vector (see [`NoiseMix`]); per agent in older checkpoints.
    #[config(default = "NoiseMix::Agent")]
    pub noise_mix: NoiseMix,
    /// Interaction module.
    #[config(default = "Pooling::Vap")]
    pub pooling: Pooling,
    /// Whose velocity VAP-Net attends with.
    #[config(default = "VelocitySource::Neighbour")]
    pub velocity_source: VelocitySource,
    /// Re-pool at every decoder step with the predicted positions and decoder state
    /// (Social-GAN's `pool_every_timestep`). Off: pool once after encoding.
    #[config(default = false)]
    pub pool_every_step: bool,
    /// Whether agent `i` is one of its own "neighbours" `j` in VAP-Net and
    /// PoolHiddenNet (as in Social-GAN). With it, every real agent has at least one
    /// valid `j`, so the softmax and the max are always over a non-empty set; an
    /// isolated agent then pools its own state. Without it, an agent with no real
    /// neighbour pools to zeros. The occupancy grid never includes the agent itself.
    #[config(default = true)]
    pub pool_include_self: bool,
    /// How the pairwise terms are computed (see [`PairwiseMode`]).
    #[config(default = "PairwiseMode::Factored")]
    pub pairwise: PairwiseMode,
    /// Upper bound on the number of f32 elements of one pairwise intermediate tensor;
    /// larger scenes are pooled in chunks of query agents to bound memory.
    #[config(default = 16777216)]
    pub pool_chunk_elems: usize,
    /// VAP-Net (factored pairwise mode) only: each agent pools over its `k` nearest
    /// agents by last position (itself included when `pool_include_self`) instead of
    /// every agent of the scene, so pooling costs `N·k` pairs instead of `N²`
    /// (Social-LSTM's neighbourhood, as a count). 0 = every agent (the paper). A model
    /// trained with all agents may be served with a neighbourhood: the pooled terms
    /// are then those of the nearest agents only, which changes its forecasts.
    #[config(default = 0)]
    pub pool_neighbours: usize,
    /// Social-LSTM grid: cells per side.
    #[config(default = 4)]
    pub grid_size: usize,
    /// Social-LSTM grid: cell side in metres.
    #[config(default = 2.0)]
    pub grid_cell: f64,
    /// Fold the decoder's "hidden → displacement → embedding → input gates" chain into
    /// the recurrent matrix (exact algebra; only when not pooling at every step).
    #[config(default = true)]
    pub fold_decoder: bool,
    /// Threads one forward call may use on a CPU backend (ndarray, flex; never under
    /// autodiff): 0 = the CPUs the process may run on, 1 = single-threaded (the
    /// reference). The K samples of the decoder and the query agents of the pooling are
    /// split into that many row blocks, and the trajectory and motion encoders run side
    /// by side; every row is computed exactly as on one thread.
    #[config(default = 0)]
    pub cpu_threads: usize,
    /// Decode a correction to constant velocity: sample `k`'s position at step `t` is
    /// `p_T + t·d_T + Σ_{s≤t} r_s`, where `d_T` is the last observed displacement and
    /// `r_s` the decoder's output, instead of `p_T + Σ_{s≤t} r_s` (the paper). With
    /// `r = 0` the forecast is exactly constant velocity, so the network spends its
    /// capacity on what CV gets wrong rather than on reproducing a metre per frame to
    /// the centimetre. Off in older checkpoints.
    #[config(default = false)]
    pub cv_residual: bool,
    /// Observed frames the constant-velocity part of [`Self::cv_residual`] averages:
    /// `d_T` becomes `(p_T − p_{T−n}) / n`, the mean of the last `n` displacements. 1
    /// (the last displacement, older checkpoints) suits smooth tracks; a walker tracked
    /// at 10 Hz sways with each step, which a longer mean does not extrapolate.
    #[config(default = 1)]
    pub cv_anchor: usize,
    /// Standard deviation of the noise `z` the model samples with (1 = as trained).
    /// Below 1 the `K` samples gather near the model's mode: fewer far-off samples for
    /// the best-of-K minimum per agent, more coherent scenes for the minimum per scene
    /// (one sample index for all agents). A serving setting, chosen on validation data.
    #[config(default = 1.0)]
    pub noise_scale: f64,
    /// The last of the `K` samples is constant velocity itself (the last observed
    /// displacement extrapolated, as [`crate::ConstantVelocity`] forecasts), the other
    /// `K − 1` the generator's. A best-of-K forecast then holds the physics prior as one
    /// hypothesis, and the generator, trained so (the variety loss takes the minimum over
    /// all `K`), spends its samples on the futures CV misses. Only with `K ≥ 2`; off in
    /// older checkpoints.
    #[config(default = false)]
    pub cv_sample: bool,
    /// Table 3 ablation: traffic-signal encoder on/off.
    #[config(default = true)]
    pub use_traffic: bool,
    /// Table 3 ablation: motion (velocity, acceleration) encoder on/off.
    #[config(default = true)]
    pub use_motion: bool,
    /// Table 3 ablation: physical-attribute (class, size) encoder on/off.
    #[config(default = true)]
    pub use_physical: bool,
}

impl Default for KiGanConfig {
    fn default() -> Self {
        Self::new()
    }
}

/// Whether a pooling can be limited to each agent's nearest neighbours
/// ([`KiGanConfig::pool_neighbours`]): VAP-Net in factored mode only, the one whose
/// pairwise terms are gathered per agent. The rule for a configuration and for a built
/// model alike.
pub fn neighbourhood_supported(pooling: Pooling, pairwise: PairwiseMode) -> bool {
    pooling == Pooling::Vap && pairwise == PairwiseMode::Factored
}

/// Parses `v` as a `T` in which any top-level field may be missing (it takes its value
/// in `defaults`); unknown fields are an error. What older checkpoints and partial
/// TOML files need.
pub fn merge_with_defaults<T>(defaults: &T, v: serde_json::Value) -> Result<T, serde_json::Error>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
{
    let mut base = serde_json::to_value(defaults)?;
    match (&mut base, v) {
        (serde_json::Value::Object(b), serde_json::Value::Object(given)) => {
            for (k, val) in given {
                if !b.contains_key(&k) {
                    return Err(serde::de::Error::unknown_field(&k, &[]));
                }
                b.insert(k, val);
            }
        }
        (_, other) => return serde_json::from_value(other),
    }
    serde_json::from_value(base)
}

/// Number of signal-phase codes (0 unknown, 1 NS green, 2 NS yellow, 3 all red,
/// 4 EW green, 5 EW yellow).
pub const PHASE_COUNT: usize = 6;

impl KiGanConfig {
    /// Parses a configuration in which any top-level field may be missing: it takes the
    /// paper default. Checkpoints written before a field existed and partial TOML files
    /// (`kigan-train --config`) therefore still load. Unknown fields are an error.
    pub fn from_value_with_defaults(v: serde_json::Value) -> Result<Self, serde_json::Error> {
        merge_with_defaults(&KiGanConfig::new(), v)
    }

    /// A small configuration for tests and quick experiments (16/16/32/64, bottleneck 32).
    pub fn small() -> Self {
        Self::new()
            .with_embedding_dim(16)
            .with_encoder_hidden(16)
            .with_decoder_hidden(32)
            .with_mlp_dim(64)
            .with_bottleneck_dim(32)
            .with_pool_hidden(32)
    }

    /// Width of the per-agent combined feature `trajectory ⊕ motion ⊕ physical`.
    pub fn combined_dim(&self) -> usize {
        self.encoder_hidden * (1 + usize::from(self.use_motion) + usize::from(self.use_physical))
    }

    /// Width of the traffic feature (0 when the traffic encoder is off).
    pub fn traffic_dim(&self) -> usize {
        if self.use_traffic {
            self.encoder_hidden
        } else {
            0
        }
    }

    /// Width of the pooled feature (0 without pooling).
    pub fn pool_dim(&self) -> usize {
        if self.pooling == Pooling::None {
            0
        } else {
            self.bottleneck_dim
        }
    }

    /// Input width of the decoder-context MLP: `pool ⊕ combined ⊕ traffic`.
    pub fn context_dim(&self) -> usize {
        self.pool_dim() + self.combined_dim() + self.traffic_dim()
    }

    /// Configuration of the matching discriminator.
    pub fn discriminator(&self) -> super::discriminator::DiscriminatorConfig {
        super::discriminator::DiscriminatorConfig::new()
            .with_embedding_dim(self.embedding_dim)
            .with_encoder_hidden(self.encoder_hidden)
            .with_mlp_dim(self.mlp_dim)
    }

    /// Rejects configurations that cannot build a working model.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |msg: String| Err(ModelError::InvalidConfig(msg));
        if self.obs_len < 2 {
            return bad(format!("obs_len must be at least 2 (got {})", self.obs_len));
        }
        if !(self.noise_scale.is_finite() && self.noise_scale >= 0.0) {
            return bad(format!(
                "noise_scale must be a finite number ≥ 0 (got {})",
                self.noise_scale
            ));
        }
        if self.cv_anchor < 1 || self.cv_anchor + 1 > self.obs_len {
            return bad(format!(
                "cv_anchor must be between 1 and obs_len − 1 = {} (got {})",
                self.obs_len.saturating_sub(1),
                self.cv_anchor
            ));
        }
        if self.pred_len < 1 {
            return bad("pred_len must be at least 1".into());
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return bad(format!(
                "dt must be a positive number of seconds (got {})",
                self.dt
            ));
        }
        for (name, v) in [
            ("embedding_dim", self.embedding_dim),
            ("mlp_dim", self.mlp_dim),
            ("bottleneck_dim", self.bottleneck_dim),
            ("pool_hidden", self.pool_hidden),
            ("grid_size", self.grid_size),
            ("pool_chunk_elems", self.pool_chunk_elems),
        ] {
            if v == 0 {
                return bad(format!("{name} must be positive"));
            }
        }
        if self.pool_neighbours > 0 && !neighbourhood_supported(self.pooling, self.pairwise) {
            return bad(format!(
                "pool_neighbours = {} needs VAP-Net pooling in factored pairwise mode (got {:?}, {:?})",
                self.pool_neighbours, self.pooling, self.pairwise
            ));
        }
        if self.encoder_hidden < 2 {
            return bad(
                "encoder_hidden must be at least 2 (the physical encoder splits it)".into(),
            );
        }
        if self.decoder_hidden <= self.noise_dim {
            return bad(format!(
                "decoder_hidden ({}) must exceed noise_dim ({})",
                self.decoder_hidden, self.noise_dim
            ));
        }
        if !(self.grid_cell.is_finite() && self.grid_cell > 0.0) {
            return bad(format!(
                "grid_cell must be positive metres (got {})",
                self.grid_cell
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The constant-velocity anchor averages between one and all observed displacements.
    #[test]
    fn cv_anchor_must_fit_the_observation() {
        let c = KiGanConfig::small().with_obs_len(8);
        assert!(c.clone().with_cv_anchor(1).validate().is_ok());
        assert!(c.clone().with_cv_anchor(7).validate().is_ok());
        for bad in [0, 8] {
            let e = c.clone().with_cv_anchor(bad).validate().unwrap_err();
            assert!(e.to_string().contains("cv_anchor"), "{e}");
        }
    }

    /// The noise scale is a finite standard deviation, 0 (the mode alone) included.
    #[test]
    fn noise_scale_must_be_finite_and_not_negative() {
        let c = KiGanConfig::small();
        for ok in [0.0, 0.5, 1.0, 2.0] {
            assert!(c.clone().with_noise_scale(ok).validate().is_ok(), "{ok}");
        }
        for bad in [-0.1, f64::NAN, f64::INFINITY] {
            let e = c.clone().with_noise_scale(bad).validate().unwrap_err();
            assert!(e.to_string().contains("noise_scale"), "{e}");
        }
    }
}
