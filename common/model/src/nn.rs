//! Small building blocks shared by the encoders, the decoder and the discriminator.
//!
//! [`FusedLstm`] exists because the decoder is driven one step at a time with inputs
//! that depend on the previous step's output, and because speed matters on CPU: it
//! keeps the four gates in one `[d_in, 4H]` and one `[H, 4H]` matrix (two matmuls per
//! step instead of `burn_nn::Lstm`'s eight), precomputes input gates for a whole known
//! sequence in one matmul, and exposes the single step and the raw weights so that the
//! decoder can fold its linear read-out/embedding chain into the recurrence.

use burn::config::Config;
use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Bool, Int, Tensor, backend::Backend};

use super::precision::{Rhs, affine_prepared, linear, matmul_prepared};

/// Configuration of a [`FusedLstm`].
#[derive(Config, Debug)]
pub struct FusedLstmConfig {
    /// Input feature width.
    pub d_input: usize,
    /// Hidden / cell width `H`.
    pub d_hidden: usize,
}

/// A single-layer LSTM with fused gate matrices. Gate order along the `4H` axis:
/// input, forget, output, cell candidate (`[i | f | o | g]`).
#[derive(Module, Debug)]
pub struct FusedLstm<B: Backend> {
    /// `x → 4H`, with the gate biases.
    pub input: Linear<B>,
    /// `h → 4H`, no bias.
    pub hidden: Linear<B>,
    /// `H`.
    pub d_hidden: usize,
}

/// Hidden and cell state of a [`FusedLstm`], each `[N, H]`.
#[derive(Debug, Clone)]
pub struct LstmCellState<B: Backend> {
    /// `h`, `[N, H]`.
    pub hidden: Tensor<B, 2>,
    /// `c`, `[N, H]`.
    pub cell: Tensor<B, 2>,
}

impl FusedLstmConfig {
    /// Builds the module. Weights use Burn's default (PyTorch-like uniform ±1/√fan_in);
    /// the forget-gate bias starts at 1 so that early training keeps memory.
    pub fn init<B: Backend>(&self, device: &B::Device) -> FusedLstm<B> {
        let h = self.d_hidden;
        let mut input = LinearConfig::new(self.d_input, 4 * h).init(device);
        let forget = Tensor::<B, 1>::zeros([4 * h], device).slice_fill(h..2 * h, 1.0);
        input.bias = Some(Param::from_tensor(forget));
        materialize(FusedLstm {
            input,
            hidden: LinearConfig::new(h, 4 * h).with_bias(false).init(device),
            d_hidden: h,
        })
    }
}

