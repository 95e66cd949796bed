//! Hand-written GPU kernels for the inference hot path.
//!
//! On a GPU the generator's forward is launch-bound: a scene of 8 agents cost about
//! 2,000 kernel launches a call (one H100, `kigan-bench infer --launch-log`), most of
//! them element-wise passes of a few thousand values. Two kinds dominate, and each
//! becomes one launch here:
//! - the LSTM cell update (four gate activations, the cell and the hidden state: about
//!   fifteen element-wise passes a step as a tensor program, with the addition of the
//!   input and recurrent gates and the gate scale) — [`lstm_cell`], [`lstm_cell_sum`];
//! - f32-accurate matrix products: Burn's CUDA matmul runs on the tensor cores in TF32,
//!   and the exact hi/lo split of [`crate::precision`] costs about nine passes per
//!   product on top of the matmul; cubek's unit matmul (one thread per output tile, f32
//!   fused multiply-adds on the CUDA cores) is exact in one launch — [`exact_matmul`].
//!
//! Each function takes tensors of any backend and returns `None` unless the backend is
//! burn's CUDA backend (no autodiff, no fusion) and the kernel is enabled
//! ([`set_enabled`]), so the model's code stays generic: a caller keeps its tensor
//! program for every other backend, for training, and when a kernel declines.

use std::sync::atomic::{AtomicBool, Ordering};

use burn::tensor::{Tensor, backend::Backend};

use super::nn::LstmCellState;

/// Whether [`lstm_cell`] may be used (process-wide; on unless [`set_enabled`] says not).
static LSTM_CELL: AtomicBool = AtomicBool::new(true);
/// Whether [`exact_matmul`] may be used (process-wide; on unless [`set_enabled`] says not).
static EXACT_MATMUL: AtomicBool = AtomicBool::new(true);

/// Turns the hand-written kernels on or off for the whole process, each on its own
/// (off, the backend runs the plain tensor program). Both are on by default: on an
/// H200 their forecasts matched the CPU's within 8.5e-7 (relative; `kigan-bench infer
/// --device cuda --agree`, `bench/results/infer-gpu-ref.md`) and they cut the launches
/// of an 8-agent forward from about 2,000 to 241; `kigan-bench infer --kernels none`
/// measures the plain program beside them.
pub fn set_enabled(lstm_cell: bool, exact_matmul: bool) {
    LSTM_CELL.store(lstm_cell, Ordering::Release);
    EXACT_MATMUL.store(exact_matmul, Ordering::Release);
}

/// Whether backend `B` has the kernels of this module.
pub fn has_kernels<B: Backend>() -> bool {
    imp::is_cuda::<B>()
}

/// Whether [`exact_matmul`] answers for backend `B` (it has the kernel and it is on).
pub fn exact_matmul_available<B: Backend>() -> bool {
    EXACT_MATMUL.load(Ordering::Acquire) && has_kernels::<B>()
}

/// Whether [`lstm_cell`] answers for backend `B` (it has the kernel and it is on).
pub fn lstm_cell_available<B: Backend>() -> bool {
    LSTM_CELL.load(Ordering::Acquire) && has_kernels::<B>()
}

/// The LSTM cell update of [`crate::nn::lstm_cell_scaled`] in one launch:
/// `σ(x) = 1/(1 + e^{s·x})` of the pre-scaled gates (i, f, o; `tanh g = 2σ(2g) − 1`),
/// `c' = f·c + i·g`, `h' = o·tanh(c')`.
///
/// # Shapes
/// - `scaled`: `[N, 4H]` (gate pre-activations times the column scale), `cell`: `[N, H]`
/// - output: `[N, H]` each; `None` where [`lstm_cell_available`] is false
pub fn lstm_cell<B: Backend>(
    scaled: &Tensor<B, 2>,
    cell: &Tensor<B, 2>,
    h: usize,
) -> Option<LstmCellState<B>> {
    if !lstm_cell_available::<B>() {
        return None;
    }
    imp::launch_lstm(scaled, None, cell, h, true)
}

