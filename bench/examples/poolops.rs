//! Times, on burn-ndarray, the element-wise steps of one VAP-Net pair-MLP chunk at the
//! size of a 3×-density SinD scene (40 query agents × 80 neighbours, M = 512, D_b =
//! 1024): what is left around the second layer's matmul, and why the pooling's CPU path
//! reduces over the neighbours with a halving tree of `max_pair`
//! ([`tree_max_dim2`]) instead of `max_dim`.
//!
//! `cargo run --release -p kigan-bench --example poolops` (best of 5, ms).

use burn::backend::NdArray;
use burn::tensor::{Distribution, Tensor, activation::relu};
use kigan_model::pooling::tree_max_dim2;
use std::time::Instant;

type B = NdArray;

fn time<F: FnMut()>(name: &str, mut f: F) {
    f();
    let mut best = f64::MAX;
    for _ in 0..5 {
        let s = Instant::now();
        f();
        best = best.min(s.elapsed().as_secs_f64());
    }
    println!("{name:32} {:8.2} ms", best * 1e3);
}

fn main() {
    let d = Default::default();
    let (n, c, a, m, db) = (1usize, 40usize, 80usize, 512usize, 1024usize);
    let a1 = Tensor::<B, 3>::random([n, a, m], Distribution::Default, &d);
    let s1 = Tensor::<B, 3>::random([n, a, m], Distribution::Default, &d);
    let g1 = Tensor::<B, 3>::random([n, a, m], Distribution::Default, &d);
    let w = Tensor::<B, 3>::random([n, c, a], Distribution::Default, &d);
    let w2 = Tensor::<B, 2>::random([m, db], Distribution::Default, &d);
    let valid = Tensor::<B, 3>::ones([n, c, a], &d);
    let rel =
        || a1.clone().unsqueeze_dim::<4>(1) - s1.clone().narrow(1, 0, c).unsqueeze_dim::<4>(2);
    let wg = || w.clone().unsqueeze_dim::<4>(3) * g1.clone().unsqueeze_dim::<4>(1);
    time("a_j − s_i (broadcast)", || drop(rel()));
    time("w_ij · g_j (broadcast)", || drop(wg()));
    let (pre, att) = (rel(), wg());
    time("add", || drop(pre.clone() + att.clone()));
    time("relu", || drop(relu(pre.clone())));
    let r = relu(pre + att).reshape([n * c * a, m]);
    time("matmul [3200,512]·[512,1024]", || {
        drop(r.clone().matmul(w2.clone()))
    });
    let x = r.matmul(w2).reshape([n, c, a, db]);
    let mask = || {
        valid
            .clone()
            .lower_elem(0.5)
            .unsqueeze_dim::<4>(3)
            .expand([n, c, a, db])
    };
    time("mask_fill (expanded mask)", || {
        drop(x.clone().mask_fill(mask(), -1e9))
    });
    let off = || {
        valid
            .clone()
            .sub_scalar(1.0)
            .mul_scalar(1e9)
            .unsqueeze_dim::<4>(3)
    };
    time("add mask offset [N,c,A,1]", || drop(x.clone() + off()));
    time("max_dim(2)", || drop(x.clone().max_dim(2)));
    time("tree of max_pair over axis 2", || {
        drop(tree_max_dim2(x.clone()))
    });
    let same = tree_max_dim2(x.clone()).into_data() == x.max_dim(2).reshape([n, c, db]).into_data();
    println!("tree max equals max_dim bit for bit: {same}");
}
