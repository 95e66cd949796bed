//! Social interaction modules: how agent `i`'s forecast learns about its neighbours.
//!
//! [`VapNet`] is KI-GAN's velocity-aware attention pooling, written as the paper's
//! equations read:
//!
//! ```text
//! E_ij   = f_spatial(p_j − p_i)                 relative position at the pooling step
//! V      = f_velocity(v)                        v = v_j (Neighbour, default) or v_i (Ego)
//! s_ij   = f_att([E_ij ; V])                    f_att = Linear → ReLU → Linear(→1, no bias)
//! W_ij   = softmax_j(s_ij)  over the valid j of i (padding never counts)
//! H'_ij  = H_j ⊙ W_ij                           neighbour state weighted by its attention
//! APF_i  = max_j MLP([E_ij ; H'_ij])            max over valid j only
//! ```
//!
//! The public reference implementation soft-maxes over a single element (all weights
//! become 1) and reshapes 192-wide features into 64-wide rows; neither is reproduced:
//! here the softmax runs over the neighbour axis of an `[N, A, A]` score tensor.
//!
//! Alternatives for the paper's Table 4: Social-GAN's PoolHiddenNet ([`PoolHiddenNet`],
//! the same pairwise MLP without attention) and Social-LSTM's occupancy grid
//! ([`GridPool`]). Whether `j = i` counts as a neighbour is a config switch
//! (`pool_include_self`, default on, as in Social-GAN); the grid never includes `i`.
//!
//! Every pooling takes `N` independent "scene instances" (`N = B` when pooling once,
//! `N = K·B` when re-pooling at every decoder step with per-sample states).

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{IndexingUpdateOp, Int, Tensor, backend::Backend};

use super::config::{KiGanConfig, PairwiseMode, Pooling, VelocitySource, neighbourhood_supported};
use super::nn::{affine, cpu_inference, cpu_threads, materialize, par_map, split_rows};
use super::precision::{linear, matmul};

/// Logit given to invalid pairs before the softmax (finite, so that a row without any
/// valid neighbour gives uniform weights instead of NaN; those are then zeroed).
const MASKED_LOGIT: f32 = -1.0e9;

/// Inputs of one pooling call.
#[derive(Debug, Clone)]
pub struct PoolInput<B: Backend> {
    /// `[N, A, 2]` positions (m) at the pooling step.
    pub pos: Tensor<B, 3>,
    /// `[N, A, 2]` velocities (m/s) at the pooling step.
    pub vel: Tensor<B, 3>,
    /// `[N, A, D]` per-agent states `H` to pool.
    pub hidden: Tensor<B, 3>,
    /// `[N, A]` 1 = real agent, 0 = padding.
    pub mask: Tensor<B, 2>,
}

/// Output of one pooling call.
#[derive(Debug, Clone)]
pub struct PoolOutput<B: Backend> {
    /// `[N, A, D_b]`; zeros for padding slots.
    pub pooled: Tensor<B, 3>,
    /// `[N, A, A]` attention weights `W_ij` (VAP-Net only): row `i` sums to 1 over the
    /// valid `j` of a real agent `i` and is 0 elsewhere.
    pub attention: Option<Tensor<B, 3>>,
}

/// Configuration of a pooling module.
#[derive(Config, Debug)]
pub struct PoolingConfig {
    /// Which module.
    pub kind: Pooling,
    /// Width `D` of the states `H` that are pooled.
    pub hidden_dim: usize,
    /// Width `E` of `f_spatial` / `f_velocity` / the attention hidden layer.
    pub embedding_dim: usize,
    /// Hidden width `M` of the pairwise MLP.
    pub pool_hidden: usize,
    /// Output width `D_b`.
    pub bottleneck_dim: usize,
    /// VAP-Net: whose velocity enters the score.
    #[config(default = "VelocitySource::Neighbour")]
    pub velocity_source: VelocitySource,
    /// Count `j = i` as a neighbour (VAP-Net, PoolHiddenNet).
    #[config(default = true)]
    pub include_self: bool,
    /// Direct or factored pairwise computation.
    #[config(default = "PairwiseMode::Factored")]
    pub pairwise: PairwiseMode,
    /// Element budget of one pairwise intermediate (chunking over query agents).
    #[config(default = 16777216)]
    pub chunk_elems: usize,
    /// Threads on a CPU backend (see [`KiGanConfig::cpu_threads`]): 0 = all the
    /// process may use, 1 = one. Chunks of query agents run side by side (factored
    /// pairwise mode only).
    #[config(default = 0)]
    pub threads: usize,
    /// VAP-Net, factored mode: pool over the `k` nearest agents only (0 = all; see
    /// [`KiGanConfig::pool_neighbours`]).
    #[config(default = 0)]
    pub neighbours: usize,
    /// Occupancy grid: cells per side.
    #[config(default = 4)]
    pub grid_size: usize,
    /// Occupancy grid: cell side (m).
    #[config(default = 2.0)]
    pub grid_cell: f64,
}

impl PoolingConfig {
    /// The pooling of a [`KiGanConfig`] over states `hidden_dim` wide.
    pub fn from_model(config: &KiGanConfig, hidden_dim: usize) -> Self {
        Self::new(
            config.pooling,
            hidden_dim,
            config.embedding_dim,
            config.pool_hidden,
            config.bottleneck_dim,
        )
        .with_velocity_source(config.velocity_source)
        .with_include_self(config.pool_include_self)
        .with_pairwise(config.pairwise)
        .with_chunk_elems(config.pool_chunk_elems)
        .with_threads(config.cpu_threads)
        .with_neighbours(config.pool_neighbours)
        .with_grid_size(config.grid_size)
        .with_grid_cell(config.grid_cell)
    }

    /// Builds the module; `None` for [`Pooling::None`].
    pub fn init<B: Backend>(&self, device: &B::Device) -> Option<PoolingNet<B>> {
        let (d, e, m, db) = (
            self.hidden_dim,
            self.embedding_dim,
            self.pool_hidden,
            self.bottleneck_dim,
        );
        let pair = || PairMlp {
            layer1: LinearConfig::new(e + d, m).init(device),
            layer2: LinearConfig::new(m, db).init(device),
        };
        let opts = PairOptions {
            include_self: self.include_self,
            pairwise: self.pairwise,
            chunk_elems: self.chunk_elems,
            threads: self.threads,
            neighbours: self.neighbours,
        };
        let net = match self.kind {
            Pooling::None => None,
            Pooling::Vap => Some(PoolingNet::Vap(VapNet {
                spatial: LinearConfig::new(2, e).init(device),
                velocity: LinearConfig::new(2, e).init(device),
                att_hidden: LinearConfig::new(2 * e, e).init(device),
                att_score: LinearConfig::new(e, 1).with_bias(false).init(device),
                pair: pair(),
                ego_velocity: self.velocity_source == VelocitySource::Ego,
                opts,
            })),
            Pooling::SocialGan => Some(PoolingNet::SocialGan(PoolHiddenNet {
                spatial: LinearConfig::new(2, e).init(device),
                pair: pair(),
                opts,
            })),
            Pooling::SocialLstm => Some(PoolingNet::SocialLstm(GridPool {
                out: LinearConfig::new(self.grid_size * self.grid_size * d, db).init(device),
                grid_size: self.grid_size,
                grid_cell: self.grid_cell,
            })),
        };
        net.map(materialize)
    }
}