/// [`lstm_cell`] of the gate pre-activations `a + b` in one launch, where `b` is
/// `[N, 4H]` or one row `[1, 4H]` added to every row (a bias); `scaled` says whether
/// the sum is already multiplied by the column scale of
/// [`crate::nn::FusedLstm::gate_scale`] (else the kernel applies it).
///
/// # Shapes
/// - `a`: `[N, 4H]`, `b`: `[N, 4H]` or `[1, 4H]`, `cell`: `[N, H]`
/// - output: `[N, H]` each; `None` where [`lstm_cell_available`] is false
pub fn lstm_cell_sum<B: Backend>(
    a: &Tensor<B, 2>,
    b: &Tensor<B, 2>,
    cell: &Tensor<B, 2>,
    h: usize,
    scaled: bool,
) -> Option<LstmCellState<B>> {
    if !lstm_cell_available::<B>() {
        return None;
    }
    imp::launch_lstm(a, Some(b), cell, h, scaled)
}

/// `a · b` with f32 accuracy in one launch (no TF32 rounding of the operands).
///
/// # Shapes
/// - `a`: `[..., M, K]`, `b`: `[..., K, N]` (batch axes broadcast as Burn's `matmul`)
/// - output: `[..., M, N]`; `None` where [`exact_matmul_available`] is false or no
///   exact kernel accepts the shapes
pub fn exact_matmul<B: Backend, const D: usize>(
    a: &Tensor<B, D>,
    b: &Tensor<B, D>,
) -> Option<Tensor<B, D>> {
    if !exact_matmul_available::<B>() {
        return None;
    }
    imp::exact_matmul(a, b)
}

/// Moves a value to type `U` when `T` is `U` (the same type under two names, as a
/// generic `Tensor<B, D>` is `Tensor<Cuda, D>` when `B` is `Cuda`); gives it back
/// otherwise.
#[cfg_attr(
    not(all(feature = "cuda", not(feature = "cuda-fusion"))),
    allow(dead_code)
)]
fn cast<T: 'static, U: 'static>(value: T) -> Result<U, T> {
    let mut slot = Some(value);
    if let Some(u) = (&mut slot as &mut dyn std::any::Any)
        .downcast_mut::<Option<U>>()
        .and_then(Option::take)
    {
        return Ok(u);
    }
    match slot {
        Some(value) => Err(value),
        // A successful downcast took the value and returned above.
        None => unreachable!("cast: the value was taken without being returned"),
    }
}

#[cfg(all(feature = "cuda", not(feature = "cuda-fusion")))]
mod imp {
    //! The CUDA implementations (burn's `CubeBackend<CudaRuntime, f32, i32, u8>`).
    use burn::backend::Cuda;
    use burn::tensor::{Tensor, TensorPrimitive, backend::Backend};
    use burn_cubecl::kernel::into_contiguous;
    use burn_cubecl::kernel::matmul::init_matmul_output;
    use burn_cubecl::ops::numeric::empty_device_dtype;
    use burn_cubecl::tensor::CubeTensor;
    use cubecl::calculate_cube_count_elemwise;
    use cubecl::cuda::CudaRuntime;
    use cubecl::prelude::*;
    use cubek::matmul::definition::{MatmulElems, MatmulGlobalElems};
    use cubek::matmul::launch::{Strategy, launch_ref};
    use cubek::std::InputBinding;

    use super::cast;
    use crate::nn::LstmCellState;

    pub(super) fn is_cuda<B: Backend>() -> bool {
        std::any::TypeId::of::<B>() == std::any::TypeId::of::<Cuda>()
    }

    fn primitive<const D: usize>(t: Tensor<Cuda, D>) -> CubeTensor<CudaRuntime> {
        t.into_primitive().tensor()
    }

    fn tensor<const D: usize>(p: CubeTensor<CudaRuntime>) -> Tensor<Cuda, D> {
        Tensor::from_primitive(TensorPrimitive::Float(p))
    }

