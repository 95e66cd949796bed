//! f32-accurate matrix products on backends whose f32 matmul is not f32.
//!
//! Burn 0.21's CUDA backend (cubecl / cubek) runs f32 matmuls on the tensor cores
//! whenever its autotuner finds them faster, and for that it rounds both operands to
//! TF32 (an 11-bit significand). On an H100 the generator's forecasts then differ from
//! the CPU's by up to 1.1e-3 relative (1.7 mm) once a scene has more than a handful of
//! agents — which kernel is picked depends on the shapes, so the error comes and goes
//! with the agent count. Nothing in Burn 0.21 turns this off.
//!
//! [`MatmulPrecision::Exact`] restores f32 accuracy without touching the backend: every
//! product `a·b` is computed as `[a_hi, a_hi, a_lo] · [b_hi; b_lo; b_hi]` (one matmul
//! with a three times longer inner axis), where `x = x_hi + x_lo` exactly and `x_hi`
//! has at most 11 significant bits, so that TF32 rounding leaves `x_hi` unchanged and
//! only touches the small `x_lo` (`|x_lo| ≤ 2^-10 |x|`). The split is element-wise
//! arithmetic, `m = 2^14·|x|`, `x_hi = (x + m) − m`, `x_lo = x − x_hi`: adding `m`
//! rounds `x` to the grid of `ulp(m) = 2^-9..2^-10 · |x|`. `m` is a power-of-two
//! multiple, so it is exact, and a compiler contracting `x + 2^14·|x|` into an FMA
//! (NVRTC does by default) gets the same bits. The per-element error left is about
//! `2^-21 |x|` (the dropped `a_lo·b_lo` and the TF32 rounding of the `lo` parts),
//! against `2^-11` for plain TF32 (see the tests, which emulate TF32 on the CPU).
//!
//! The choice is per backend type and process-wide ([`set_matmul_precision`]): the
//! inference paths on CUDA ask for `Exact` unless told otherwise; the CPU backends are
//! exact natively and never split; training keeps the fast native products.

use std::any::TypeId;
use std::sync::RwLock;
use std::sync::atomic::{AtomicBool, Ordering};

use burn::nn::Linear;
use burn::tensor::{Tensor, backend::Backend};

use super::kernels;

/// How a backend's f32 matrix products are computed by this crate's models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    /// The backend's own products: exact f32 on CPU, TF32 tensor cores on CUDA where
    /// the autotuner picks them. The default for every backend not set otherwise.
    #[default]
    Native,
    /// f32-accurate products: on burn's CUDA backend one launch of an f32 kernel on the
    /// CUDA cores ([`crate::kernels::exact_matmul`]); elsewhere, or with the kernels
    /// off, the hi/lo split (three times the multiply work, one matmul launch as
    /// before, plus the split's element-wise passes).
    Exact,
}

impl MatmulPrecision {
    /// `"native"` / `"exact"`.
    pub fn as_str(self) -> &'static str {
        match self {
            MatmulPrecision::Native => "native",
            MatmulPrecision::Exact => "exact",
        }
    }
}

/// A matmul precision name that is none of `exact`, `f32`, `native`, `tf32`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown matmul precision '{0}' (expected exact|native; tf32 = native)")]
pub struct UnknownPrecision(pub String);

impl std::str::FromStr for MatmulPrecision {
    type Err = UnknownPrecision;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "native" | "tf32" => Ok(MatmulPrecision::Native),
            "exact" | "f32" => Ok(MatmulPrecision::Exact),
            other => Err(UnknownPrecision(other.to_string())),
        }
    }
}

impl std::fmt::Display for MatmulPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Backend types that split their products.
static EXACT: RwLock<Vec<TypeId>> = RwLock::new(Vec::new());
/// Fast path: no backend splits (the CPU-only processes).
static ANY_EXACT: AtomicBool = AtomicBool::new(false);