/// One of the pooling modules (the `None` choice is an absent `Option<PoolingNet>`).
// One pooling module exists per model; boxing variants would buy nothing and Burn's
// `Module` derive does not see through `Box`.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum PoolingNet<B: Backend> {
    /// KI-GAN's VAP-Net.
    Vap(VapNet<B>),
    /// Social-GAN's PoolHiddenNet.
    SocialGan(PoolHiddenNet<B>),
    /// Social-LSTM's occupancy-grid pooling.
    SocialLstm(GridPool<B>),
}

impl<B: Backend> PoolingNet<B> {
    /// Pools over each agent's `k` nearest agents (0 = all; see
    /// [`KiGanConfig::pool_neighbours`]). VAP-Net in factored mode only.
    pub fn set_neighbours(&mut self, k: usize) -> Result<(), crate::ModelError> {
        match self {
            PoolingNet::Vap(v) if neighbourhood_supported(Pooling::Vap, v.opts.pairwise) => {
                v.opts.neighbours = k;
                Ok(())
            }
            _ if k == 0 => Ok(()),
            other => Err(crate::ModelError::InvalidConfig(format!(
                "a neighbourhood of {k} needs VAP-Net pooling in factored mode (this model has {})",
                match other {
                    PoolingNet::Vap(_) => "VAP-Net in direct mode",
                    PoolingNet::SocialGan(_) => "Social-GAN pooling",
                    PoolingNet::SocialLstm(_) => "Social-LSTM grid pooling",
                }
            ))),
        }
    }

    /// # Shapes
    /// - `input`: `pos [N,A,2]`, `vel [N,A,2]`, `hidden [N,A,D]`, `mask [N,A]`
    /// - output: `pooled [N,A,D_b]`, `attention [N,A,A]` (VAP-Net only)
    pub fn forward(&self, input: PoolInput<B>) -> PoolOutput<B> {
        match self {
            PoolingNet::Vap(m) => m.forward(input),
            PoolingNet::SocialGan(m) => m.forward(input),
            PoolingNet::SocialLstm(m) => m.forward(input),
        }
    }
}

/// Fewest query rows (scenes × query agents) worth a worker thread: below it a second
/// thread costs more than it saves (2-core box, 8 agents, K = 1: 6.1 ms on one thread
/// against 6.7 ms on two pooling once, 37.9 against 42.8 ms pooling every step; 16
/// agents every step: 82 against 64 ms; `kigan-bench infer --threads 1|2`).
const MIN_QUERIES_PER_THREAD: usize = 8;

/// Shared non-parameter options of the pairwise poolings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PairOptions {
    /// `j = i` counts.
    pub include_self: bool,
    /// Direct or factored.
    pub pairwise: PairwiseMode,
    /// Chunk budget (elements).
    pub chunk_elems: usize,
    /// Threads (0 = all, 1 = one; CPU backends only).
    pub threads: usize,
    /// Nearest agents each agent pools over (0 = all; VAP-Net, factored mode).
    pub neighbours: usize,
}

impl PairOptions {
    /// The query-agent chunks `(i0, c)` of a pooling call over `n` scenes of `a` agents
    /// with at most `rows` per chunk, grouped into one contiguous run of chunks per
    /// thread; at least [`MIN_QUERIES_PER_THREAD`] query rows (`n · c`) a thread.
    fn chunk_groups<B: Backend>(
        &self,
        n: usize,
        a: usize,
        rows: usize,
        device: &B::Device,
    ) -> Vec<Vec<(usize, usize)>> {
        let threads = cpu_threads::<B>(self.threads, device)
            .min(a.max(1))
            .min((n * a / MIN_QUERIES_PER_THREAD).max(1));
        let rows = if threads > 1 {
            rows.min(a.div_ceil(threads))
        } else {
            rows
        };
        let chunks: Vec<(usize, usize)> = (0..a)
            .step_by(rows.max(1))
            .map(|i0| (i0, rows.min(a - i0)))
            .collect();
        split_rows(chunks.len(), threads, 1)
            .into_iter()
            .map(|(start, len)| chunks[start..start + len].to_vec())
            .collect()
    }
}

/// The pairwise MLP `[E_ij ; H'_ij] → M → D_b` (ReLU after both layers) shared by
/// VAP-Net and PoolHiddenNet.
#[derive(Module, Debug)]
pub struct PairMlp<B: Backend> {
    /// `E + D → M`.
    pub layer1: Linear<B>,
    /// `M → D_b`.
    pub layer2: Linear<B>,
}

/// KI-GAN's velocity-aware attention pooling.
#[derive(Module, Debug)]
pub struct VapNet<B: Backend> {
    /// `f_spatial`: `2 → E`.
    pub spatial: Linear<B>,
    /// `f_velocity`: `2 → E`.
    pub velocity: Linear<B>,
    /// First layer of `f_att`: `2E → E`.
    pub att_hidden: Linear<B>,
    /// Second layer of `f_att`: `E → 1`. No bias: a constant added to every score of a
    /// row cancels in the softmax, so a bias could never learn anything.
    pub att_score: Linear<B>,
    /// `MLP([E_ij ; H'_ij])`.
    pub pair: PairMlp<B>,
    /// `V = f_velocity(v_i)` instead of `f_velocity(v_j)`.
    #[module(skip)]
    pub ego_velocity: bool,
    /// Options.
    #[module(skip)]
    pub opts: PairOptions,
}

/// Social-GAN's PoolHiddenNet: `max_j MLP([f_spatial(p_j − p_i) ; H_j])`.
#[derive(Module, Debug)]
pub struct PoolHiddenNet<B: Backend> {
    /// `2 → E`.
    pub spatial: Linear<B>,
    /// The pairwise MLP.
    pub pair: PairMlp<B>,
    /// Options.
    #[module(skip)]
    pub opts: PairOptions,
}