impl<B: Backend> FusedLstm<B> {
    /// Input-gate pre-activations `x·W_x + b` for any number of leading axes.
    ///
    /// # Shapes
    /// - `x`: `[..., d_input]`
    /// - output: `[..., 4H]`
    pub fn input_gates<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        linear(&self.input, x)
    }

    /// One step from precomputed input gates.
    ///
    /// # Shapes
    /// - `gates_x`: `[N, 4H]` (from [`FusedLstm::input_gates`])
    /// - `state`: `[N, H]` each; `None` means zeros
    /// - output: `[N, H]` each
    pub fn step(&self, gates_x: Tensor<B, 2>, state: Option<LstmCellState<B>>) -> LstmCellState<B> {
        self.step_prepared(gates_x, state, &self.recurrent_weight())
    }

    /// The recurrent matrix `W_h` prepared for [`FusedLstm::step_prepared`] (once per
    /// sequence rather than once per step).
    ///
    /// # Shapes
    /// - output: `[H, 4H]` (`[3H, 4H]` stacked under exact matmul precision)
    pub fn recurrent_weight(&self) -> Rhs<B, 2> {
        Rhs::new(self.hidden.weight.val())
    }

    /// [`FusedLstm::step`] with `W_h` from [`FusedLstm::recurrent_weight`].
    ///
    /// # Shapes
    /// - as [`FusedLstm::step`]
    pub fn step_prepared(
        &self,
        gates_x: Tensor<B, 2>,
        state: Option<LstmCellState<B>>,
        w_h: &Rhs<B, 2>,
    ) -> LstmCellState<B> {
        let [n, _] = gates_x.dims();
        let h = self.d_hidden;
        let (gates, cell) = match state {
            // [N,4H] + [N,H]·[H,4H]
            Some(s) => {
                let recurrent = matmul_prepared(s.hidden, w_h);
                // One launch for the sum, the scale and the cell update where there is a kernel.
                if let Some(next) =
                    super::kernels::lstm_cell_sum(&gates_x, &recurrent, &s.cell, h, false)
                {
                    return next;
                }
                (gates_x + recurrent, s.cell)
            }
            None => (gates_x, Tensor::zeros([n, h], &self.input.weight.device())),
        };
        self.gate_update(gates, cell)
    }

    /// The LSTM cell update from full gate pre-activations.
    ///
    /// # Shapes
    /// - `gates`: `[N, 4H]`, `cell`: `[N, H]`
    /// - output: `[N, H]` each
    pub fn gate_update(&self, gates: Tensor<B, 2>, cell: Tensor<B, 2>) -> LstmCellState<B> {
        let scale = self.gate_scale(&gates.device()).unsqueeze_dim(0); // [1,4H]
        self.gate_update_scaled(gates * scale, cell)
    }

    /// Column scale `s = [−1 (i, f, o) | −2 (g)]` of [`FusedLstm::gate_update_scaled`].
    ///
    /// # Shapes
    /// - output: `[4H]`
    pub fn gate_scale(&self, device: &B::Device) -> Tensor<B, 1> {
        let h = self.d_hidden;
        Tensor::full([4 * h], -1.0, device).slice_fill(3 * h..4 * h, -2.0)
    }

    /// The cell update from gate pre-activations already multiplied column-wise by
    /// [`FusedLstm::gate_scale`], so that one `exp` pass gives all four activations:
    /// `σ(x) = 1/(1 + e^{−x})` for i, f, o and `tanh(g) = 2σ(2g) − 1`. (Callers that
    /// build gates from their own matrices fold `s` into them and skip a pass.)
    ///
    /// # Shapes
    /// - `scaled`: `[N, 4H]`, `cell`: `[N, H]`
    /// - output: `[N, H]` each
    pub fn gate_update_scaled(&self, scaled: Tensor<B, 2>, cell: Tensor<B, 2>) -> LstmCellState<B> {
        lstm_cell_scaled(scaled, cell, self.d_hidden)
    }

    /// Runs the whole sequence and returns the final state.
    ///
    /// # Shapes
    /// - `x`: `[N, L, d_input]` (batch first)
    /// - output: `[N, H]` each
    pub fn forward(&self, x: Tensor<B, 3>) -> LstmCellState<B> {
        let [n, l, d] = x.dims();
        // Time-major so that each step's slice is contiguous: [L,N,d] → [L,N,4H].
        let gates = self
            .input_gates(x.swap_dims(0, 1).reshape([l * n, d]))
            .reshape([l, n, 4 * self.d_hidden]);
        let mut state = None;
        let w_h = self.recurrent_weight();
        for t in 0..l {
            let g_t = gates
                .clone()
                .narrow(0, t, 1)
                .reshape([n, 4 * self.d_hidden]); // [N,4H]
            state = Some(self.step_prepared(g_t, state, &w_h));
        }
        state.unwrap_or_else(|| {
            let device = self.input.weight.device();
            LstmCellState {
                hidden: Tensor::zeros([n, self.d_hidden], &device),
                cell: Tensor::zeros([n, self.d_hidden], &device),
            }
        })
    }
}

/// [`FusedLstm::gate_update_scaled`] as a free function of the hidden width `h` (so
/// that it can run on worker threads without the module).
///
/// # Shapes
/// - `scaled`: `[N, 4H]`, `cell`: `[N, H]`
/// - output: `[N, H]` each
pub fn lstm_cell_scaled<B: Backend>(
    scaled: Tensor<B, 2>,
    cell: Tensor<B, 2>,
    h: usize,
) -> LstmCellState<B> {
    if let Some(state) = super::kernels::lstm_cell(&scaled, &cell, h) {
        return state;
    }
    let act = clamp_for_grad(scaled).exp().add_scalar(1.0).recip(); // [N,4H]
    let i = act.clone().narrow(1, 0, h);
    let f = act.clone().narrow(1, h, h);
    let o = act.clone().narrow(1, 2 * h, h);
    let g = act.narrow(1, 3 * h, h).mul_scalar(2.0).sub_scalar(1.0); // [N,H]
    let cell = f * cell + i * g;
    let hidden = o * exp_tanh(cell.clone());
    LstmCellState { hidden, cell }
}

