//! Training losses and evaluation metrics, shared by the trainer and the evaluation so
//! that "ADE" means one thing everywhere.
//!
//! * [`variety_loss`]: Social-GAN's best-of-K L2 loss (per agent, min over K); its
//!   parts [`sample_errors`] → [`best_of_k`], and [`mean_of_k`] over the same errors;
//! * [`generator_adversarial_loss`] / [`discriminator_loss`]: binary cross-entropy on
//!   the discriminator's logits, numerically stable, masked;
//! * [`ade_fde`], [`min_ade_fde`], [`displacement_errors`]: the displacement metric
//!   (minADE / minFDE over K) on host data, the one every consumer uses.

use burn::tensor::activation::relu;
use burn::tensor::{Tensor, backend::Backend};

/// Best-of-K variety loss: for every real agent, the smallest over the `K` samples of
/// the squared L2 error summed over the horizon and both coordinates
/// (`Σ_t ‖ŷ_t − y_t‖²`, Social-GAN's `l2_loss(mode="raw")`), averaged over real agents.
///
/// # Shapes
/// - `pred`: `[K, B, A, P, 2]`, `truth`: `[B, A, P, 2]`, `mask`: `[B, A]`
/// - output: `[1]`
pub fn variety_loss<B: Backend>(
    pred: Tensor<B, 5>,
    truth: Tensor<B, 4>,
    mask: Tensor<B, 2>,
) -> Tensor<B, 1> {
    let [k, b, a, _, _] = pred.dims();
    let err = (pred - truth.unsqueeze_dim::<5>(0))
        .square()
        .sum_dims_squeeze::<3, usize>(&[3, 4]); // [K,B,A]
    debug_assert_eq!(err.dims(), [k, b, a]);
    let best = err.min_dim(0).reshape([b, a]); // [B,A]
    masked_mean(best, mask)
}

/// How the best-of-K minimum of the variety loss is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VarietyReduction {
    /// The best sample of every agent on its own (min over K per agent).
    #[default]
    Agent,
    /// The best sample of a whole scene (Social-GAN and the public KI-GAN code): the
    /// errors of a scene's agents are summed per sample, the minimum is over K per
    /// scene, and the sum over scenes is divided by the number of real agents.
    Scene,
}

/// What the variety loss compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossSpace {
    /// Absolute future positions (what minADE scores).
    #[default]
    Position,
    /// Per-step displacements, the first from the last observed position (Social-GAN's
    /// `pred_traj_rel` loss).
    Displacement,
}

/// Per-step displacements of a future, the first from `last`.
///
/// # Shapes
/// - `future`: `[K, B, A, P, 2]`, `last`: `[B, A, 2]`
/// - output: `[K, B, A, P, 2]`
fn future_displacements<B: Backend>(future: Tensor<B, 5>, last: Tensor<B, 3>) -> Tensor<B, 5> {
    let [k, b, a, p, _] = future.dims();
    let last = last.reshape([1, b, a, 1, 2]).expand([k, b, a, 1, 2]);
    let prev = Tensor::cat(vec![last, future.clone().narrow(3, 0, p - 1)], 3);
    future - prev
}

/// Every sample's squared L2 error summed over the horizon and both coordinates, in
/// `space`: the one error that [`best_of_k`] (the variety loss) and [`mean_of_k`]
/// reduce, computed once when a step needs both.
///
/// # Shapes
/// - `pred`: `[K, B, A, P, 2]`, `truth`: `[B, A, P, 2]`, `last`: `[B, A, 2]` last
///   observed positions (used by `Displacement`)
/// - output: `[K, B, A]`
pub fn sample_errors<B: Backend>(
    pred: Tensor<B, 5>,
    truth: Tensor<B, 4>,
    last: Tensor<B, 3>,
    space: LossSpace,
) -> Tensor<B, 3> {
    let (pred, truth) = match space {
        LossSpace::Position => (pred, truth),
        LossSpace::Displacement => (
            future_displacements(pred, last.clone()),
            future_displacements(truth.unsqueeze_dim::<5>(0), last).squeeze_dim::<4>(0),
        ),
    };
    (pred - truth.unsqueeze_dim::<5>(0))
        .square()
        .sum_dims_squeeze::<3, usize>(&[3, 4])
}