/// Social-LSTM occupancy-grid pooling: the states of the neighbours in each cell of a
/// `G × G` grid of `c`-metre cells centred on agent `i` (covering `[−Gc/2, Gc/2)²`
/// relative to `p_i`) are summed per cell; the flattened grid goes through a linear
/// layer and ReLU.
#[derive(Module, Debug)]
pub struct GridPool<B: Backend> {
    /// `G²·D → D_b`.
    pub out: Linear<B>,
    /// `G`.
    pub grid_size: usize,
    /// `c` (m).
    pub grid_cell: f64,
}

/// `[N, A, A]` float mask of the pairs `(i, j)` that may interact: both real, and
/// `j ≠ i` unless `include_self`.
fn pair_mask<B: Backend>(mask: &Tensor<B, 2>, include_self: bool) -> Tensor<B, 3> {
    let [_, a] = mask.dims();
    let pm = mask.clone().unsqueeze_dim::<3>(2) * mask.clone().unsqueeze_dim::<3>(1); // [N,A,1]·[N,1,A]
    if include_self {
        pm
    } else {
        let not_eye = Tensor::<B, 2>::eye(a, &mask.device()).neg().add_scalar(1.0); // [A,A]
        pm * not_eye.unsqueeze_dim(0)
    }
}

/// Rows of query agents per chunk so that `N · rows · A · width ≤ budget`.
fn chunk_rows(n: usize, a: usize, width: usize, budget: usize) -> usize {
    (budget / (n * a * width).max(1)).clamp(1, a.max(1))
}

/// Masked softmax over the neighbour axis.
///
/// # Shapes
/// - `logits`, `valid`: `[N, c, A]`
/// - output: `[N, c, A]`, zero where `valid` is 0
fn masked_softmax<B: Backend>(logits: Tensor<B, 3>, valid: Tensor<B, 3>) -> Tensor<B, 3> {
    let logits = logits.mask_fill(valid.clone().lower_elem(0.5), MASKED_LOGIT);
    softmax(logits, 2) * valid
}

impl<B: Backend> PairMlp<B> {
    /// Second layer, ReLU and masked max over `j`.
    ///
    /// `x ↦ relu(x + b)` is monotone, so `max_j relu(x_ij + b) = relu(b + max_j x_ij)`:
    /// the bias and ReLU are applied after the max, on `[N, c, D_b]` instead of
    /// `[N, c, A, D_b]`. Invalid pairs are filled with a very negative value first, so
    /// the max runs over valid `j` only and a row with none gives `relu(b − 10⁹) = 0`.
    ///
    /// # Shapes
    /// - `pre1`: `[N, c, A, M]` first-layer pre-activations
    /// - `valid`: `[N, c, A]`
    /// - output: `[N, c, D_b]`
    fn finish(&self, pre1: Tensor<B, 4>, valid: Tensor<B, 3>) -> Tensor<B, 3> {
        let [n, c, _, _] = pre1.dims();
        let x = affine(relu(pre1), self.layer2.weight.val(), None); // [N,c,A,D_b]
        let [_, _, a, db] = x.dims();
        let mut best = if cpu_inference::<B>(&x.device()) {
            // 0 for valid pairs (x + 0 = x exactly), −10⁹ for the others.
            let off = valid.sub_scalar(1.0).mul_scalar(-MASKED_LOGIT); // [N,c,A]
            tree_max_dim2(x + off.unsqueeze_dim::<4>(3)) // [N,c,D_b]
        } else {
            let x = x.mask_fill(
                valid
                    .lower_elem(0.5)
                    .unsqueeze_dim::<4>(3)
                    .expand([n, c, a, db]),
                MASKED_LOGIT,
            );
            x.max_dim(2).reshape([n, c, db]) // [N,c,D_b]
        };
        if let Some(b) = self.layer2.bias.as_ref() {
            best = best + b.val().unsqueeze_dim::<2>(0).unsqueeze_dim(0);
        }
        relu(best)
    }

    /// Splits `layer1`'s weight into the `E_ij` rows and the `H'_ij` rows.
    fn split_layer1(&self, e: usize) -> (Tensor<B, 2>, Tensor<B, 2>, Option<Tensor<B, 1>>) {
        let w = self.layer1.weight.val(); // [E+D, M]
        let [rows, _] = w.dims();
        (
            w.clone().narrow(0, 0, e),
            w.narrow(0, e, rows - e),
            self.layer1.bias.as_ref().map(|b| b.val()),
        )
    }

    /// Factored first layer: per-agent terms `(a_j, s_i, g_j)` with
    /// `layer1([E_ij ; w_ij H_j]) = a_j − s_i + w_ij g_j`.
    ///
    /// # Shapes
    /// - `pos`: `[N, A, 2]`, `hidden`: `[N, A, D]`
    /// - outputs: `[N, A, M]` each
    fn factored_terms(
        &self,
        spatial: &Linear<B>,
        pos: Tensor<B, 3>,
        hidden: Tensor<B, 3>,
    ) -> (Tensor<B, 3>, Tensor<B, 3>, Tensor<B, 3>) {
        let ws = spatial.weight.val(); // [2,E]
        let [_, e] = ws.dims();
        let (w1e, w1h, b1) = self.split_layer1(e);
        let pos_w = matmul(ws, w1e.clone()); // [2,M]
        let mut c1 = spatial
            .bias
            .as_ref()
            .map(|bs| matmul(bs.val().unsqueeze_dim::<2>(0), w1e).squeeze_dim::<1>(0)); // [M]
        if let Some(b1) = b1 {
            c1 = Some(match c1 {
                Some(c) => c + b1,
                None => b1,
            });
        }
        let s = affine(pos, pos_w, None); // [N,A,M]
        let a = match c1 {
            Some(c) => s.clone() + c.unsqueeze_dim::<2>(0).unsqueeze_dim(0),
            None => s.clone(),
        };
        let g = affine(hidden, w1h, None); // [N,A,M]
        (a, s, g)
    }
}