    /// One thread per `(row, unit)` of the `[N, H]` state: the cell update of the gate
    /// pre-activations `a` (`[N, 4H]`), plus `b` when `has_b` (`[N, 4H]`, or one
    /// broadcast row `[1, 4H]` when `b_row`), times the gate scale (−1 for i, f, o; −2
    /// for g) unless `scaled`; all contiguous, f32.
    #[cube(launch)]
    fn lstm_kernel<F: Float>(
        a: &Array<F>,
        b: &Array<F>,
        cell: &Array<F>,
        hidden_out: &mut Array<F>,
        cell_out: &mut Array<F>,
        #[comptime] h: usize,
        #[comptime] has_b: bool,
        #[comptime] b_row: bool,
        #[comptime] scaled: bool,
    ) {
        let idx = ABSOLUTE_POS;
        if idx < cell.len() {
            let row = idx / h;
            let col = idx - row * h;
            let base = row * 4 * h + col;
            let bbase = if b_row { col } else { base };
            let one = F::new(1.0);
            let two = F::new(2.0);
            let s_ifo = if scaled { one } else { F::new(-1.0) };
            let s_g = if scaled { one } else { F::new(-2.0) };
            let pi = if has_b { a[base] + b[bbase] } else { a[base] };
            let pf = if has_b {
                a[base + h] + b[bbase + h]
            } else {
                a[base + h]
            };
            let po = if has_b {
                a[base + 2 * h] + b[bbase + 2 * h]
            } else {
                a[base + 2 * h]
            };
            let pg = if has_b {
                a[base + 3 * h] + b[bbase + 3 * h]
            } else {
                a[base + 3 * h]
            };
            let i = one / (one + F::exp(s_ifo * pi));
            let f = one / (one + F::exp(s_ifo * pf));
            let o = one / (one + F::exp(s_ifo * po));
            let g = two * (one / (one + F::exp(s_g * pg))) - one;
            let c = f * cell[idx] + i * g;
            let t = two * (one / (one + F::exp(F::new(-2.0) * c))) - one;
            cell_out[idx] = c;
            hidden_out[idx] = o * t;
        }
    }

    /// [`lstm_kernel`] on `a (+ b)` and `cell`, checked: `a` `[N, 4H]`, `b` the same or
    /// `[1, 4H]`, `cell` `[N, H]`; `None` for any other shapes or another backend.
    pub(super) fn launch_lstm<B: Backend>(
        a: &Tensor<B, 2>,
        b: Option<&Tensor<B, 2>>,
        cell: &Tensor<B, 2>,
        h: usize,
        scaled: bool,
    ) -> Option<LstmCellState<B>> {
        let a = cast::<_, Tensor<Cuda, 2>>(a.clone()).ok()?;
        let b = match b {
            Some(b) => Some(cast::<_, Tensor<Cuda, 2>>(b.clone()).ok()?),
            None => None,
        };
        let cell = cast::<_, Tensor<Cuda, 2>>(cell.clone()).ok()?;
        let [n, w] = a.dims();
        let b_rows = b.as_ref().map(|b| b.dims());
        if w != 4 * h || cell.dims() != [n, h] || n * h == 0 {
            return None;
        }
        if let Some([bn, bw]) = b_rows
            && (bw != w || (bn != n && bn != 1))
        {
            return None;
        }
        let a = into_contiguous(primitive(a));
        let b = b.map(|b| into_contiguous(primitive(b)));
        let cell = into_contiguous(primitive(cell));
        let client = cell.client.clone();
        let shape = cell.meta.shape().clone();
        let hidden_out = empty_device_dtype(
            client.clone(),
            cell.device.clone(),
            shape.clone(),
            cell.dtype,
        );
        let cell_out = empty_device_dtype(client.clone(), cell.device.clone(), shape, cell.dtype);
        let units = cell.meta.num_elements();
        let cube_dim = CubeDim::new(&client, units);
        let cube_count = calculate_cube_count_elemwise(&client, units, cube_dim);
        let b_row = matches!(b_rows, Some([1, _])) && n != 1;
        let has_b = b.is_some();
        lstm_kernel::launch::<f32, CudaRuntime>(
            &client,
            cube_count,
            cube_dim,
            a.clone().into_array_arg(),
            // Without `b` the kernel never reads its second input.
            b.unwrap_or(a).into_array_arg(),
            cell.into_array_arg(),
            hidden_out.clone().into_array_arg(),
            cell_out.clone().into_array_arg(),
            h,
            has_b,
            b_row,
            scaled,
        );
        Some(LstmCellState {
            hidden: cast::<Tensor<Cuda, 2>, Tensor<B, 2>>(tensor(hidden_out)).ok()?,
            cell: cast::<Tensor<Cuda, 2>, Tensor<B, 2>>(tensor(cell_out)).ok()?,
        })
    }