/// The best-of-K minimum of [`sample_errors`], per agent or per scene, over the real
/// agents: the variety loss.
///
/// # Shapes
/// - `err`: `[K, B, A]`, `mask`: `[B, A]`
/// - output: `[1]`
pub fn best_of_k<B: Backend>(
    err: Tensor<B, 3>,
    mask: Tensor<B, 2>,
    reduction: VarietyReduction,
) -> Tensor<B, 1> {
    let [_, b, a] = err.dims();
    match reduction {
        VarietyReduction::Agent => masked_mean(err.min_dim(0).reshape([b, a]), mask),
        VarietyReduction::Scene => {
            let per_scene = (err * mask.clone().unsqueeze_dim::<3>(0)).sum_dim(2); // [K,B,1]
            let best = per_scene.min_dim(0).reshape([b]); // [B]
            best.sum() / mask.sum().clamp_min(1.0)
        }
    }
}

/// The error of every sample, not only the best: [`sample_errors`] averaged over the
/// `K` samples and the real agents. The variety loss trains only each scene's best
/// sample, so the others may stray as far as they like; a small weight of this term
/// pulls all of them toward the truth and narrows the spread (a one-sample model
/// trained on it alone is a plain L2 regression).
///
/// # Shapes
/// - `err`: `[K, B, A]`, `mask`: `[B, A]`
/// - output: `[1]`
pub fn mean_of_k<B: Backend>(err: Tensor<B, 3>, mask: Tensor<B, 2>) -> Tensor<B, 1> {
    let [_, b, a] = err.dims();
    masked_mean(err.mean_dim(0).reshape([b, a]), mask)
}

/// The variety loss in any of its forms: [`variety_loss`] is `Agent` + `Position`.
///
/// # Shapes
/// - `pred`: `[K, B, A, P, 2]`, `truth`: `[B, A, P, 2]`, `mask`: `[B, A]`,
///   `last`: `[B, A, 2]` last observed positions (used by `Displacement`)
/// - output: `[1]`
pub fn variety_loss_with<B: Backend>(
    pred: Tensor<B, 5>,
    truth: Tensor<B, 4>,
    mask: Tensor<B, 2>,
    last: Tensor<B, 3>,
    reduction: VarietyReduction,
    space: LossSpace,
) -> Tensor<B, 1> {
    best_of_k(sample_errors(pred, truth, last, space), mask, reduction)
}

/// Discriminator accuracy on one side: the share of real agents whose logit is on the
/// side of `label` (`> 0` for real, `< 0` for fake).
///
/// # Shapes
/// - `logits`, `mask`: `[M, A]`
/// - output: `[1]`
pub fn discriminator_accuracy<B: Backend>(
    logits: Tensor<B, 2>,
    mask: Tensor<B, 2>,
    real: bool,
) -> Tensor<B, 1> {
    let hit = if real {
        logits.greater_elem(0.0)
    } else {
        logits.lower_elem(0.0)
    };
    masked_mean(hit.float(), mask)
}

/// `Σ x·m / max(Σ m, 1)` over all elements.
///
/// # Shapes
/// - `x`, `mask`: `[B, A]`
/// - output: `[1]`
fn masked_mean<B: Backend>(x: Tensor<B, 2>, mask: Tensor<B, 2>) -> Tensor<B, 1> {
    let count = mask.clone().sum().clamp_min(1.0);
    (x * mask).sum() / count
}

/// Binary cross-entropy of logits against a constant label, per element:
/// `max(x, 0) − x·y + log(1 + e^{−|x|})`.
fn bce_with_logits<B: Backend>(logits: Tensor<B, 2>, label: f32) -> Tensor<B, 2> {
    relu(logits.clone()) - logits.clone().mul_scalar(label) + logits.abs().neg().exp().log1p()
}