/// `max` over axis 2 as a halving tree of element-wise maxima (exact: the maximum does
/// not depend on the order). burn-ndarray's `max_dim` over an inner axis walks one
/// strided lane per output element: at 80 agents × 1024 features it takes 30–50 ms for a
/// 40-agent chunk, the tree ~8 ms (`cargo run --release -p kigan-bench --example
/// poolops`). CPU backends only: on a GPU the tree would be log₂ A launches instead of one.
///
/// # Shapes
/// - `x`: `[N, c, A, D]` (A ≥ 1); output: `[N, c, D]`
pub fn tree_max_dim2<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 3> {
    let [n, c, a, d] = x.dims();
    if a == 0 {
        return Tensor::full([n, c, d], MASKED_LOGIT, &x.device());
    }
    let mut x = x;
    let mut len = a;
    let mut odd: Option<Tensor<B, 4>> = None; // max of the elements left over at odd lengths
    while len > 1 {
        let half = len / 2;
        if len % 2 == 1 {
            let last = x.clone().narrow(2, len - 1, 1);
            odd = Some(match odd {
                Some(o) => o.max_pair(last),
                None => last,
            });
        }
        x = x
            .clone()
            .narrow(2, 0, half)
            .max_pair(x.narrow(2, half, half));
        len = half;
    }
    if let Some(o) = odd {
        x = x.max_pair(o);
    }
    x.reshape([n, c, d])
}

/// `[N, c, A, 2]` relative positions `p_j − p_i` for query rows `i ∈ [i0, i0+c)`.
fn relative_positions<B: Backend>(pos: &Tensor<B, 3>, i0: usize, c: usize) -> Tensor<B, 4> {
    pos.clone().unsqueeze_dim::<4>(1) - pos.clone().narrow(1, i0, c).unsqueeze_dim::<4>(2)
}

/// Far enough that an invalid pair sorts after every valid one (squared metres).
const FAR_SQ: f32 = 1.0e20;

/// Each agent's `k` nearest pair partners `j` by last position, valid pairs first
/// (a sort of `|p_j − p_i|²`, invalid pairs pushed to the end); where an agent has
/// fewer than `k` valid partners, the rest of its row are invalid pairs, which the
/// caller masks.
///
/// # Shapes
/// - `pos`: `[N, A, 2]`, `valid`: `[N, A, A]`, `k ≤ A`
/// - output: `[N, A, k]` indices into the agent axis
fn nearest_partners<B: Backend>(
    pos: &Tensor<B, 3>,
    valid: &Tensor<B, 3>,
    k: usize,
) -> Tensor<B, 3, Int> {
    let [n, a, _] = pos.dims();
    let d = relative_positions(pos, 0, a); // [N,A,A,2]
    let d2 = (d.clone() * d).sum_dim(3).reshape([n, a, a]); // [N,A,A]
    let key = d2 + valid.clone().neg().add_scalar(1.0).mul_scalar(FAR_SQ);
    key.argsort(2).narrow(2, 0, k) // [N,A,k]
}

/// `x[n, idx[n, i, s], :]` for the query rows of `idx`.
///
/// # Shapes
/// - `x`: `[N, A, W]`, `idx`: `[N, c, k]`
/// - output: `[N, c, k, W]`
fn gather_partners<B: Backend>(x: &Tensor<B, 3>, idx: &Tensor<B, 3, Int>) -> Tensor<B, 4> {
    let [n, c, k] = idx.dims();
    let [_, _, w] = x.dims();
    let flat = idx
        .clone()
        .reshape([n, c * k])
        .unsqueeze_dim::<3>(2)
        .expand([n, c * k, w]); // [N,c·k,W]
    x.clone().gather(1, flat).reshape([n, c, k, w])
}

/// The per-agent terms of VAP-Net's factored pairwise computation.
struct FactoredTerms<'a, B: Backend> {
    /// `[N, A, E]`: attention pre-activation `att_j − att_i`.
    att_j: &'a Tensor<B, 3>,
    att_i: &'a Tensor<B, 3>,
    /// `[N, A, M]`: pairwise first layer `a_j − s_i + w_ij g_j`.
    a1: &'a Tensor<B, 3>,
    s1: &'a Tensor<B, 3>,
    g1: &'a Tensor<B, 3>,
    /// `[E, 1]`.
    w_score: &'a Tensor<B, 2>,
}

impl<B: Backend> VapNet<B> {
    /// VAP-Net over each agent's nearest partners `idx` only: the same terms as the
    /// all-pairs factored path, gathered for `k` partners per agent instead of
    /// broadcast over all `A` (chunks of query agents as there, one run per thread).
    ///
    /// # Shapes
    /// - `idx`: `[N, A, k]` (from [`nearest_partners`]), `valid`: `[N, A, A]`
    /// - output: `pooled [N, A, D_b]`, `attention [N, A, A]` (zero off the partners)
    fn pool_nearest(
        &self,
        idx: Tensor<B, 3, Int>,
        valid: &Tensor<B, 3>,
        t: FactoredTerms<'_, B>,
        width: usize,
        device: &B::Device,
    ) -> PoolOutput<B> {
        let [n, a, k] = idx.dims();
        let valid_k = valid.clone().gather(2, idx.clone()); // [N,A,k]
        let rows = (self.opts.chunk_elems / (n * k * width).max(1)).clamp(1, a.max(1));
        let groups = self.opts.chunk_groups::<B>(n, a, rows, device);
        let pair = &self.pair;
        let results = par_map(groups, |group| {
            group
                .into_iter()
                .map(|(i0, c)| {
                    let idx_c = idx.clone().narrow(1, i0, c); // [N,c,k]
                    let valid_c = valid_k.clone().narrow(1, i0, c); // [N,c,k]
                    let pre = gather_partners(t.att_j, &idx_c)
                        - t.att_i.clone().narrow(1, i0, c).unsqueeze_dim::<4>(2); // [N,c,k,E]
                    let logits = affine(relu(pre), t.w_score.clone(), None).reshape([n, c, k]);
                    let w = masked_softmax(logits, valid_c.clone()); // [N,c,k]
                    let pre1 = gather_partners(t.a1, &idx_c)
                        - t.s1.clone().narrow(1, i0, c).unsqueeze_dim::<4>(2)
                        + w.clone().unsqueeze_dim::<4>(3) * gather_partners(t.g1, &idx_c); // [N,c,k,M]
                    (pair.finish(pre1, valid_c), w)
                })
                .collect::<Vec<_>>()
        });
        let (pooled, weights): (Vec<_>, Vec<_>) = results.into_iter().flatten().unzip();
        let attention = Tensor::<B, 3>::zeros([n, a, a], device).scatter(
            2,
            idx,
            Tensor::cat(weights, 1),
            IndexingUpdateOp::Add,
        ); // the partners of a row are distinct: a sort's prefix
        PoolOutput {
            pooled: Tensor::cat(pooled, 1),
            attention: Some(attention),
        }
    }

