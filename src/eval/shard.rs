//! One evaluation split across processes: `surgwam eval --shard I/N` evaluates the I-th of N contiguous
//! runs of the split's clips and also writes `shard.json`, the whole per-clip record; `surgwam eval
//! merge DIR...` reads the N records, checks that they are shards of one evaluation (same arguments but
//! the shard and the output, same bundle, every clip exactly once) and writes the files of a single
//! run from them, its tables equal to the unsharded run's (tests/eval_pipeline.rs).
//!
//! What a merge does not reproduce: the figures (they need the frames in memory; each is in the
//! output of the shard that held its clip), the wall time (the sum over shards) and the command line.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use super::results::Evaluation;
use super::settings::EvalSettings;
pub use super::settings::Shard;

/// The schema of shard.json.
pub const SHARD_SCHEMA: &str = "surgwam-eval-shard/1";
/// The record's file name in a shard's output directory.
pub const SHARD_FILE: &str = "shard.json";

/// A shard's record as written: the evaluation itself, which is everything the tables and files of a
/// run are made from (its figures are not serialised).
#[derive(Serialize)]
struct RecordOut<'a> {
    schema: &'static str,
    evaluation: &'a Evaluation,
}

/// A shard's record as read back.
#[derive(Deserialize)]
struct Record {
    schema: String,
    evaluation: Evaluation,
}

impl Record {
    fn shard(&self) -> Shard {
        self.evaluation
            .settings
            .shard
            .expect("read_record checks that the record is a shard's")
    }
}

/// Writes `shard.json` of a sharded run into `out`.
pub fn write_record(eval: &Evaluation, out: &Path) -> Result<PathBuf> {
    ensure!(eval.settings.shard.is_some(), "not a sharded run");
    let record = RecordOut {
        schema: SHARD_SCHEMA,
        evaluation: eval,
    };
    let path = out.join(SHARD_FILE);
    crate::files::write_atomic(&path, (serde_json::to_string(&record)? + "\n").as_bytes())?;
    Ok(path)
}

fn read_record(dir: &Path) -> Result<Record> {
    let path = dir.join(SHARD_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {}: is {} the output of `surgwam eval --shard I/N`?",
            path.display(),
            dir.display()
        )
    })?;
    let record: Record =
        serde_json::from_str(&text).with_context(|| format!("{} is not a shard record", path.display()))?;
    ensure!(
        record.schema == SHARD_SCHEMA,
        "{}: schema '{}', this build reads '{SHARD_SCHEMA}'",
        path.display(),
        record.schema
    );
    ensure!(
        record.evaluation.settings.shard.is_some(),
        "{} is the record of an unsharded run",
        path.display()
    );
    Ok(record)
}

/// The settings that must agree between the shards of one evaluation (all but the shard and the
/// progress bar; the output directory is not a setting).
fn comparable(settings: &EvalSettings) -> EvalSettings {
    EvalSettings {
        shard: None,
        quiet: false,
        ..settings.clone()
    }
}

