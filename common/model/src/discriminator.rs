//! The adversary: scores whether an agent's observed-plus-future trajectory looks real.
//!
//! Local (per-agent) discriminator as in Social-GAN's `d_type = local`: an LSTM over
//! the embedded displacements of the whole `T + P` trajectory, then an MLP to one
//! logit. It looks at each agent alone; the interaction realism is left to the
//! generator's pooling and the variety loss.
//!
//! Two input choices decide whether it learns at all. Raw displacements in metres are
//! tiny at 10 Hz (a walker moves ~0.13 m a frame), and what gives a generated track
//! away is mostly second order: how each step's displacement changes from the last.
//! An LSTM can only find that by differencing its own inputs, and on a toy that a
//! human sees at a glance (smooth against lightly jittered tracks) it stayed at
//! chance for 600 Adam steps. So the input is each displacement divided by the data's
//! mean displacement ([`DiscriminatorConfig::disp_scale`]) together with its change
//! since the previous step divided by the data's mean change
//! ([`DiscriminatorConfig::accel_scale`]), both of order one on real data.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Tensor, backend::Backend};

use super::nn::{FusedLstm, FusedLstmConfig, Mlp, MlpConfig, materialize};
use super::precision::linear;

/// Configuration of a [`Discriminator`] (see [`super::KiGanConfig::discriminator`]).
#[derive(Config, Debug)]
pub struct DiscriminatorConfig {
    /// Displacement embedding width.
    #[config(default = 64)]
    pub embedding_dim: usize,
    /// LSTM hidden width.
    #[config(default = 64)]
    pub encoder_hidden: usize,
    /// Classifier hidden width.
    #[config(default = 1024)]
    pub mlp_dim: usize,
    /// Displacements are divided by this (m per frame); the trainer sets the mean
    /// displacement of its training data. 1 = raw metres, as older checkpoints have it.
    #[config(default = 1.0)]
    pub disp_scale: f64,
    /// Also feed each step's change of displacement (second difference), divided by
    /// `accel_scale`. Off in older checkpoints.
    #[config(default = false)]
    pub second_differences: bool,
    /// Divisor of the second differences (m per frame²); the trainer sets the mean of
    /// its training data.
    #[config(default = 1.0)]
    pub accel_scale: f64,
}

impl DiscriminatorConfig {
    /// Parses a configuration in which any field may be missing (it takes the default,
    /// which is what checkpoints written before the field existed mean). Unknown
    /// fields are an error.
    pub fn from_value_with_defaults(v: serde_json::Value) -> Result<Self, serde_json::Error> {
        super::config::merge_with_defaults(&DiscriminatorConfig::new(), v)
    }

    /// Input features per step: the displacement, and its change when enabled.
    pub fn input_dim(&self) -> usize {
        if self.second_differences { 4 } else { 2 }
    }
}

/// Per-agent LSTM discriminator producing one real/fake logit per agent.
#[derive(Module, Debug)]
pub struct Discriminator<B: Backend> {
    /// `(Δx, Δy) → E`.
    pub embed: Linear<B>,
    /// LSTM over the `T + P − 1` displacements.
    pub lstm: FusedLstm<B>,
    /// `H → mlp_dim → 1` (ReLU hidden, linear logit).
    pub classifier: Mlp<B>,
    /// `1 / disp_scale`.
    pub disp_gain: f64,
    /// `1 / accel_scale` when second differences are fed, else 0 (none).
    pub accel_gain: f64,
}

impl DiscriminatorConfig {
    /// Builds the module.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Discriminator<B> {
        materialize(Discriminator {
            embed: LinearConfig::new(self.input_dim(), self.embedding_dim).init(device),
            lstm: FusedLstmConfig::new(self.embedding_dim, self.encoder_hidden).init(device),
            classifier: MlpConfig::new(vec![self.encoder_hidden, self.mlp_dim, 1])
                .with_final_relu(false)
                .init(device),
            disp_gain: 1.0 / self.disp_scale.max(1e-9),
            accel_gain: if self.second_differences {
                1.0 / self.accel_scale.max(1e-9)
            } else {
                0.0
            },
        })
    }
}