    /// # Shapes
    /// - `input`: `pos [N,A,2]`, `vel [N,A,2]`, `hidden [N,A,D]`, `mask [N,A]`
    /// - output: `pooled [N,A,D_b]`, `attention [N,A,A]`
    pub fn forward(&self, input: PoolInput<B>) -> PoolOutput<B> {
        let PoolInput {
            pos,
            vel,
            hidden,
            mask,
        } = input;
        let [n, a, _] = pos.dims();
        let valid = pair_mask(&mask, self.opts.include_self); // [N,A,A]
        let e = self.spatial.weight.dims()[1];
        let [_, m] = self.pair.layer1.weight.dims();
        let db = self.pair.layer2.weight.dims()[1];
        let rows = chunk_rows(n, a, m.max(db).max(e), self.opts.chunk_elems);
        let v = linear(&self.velocity, vel); // [N,A,E]

        let mut pooled = Vec::new();
        let mut attention = Vec::new();
        match self.opts.pairwise {
            PairwiseMode::Factored => {
                // Attention first layer: [E_ij ; V]·W + b = (p_j − p_i)·(W_s·W_ae) + (b_s·W_ae + b) + V·W_av
                let wa = self.att_hidden.weight.val(); // [2E, E]
                let (wae, wav) = (wa.clone().narrow(0, 0, e), wa.narrow(0, e, e));
                let q = affine(
                    pos.clone(),
                    matmul(self.spatial.weight.val(), wae.clone()),
                    None,
                ); // [N,A,E]
                let mut c_att = self.att_hidden.bias.as_ref().map(|b| b.val());
                if let Some(bs) = self.spatial.bias.as_ref() {
                    let t = matmul(bs.val().unsqueeze_dim::<2>(0), wae).squeeze_dim::<1>(0); // [E]
                    c_att = Some(match c_att {
                        Some(c) => c + t,
                        None => t,
                    });
                }
                let u = affine(v, wav, None); // [N,A,E]
                let q_c = match c_att {
                    Some(c) => q.clone() + c.unsqueeze_dim::<2>(0).unsqueeze_dim(0),
                    None => q.clone(),
                };
                // pre_att_ij = att_j − att_i
                let (att_j, att_i) = if self.ego_velocity {
                    (q_c, q - u)
                } else {
                    (q_c + u, q)
                };
                let device = pos.device();
                let kn = self.opts.neighbours;
                let nearest = (kn > 0 && kn < a).then(|| nearest_partners(&pos, &valid, kn));
                let (a1, s1, g1) = self.pair.factored_terms(&self.spatial, pos, hidden);
                let w_score = self.att_score.weight.val(); // [E,1]
                let pair = &self.pair;
                if let Some(idx) = nearest {
                    let terms = FactoredTerms {
                        att_j: &att_j,
                        att_i: &att_i,
                        a1: &a1,
                        s1: &s1,
                        g1: &g1,
                        w_score: &w_score,
                    };
                    return self.pool_nearest(idx, &valid, terms, m.max(db).max(e), &device);
                }
                // Chunks of query agents are independent: one run of them per thread.
                let groups = self.opts.chunk_groups::<B>(n, a, rows, &device);
                let results = par_map(groups, |group| {
                    group
                        .into_iter()
                        .map(|(i0, c)| {
                            let valid_c = valid.clone().narrow(1, i0, c); // [N,c,A]
                            let pre = att_j.clone().unsqueeze_dim::<4>(1)
                                - att_i.clone().narrow(1, i0, c).unsqueeze_dim::<4>(2); // [N,c,A,E]
                            let logits =
                                affine(relu(pre), w_score.clone(), None).reshape([n, c, a]); // [N,c,A]
                            let w = masked_softmax(logits, valid_c.clone()); // [N,c,A]
                            let pre1 = a1.clone().unsqueeze_dim::<4>(1)
                                - s1.clone().narrow(1, i0, c).unsqueeze_dim::<4>(2)
                                + w.clone().unsqueeze_dim::<4>(3)
                                    * g1.clone().unsqueeze_dim::<4>(1); // [N,c,A,M]
                            (pair.finish(pre1, valid_c), w)
                        })
                        .collect::<Vec<_>>()
                });
                for (p, w) in results.into_iter().flatten() {
                    pooled.push(p);
                    attention.push(w);
                }
            }
            PairwiseMode::Direct => {
                let [_, _, d] = hidden.dims();
                for i0 in (0..a).step_by(rows) {
                    let c = rows.min(a - i0);
                    let valid_c = valid.clone().narrow(1, i0, c); // [N,c,A]
                    let e_ij = linear(&self.spatial, relative_positions(&pos, i0, c)); // [N,c,A,E]
                    let v_x = if self.ego_velocity {
                        v.clone()
                            .narrow(1, i0, c)
                            .unsqueeze_dim::<4>(2)
                            .expand([n, c, a, e])
                    } else {
                        v.clone().unsqueeze_dim::<4>(1).expand([n, c, a, e])
                    };
                    let att_in = Tensor::cat(vec![e_ij.clone(), v_x], 3); // [N,c,A,2E]
                    let logits = linear(&self.att_score, relu(linear(&self.att_hidden, att_in)))
                        .reshape([n, c, a]);
                    let w = masked_softmax(logits, valid_c.clone()); // [N,c,A]
                    let h_w = w.clone().unsqueeze_dim::<4>(3)
                        * hidden.clone().unsqueeze_dim::<4>(1).expand([n, c, a, d]); // [N,c,A,D]
                    let pre1 = linear(&self.pair.layer1, Tensor::cat(vec![e_ij, h_w], 3)); // [N,c,A,M]
                    pooled.push(self.pair.finish(pre1, valid_c));
                    attention.push(w);
                }
            }
        }
        PoolOutput {
            pooled: Tensor::cat(pooled, 1),
            attention: Some(Tensor::cat(attention, 1)),
        }
    }
}