/// Reads the shard records in `dirs` and combines them into the evaluation of a single run. Frame
/// paths become absolute (they stay in the
/// shards' directories). An incomplete, overlapping or mixed set of shards is an error that says which.
pub fn merge(dirs: &[PathBuf]) -> Result<Evaluation> {
    ensure!(!dirs.is_empty(), "eval merge: no shard directories given");
    let mut records = dirs
        .iter()
        .map(|d| read_record(d).map(|r| (d.clone(), r)))
        .collect::<Result<Vec<_>>>()?;
    records.sort_by_key(|(_, r)| r.shard().index);
    let (first_dir, first) = &records[0];
    let (count, total) = (first.shard().count, first.evaluation.clips_total);
    for (dir, r) in &records {
        let differs = |what: &str| -> Result<()> {
            bail!(
                "{} and {} are not shards of one evaluation: their {what} differ",
                first_dir.display(),
                dir.display()
            )
        };
        let (e, f) = (&r.evaluation, &first.evaluation);
        if r.shard().count != count || e.clips_total != total {
            differs("shard counts or clip totals")?;
        }
        if comparable(&e.settings) != comparable(&f.settings) {
            differs("arguments")?;
        }
        if e.weights_sha256 != f.weights_sha256 {
            differs("model weights (sha256)")?;
        }
        if e.rows != f.rows
            || e.lpips != f.lpips
            || e.composition != f.composition
            || e.trajectory_prior != f.trajectory_prior
            || e.ensemble != f.ensemble
        {
            differs("rows, LPIPS status, frame composition, trajectory prior or rollout ensemble")?;
        }
        let opened_without = |e: &Evaluation| {
            e.skipped
                .iter()
                .filter(|s| s.index.is_none())
                .cloned()
                .collect::<Vec<_>>()
        };
        if e.dataset_clips != f.dataset_clips || e.image_size != f.image_size || opened_without(e) != opened_without(f)
        {
            differs("datasets")?;
        }
    }
    let mut seen = vec![None::<&Path>; count];
    for (dir, r) in &records {
        let shard = r.shard();
        if let Some(prev) = seen[shard.index].replace(dir) {
            bail!(
                "shard {shard} appears twice: in {} and {}",
                prev.display(),
                dir.display()
            );
        }
        // A clip skipped while running (`--skip-bad-clips`) is accounted for by its record.
        let skipped: Vec<usize> = r.evaluation.skipped.iter().filter_map(|s| s.index).collect();
        let want: Vec<usize> = shard.range(total).filter(|i| !skipped.contains(i)).collect();
        let got: Vec<usize> = r.evaluation.clips.iter().map(|c| c.index).collect();
        ensure!(
            got == want,
            "{}: shard {shard} holds clips {:?}, expected {:?} (an interrupted or edited shard?)",
            dir.display(),
            span(&got),
            span(&want)
        );
    }
    let missing: Vec<String> = (0..count)
        .filter(|&i| seen[i].is_none())
        .map(|i| format!("{i}/{count}"))
        .collect();
    ensure!(
        missing.is_empty(),
        "eval merge: missing shard(s) {}",
        missing.join(", ")
    );

    // The first shard's evaluation, with every shard's clips (frame paths made absolute, as the
    // frames stay in the shards' directories) and the sums over shards.
    let mut evaluations: Vec<(PathBuf, Evaluation)> = records.into_iter().map(|(d, r)| (d, r.evaluation)).collect();
    let mut clips = Vec::with_capacity(total);
    let (mut wall_s, mut neighbour_left_out) = (0.0, 0);
    // Clips left out when the split was opened are the same in every shard; those left out while
    // running belong to the shard that met them.
    let mut skipped: Vec<crate::data::SkippedClip> = evaluations[0]
        .1
        .skipped
        .iter()
        .filter(|s| s.index.is_none())
        .cloned()
        .collect();
    for (dir, e) in &mut evaluations {
        wall_s += e.wall_s;
        skipped.extend(e.skipped.iter().filter(|s| s.index.is_some()).cloned());
        neighbour_left_out += e.neighbour_left_out;
        for mut c in std::mem::take(&mut e.clips) {
            for row in c.rows.iter_mut().flatten() {
                for f in &mut row.frames {
                    if Path::new(f.as_str()).is_relative() {
                        *f = crate::files::absolute(&dir.join(f.as_str()));
                    }
                }
            }
            clips.push(c);
        }
    }
    let (_, mut merged) = evaluations.swap_remove(0);
    merged.settings.shard = None;
    merged.clips = clips;
    merged.wall_s = wall_s;
    merged.neighbour_left_out = neighbour_left_out;
    merged.skipped = skipped;
    Ok(merged)
}

fn span(idx: &[usize]) -> String {
    match (idx.first(), idx.last()) {
        (Some(a), Some(b)) => format!("{a}..={b} ({} clips)", idx.len()),
        _ => "none".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_clip_once_in_order() {
        for n in [0, 1, 2, 7, 150] {
            for count in 1..=5 {
                let all: Vec<usize> = (0..count).flat_map(|i| Shard { index: i, count }.range(n)).collect();
                assert_eq!(all, (0..n).collect::<Vec<_>>(), "n {n}, count {count}");
                let lens: Vec<usize> = (0..count).map(|i| Shard { index: i, count }.range(n).len()).collect();
                assert!(lens.iter().max().unwrap() - lens.iter().min().unwrap() <= 1);
            }
        }
    }

    #[test]
    fn shard_text_is_checked() {
        assert_eq!("2/3".parse::<Shard>().unwrap(), Shard { index: 2, count: 3 });
        for bad in ["3/3", "1", "a/3", "1/0", "-1/3", ""] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