/// Masked mean BCE of logits against a constant label (1 = real, 0 = fake).
///
/// # Shapes
/// - `logits`, `mask`: `[M, A]`
/// - output: `[1]`
pub fn bce_masked<B: Backend>(
    logits: Tensor<B, 2>,
    mask: Tensor<B, 2>,
    label: f32,
) -> Tensor<B, 1> {
    masked_mean(bce_with_logits(logits, label), mask)
}

/// Generator's adversarial loss: BCE of the discriminator's logits on generated
/// trajectories against the "real" label, averaged over real agents.
///
/// # Shapes
/// - `fake_logits`: `[M, A]`, `mask`: `[M, A]`
/// - output: `[1]`
pub fn generator_adversarial_loss<B: Backend>(
    fake_logits: Tensor<B, 2>,
    mask: Tensor<B, 2>,
) -> Tensor<B, 1> {
    masked_mean(bce_with_logits(fake_logits, 1.0), mask)
}

/// Discriminator loss: BCE(real → 1) + BCE(fake → 0), each averaged over real agents.
///
/// # Shapes
/// - `real_logits`, `fake_logits`, `mask`: `[M, A]` (the same scene instances)
/// - output: `[1]`
pub fn discriminator_loss<B: Backend>(
    real_logits: Tensor<B, 2>,
    fake_logits: Tensor<B, 2>,
    mask: Tensor<B, 2>,
) -> Tensor<B, 1> {
    masked_mean(bce_with_logits(real_logits, 1.0), mask.clone())
        + masked_mean(bce_with_logits(fake_logits, 0.0), mask)
}

/// minADE / minFDE over the `K` samples, per real agent and averaged.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplacementErrors {
    /// `(scene, agent)` of each real agent, in batch order.
    pub agents: Vec<(usize, usize)>,
    /// Per real agent: `min_k mean_t ‖ŷ_t − y_t‖` (m).
    pub min_ade: Vec<f64>,
    /// Per real agent: `min_k ‖ŷ_P − y_P‖` (m).
    pub min_fde: Vec<f64>,
    /// Mean of `min_ade` (0 with no agents).
    pub ade: f64,
    /// Mean of `min_fde` (0 with no agents).
    pub fde: f64,
}