impl<B: Backend> PoolHiddenNet<B> {
    /// # Shapes
    /// - `input`: `pos [N,A,2]`, `hidden [N,A,D]`, `mask [N,A]` (`vel` unused)
    /// - output: `pooled [N,A,D_b]`
    pub fn forward(&self, input: PoolInput<B>) -> PoolOutput<B> {
        let PoolInput {
            pos, hidden, mask, ..
        } = input;
        let [n, a, d] = hidden.dims();
        let valid = pair_mask(&mask, self.opts.include_self);
        let e = self.spatial.weight.dims()[1];
        let [_, m] = self.pair.layer1.weight.dims();
        let db = self.pair.layer2.weight.dims()[1];
        let rows = chunk_rows(n, a, m.max(db).max(e), self.opts.chunk_elems);
        let mut pooled = Vec::new();
        match self.opts.pairwise {
            PairwiseMode::Factored => {
                let device = pos.device();
                let (a1, s1, g1) = self.pair.factored_terms(&self.spatial, pos, hidden);
                let aj = (a1 + g1).unsqueeze_dim::<4>(1); // [N,1,A,M]
                let pair = &self.pair;
                let groups = self.opts.chunk_groups::<B>(n, a, rows, &device);
                let results = par_map(groups, |group| {
                    group
                        .into_iter()
                        .map(|(i0, c)| {
                            let pre1 =
                                aj.clone() - s1.clone().narrow(1, i0, c).unsqueeze_dim::<4>(2); // [N,c,A,M]
                            pair.finish(pre1, valid.clone().narrow(1, i0, c))
                        })
                        .collect::<Vec<_>>()
                });
                pooled.extend(results.into_iter().flatten());
            }
            PairwiseMode::Direct => {
                for i0 in (0..a).step_by(rows) {
                    let c = rows.min(a - i0);
                    let e_ij = linear(&self.spatial, relative_positions(&pos, i0, c)); // [N,c,A,E]
                    let h_j = hidden.clone().unsqueeze_dim::<4>(1).expand([n, c, a, d]);
                    let pre1 = linear(&self.pair.layer1, Tensor::cat(vec![e_ij, h_j], 3));
                    pooled.push(self.pair.finish(pre1, valid.clone().narrow(1, i0, c)));
                }
            }
        }
        PoolOutput {
            pooled: Tensor::cat(pooled, 1),
            attention: None,
        }
    }
}