/// Sets how the models compute matrix products on backend `B`, for the whole process
/// (every model, every thread). Call it before the first forward pass; changing it
/// later only affects later calls.
pub fn set_matmul_precision<B: Backend>(precision: MatmulPrecision) {
    let id = TypeId::of::<B>();
    let mut set = EXACT.write().unwrap_or_else(|e| e.into_inner());
    set.retain(|t| *t != id);
    if precision == MatmulPrecision::Exact {
        set.push(id);
    }
    ANY_EXACT.store(!set.is_empty(), Ordering::Release);
}

/// The precision set for backend `B` ([`MatmulPrecision::Native`] unless set).
pub fn matmul_precision<B: Backend>() -> MatmulPrecision {
    if !ANY_EXACT.load(Ordering::Acquire) {
        return MatmulPrecision::Native;
    }
    let set = EXACT.read().unwrap_or_else(|e| e.into_inner());
    if set.contains(&TypeId::of::<B>()) {
        MatmulPrecision::Exact
    } else {
        MatmulPrecision::Native
    }
}

/// `2^14`: `m = SPLIT_SCALE·|x|` is exact and `ulp(x + m)` is `2^-10..2^-8 · |x|`, so
/// `x_hi` needs at most 11 significant bits (TF32's).
const SPLIT_SCALE: f64 = 16384.0;

/// `x = hi + lo` exactly, element-wise, with `hi` representable in TF32 (≤ 11
/// significant bits) and `|lo| ≤ 2^-9 |x|`.
///
/// # Shapes
/// - `x`: any; outputs: same
pub fn split<B: Backend, const D: usize>(x: Tensor<B, D>) -> (Tensor<B, D>, Tensor<B, D>) {
    let m = x.clone().abs().mul_scalar(SPLIT_SCALE); // exact: a power of two
    let hi = (x.clone() + m.clone()) - m;
    let lo = x - hi.clone();
    (hi, lo)
}

/// How [`matmul_prepared`] computes a product with a prepared operand, decided once in
/// [`Rhs::new`] (not on every call).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Product {
    /// The backend's own matmul.
    Native,
    /// The hi/lo split: the operand is stored stacked as `[b_hi; b_lo; b_hi]`.
    Split,
    /// The f32 kernel of [`kernels::exact_matmul`] (the split where it declines).
    Kernel,
}

/// A right-hand matmul operand, prepared once for [`matmul_prepared`] (in
/// [`MatmulPrecision::Exact`] without the f32 kernel, stacked as `[b_hi; b_lo; b_hi]`
/// along the inner axis).
#[derive(Debug, Clone)]
pub struct Rhs<B: Backend, const D: usize> {
    tensor: Tensor<B, D>,
    product: Product,
}

/// `[b_hi; b_lo; b_hi]` along the inner axis of `b` (`[..., K, N]` → `[..., 3K, N]`).
fn stacked_rhs<B: Backend, const D: usize>(b: Tensor<B, D>) -> Tensor<B, D> {
    let (hi, lo) = split(b);
    Tensor::cat(vec![hi.clone(), lo, hi], D - 2)
}

/// `[a_hi, a_hi, a_lo] · stacked` (`a`: `[..., M, K]`, `stacked` from [`stacked_rhs`]).
fn split_product<B: Backend, const D: usize>(
    a: Tensor<B, D>,
    stacked: Tensor<B, D>,
) -> Tensor<B, D> {
    let (hi, lo) = split(a);
    Tensor::cat(vec![hi.clone(), hi, lo], D - 1).matmul(stacked) // [..., M, 3K]·[..., 3K, N]
}

impl<B: Backend, const D: usize> Rhs<B, D> {
    /// Prepares `b` (`[..., K, N]`) for the precision set for `B`.
    pub fn new(b: Tensor<B, D>) -> Self {
        match matmul_precision::<B>() {
            MatmulPrecision::Native => Rhs {
                tensor: b,
                product: Product::Native,
            },
            MatmulPrecision::Exact if kernels::exact_matmul_available::<B>() => Rhs {
                tensor: b,
                product: Product::Kernel,
            },
            MatmulPrecision::Exact => Rhs {
                tensor: stacked_rhs(b),
                product: Product::Split,
            },
        }
    }
}