/// Why a metric could not be computed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MetricError {
    /// A buffer does not match `K·B·A·P·2` / `B·A·P·2` / `B·A`.
    #[error("{what} has {got} elements, expected {expected}")]
    Length {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// `K` or `P` is zero.
    #[error("{0} must be positive")]
    Empty(&'static str),
}

/// ADE and FDE of one forecast of one agent: the mean and the last of the `p` Euclidean
/// distances between `pred(t)` and `truth(t)`, `t = 0..p`, computed in f64.
///
/// The one displacement metric: [`min_ade_fde`], [`displacement_errors`], the offline
/// evaluation and the live metrics stage all measure through it.
pub fn ade_fde(
    p: usize,
    pred: impl Fn(usize) -> [f32; 2],
    truth: impl Fn(usize) -> [f32; 2],
) -> (f64, f64) {
    let mut sum = 0.0f64;
    let mut last = 0.0f64;
    for t in 0..p {
        let (q, g) = (pred(t), truth(t));
        let dx = f64::from(q[0]) - f64::from(g[0]);
        let dy = f64::from(q[1]) - f64::from(g[1]);
        last = (dx * dx + dy * dy).sqrt();
        sum += last;
    }
    (sum / p.max(1) as f64, last)
}

/// minADE and minFDE of one agent over `k` forecasts `pred(sample, t)`, each minimum
/// taken on its own (the usual best-of-K protocol); infinite when `k` is 0.
pub fn min_ade_fde(
    k: usize,
    p: usize,
    pred: impl Fn(usize, usize) -> [f32; 2],
    truth: impl Fn(usize) -> [f32; 2],
) -> (f64, f64) {
    (0..k).fold((f64::INFINITY, f64::INFINITY), |(ba, bf), s| {
        let (a, f) = ade_fde(p, |t| pred(s, t), &truth);
        (ba.min(a), bf.min(f))
    })
}

/// minADE / minFDE on host buffers. The minimum over `K` is taken separately for ADE
/// and FDE (the usual best-of-K protocol).
///
/// Layouts: `pred [K,B,A,P,2]`, `truth [B,A,P,2]`, `mask [B,A]`, row-major.
pub fn displacement_errors(
    pred: &[f32],
    truth: &[f32],
    mask: &[f32],
    [k, b, a, p]: [usize; 4],
) -> Result<DisplacementErrors, MetricError> {
    if k == 0 {
        return Err(MetricError::Empty("K"));
    }
    if p == 0 {
        return Err(MetricError::Empty("P"));
    }
    for (what, expected, got) in [
        ("pred", k * b * a * p * 2, pred.len()),
        ("truth", b * a * p * 2, truth.len()),
        ("mask", b * a, mask.len()),
    ] {
        if expected != got {
            return Err(MetricError::Length {
                what,
                expected,
                got,
            });
        }
    }
    let mut out = DisplacementErrors {
        agents: Vec::new(),
        min_ade: Vec::new(),
        min_fde: Vec::new(),
        ade: 0.0,
        fde: 0.0,
    };
    for bi in 0..b {
        for ai in 0..a {
            if mask[bi * a + ai] == 0.0 {
                continue;
            }
            let t0 = (bi * a + ai) * p * 2;
            let (best_ade, best_fde) = min_ade_fde(
                k,
                p,
                |ki, t| {
                    let i = ((ki * b + bi) * a + ai) * p * 2 + 2 * t;
                    [pred[i], pred[i + 1]]
                },
                |t| [truth[t0 + 2 * t], truth[t0 + 2 * t + 1]],
            );
            out.agents.push((bi, ai));
            out.min_ade.push(best_ade);
            out.min_fde.push(best_fde);
        }
    }
    let n = out.agents.len().max(1) as f64;
    out.ade = out.min_ade.iter().sum::<f64>() / n;
    out.fde = out.min_fde.iter().sum::<f64>() / n;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use burn::tensor::TensorData;

    type B = NdArray;

    fn t<const D: usize>(v: Vec<f32>, shape: [usize; D]) -> Tensor<B, D> {
        Tensor::from_data(TensorData::new(v, shape), &Default::default())
    }

    #[test]
    fn variety_loss_takes_best_sample_per_agent_and_ignores_padding() {
        // K=2, B=1, A=2, P=1. Agent 0: sample errors 4 and 1 → 1. Agent 1 is padding.
        let pred = t(
            vec![2.0, 0.0, 50.0, 50.0, 1.0, 0.0, 70.0, 70.0],
            [2, 1, 2, 1, 2],
        );
        let truth = t(vec![0.0, 0.0, 0.0, 0.0], [1, 2, 1, 2]);
        let mask = t(vec![1.0, 0.0], [1, 2]);
        let loss = variety_loss(pred, truth, mask).into_scalar();
        assert!((loss - 1.0).abs() < 1e-6, "{loss}");
    }

    #[test]
    fn variety_forms_by_hand() {
        // K=2, B=1, A=2, P=2, last positions (0,0) and (10,0); truth stands still.
        // Sample 0: agent 0 exact, agent 1 off by (1,0) at both steps → errors 0, 2.
        // Sample 1: agent 0 off by (0,1) at step 1 only → 1; agent 1 exact → 0.
        let pred = t(
            vec![
                0.0, 0.0, 0.0, 0.0, 11.0, 0.0, 11.0, 0.0, // k=0
                0.0, 0.0, 0.0, 1.0, 10.0, 0.0, 10.0, 0.0, // k=1
            ],
            [2, 1, 2, 2, 2],
        );
        let truth = t(vec![0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 10.0, 0.0], [1, 2, 2, 2]);
        let last = t(vec![0.0, 0.0, 10.0, 0.0], [1, 2, 2]);
        let mask = t(vec![1.0, 1.0], [1, 2]);
        let run = |r, s| {
            variety_loss_with(
                pred.clone(),
                truth.clone(),
                mask.clone(),
                last.clone(),
                r,
                s,
            )
            .into_scalar()
        };
        use LossSpace::*;
        use VarietyReduction::*;
        // Per agent: min(0,1) + min(2,0) = 0 → 0 / 2 agents.
        assert!((run(Agent, Position) - 0.0).abs() < 1e-6);
        // Per scene: sample totals 2 and 1 → min 1, / 2 agents = 0.5.
        assert!((run(Scene, Position) - 0.5).abs() < 1e-6);
        // Displacements: sample 0 agent 1: (1,0) then (0,0) → 1; sample 1 agent 0:
        // (0,0) then (0,1) → 1. Per agent: min(0,1) + min(1,0) = 0; per scene: min(1,1)/2.
        assert!((run(Agent, Displacement) - 0.0).abs() < 1e-6);
        assert!((run(Scene, Displacement) - 0.5).abs() < 1e-6);
        // Every sample: agent 0 (0 + 1) / 2, agent 1 (2 + 0) / 2 → (0.5 + 1) / 2 agents.
        let err = sample_errors(pred.clone(), truth.clone(), last.clone(), Position);
        let all = |m: &Tensor<B, 2>| mean_of_k(err.clone(), m.clone()).into_scalar();
        assert!((all(&mask) - 0.75).abs() < 1e-6);
        // Padding is ignored in the scene sum and the count.
        let pad = t(vec![1.0, 0.0], [1, 2]);
        assert!((all(&pad) - 0.5).abs() < 1e-6);
        let v = variety_loss_with(pred, truth, pad, last, Scene, Position).into_scalar();
        assert!((v - 0.0).abs() < 1e-6, "{v}");
    }

    #[test]
    fn accuracy_counts_the_right_side() {
        let logits = t(vec![2.0, -1.0, 0.5, 9.0], [2, 2]);
        let mask = t(vec![1.0, 1.0, 1.0, 0.0], [2, 2]);
        let real = discriminator_accuracy(logits.clone(), mask.clone(), true).into_scalar();
        let fake = discriminator_accuracy(logits, mask, false).into_scalar();
        assert!((real - 2.0 / 3.0).abs() < 1e-6 && (fake - 1.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn bce_losses_match_closed_form() {
        let mask = t(vec![1.0, 1.0], [1, 2]);
        let g = generator_adversarial_loss(t(vec![0.0, 2.0], [1, 2]), mask.clone()).into_scalar();
        let expect = ((2.0f32).ln() + (1.0 + (-2.0f32).exp()).ln()) / 2.0;
        assert!((g - expect).abs() < 1e-6);
        // Large logits stay finite.
        let d = discriminator_loss(
            t(vec![100.0, -100.0], [1, 2]),
            t(vec![-100.0, 100.0], [1, 2]),
            mask,
        )
        .into_scalar();
        assert!(d.is_finite());
        assert!((d - (100.0 + 100.0) / 2.0).abs() < 1e-3, "{d}");
    }

    #[test]
    fn ade_fde_min_over_k() {
        // K=2, B=1, A=1, P=2; truth (0,0),(0,0); sample 0: (3,4),(0,0) → ADE 2.5, FDE 0;
        // sample 1: (1,0),(1,0) → ADE 1, FDE 1. min ADE 1, min FDE 0.
        let pred = [3.0, 4.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let e = displacement_errors(&pred, &[0.0; 4], &[1.0], [2, 1, 1, 2]).expect("sizes");
        assert_eq!(e.agents, vec![(0, 0)]);
        assert!((e.ade - 1.0).abs() < 1e-12 && e.fde.abs() < 1e-12);
        assert!(displacement_errors(&pred, &[0.0; 3], &[1.0], [2, 1, 1, 2]).is_err());
    }
}
