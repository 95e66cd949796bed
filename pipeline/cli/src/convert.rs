//! `kigan convert`: a copy of a checkpoint folder with the generator's weights stored at
//! another precision (half precision halves the shipped models' size). Every other file
//! of the folder (meta, curves, discriminator) is copied as it is, so the copy keeps
//! its provenance; the weights are decoded and re-encoded, so a corrupt source is an
//! error, never a silent copy.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use burn::backend::NdArray;
use clap::{Args, ValueEnum};

use kigan_model::checkpoint::CONFIG_FILE;
use kigan_model::{Precision, load_model, save_model_with};

/// The precisions `kigan convert` writes.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PrecisionArg {
    /// f32.
    Full,
    /// f16.
    Half,
}

/// `kigan convert`.
#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// A checkpoint folder (holding config.json and model.mpk), or a training run's
    /// folder (its `best` checkpoint, else `latest`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The new folder (created; must not hold a checkpoint yet unless it is the source).
    #[arg(long)]
    pub out: PathBuf,
    /// The generator weights' precision in the copy.
    #[arg(long, value_enum, default_value = "half")]
    pub precision: PrecisionArg,
}

/// Files written by `save_model_with` (never copied from the source).
const GENERATOR_FILES: [&str; 3] = [CONFIG_FILE, "model.mpk", "model.manifest.json"];

pub fn convert(a: ConvertArgs) -> anyhow::Result<ExitCode> {
    let src = &kigan_pipeline::evaluate::resolve_checkpoint(&a.checkpoint, true)?;
    let size = |d: &Path| {
        std::fs::metadata(d.join("model.mpk"))
            .map(|m| m.len())
            .unwrap_or(0)
    };
    let src_bytes = size(src);
    let (model, cfg) = load_model::<NdArray>(src, &Default::default())
        .with_context(|| format!("kigan convert: {}", src.display()))?;
    let same = a.out.canonicalize().ok() == src.canonicalize().ok();
    if !same && a.out.join(CONFIG_FILE).exists() {
        bail!(
            "kigan convert: {} already holds a checkpoint; choose an empty folder",
            a.out.display()
        );
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if !same {
        copy_other_files(src, &a.out)?;
    }
    let precision = match a.precision {
        PrecisionArg::Full => Precision::Full,
        PrecisionArg::Half => Precision::Half,
    };
    save_model_with(&a.out, &model, &cfg, precision)
        .with_context(|| format!("kigan convert: writing {}", a.out.display()))?;
    eprintln!(
        "kigan convert: {} ({} bytes of weights) → {} ({} bytes, {precision:?})",
        src.display(),
        src_bytes,
        a.out.display(),
        size(&a.out)
    );
    Ok(ExitCode::SUCCESS)
}

fn copy_other_files(src: &Path, out: &Path) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(src).with_context(|| format!("reading {}", src.display()))? {
        let entry = entry.with_context(|| format!("reading {}", src.display()))?;
        let name = entry.file_name();
        if !entry.file_type()?.is_file() || GENERATOR_FILES.iter().any(|g| name == *g) {
            continue;
        }
        let to = out.join(&name);
        std::fs::copy(entry.path(), &to)
            .with_context(|| format!("copying {} to {}", entry.path().display(), to.display()))?;
    }
    Ok(())
}