    pub(super) fn exact_matmul<B: Backend, const D: usize>(
        a: &Tensor<B, D>,
        b: &Tensor<B, D>,
    ) -> Option<Tensor<B, D>> {
        let a = primitive(cast::<_, Tensor<Cuda, D>>(a.clone()).ok()?);
        let b = primitive(cast::<_, Tensor<Cuda, D>>(b.clone()).ok()?);
        let out = init_matmul_output(&a, &b, a.dtype);
        // The unit matmul first (register tiles, f32 FMAs); the naive kernel where it
        // declines the shapes. Neither touches the tensor cores.
        for strategy in [Strategy::SimpleUnit(Default::default()), Strategy::Naive] {
            let mut dtypes = MatmulElems::from_globals(&MatmulGlobalElems {
                lhs: a.dtype.into(),
                rhs: b.dtype.into(),
                out: out.dtype.into(),
            });
            let launched = launch_ref(
                &strategy,
                &out.client,
                InputBinding::new(a.clone().binding(), a.dtype.into()),
                InputBinding::new(b.clone().binding(), b.dtype.into()),
                out.clone().binding(),
                &mut dtypes,
            );
            if launched.is_ok() {
                return cast::<Tensor<Cuda, D>, Tensor<B, D>>(tensor(out)).ok();
            }
        }
        None
    }
}

#[cfg(not(all(feature = "cuda", not(feature = "cuda-fusion"))))]
mod imp {
    //! No kernels in this build: every backend takes its tensor program (the callers
    //! ask [`is_cuda`] first, so the launchers below are never reached).
    use burn::tensor::{Tensor, backend::Backend};

    use crate::nn::LstmCellState;

    // The signature of the CUDA build's, where `B` is compared with burn's `Cuda`.
    #[allow(clippy::extra_unused_type_parameters)]
    pub(super) fn is_cuda<B: Backend>() -> bool {
        false
    }

    pub(super) fn launch_lstm<B: Backend>(
        _: &Tensor<B, 2>,
        _: Option<&Tensor<B, 2>>,
        _: &Tensor<B, 2>,
        _: usize,
        _: bool,
    ) -> Option<LstmCellState<B>> {
        None
    }

    pub(super) fn exact_matmul<B: Backend, const D: usize>(
        _: &Tensor<B, D>,
        _: &Tensor<B, D>,
    ) -> Option<Tensor<B, D>> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cast_moves_between_one_type_and_gives_back_another() {
        assert_eq!(cast::<u32, u32>(7), Ok(7));
        assert_eq!(cast::<u32, u64>(7), Err(7));
        let v = vec![1.0f32, 2.0];
        assert_eq!(cast::<Vec<f32>, Vec<f32>>(v.clone()), Ok(v));
    }

    #[test]
    fn cpu_backends_have_no_kernels() {
        type B = burn::backend::NdArray;
        assert!(!has_kernels::<B>());
        assert!(!exact_matmul_available::<B>() && !lstm_cell_available::<B>());
        let dev = Default::default();
        let a = Tensor::<B, 2>::ones([2, 3], &dev);
        let b = Tensor::<B, 2>::ones([3, 4], &dev);
        assert!(exact_matmul(&a, &b).is_none());
        let gates = Tensor::<B, 2>::zeros([2, 8], &dev);
        let cell = Tensor::<B, 2>::zeros([2, 2], &dev);
        assert!(lstm_cell(&gates, &cell, 2).is_none());
        assert!(lstm_cell_sum(&gates, &gates, &cell, 2, false).is_none());
    }
}
