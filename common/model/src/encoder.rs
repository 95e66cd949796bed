//! The generator's encoders: what each agent did (trajectory), how it moved (motion),
//! what it is (physical attributes) and what the signals said (traffic).
//!
//! KI-GAN's point is that the last three ("knowledge") streams are encoded next to the
//! plain trajectory and concatenated into one per-agent feature; each of them can be
//! switched off for the paper's Table 3 ablation, in which case its module is absent
//! and the combined width shrinks.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::tensor::{Int, Tensor, backend::Backend};

use kigan_data::AgentClass;

use super::config::PHASE_COUNT;
use super::nn::{FusedLstm, FusedLstmConfig, materialize};
use super::precision::linear;

/// Configuration of an [`AgentEncoder`].
#[derive(Config, Debug)]
pub struct AgentEncoderConfig {
    /// Width of the displacement / motion embeddings.
    pub embedding_dim: usize,
    /// Hidden width `H` of each LSTM and of the physical feature.
    pub hidden: usize,
    /// Build the motion encoder.
    #[config(default = true)]
    pub use_motion: bool,
    /// Build the physical-attribute encoder.
    #[config(default = true)]
    pub use_physical: bool,
}

/// Per-agent encoders whose outputs are concatenated into the combined feature
/// `trajectory ⊕ motion ⊕ physical` (each `H` wide).
#[derive(Module, Debug)]
pub struct AgentEncoder<B: Backend> {
    /// Linear embedding of a displacement `(Δx, Δy)`.
    pub traj_embed: Linear<B>,
    /// LSTM over the embedded displacements.
    pub traj_lstm: FusedLstm<B>,
    /// Linear embedding of `(vx, vy, ax, ay)`.
    pub motion_embed: Option<Linear<B>>,
    /// LSTM over the embedded motion states.
    pub motion_lstm: Option<FusedLstm<B>>,
    /// Class embedding, `H/2` wide.
    pub class_embed: Option<Embedding<B>>,
    /// Linear map of `(length, width)`, `H − H/2` wide.
    pub size_embed: Option<Linear<B>>,
}

impl AgentEncoderConfig {
    /// Builds the module.
    pub fn init<B: Backend>(&self, device: &B::Device) -> AgentEncoder<B> {
        let (e, h) = (self.embedding_dim, self.hidden);
        let class_w = h / 2;
        materialize(AgentEncoder {
            traj_embed: LinearConfig::new(2, e).init(device),
            traj_lstm: FusedLstmConfig::new(e, h).init(device),
            motion_embed: self
                .use_motion
                .then(|| LinearConfig::new(4, e).init(device)),
            motion_lstm: self
                .use_motion
                .then(|| FusedLstmConfig::new(e, h).init(device)),
            class_embed: self
                .use_physical
                .then(|| EmbeddingConfig::new(AgentClass::COUNT, class_w).init(device)),
            size_embed: self
                .use_physical
                .then(|| LinearConfig::new(2, h - class_w).init(device)),
        })
    }
}

impl<B: Backend> AgentEncoder<B> {
    /// Encodes every agent slot of every scene.
    ///
    /// # Shapes
    /// - `displacements`: `[B, A, T−1, 2]`
    /// - `motion`: `[B, A, T, 4]`
    /// - `class`: `[B, A]`
    /// - `size`: `[B, A, 2]`
    /// - output: `[B, A, C]` with `C = H · (1 + motion + physical)`
    pub fn forward(
        &self,
        displacements: Tensor<B, 4>,
        motion: Tensor<B, 4>,
        class: Tensor<B, 2, Int>,
        size: Tensor<B, 3>,
    ) -> Tensor<B, 3> {
        self.forward_threaded(displacements, motion, class, size, 1)
    }

    /// [`AgentEncoder::forward`], with the trajectory LSTM on a thread of its own beside
    /// the motion LSTM when `threads > 1` (same numbers: the two are independent).
    ///
    /// # Shapes
    /// As [`AgentEncoder::forward`].
    pub fn forward_threaded(
        &self,
        displacements: Tensor<B, 4>,
        motion: Tensor<B, 4>,
        class: Tensor<B, 2, Int>,
        size: Tensor<B, 3>,
        threads: usize,
    ) -> Tensor<B, 3> {
        let [b, a, l, _] = displacements.dims();
        let n = b * a;
        let mut parts = Vec::with_capacity(3);

        // Trajectory: [N,T-1,2] → [N,T-1,E] → LSTM → [N,H]
        let trajectory = move || {
            let emb = linear(&self.traj_embed, displacements.reshape([n, l, 2]));
            self.traj_lstm.forward(emb).hidden
        };
        // Motion: [N,T,4] → [N,T,E] → LSTM → [N,H]
        let motion_part = |embed: &Linear<B>, lstm: &FusedLstm<B>| {
            let [_, _, t, _] = motion.dims();
            let emb = linear(embed, motion.clone().reshape([n, t, 4]));
            lstm.forward(emb).hidden
        };
        match (&self.motion_embed, &self.motion_lstm) {
            (Some(embed), Some(lstm)) if threads > 1 => std::thread::scope(|scope| {
                let handle = scope.spawn(trajectory);
                let m = motion_part(embed, lstm);
                match handle.join() {
                    Ok(t) => parts.push(t),
                    Err(panic) => std::panic::resume_unwind(panic),
                }
                parts.push(m);
            }),
            (Some(embed), Some(lstm)) => {
                parts.push(trajectory());
                parts.push(motion_part(embed, lstm));
            }
            _ => parts.push(trajectory()),
        }

        // Physical: class [N,1] → [N,1,H/2] → [N,H/2]; size [N,2] → [N,H−H/2]
        if let (Some(class_embed), Some(size_embed)) = (&self.class_embed, &self.size_embed) {
            let c = class_embed.forward(class.reshape([n, 1]));
            let [_, _, cw] = c.dims();
            parts.push(c.reshape([n, cw]));
            parts.push(linear(size_embed, size.reshape([n, 2])));
        }

        let combined = Tensor::cat(parts, 1); // [N,C]
        let [_, c] = combined.dims();
        combined.reshape([b, a, c])
    }
}

/// Configuration of a [`TrafficEncoder`].
#[derive(Config, Debug)]
pub struct TrafficEncoderConfig {
    /// Phase embedding width.
    pub embedding_dim: usize,
    /// LSTM hidden width.
    pub hidden: usize,
}

/// Scene-level traffic-signal encoder: embedding of the phase code of each observed
/// frame, LSTM over the frames. One feature per scene, shared by all its agents.
#[derive(Module, Debug)]
pub struct TrafficEncoder<B: Backend> {
    /// Embedding of the 6 phase codes.
    pub phase_embed: Embedding<B>,
    /// LSTM over the observed frames.
    pub lstm: FusedLstm<B>,
}

impl TrafficEncoderConfig {
    /// Builds the module.
    pub fn init<B: Backend>(&self, device: &B::Device) -> TrafficEncoder<B> {
        materialize(TrafficEncoder {
            phase_embed: EmbeddingConfig::new(PHASE_COUNT, self.embedding_dim).init(device),
            lstm: FusedLstmConfig::new(self.embedding_dim, self.hidden).init(device),
        })
    }
}

impl<B: Backend> TrafficEncoder<B> {
    /// # Shapes
    /// - `phase`: `[B, T]` codes
    /// - output: `[B, H]`
    pub fn forward(&self, phase: Tensor<B, 2, Int>) -> Tensor<B, 2> {
        let emb = self.phase_embed.forward(phase); // [B,T,E]
        self.lstm.forward(emb).hidden
    }
}
