//! Fuzzing in CI: a few thousand mutated inputs of every target of the fuzz harness
//! (`kigan_bench::fuzz`: payloads through the stages' checks, SinD and ETH/UCY files
//! through the readers, checkpoint files through model loading), under the test
//! profile. Every case must end in `Ok` or an error — no panic, no hang — and the
//! mutations must reach the error paths (some inputs rejected), or the test proves
//! nothing. The long campaign is `kigan-bench fuzz --cases N` (`bench/results/fuzz.md`).

use std::time::Duration;

use kigan_bench::fuzz::{self, FuzzConfig, Target};
use kigan_tests::data_or_skip;

fn campaign(target: Target, cases: usize) {
    let Some(data) = data_or_skip(&format!("fuzz {target:?}")) else {
        return;
    };
    let cfg = FuzzConfig {
        cases,
        seed: 1,
        data,
        models: kigan_pipeline::cache::models_root(),
        hang: Duration::from_secs(20),
    };
    let r = fuzz::run(target, &cfg).expect("the fuzz inputs are there");
    let table = fuzz::markdown(std::slice::from_ref(&r), "cargo test fuzz");
    eprintln!("{table}");
    assert_eq!(r.cases, cases);
    assert!(r.panics.is_empty(), "panics:\n{table}");
    assert!(r.hangs.is_empty(), "hangs:\n{table}");
    assert!(
        r.rejected > 0,
        "no mutation reached an error path:\n{table}"
    );
    assert_eq!(r.accepted + r.rejected, cases);
}

#[test]
fn payloads_never_panic() {
    campaign(Target::Payload, 3000);
}

#[test]
fn mutated_sind_files_never_panic() {
    campaign(Target::Sind, 120);
}

#[test]
fn mutated_eth_files_never_panic() {
    campaign(Target::Eth, 600);
}

#[test]
fn mutated_checkpoints_never_panic() {
    campaign(Target::Checkpoint, 300);
}