/// Whether `B` is a CPU backend without autodiff (`ndarray`, `flex`): where the model
/// takes its CPU-only paths (worker threads, the pooling's tree max). GPU backends and
/// training keep the plain tensor program.
pub fn cpu_inference<B: Backend>(device: &B::Device) -> bool {
    if B::ad_enabled(device) {
        return false;
    }
    let name = B::name(device);
    name.starts_with("ndarray") || name.starts_with("flex")
}

/// Worker threads a forward call may use on this backend and device.
///
/// `requested` is [`KiGanConfig::cpu_threads`](super::config::KiGanConfig::cpu_threads):
/// 0 means the CPUs this process may run on (`available_parallelism`, which follows
/// the affinity mask, e.g. `taskset -c 0,1` → 2), 1 the single-threaded path. Only the
/// CPU backends without autodiff (`ndarray`, `flex`) split work over threads: a GPU
/// backend queues kernels asynchronously anyway, and training keeps one autodiff graph
/// on one thread.
pub fn cpu_threads<B: Backend>(requested: usize, device: &B::Device) -> usize {
    static AUTO: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    if requested == 1 || !cpu_inference::<B>(device) {
        return 1;
    }
    if requested == 0 {
        *AUTO.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    } else {
        requested
    }
}

/// Maps `f` over `items`, the first on the calling thread and each other one on its
/// own scoped thread; results in the order of `items`. With one item, no thread is
/// started.
pub fn par_map<T: Send, R: Send, F: Fn(T) -> R + Sync>(items: Vec<T>, f: F) -> Vec<R> {
    let mut items = items.into_iter();
    let Some(first) = items.next() else {
        return Vec::new();
    };
    let rest: Vec<T> = items.collect();
    if rest.is_empty() {
        return vec![f(first)];
    }
    let f = &f;
    std::thread::scope(|scope| {
        let handles: Vec<_> = rest
            .into_iter()
            .map(|item| scope.spawn(move || f(item)))
            .collect();
        let mut out = Vec::with_capacity(handles.len() + 1);
        out.push(f(first));
        for h in handles {
            match h.join() {
                Ok(r) => out.push(r),
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
        out
    })
}

/// Splits `0..n` into at most `parts` contiguous ranges `(start, len)` of near-equal
/// length, none shorter than `min_len` (except when `n < min_len`: one range).
pub fn split_rows(n: usize, parts: usize, min_len: usize) -> Vec<(usize, usize)> {
    let parts = parts.min(n / min_len.max(1)).max(1);
    let base = n / parts;
    let extra = n % parts;
    let mut out = Vec::with_capacity(parts);
    let mut start = 0;
    for p in 0..parts {
        let len = base + usize::from(p < extra);
        out.push((start, len));
        start += len;
    }
    out
}

/// Makes glibc's allocator keep freed memory instead of returning it to the kernel
/// after every forward call.
///
/// A CPU forward call allocates and frees tensors of hundreds of KiB to tens of MiB.
/// With glibc's defaults the top of the heap is trimmed (and large blocks unmapped)
/// as soon as they are freed, so the next call faults the same pages in again: on the
/// 2-core VM that was ~2600 page faults and ~15 % of the call's CPU time in the
/// kernel at 12 agents, K = 20. This sets `M_TRIM_THRESHOLD` to 1 GiB, `M_TOP_PAD` to
/// 64 MiB and `M_MMAP_THRESHOLD` to its maximum (32 MiB), so blocks up to 32 MiB
/// are reused from the heap; the price is that the process keeps its peak heap. It is
/// process-wide and idempotent; call it once at start-up of an inference process.
/// Returns whether every setting was accepted (false on non-glibc targets).
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: the declaration matches glibc's `int mallopt(int param, int value)`
        // (malloc.h), which this cfg (linux + gnu) guarantees is linked.
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_TOP_PAD: i32 = -2;
        const M_MMAP_THRESHOLD: i32 = -3;
        // SAFETY: mallopt only changes allocator tunables; any value is either
        // accepted or rejected (return 0).
        unsafe {
            let a = mallopt(M_MMAP_THRESHOLD, 32 << 20);
            let b = mallopt(M_TRIM_THRESHOLD, 1 << 30);
            let c = mallopt(M_TOP_PAD, 64 << 20);
            a == 1 && b == 1 && c == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Visitor that forces every lazily initialised parameter to take its value.
struct Materialize;

impl<B: Backend> ModuleVisitor<B> for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let _ = param.val();
    }
    fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<B, D, Int>>) {
        let _ = param.val();
    }
    fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<B, D, Bool>>) {
        let _ = param.val();
    }
}