/// `a · b` with `b` prepared by [`Rhs::new`].
///
/// # Shapes
/// - `a`: `[..., M, K]`, `b`: `[..., K, N]` (broadcast as Burn's `matmul`)
/// - output: `[..., M, N]`
pub fn matmul_prepared<B: Backend, const D: usize>(a: Tensor<B, D>, b: &Rhs<B, D>) -> Tensor<B, D> {
    match b.product {
        Product::Native => a.matmul(b.tensor.clone()),
        Product::Split => split_product(a, b.tensor.clone()),
        // One launch on the CUDA cores; the split where the kernel declines the shapes.
        Product::Kernel => kernels::exact_matmul(&a, &b.tensor)
            .unwrap_or_else(|| split_product(a, stacked_rhs(b.tensor.clone()))),
    }
}

/// `a · b` at the precision set for `B`.
///
/// # Shapes
/// - `a`: `[..., M, K]`, `b`: `[..., K, N]`
/// - output: `[..., M, N]`
pub fn matmul<B: Backend, const D: usize>(a: Tensor<B, D>, b: Tensor<B, D>) -> Tensor<B, D> {
    matmul_prepared(a, &Rhs::new(b))
}

/// `x·W + b` over the last axis with a prepared weight.
///
/// # Shapes
/// - `x`: `[..., d_in]`, `weight`: `[d_in, d_out]`, `bias`: `[d_out]`
/// - output: `[..., d_out]`
pub fn affine_prepared<B: Backend, const D: usize>(
    x: Tensor<B, D>,
    weight: &Rhs<B, 2>,
    bias: Option<Tensor<B, 1>>,
) -> Tensor<B, D> {
    let dims = x.dims();
    let d_in = dims[D - 1];
    let rows = dims.iter().take(D - 1).product::<usize>();
    let mut y = matmul_prepared(x.reshape([rows, d_in]), weight); // [rows, d_out]
    if let Some(b) = bias {
        y = y + b.unsqueeze_dim(0);
    }
    let [_, d_out] = y.dims();
    let mut out = dims;
    out[D - 1] = d_out;
    y.reshape(out)
}

