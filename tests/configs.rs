//! Every training recipe the repository ships (configs/, configs/ablation/) parses as a training
//! config, so a recipe named in the docs cannot rot into one that `surgwam-train` refuses.

use std::path::{Path, PathBuf};

use surgwam::train::TrainConfig;

fn recipes(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            recipes(&path, out);
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
}

#[test]
fn every_shipped_recipe_parses() {
    let mut paths = Vec::new();
    recipes(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs"), &mut paths);
    assert!(paths.len() >= 40, "only {} recipes found", paths.len());
    for path in &paths {
        let text = std::fs::read_to_string(path).unwrap();
        if let Err(e) = TrainConfig::from_toml_str(&text) {
            panic!("{} does not parse: {e:#}", path.display());
        }
    }
    // The parser is strict, so the loop above can fail: a misspelt field is refused by name.
    let err = TrainConfig::from_toml_str("[optim]\nlr_scael = { depth_embed = 2.0 }\n").unwrap_err();
    assert!(format!("{err:#}").contains("lr_scael"), "{err:#}");
}