/// Initialises every parameter of `module` now.
///
/// Burn initialises parameters lazily, and a *clone* of a not-yet-initialised module
/// draws its own random values: a model that was cloned (to save it, to fork it onto
/// another device, to compare two code paths) before its first forward call would
/// silently not be the model that was saved. Every `init` of this crate calls this.
pub fn materialize<B: Backend, M: Module<B>>(module: M) -> M {
    materialize_in_place(&module);
    module
}

/// [`materialize`] through a shared reference (parameters initialise in place).
pub fn materialize_in_place<B: Backend, M: Module<B>>(module: &M) {
    module.visit(&mut Materialize);
}

/// Largest |x| fed to `exp` in [`exp_sigmoid`]: σ(±30) is 1 or 0 to f32 precision,
/// and the clamp keeps `exp` finite so that its backward pass never forms `0 · ∞`.
const SIGMOID_CLAMP: f64 = 30.0;

/// Logistic function `1 / (1 + e^{−x})` with a single `exp` per element.
///
/// Burn's generic `sigmoid` evaluates `exp(−log(1 + exp(−x)))` (three transcendental
/// calls) and ndarray's `tanh` goes through f64; on CPU these dominated the decoder, so
/// the LSTM uses this and [`exp_tanh`] instead (same values to f32 rounding).
///
/// # Shapes
/// - `x`: any; output: same
pub fn exp_sigmoid<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    clamp_for_grad(x.neg()).exp().add_scalar(1.0).recip()
}

/// Clamps to ±[`SIGMOID_CLAMP`] only on an autodiff backend: without a backward pass
/// `exp` may overflow to `∞` harmlessly (`1/(1+∞) = 0`), and the clamp would be one
/// more pass over the data.
fn clamp_for_grad<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    if B::ad_enabled(&x.device()) {
        x.clamp(-SIGMOID_CLAMP, SIGMOID_CLAMP)
    } else {
        x
    }
}

/// `tanh(x) = 2σ(2x) − 1` through [`exp_sigmoid`].
///
/// # Shapes
/// - `x`: any; output: same
pub fn exp_tanh<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    clamp_for_grad(x.mul_scalar(-2.0))
        .exp()
        .add_scalar(1.0)
        .recip()
        .mul_scalar(2.0)
        .sub_scalar(1.0)
}

/// Configuration of an [`Mlp`].
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// Layer widths, input first: `[d_in, h_1, …, d_out]` (at least two entries).
    pub dims: Vec<usize>,
    /// Apply ReLU after the last layer too (Social-GAN's `make_mlp` does).
    #[config(default = true)]
    pub final_relu: bool,
}

/// A stack of linear layers with ReLU between them.
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    /// The layers, input first.
    pub layers: Vec<Linear<B>>,
    /// ReLU after the last layer.
    pub final_relu: bool,
}

impl MlpConfig {
    /// Builds the module (an identity-free stack; `dims.len() < 2` gives no layers).
    pub fn init<B: Backend>(&self, device: &B::Device) -> Mlp<B> {
        let layers = self
            .dims
            .windows(2)
            .map(|w| LinearConfig::new(w[0], w[1]).init(device))
            .collect();
        Mlp {
            layers,
            final_relu: self.final_relu,
        }
    }
}

impl<B: Backend> Mlp<B> {
    /// # Shapes
    /// - `x`: `[..., d_in]`
    /// - output: `[..., d_out]`
    pub fn forward<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        let last = self.layers.len().saturating_sub(1);
        let mut x = x;
        for (i, layer) in self.layers.iter().enumerate() {
            x = linear(layer, x);
            if i < last || self.final_relu {
                x = relu(x);
            }
        }
        x
    }
}