impl<B: Backend> Discriminator<B> {
    /// Scores full trajectories.
    ///
    /// # Shapes
    /// - `trajectory`: `[M, A, L, 2]` absolute positions, `L = T + P ≥ 2` (any number
    ///   `M` of scene instances, e.g. `B` real ones or `K·B` generated ones)
    /// - output: `[M, A]` logits (higher = more real)
    pub fn forward(&self, trajectory: Tensor<B, 4>) -> Tensor<B, 2> {
        let [m, a, l, _] = trajectory.dims();
        let disp = trajectory.clone().narrow(2, 1, l - 1) - trajectory.narrow(2, 0, l - 1); // [M,A,L-1,2]
        let features = if self.accel_gain > 0.0 && l > 2 {
            // Change of displacement, zero at the first step: [M,A,L-1,2].
            let change = disp.clone().narrow(2, 1, l - 2) - disp.clone().narrow(2, 0, l - 2);
            let change = Tensor::cat(vec![Tensor::zeros([m, a, 1, 2], &disp.device()), change], 2);
            Tensor::cat(
                vec![
                    disp.mul_scalar(self.disp_gain),
                    change.mul_scalar(self.accel_gain),
                ],
                3,
            )
        } else if self.accel_gain > 0.0 {
            Tensor::cat(
                vec![disp.clone().mul_scalar(self.disp_gain), disp.zeros_like()],
                3,
            )
        } else {
            disp.mul_scalar(self.disp_gain)
        };
        let f = features.dims()[3];
        let emb = linear(&self.embed, features.reshape([m * a, l - 1, f])); // [M·A,L-1,E]
        let h = self.lstm.forward(emb).hidden; // [M·A,H]
        self.classifier.forward(h).reshape([m, a])
    }

    /// Joins observed and predicted positions into the trajectory [`forward`](Self::forward) takes.
    ///
    /// # Shapes
    /// - `obs_xy`: `[B, A, T, 2]`, `future`: `[K, B, A, P, 2]`
    /// - output: `[K·B, A, T + P, 2]`
    pub fn join(obs_xy: Tensor<B, 4>, future: Tensor<B, 5>) -> Tensor<B, 4> {
        let [k, b, a, p, _] = future.dims();
        let [_, _, t, _] = obs_xy.dims();
        let obs = obs_xy.unsqueeze_dim::<5>(0).expand([k, b, a, t, 2]);
        Tensor::cat(vec![obs, future], 3).reshape([k * b, a, t + p, 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generator::tests::params_without_grad;
    use burn::backend::{Autodiff, NdArray};
    use burn::tensor::Distribution;

    #[test]
    fn scores_have_agent_shape_and_every_parameter_learns() {
        type AB = Autodiff<NdArray>;
        let dev = Default::default();
        let d = DiscriminatorConfig::new()
            .with_embedding_dim(8)
            .with_encoder_hidden(8)
            .with_mlp_dim(16)
            .init::<AB>(&dev);
        let obs = Tensor::<AB, 4>::random([2, 3, 4, 2], Distribution::Normal(0.0, 5.0), &dev);
        let fut = Tensor::<AB, 5>::random([2, 2, 3, 5, 2], Distribution::Normal(0.0, 5.0), &dev);
        let traj = Discriminator::join(obs, fut);
        assert_eq!(traj.dims(), [4, 3, 9, 2]);
        let scores = d.forward(traj);
        assert_eq!(scores.dims(), [4, 3]);
        let mask = Tensor::<AB, 2>::ones([4, 3], &dev);
        let loss = crate::loss::discriminator_loss(scores.clone(), -scores, mask);
        let grads = loss.backward();
        let (count, missing) = params_without_grad(&d, &grads);
        assert_eq!(count, 9);
        assert!(missing.is_empty(), "{missing:?}");
    }
}
