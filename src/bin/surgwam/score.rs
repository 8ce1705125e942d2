//! `surgwam score`: its flags, turned into the library's score settings.

use std::path::PathBuf;

use surgwam::eval::image_metrics::SsimVariant;
use surgwam::eval::score::{ScoreInput, ScoreSettings};

/// Score predicted images against the truth with PSNR, SSIM (each variant) and LPIPS: one pair of
/// files, two folders matched by file name, or the predictions folder of `surgwam eval`.
#[derive(Debug, Clone, clap::Args)]
pub(crate) struct ScoreArgs {
    /// A predicted image (PNG or JPEG), or a folder of them.
    #[arg(required_unless_present = "predictions")]
    prediction: Option<PathBuf>,
    /// The truth image, or a folder holding images of the same file names.
    #[arg(required_unless_present = "predictions")]
    truth: Option<PathBuf>,
    /// Score an output folder of `surgwam eval` instead: every row's frames in its predictions.json
    /// against the clip's truth frames, averaged per row.
    #[arg(long, conflicts_with_all = ["prediction", "truth"])]
    predictions: Option<PathBuf>,
    /// SSIM variants (docs/METRICS.md), comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "wang,skimage-default,global,global-pooled"
    )]
    ssim: Vec<SsimVariant>,
    /// LPIPS weights: safetensors or a PyTorch .pth, in any key layout docs/METRICS.md lists; repeat to
    /// combine files (torchvision's alexnet-owt-*.pth with lpips' alex.pth). Without it LPIPS is
    /// reported as unavailable.
    #[arg(long)]
    lpips: Vec<PathBuf>,
    /// Resize predictions to their truth's size (bicubic) when they differ, instead of refusing.
    #[arg(long)]
    resize: bool,
    /// Also write the report as JSON here (every pair and the means).
    #[arg(long)]
    pub(crate) json: Option<PathBuf>,
}

impl ScoreArgs {
    /// The settings, with the input kind told from what the paths are.
    pub(crate) fn settings(&self) -> anyhow::Result<ScoreSettings> {
        let input = match (&self.predictions, &self.prediction, &self.truth) {
            (Some(dir), _, _) => ScoreInput::EvalPredictions { dir: dir.clone() },
            (None, Some(p), Some(t)) if p.is_dir() && t.is_dir() => ScoreInput::Folders {
                predictions: p.clone(),
                truth: t.clone(),
            },
            (None, Some(p), Some(t)) if p.is_dir() || t.is_dir() => anyhow::bail!(
                "give two image files or two folders: {} is a {} and {} is a {}",
                p.display(),
                kind(p),
                t.display(),
                kind(t)
            ),
            (None, Some(p), Some(t)) => ScoreInput::Pair {
                prediction: p.clone(),
                truth: t.clone(),
            },
            _ => anyhow::bail!("give PREDICTION and TRUTH, or --predictions DIR"),
        };
        Ok(ScoreSettings {
            input,
            ssim: self.ssim.clone(),
            lpips: self.lpips.clone(),
            resize: self.resize,
        })
    }
}

fn kind(p: &std::path::Path) -> &'static str {
    if p.is_dir() {
        "folder"
    } else if p.exists() {
        "file"
    } else {
        "path that does not exist"
    }
}
