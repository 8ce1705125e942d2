//! `surgwam forecast`: the service's request path driven from image files, without HTTP.
//! Writes the predicted frames as PNG, the response JSON (trajectory, model identity, timings) and an
//! overlay picture of the forecast.

use std::path::{Path, PathBuf};

use anyhow::Context;

use super::input::{self, ForecastOptions, InputSpec, OutputSize, RawRequest};
use super::output;
use super::worker::run_batch;
use crate::model::RolloutMode;
use crate::viz;

/// Settings of `surgwam forecast` (its flags live in the binary).
#[derive(Debug, Clone)]
pub struct ForecastSettings {
    /// The history frames, oldest first (PNG or JPEG).
    pub frames: Vec<PathBuf>,
    /// The instrument points as JSON, `[[x,y],...]` in frame pixels, or a path to a JSON file.
    pub points: String,
    /// Output directory.
    pub out: PathBuf,
    /// Model bundle directory.
    pub weights: PathBuf,
    /// Encoder weights to use instead of the bundle's.
    pub encoder_weights: Option<PathBuf>,
    /// Matmul precision (`--dtype`).
    pub precision: crate::device::Precision,
    /// Chunked or one-shot prediction.
    pub mode: RolloutMode,
    /// Future steps to predict; the config's maximum when `None`.
    pub horizon: Option<usize>,
    /// Write frames at the input size (bicubic) instead of the model's.
    pub input_size: bool,
}

/// Runs `surgwam forecast`: loads the model onto `device`, forecasts from the files and writes the
/// outputs.
pub fn run(args: ForecastSettings, device: &candle_core::Device) -> anyhow::Result<()> {
    let (model, trained) = super::load_model(&args.weights, args.encoder_weights.as_deref(), device, args.precision)?;
    let points_text = if Path::new(&args.points).is_file() {
        std::fs::read_to_string(&args.points)?
    } else {
        args.points.clone()
    };
    let points: serde_json::Value = serde_json::from_str(&points_text).context("--points is not valid JSON")?;
    let frames = args
        .frames
        .iter()
        .map(|p| std::fs::read(p).with_context(|| format!("cannot read frame {}", p.display())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let cfg = &model.cfg;
    let options = ForecastOptions {
        mode: args.mode,
        horizon: args.horizon.unwrap_or(cfg.rollout.horizon),
        return_frames: true,
        output_size: if args.input_size {
            OutputSize::Input
        } else {
            OutputSize::Model
        },
    };
    let spec = InputSpec::for_model(&model);
    let raw = RawRequest {
        frames: frames.clone(),
        points,
        options,
    };
    let input = input::build(&spec, raw)?;
    let out = run_batch(&model, &[&input], None)?.pop().context("no forecast")?;
    let response = output::response_without_frames(
        &super::identity(&model, trained),
        input.input_size,
        &input.options,
        &out,
    );
    let images = output::frame_images(&out, &input.options, input.input_size)?;

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut json = serde_json::to_value(&response)?;
    let mut written = Vec::new();
    if let Some(images) = &images {
        // The PNGs are written beside the JSON, which names each file where the service inlines it.
        let mut listed = Vec::with_capacity(images.len());
        for (j, img) in images.iter().enumerate() {
            let name = format!("forecast_t+{:02}.png", j + 1);
            let path = args.out.join(&name);
            std::fs::write(&path, output::encode_png(img)?)?;
            listed.push(serde_json::json!({
                "step": j + 1,
                "width": img.width(),
                "height": img.height(),
                "path": name,
            }));
            written.push(path);
        }
        json["frames"] = serde_json::Value::Array(listed);
    }
    std::fs::write(args.out.join("trajectory.json"), serde_json::to_string_pretty(&json)?)?;

    let overlay = overlay(&frames, &input, &response, images.as_deref().unwrap_or_default())?;
    overlay.save(args.out.join("overlay.png"))?;
    if !trained {
        eprintln!(
            "warning: no trained weights in {}: this forecast comes from a RANDOM model",
            args.weights.display()
        );
    }
    println!(
        "wrote {} frames, trajectory.json and overlay.png to {}",
        written.len(),
        args.out.display()
    );
    for p in &response.trajectory {
        println!("t+{:02}  x {:8.2}  y {:8.2}", p.step, p.x, p.y);
    }
    Ok(())
}

/// The last observed frame with the observed track (green) and the forecast (amber), beside the
/// predicted frames at every third step.
fn overlay(
    frames: &[Vec<u8>],
    input: &input::ForecastInput,
    response: &output::ForecastResponse,
    predicted: &[image::RgbImage],
) -> anyhow::Result<image::RgbImage> {
    let (w, h) = input.input_size;
    let mut last = image::load_from_memory(frames.last().context("no frames")?)?.to_rgb8();
    let history: Vec<(f64, f64)> = input
        .points
        .iter()
        .map(|p| (p[0] as f64 * w as f64, p[1] as f64 * h as f64))
        .collect();
    let mut future = vec![*history.last().unwrap()];
    future.extend(response.trajectory.iter().map(|p| (p.x, p.y)));
    let thick = (w.max(h) as f64 / 200.0).max(1.5);
    viz::draw_track(&mut last, &history, thick, viz::HISTORY);
    viz::draw_track(&mut last, &future, thick, viz::FORECAST);
    let mut tiles = vec![last];
    for (j, frame) in predicted.iter().enumerate().filter(|(j, _)| (j + 1) % 3 == 0) {
        let mut img = image::imageops::resize(frame, w, h, image::imageops::FilterType::CatmullRom);
        let p = &response.trajectory[j];
        viz::draw_disc(&mut img, p.x, p.y, thick * 2.0, viz::FORECAST);
        tiles.push(img);
    }
    Ok(viz::grid(&tiles, 3, 4))
}