impl<B: Backend> GridPool<B> {
    /// # Shapes
    /// - `input`: `pos [N,A,2]`, `hidden [N,A,D]`, `mask [N,A]` (`vel` unused)
    /// - output: `pooled [N,A,D_b]`
    pub fn forward(&self, input: PoolInput<B>) -> PoolOutput<B> {
        let PoolInput {
            pos, hidden, mask, ..
        } = input;
        let [n, a, d] = hidden.dims();
        let g = self.grid_size;
        let device = pos.device();
        let valid = pair_mask(&mask, false); // [N,A,A]
        // Cell coordinates of j around i; floor has no useful gradient, so detach.
        let cell =
            (relative_positions(&pos.detach(), 0, a) / self.grid_cell + (g as f64) / 2.0).floor(); // [N,A,A,2]
        let cx = cell.clone().narrow(3, 0, 1).reshape([n, a, a]);
        let cy = cell.narrow(3, 1, 1).reshape([n, a, a]);
        let inside = |x: Tensor<B, 3>| {
            x.clone().greater_equal_elem(0.0).float() * x.lower_elem(g as f64).float()
        };
        let keep = inside(cx.clone()) * inside(cy.clone()) * valid; // [N,A,A]
        let index = cx * (g as f64) + cy; // [N,A,A], integer-valued
        // One-hot over G² cells: relu(1 − |index − k|) is 1 at k = index and 0 at every
        // other integer k.
        let cells = Tensor::<B, 1, Int>::arange(0..(g * g) as i64, &device)
            .float()
            .reshape([1, 1, 1, g * g]);
        let onehot = (index.unsqueeze_dim::<4>(3) - cells)
            .abs()
            .neg()
            .add_scalar(1.0);
        let onehot = relu(onehot) * keep.unsqueeze_dim(3); // [N,A,A,G²]
        // grid[n,i,k,:] = Σ_j onehot[n,i,j,k] · H[n,j,:]
        let grid = matmul(onehot.swap_dims(2, 3).reshape([n, a * g * g, a]), hidden); // [N,A·G²,D]
        let pooled = relu(linear(&self.out, grid.reshape([n, a, g * g * d]))); // [N,A,D_b]
        PoolOutput {
            pooled: pooled * mask.unsqueeze_dim(2),
            attention: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use burn::tensor::{Distribution, TensorData};

    type B = NdArray;

    #[test]
    fn tree_max_is_max_dim_bit_for_bit() {
        let dev = Default::default();
        for a in [1usize, 2, 3, 5, 7, 8, 13, 80, 129] {
            let x = Tensor::<B, 4>::random([2, 3, a, 5], Distribution::Normal(0.0, 10.0), &dev);
            let tree = tree_max_dim2(x.clone()).into_data();
            let reference = x.max_dim(2).reshape([2, 3, 5]).into_data();
            assert_eq!(tree, reference, "a = {a}");
        }
        let empty = tree_max_dim2(Tensor::<B, 4>::zeros([1, 2, 0, 3], &dev));
        assert_eq!(empty.dims(), [1, 2, 3]);
    }

    fn cfg(kind: Pooling) -> PoolingConfig {
        PoolingConfig::new(kind, 6, 8, 12, 10)
    }

    /// The CPU-only reduction (mask offset + tree max) gives what the plain tensor
    /// program (mask fill + `max_dim`, which GPUs and training run) gives, padding and
    /// agents without neighbours included.
    #[test]
    fn cpu_reduction_equals_the_tensor_program() {
        use burn::module::AutodiffModule;
        type AB = burn::backend::Autodiff<B>;
        let dev = Default::default();
        for kind in [Pooling::Vap, Pooling::SocialGan] {
            for pairwise in [PairwiseMode::Factored, PairwiseMode::Direct] {
                let plain = cfg(kind)
                    .with_pairwise(pairwise)
                    .with_include_self(false)
                    .init::<AB>(&dev)
                    .expect("pooling");
                let cpu = plain.valid();
                let mut input = scene(&dev, 2, 5, 6);
                // Scene 2 has one real agent: no neighbour at all.
                input.mask = mask_2x5(&dev, [1., 1., 0., 1., 1., 0., 0., 1., 0., 0.]);
                let to_ab = |x: &Tensor<B, 3>| Tensor::<AB, 3>::from_data(x.to_data(), &dev);
                let ab_input = PoolInput {
                    pos: to_ab(&input.pos),
                    vel: to_ab(&input.vel),
                    hidden: to_ab(&input.hidden),
                    mask: Tensor::<AB, 2>::from_data(input.mask.to_data(), &dev),
                };
                let x = cpu.forward(input).pooled.into_data();
                let y = plain.forward(ab_input).pooled.into_data();
                x.assert_approx_eq::<f32>(&y, burn::tensor::Tolerance::absolute(1e-6));
            }
        }
    }

    fn scene(dev: &burn::tensor::Device<B>, n: usize, a: usize, d: usize) -> PoolInput<B> {
        PoolInput {
            pos: Tensor::random([n, a, 2], Distribution::Uniform(-5.0, 5.0), dev),
            vel: Tensor::random([n, a, 2], Distribution::Uniform(-10.0, 10.0), dev),
            hidden: Tensor::random([n, a, d], Distribution::Normal(0.0, 1.0), dev),
            mask: Tensor::ones([n, a], dev),
        }
    }

    /// A `[2, 5]` agent mask (two scenes of five slots).
    fn mask_2x5(dev: &burn::tensor::Device<B>, v: [f32; 10]) -> Tensor<B, 2> {
        Tensor::from_data(TensorData::new(v.to_vec(), [2, 5]), dev)
    }

    fn max_abs_diff<const D: usize>(x: Tensor<B, D>, y: Tensor<B, D>) -> f32 {
        (x - y).abs().max().into_scalar()
    }

    /// The factored pairwise computation is the direct one, reorganised.
    #[test]
    fn factored_equals_direct() {
        let dev = Default::default();
        for kind in [Pooling::Vap, Pooling::SocialGan] {
            for source in [VelocitySource::Neighbour, VelocitySource::Ego] {
                for include_self in [true, false] {
                    let base = cfg(kind)
                        .with_velocity_source(source)
                        .with_include_self(include_self);
                    let factored = base.clone().init::<B>(&dev).expect("pooling");
                    let direct = factored.clone();
                    let set = |m: PoolingNet<B>, mode| match m {
                        PoolingNet::Vap(mut v) => {
                            v.opts.pairwise = mode;
                            PoolingNet::Vap(v)
                        }
                        PoolingNet::SocialGan(mut v) => {
                            v.opts.pairwise = mode;
                            PoolingNet::SocialGan(v)
                        }
                        other => other,
                    };
                    let factored = set(factored, PairwiseMode::Factored);
                    let direct = set(direct, PairwiseMode::Direct);
                    let mut input = scene(&dev, 2, 5, 6);
                    input.mask = mask_2x5(&dev, [1., 1., 0., 1., 1., 1., 1., 1., 1., 0.]);
                    let x = factored.forward(input.clone());
                    let y = direct.forward(input);
                    let diff = max_abs_diff(x.pooled, y.pooled);
                    assert!(
                        diff < 1e-4,
                        "{kind:?} {source:?} self={include_self}: {diff}"
                    );
                    if let (Some(p), Some(q)) = (x.attention, y.attention) {
                        assert!(max_abs_diff(p, q) < 1e-5);
                    }
                }
            }
        }
    }

    fn with_neighbours(m: &PoolingNet<B>, k: usize, chunk_elems: usize) -> PoolingNet<B> {
        let mut m = m.clone();
        if let PoolingNet::Vap(v) = &mut m {
            v.opts.neighbours = k;
            v.opts.chunk_elems = chunk_elems;
        }
        m
    }

    /// With at least as many partners as an agent has valid ones, the neighbourhood
    /// is the whole scene: the all-pairs result, padding slots and a lone agent
    /// included, chunked or not, with and without self.
    #[test]
    fn nearest_covering_every_partner_is_all_pairs() {
        let dev = Default::default();
        for include_self in [true, false] {
            let all = cfg(Pooling::Vap)
                .with_include_self(include_self)
                .init::<B>(&dev)
                .expect("pooling");
            // Scene 1: 4 real agents of 5; scene 2: one real agent.
            let mut input = scene(&dev, 2, 5, 6);
            input.mask = mask_2x5(&dev, [1., 1., 0., 1., 1., 0., 0., 1., 0., 0.]);
            let x = all.forward(input.clone());
            for chunk in [usize::MAX / 2, 1] {
                let y = with_neighbours(&all, 4, chunk).forward(input.clone());
                let real = input.mask.clone().unsqueeze_dim::<3>(2);
                let diff = max_abs_diff(x.pooled.clone() * real.clone(), y.pooled * real.clone());
                assert!(diff < 1e-5, "self={include_self} chunk={chunk}: {diff}");
                let (p, q) = (x.attention.clone().expect("vap"), y.attention.expect("vap"));
                assert!(max_abs_diff(p * real.clone(), q * real) < 1e-6);
            }
        }
    }

    /// Each agent's result is the all-pairs pooling of the sub-scene made of it and its
    /// `k − 1` nearest agents (host brute force), and the attention is zero off them.
    #[test]
    fn nearest_equals_pooling_the_sub_scene_of_the_nearest() {
        let dev = Default::default();
        let (a, k, d) = (7usize, 3usize, 6usize);
        let all = cfg(Pooling::Vap).init::<B>(&dev).expect("pooling");
        let near = with_neighbours(&all, k, usize::MAX / 2);
        let input = scene(&dev, 1, a, d);
        let out = near.forward(input.clone());
        let pos: Vec<f32> = input.pos.to_data().to_vec().expect("f32");
        let pooled: Vec<f32> = out.pooled.to_data().to_vec().expect("f32");
        let att: Vec<f32> = out.attention.expect("vap").to_data().to_vec().expect("f32");
        let db = pooled.len() / a;
        for i in 0..a {
            let d2 = |j: usize| {
                (pos[2 * j] - pos[2 * i]).powi(2) + (pos[2 * j + 1] - pos[2 * i + 1]).powi(2)
            };
            let mut order: Vec<usize> = (0..a).collect();
            order.sort_by(|&x, &y| d2(x).total_cmp(&d2(y)));
            let mut keep = order[..k].to_vec();
            assert_eq!(keep[0], i, "an agent is its own nearest");
            keep.sort_unstable();
            for j in 0..a {
                if !keep.contains(&j) {
                    assert_eq!(att[i * a + j], 0.0, "attention of {i} on far agent {j}");
                }
            }
            let ids = Tensor::<B, 1, Int>::from_data(
                TensorData::new(keep.iter().map(|&j| j as i64).collect::<Vec<_>>(), [k]),
                &dev,
            );
            let sub = PoolInput {
                pos: input.pos.clone().select(1, ids.clone()),
                vel: input.vel.clone().select(1, ids.clone()),
                hidden: input.hidden.clone().select(1, ids),
                mask: Tensor::ones([1, k], &dev),
            };
            let row = keep.iter().position(|&j| j == i).expect("kept");
            let want: Vec<f32> = all.forward(sub).pooled.to_data().to_vec().expect("f32");
            for f in 0..db {
                let (x, y) = (pooled[i * db + f], want[row * db + f]);
                assert!((x - y).abs() < 1e-5, "agent {i} feature {f}: {x} vs {y}");
            }
        }
    }

    /// A neighbourhood is VAP-Net's (factored) alone: asked of another pooling it is an
    /// error, in the configuration and on a built module; 0 (all agents) always goes.
    #[test]
    fn neighbourhoods_are_for_factored_vap_net_only() {
        let dev = Default::default();
        let mut sgan = cfg(Pooling::SocialGan).init::<B>(&dev).expect("pooling");
        assert!(sgan.set_neighbours(0).is_ok());
        let err = sgan
            .set_neighbours(8)
            .expect_err("Social-GAN has no neighbourhood");
        assert!(err.to_string().contains("Social-GAN"), "{err}");
        let mut vap = cfg(Pooling::Vap).init::<B>(&dev).expect("pooling");
        assert!(vap.set_neighbours(8).is_ok());
        let model = KiGanConfig::new().with_pool_neighbours(8);
        assert!(model.validate().is_ok());
        for bad in [
            model.clone().with_pooling(Pooling::SocialGan),
            model.clone().with_pairwise(PairwiseMode::Direct),
        ] {
            let err = bad.validate().expect_err("not factored VAP-Net");
            assert!(err.to_string().contains("pool_neighbours"), "{err}");
        }
    }

    /// Chunking over query agents changes nothing.
    #[test]
    fn chunked_equals_unchunked() {
        let dev = Default::default();
        for kind in [Pooling::Vap, Pooling::SocialGan] {
            let whole = cfg(kind).init::<B>(&dev).expect("pooling");
            let mut chunked = whole.clone();
            match &mut chunked {
                PoolingNet::Vap(v) => v.opts.chunk_elems = 1,
                PoolingNet::SocialGan(v) => v.opts.chunk_elems = 1,
                PoolingNet::SocialLstm(_) => {}
            }
            let input = scene(&dev, 1, 7, 6);
            let diff = max_abs_diff(
                whole.forward(input.clone()).pooled,
                chunked.forward(input).pooled,
            );
            assert!(diff < 1e-6, "{kind:?}: {diff}");
        }
    }

    /// Attention weights are a distribution over the valid neighbours, depend on the
    /// geometry, and are not constant over neighbours (the reference code's defect
    /// would make every weight 1).
    #[test]
    fn attention_is_a_real_softmax_over_neighbours() {
        let dev = Default::default();
        let net = cfg(Pooling::Vap).init::<B>(&dev).expect("pooling");
        let mut input = scene(&dev, 1, 6, 6);
        let mask = vec![1.0f32, 1.0, 1.0, 0.0, 1.0, 1.0];
        input.mask = Tensor::from_data(TensorData::new(mask.clone(), [1, 6]), &dev);
        let w: Vec<f32> = net
            .forward(input.clone())
            .attention
            .expect("vap")
            .into_data()
            .to_vec()
            .expect("f32");
        for i in 0..6 {
            let row = &w[i * 6..(i + 1) * 6];
            let sum: f32 = row.iter().sum();
            if mask[i] == 1.0 {
                assert!((sum - 1.0).abs() < 1e-5, "row {i} sums to {sum}");
                assert_eq!(row[3], 0.0, "padding neighbour got weight");
                let valid: Vec<f32> = (0..6).filter(|&j| mask[j] == 1.0).map(|j| row[j]).collect();
                let (lo, hi) = valid
                    .iter()
                    .fold((f32::MAX, f32::MIN), |(l, h), &x| (l.min(x), h.max(x)));
                assert!(
                    hi - lo > 1e-4,
                    "row {i}: weights constant over neighbours: {valid:?}"
                );
            } else {
                assert_eq!(sum, 0.0, "padding row has weights");
            }
        }
        // Move one neighbour: the weights of the others change.
        let mut moved = input.clone();
        let shift = Tensor::<B, 3>::from_data(
            TensorData::new(
                vec![
                    0.0f32, 0.0, 0.0, 0.0, 8.0, -6.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                ],
                [1, 6, 2],
            ),
            &dev,
        );
        moved.pos = moved.pos + shift;
        let w2: Vec<f32> = net
            .forward(moved)
            .attention
            .expect("vap")
            .into_data()
            .to_vec()
            .expect("f32");
        let change = w
            .iter()
            .zip(&w2)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(change > 1e-4, "attention ignores geometry");
    }

    /// Without `j = i`, a lone agent pools to zeros (no NaN).
    #[test]
    fn lone_agent_without_self_pools_to_zero() {
        let dev = Default::default();
        let net = cfg(Pooling::Vap)
            .with_include_self(false)
            .init::<B>(&dev)
            .expect("pooling");
        let mut input = scene(&dev, 1, 3, 6);
        input.mask = Tensor::from_data(TensorData::new(vec![1.0f32, 0.0, 0.0], [1, 3]), &dev);
        let out = net.forward(input);
        let p: Vec<f32> = out.pooled.into_data().to_vec().expect("f32");
        assert!(p.iter().all(|x| *x == 0.0), "{p:?}");
        let w: Vec<f32> = out
            .attention
            .expect("vap")
            .into_data()
            .to_vec()
            .expect("f32");
        assert!(w.iter().all(|x| x.is_finite() && *x == 0.0));
    }

    /// The occupancy grid sums neighbour states into the right cells.
    #[test]
    fn grid_pool_bins_neighbours() {
        let dev = Default::default();
        let PoolingNet::SocialLstm(mut grid) = cfg(Pooling::SocialLstm)
            .with_grid_size(2)
            .with_grid_cell(1.0)
            .init::<B>(&dev)
            .expect("pooling")
        else {
            panic!("wrong module")
        };
        // Identity-like read-out: G²·D = 4·1 → 4, weight = I, no bias.
        grid.out.weight = burn::module::Param::from_tensor(Tensor::eye(4, &dev));
        grid.out.bias = None;
        // Agent 0 at origin; agent 1 at (−0.5, 0.5) → cell (0,1) = index 1; agent 2 at (0.5, −0.5)
        // → cell (1,0) = index 2; agent 3 far away → outside.
        let pos = Tensor::from_data(
            TensorData::new(vec![0.0f32, 0.0, -0.5, 0.5, 0.5, -0.5, 9.0, 9.0], [1, 4, 2]),
            &dev,
        );
        let hidden = Tensor::from_data(
            TensorData::new(vec![100.0f32, 1.0, 2.0, 3.0], [1, 4, 1]),
            &dev,
        );
        let input = PoolInput {
            pos: pos.clone(),
            vel: pos,
            hidden,
            mask: Tensor::ones([1, 4], &dev),
        };
        let p: Vec<f32> = grid
            .forward(input)
            .pooled
            .into_data()
            .to_vec()
            .expect("f32");
        assert_eq!(&p[0..4], &[0.0, 1.0, 2.0, 0.0]);
    }
}