/// [`Linear::forward`] at the precision set for `B`, always as one 2-D matmul over the
/// flattened leading axes: Burn's `Linear` on a rank-3 input broadcasts the weight
/// into a batched matmul, which burn-ndarray runs about 4× slower (the full-size
/// context MLP, `[1, 8, 1280]·[1280, 1024]`: 7.4 ms against 1.8 ms flattened, 2-core
/// box, `kigan-bench infer --agents 8 --k 1 --threads 1 --breakdown`).
///
/// # Shapes
/// - `x`: `[..., d_in]`; output: `[..., d_out]`
pub fn linear<B: Backend, const D: usize>(layer: &Linear<B>, x: Tensor<B, D>) -> Tensor<B, D> {
    affine_prepared(
        x,
        &Rhs::new(layer.weight.val()),
        layer.bias.as_ref().map(|b| b.val()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use burn::tensor::TensorData;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    type B = NdArray;

    /// Rounds to TF32 (11 significant bits, round to nearest, ties away) as the
    /// tensor cores' operand conversion does.
    fn tf32(x: f32) -> f32 {
        let bits = x.to_bits();
        f32::from_bits(bits.wrapping_add(1 << 12) & !0x1fff)
    }

    /// `a·b` as a TF32 tensor-core kernel computes it: operands rounded to TF32,
    /// products and sums in f32.
    fn tf32_matmul(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f32;
                for l in 0..k {
                    s += tf32(a[i * k + l]) * tf32(b[l * n + j]);
                }
                out[i * n + j] = s;
            }
        }
        out
    }

    fn exact_matmul(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f64> {
        let mut out = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k)
                    .map(|l| a[i * k + l] as f64 * b[l * n + j] as f64)
                    .sum();
            }
        }
        out
    }

    /// Values over several binades per row, some rows much larger than others.
    fn data(rows: usize, cols: usize, seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..rows * cols)
            .map(|i| {
                let row_scale = 10f32.powi((i / cols % 5) as i32 - 2);
                rng.random_range(-1.0f32..1.0) * row_scale * 2f32.powi(rng.random_range(-6..1))
            })
            .collect()
    }

    fn to_vec<const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
        t.into_data().to_vec().expect("f32")
    }

    #[test]
    fn split_is_exact_and_hi_fits_tf32() {
        let (r, c) = (7, 300);
        let x = data(r, c, 1);
        let t = Tensor::<B, 2>::from_data(TensorData::new(x.clone(), [r, c]), &Default::default());
        let (hi, lo) = split(t);
        let (hi, lo) = (to_vec(hi), to_vec(lo));
        let mut nonzero_lo = 0;
        for i in 0..x.len() {
            assert_eq!(hi[i] + lo[i], x[i], "hi + lo must be x exactly at {i}");
            assert_eq!(
                tf32(hi[i]),
                hi[i],
                "hi must be TF32-exact at {i}: {}",
                hi[i]
            );
            assert!(
                lo[i].abs() <= x[i].abs() * 2f32.powi(-9),
                "lo too large at {i}"
            );
            nonzero_lo += usize::from(lo[i] != 0.0);
        }
        assert!(nonzero_lo > x.len() / 2, "the split must actually split");
    }

    /// Values at and around binade edges, signs, zero.
    #[test]
    fn split_handles_binade_edges() {
        let mut x = vec![
            0.0f32, -0.0, 1.0, -1.0, 2.0, 1.9999999, -1.9999999, 1.0000001,
        ];
        for e in [-30, -7, 0, 5, 20] {
            let p = 2f32.powi(e);
            for m in [
                1.0f32,
                1.0 + 2f32.powi(-23),
                1.5,
                2.0 - 2f32.powi(-22),
                1.333_333_3,
            ] {
                x.push(p * m);
                x.push(-p * m);
            }
        }
        let n = x.len();
        let t = Tensor::<B, 1>::from_data(TensorData::new(x.clone(), [n]), &Default::default());
        let (hi, lo) = split(t);
        let (hi, lo) = (to_vec(hi), to_vec(lo));
        for i in 0..n {
            assert_eq!(hi[i] + lo[i], x[i], "{}", x[i]);
            assert_eq!(tf32(hi[i]), hi[i], "{} → hi {}", x[i], hi[i]);
            assert!(
                lo[i].abs() <= x[i].abs() * 2f32.powi(-9),
                "{} → lo {}",
                x[i],
                lo[i]
            );
        }
    }

    /// The point of the split: under TF32 operand rounding, the stacked product is
    /// f32-accurate while the plain one is off by ~2^-11.
    #[test]
    fn stacked_product_survives_tf32_rounding() {
        let (m, k, n) = (5, 256, 9);
        let a = data(m, k, 2);
        let b = data(k, n, 3);
        let dev = Default::default();
        let ta = Tensor::<B, 2>::from_data(TensorData::new(a.clone(), [m, k]), &dev);
        let tb = Tensor::<B, 2>::from_data(TensorData::new(b.clone(), [k, n]), &dev);
        let (ah, al) = split(ta);
        let (bh, bl) = split(tb);
        let a3 = to_vec(Tensor::cat(vec![ah.clone(), ah, al], 1));
        let b3 = to_vec(Tensor::cat(vec![bh.clone(), bl, bh], 0));
        let truth = exact_matmul(&a, &b, m, k, n);
        let scale: Vec<f64> = {
            let abs_a: Vec<f32> = a.iter().map(|v| v.abs()).collect();
            let abs_b: Vec<f32> = b.iter().map(|v| v.abs()).collect();
            exact_matmul(&abs_a, &abs_b, m, k, n)
        };
        let err = |got: &[f32]| {
            got.iter()
                .zip(&truth)
                .zip(&scale)
                .map(|((g, t), s)| (*g as f64 - t).abs() / s)
                .fold(0.0f64, f64::max)
        };
        let plain = err(&tf32_matmul(&a, &b, m, k, n));
        let stacked = err(&tf32_matmul(&a3, &b3, m, 3 * k, n));
        assert!(
            plain > 1e-4,
            "TF32 emulation should be visibly inexact: {plain:e}"
        );
        assert!(
            stacked < 1e-6,
            "split product error {stacked:e} (plain {plain:e})"
        );
    }

    #[test]
    fn precision_is_per_backend_and_linear_matches() {
        use burn::nn::LinearConfig;
        // A backend type no other test uses: the setting is process-wide.
        type Ad = NdArray<f64>;
        let dev = Default::default();
        let layer = LinearConfig::new(6, 4).init::<B>(&dev);
        let x = Tensor::<B, 3>::from_data(TensorData::new(data(6, 6, 4), [2, 3, 6]), &dev);
        let native = to_vec(linear(&layer, x.clone()));
        assert_eq!(matmul_precision::<B>(), MatmulPrecision::Native);
        // Another backend type's setting does not leak into this one.
        set_matmul_precision::<Ad>(MatmulPrecision::Exact);
        assert_eq!(matmul_precision::<B>(), MatmulPrecision::Native);
        assert_eq!(matmul_precision::<Ad>(), MatmulPrecision::Exact);
        let lad = LinearConfig::new(6, 4).init::<Ad>(&dev);
        let xad = Tensor::<Ad, 3>::from_data(x.to_data(), &dev);
        let read = |t: Tensor<Ad, 3>| -> Vec<f32> {
            t.into_data().convert::<f32>().to_vec().expect("f32")
        };
        let split_out = read(linear(&lad, xad.clone()));
        let plain_out = read(lad.forward(xad));
        set_matmul_precision::<Ad>(MatmulPrecision::Native);
        assert_eq!(matmul_precision::<Ad>(), MatmulPrecision::Native);
        for (s, p) in split_out.iter().zip(&plain_out) {
            assert!((s - p).abs() <= 1e-5 * p.abs().max(1.0), "{s} vs {p}");
        }
        assert_eq!(native.len(), 2 * 3 * 4);
        assert!("exact".parse::<MatmulPrecision>() == Ok(MatmulPrecision::Exact));
        assert!("tf32".parse::<MatmulPrecision>() == Ok(MatmulPrecision::Native));
        assert!("fast".parse::<MatmulPrecision>().is_err());
    }

    /// Every model variant runs under exact precision (the stacked operands fit every
    /// matmul and batched matmul in it) and gives the native forecasts.
    #[test]
    fn exact_precision_serves_every_model_variant() {
        use crate::PairwiseMode;
        use crate::agreement::backend_agreement;
        use crate::generator::tests::{synthetic_batch, variants};
        // Its own backend type: the setting is process-wide.
        type X = NdArray<f32, i32>;
        set_matmul_precision::<X>(MatmulPrecision::Exact);
        let mut configs = variants();
        configs.push(crate::generator::tests::test_config().with_pairwise(PairwiseMode::Direct));
        for cfg in configs {
            let host = synthetic_batch(&[5, 3], 5, cfg.obs_len, 7);
            let dev = Default::default();
            let r = backend_agreement::<B, X>(&cfg, &host, 3, 1, &dev, &dev).expect("runs");
            assert!(r.values > 0);
            assert!(r.max_rel <= 1e-5, "{cfg}: {r:?}");
        }
    }
}