/// Applies a 2-D linear map to the last axis of a rank-`D` tensor via one
/// `[rows, d_in]·[d_in, d_out]` matmul (flattening the leading axes first).
///
/// # Shapes
/// - `x`: `[..., d_in]`, `weight`: `[d_in, d_out]`, `bias`: `[d_out]`
/// - output: `[..., d_out]`
pub fn affine<B: Backend, const D: usize>(
    x: Tensor<B, D>,
    weight: Tensor<B, 2>,
    bias: Option<Tensor<B, 1>>,
) -> Tensor<B, D> {
    affine_prepared(x, &Rhs::new(weight), bias)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use burn::nn::LstmConfig;

    type B = NdArray;

    #[test]
    fn exp_activations_match_reference() {
        let dev = Default::default();
        let xs: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.25).collect();
        let x =
            Tensor::<B, 1>::from_data(burn::tensor::TensorData::new(xs.clone(), [xs.len()]), &dev);
        let s: Vec<f32> = exp_sigmoid(x.clone()).into_data().to_vec().expect("f32");
        let t: Vec<f32> = exp_tanh(x).into_data().to_vec().expect("f32");
        for ((x, s), t) in xs.iter().zip(&s).zip(&t) {
            let (x, s, t) = (f64::from(*x), f64::from(*s), f64::from(*t));
            assert!((s - 1.0 / (1.0 + (-x).exp())).abs() < 1e-6, "σ({x}) = {s}");
            assert!((t - x.tanh()).abs() < 1e-6, "tanh({x}) = {t}");
        }
    }

    /// Saturated activations keep finite gradients (the clamp under autodiff).
    #[test]
    fn exp_activations_have_finite_gradients_when_saturated() {
        type AB = burn::backend::Autodiff<B>;
        let dev = Default::default();
        let x = Tensor::<AB, 1>::from_data(
            burn::tensor::TensorData::new(vec![-300.0f32, -60.0, 0.0, 60.0, 300.0], [5]),
            &dev,
        )
        .require_grad();
        let y =
            (exp_sigmoid(x.clone().mul_scalar(1.0)) + exp_tanh(x.clone().mul_scalar(1.0))).sum();
        let grads = y.backward();
        let g: Vec<f32> = x
            .grad(&grads)
            .expect("grad")
            .into_data()
            .to_vec()
            .expect("f32");
        assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
        assert!((g[2] - 1.25).abs() < 1e-5, "{g:?}");
    }

    /// The fused LSTM computes the same function as `burn::nn::Lstm` with the same weights.
    #[test]
    fn fused_lstm_matches_burn_lstm() {
        let dev = Default::default();
        let (d, h, n, l) = (3, 5, 4, 6);
        let fused = FusedLstmConfig::new(d, h).init::<B>(&dev);
        let mut reference = LstmConfig::new(d, h, true).init::<B>(&dev);
        let wx = fused.input.weight.val(); // [d,4H]
        let bx = fused.input.bias.as_ref().map(|b| b.val()).expect("bias");
        let wh = fused.hidden.weight.val(); // [H,4H]
        let gate = |k: usize| {
            (
                wx.clone().narrow(1, k * h, h),
                bx.clone().narrow(0, k * h, h),
                wh.clone().narrow(1, k * h, h),
            )
        };
        let set = |g: &mut burn::nn::GateController<B>, k: usize| {
            let (w, b, u) = gate(k);
            g.input_transform.weight = Param::from_tensor(w);
            g.input_transform.bias = Some(Param::from_tensor(b));
            g.hidden_transform.weight = Param::from_tensor(u);
            g.hidden_transform.bias = g
                .hidden_transform
                .bias
                .take()
                .map(|p| p.map(|t| t.mul_scalar(0.0)));
        };
        set(&mut reference.input_gate, 0);
        set(&mut reference.forget_gate, 1);
        set(&mut reference.output_gate, 2);
        set(&mut reference.cell_gate, 3);
        let x = Tensor::<B, 3>::random(
            [n, l, d],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &dev,
        );
        let ours = fused.forward(x.clone());
        let (_, theirs) = reference.forward(x, None);
        let diff = (ours.hidden - theirs.hidden).abs().max().into_scalar();
        assert!(diff < 1e-5, "max |Δh| = {diff}");
        let diff = (ours.cell - theirs.cell).abs().max().into_scalar();
        assert!(diff < 1e-5, "max |Δc| = {diff}");
    }
}
