//! Checkpoint resolution (path, bundled folder, HF cache layout) and weight checking — all offline.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::hub::{architecture_json, resolve_with, save, Checkpoint, ModelConfig};
use gaptdar::Error;
use std::path::Path;

#[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug, Clone, Default)]
struct TinyInference {
    window: usize,
}

#[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug, Clone, Default)]
struct TinyTraining {
    weight: f64,
}

#[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug, Clone)]
struct TinyConfig {
    model: String,
    hidden: usize,
    #[serde(default)]
    inference: TinyInference,
    #[serde(default, skip_serializing)]
    training: TinyTraining,
}

impl ModelConfig for TinyConfig {
    const MODEL: &'static str = "tiny";
    const LEGACY_INFERENCE_KEYS: &'static [&'static str] = &["window"];
    const LEGACY_TRAINING_KEYS: &'static [&'static str] = &["weight"];
    fn training_json(&self) -> gaptdar::Result<serde_json::Value> {
        Ok(serde_json::to_value(&self.training)?)
    }
}

fn tiny(hidden: usize) -> TinyConfig {
    TinyConfig {
        model: "tiny".into(),
        hidden,
        inference: TinyInference { window: 2 },
        training: TinyTraining { weight: 0.5 },
    }
}

fn build(cfg: &TinyConfig) -> (VarMap, impl Module) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let a = candle_nn::linear(3, cfg.hidden, vb.pp("enc")).unwrap();
    let b = candle_nn::linear(cfg.hidden, 2, vb.pp("head")).unwrap();
    (vm, candle_nn::seq().add(a).add(b))
}

fn write_ckpt(dir: &Path, hidden: usize) -> TinyConfig {
    let cfg = tiny(hidden);
    let (vm, _) = build(&cfg);
    save(dir, &cfg, &vm, "---\nlibrary_name: gaptdar\n---\n# tiny\n").unwrap();
    cfg
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(8);
    let (vm, model) = build(&cfg);
    let x = Tensor::arange(0f32, 12., &Device::Cpu)
        .unwrap()
        .reshape((4, 3))
        .unwrap();
    let y = model.forward(&x).unwrap();
    let ck = save(&dir.path().join("c"), &cfg, &vm, "card").unwrap();
    let cfg2: TinyConfig = ck.config().unwrap();
    assert_eq!(cfg2, cfg);
    let (vm2, model2) = build(&cfg2);
    ck.load_weights(&vm2).unwrap();
    let y2 = model2.forward(&x).unwrap();
    let d = (y - y2)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(d, 0.0);
}

#[test]
fn mismatches_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    write_ckpt(dir.path(), 8);
    // Config says 16 hidden units: enc.weight, enc.bias, head.weight are mis-shaped.
    let (vm, _) = build(&tiny(16));
    let ck = Checkpoint {
        dir: dir.path().to_path_buf(),
    };
    match ck.load_weights(&vm).unwrap_err() {
        Error::WeightsMismatch {
            missing,
            unexpected,
            mis_shaped,
            ..
        } => {
            assert!(missing.is_empty() && unexpected.is_empty());
            let names: Vec<&str> = mis_shaped.iter().map(|m| m.0.as_str()).collect();
            assert_eq!(names, ["enc.bias", "enc.weight", "head.weight"]);
            assert_eq!(mis_shaped[1].1, vec![16, 3]);
            assert_eq!(mis_shaped[1].2, vec![8, 3]);
        }
        e => panic!("{e}"),
    }
    // A model with an extra layer: its tensors are missing; a model with fewer: the stored ones are unexpected.
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    candle_nn::linear(3, 8, vb.pp("enc")).unwrap();
    candle_nn::linear(8, 2, vb.pp("head")).unwrap();
    candle_nn::linear(2, 2, vb.pp("extra")).unwrap();
    let e = ck.load_weights(&vm).unwrap_err();
    assert!(
        e.to_string()
            .contains("missing [\"extra.bias\", \"extra.weight\"]"),
        "{e}"
    );
    let vm = VarMap::new();
    candle_nn::linear(
        3,
        8,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("enc"),
    )
    .unwrap();
    let e = ck.load_weights(&vm).unwrap_err();
    assert!(
        e.to_string()
            .contains("unexpected [\"head.bias\", \"head.weight\"]"),
        "{e}"
    );
}

#[test]
fn corrupt_and_wrong_model_are_typed() {
    let dir = tempfile::tempdir().unwrap();
    write_ckpt(dir.path(), 8);
    let ck = Checkpoint {
        dir: dir.path().to_path_buf(),
    };
    assert!(
        matches!(ck.config::<gaptdar::models::gaptdar::Config>(), Err(Error::Config(m)) if m.contains("\"tiny\" checkpoint"))
    );
    let w = ck.weights_path();
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let (vm, _) = build(&tiny(8));
    assert!(matches!(
        ck.load_weights(&vm),
        Err(Error::CorruptWeights { .. })
    ));
}

#[test]
fn resolution_order_and_cache_layout() {
    let t = tempfile::tempdir().unwrap();
    let bundled = t.path().join("checkpoints");
    let cache = t.path().join("hub");
    // Not anywhere: the error lists where it looked.
    let e = resolve_with("garmenttracking-shirt", &bundled, Some(&cache)).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, Error::CheckpointNotFound { .. })
            && msg.contains("models--gaptdar--garmenttracking-shirt"),
        "{msg}"
    );
    assert!(resolve_with("../etc", &bundled, Some(&cache)).is_err());
    // In the HF cache: refs/main (with a trailing newline, as some tools write it) → snapshots/<sha>/.
    let sha = "0123456789abcdef0123456789abcdef01234567";
    let repo = cache.join("models--gaptdar--garmenttracking-shirt");
    write_ckpt(&repo.join("snapshots").join(sha), 8);
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), format!("{sha}\n")).unwrap();
    let got = resolve_with("garmenttracking-shirt", &bundled, Some(&cache)).unwrap();
    assert_eq!(got.dir, repo.join("snapshots").join(sha));
    // A pinned commit, and an unknown ref.
    assert_eq!(
        resolve_with(
            &format!("garmenttracking-shirt@{sha}"),
            &bundled,
            Some(&cache)
        )
        .unwrap(),
        got
    );
    assert!(resolve_with("garmenttracking-shirt@v9", &bundled, Some(&cache)).is_err());
    // The bundled folder wins over the cache.
    write_ckpt(&bundled.join("garmenttracking-shirt"), 8);
    let got = resolve_with("garmenttracking-shirt", &bundled, Some(&cache)).unwrap();
    assert_eq!(got.dir, bundled.join("garmenttracking-shirt"));
    // A path wins over everything; a folder without weights is named.
    let p = t.path().join("mine");
    write_ckpt(&p, 8);
    assert_eq!(
        resolve_with(p.to_str().unwrap(), &bundled, Some(&cache))
            .unwrap()
            .dir,
        p
    );
    std::fs::remove_file(p.join("model.safetensors")).unwrap();
    let e = resolve_with(p.to_str().unwrap(), &bundled, Some(&cache)).unwrap_err();
    assert!(
        matches!(
            e,
            Error::CheckpointFileMissing {
                file: "model.safetensors",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn config_json_holds_architecture_and_inference_training_json_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_ckpt(dir.path(), 8);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("config.json")).unwrap())
            .unwrap();
    assert_eq!(
        config,
        serde_json::json!({"model": "tiny", "hidden": 8, "inference": {"window": 2}})
    );
    let training: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("training.json")).unwrap())
            .unwrap();
    assert_eq!(training, serde_json::json!({"weight": 0.5}));
    let ck = Checkpoint {
        dir: dir.path().to_path_buf(),
    };
    assert_eq!(ck.config::<TinyConfig>().unwrap(), cfg);
    // Inference options are overridable per run; the architecture is what --resume compares.
    let over: TinyConfig = ck.config_with(&serde_json::json!({"window": 7})).unwrap();
    assert_eq!(over.inference.window, 7);
    assert_eq!(over.training, cfg.training);
    assert_eq!(
        architecture_json(&over).unwrap(),
        architecture_json(&cfg).unwrap()
    );
    assert_ne!(
        architecture_json(&tiny(9)).unwrap(),
        architecture_json(&cfg).unwrap()
    );
}

#[test]
fn older_flat_config_json_loads() {
    // Before the split, every field sat at the top level of config.json and there was no training.json.
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_ckpt(dir.path(), 8);
    std::fs::remove_file(dir.path().join("training.json")).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        r#"{"model": "tiny", "hidden": 8, "window": 2, "weight": 0.5}"#,
    )
    .unwrap();
    let ck = Checkpoint {
        dir: dir.path().to_path_buf(),
    };
    assert_eq!(ck.config::<TinyConfig>().unwrap(), cfg);
    // A training.json beside it wins over the legacy keys.
    std::fs::write(dir.path().join("training.json"), r#"{"weight": 3.0}"#).unwrap();
    assert_eq!(ck.config::<TinyConfig>().unwrap().training.weight, 3.0);
    // A section of the wrong kind is a typed error naming the file.
    std::fs::write(
        dir.path().join("config.json"),
        r#"{"model": "tiny", "hidden": 8, "inference": 3}"#,
    )
    .unwrap();
    let e = ck.config::<TinyConfig>().unwrap_err();
    assert!(
        matches!(&e, Error::Config(m) if m.contains("config.json") && m.contains("\"inference\" must be an object")),
        "{e}"
    );
}

#[test]
fn split_configs_may_leave_sections_out_or_partial() {
    // A config.json in the new layout without training.json (or with a partial one) takes the model's defaults.
    use gaptdar::models::gaptdar::{Config, Projection};
    let dir = tempfile::tempdir().unwrap();
    let mut arch = serde_json::to_value(Config::tiny()).unwrap();
    arch.as_object_mut().unwrap().remove("inference");
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_string(&arch).unwrap(),
    )
    .unwrap();
    let ck = Checkpoint {
        dir: dir.path().to_path_buf(),
    };
    let c: Config = ck.config().unwrap();
    assert_eq!(c.inference, Default::default());
    assert_eq!(c.training, Default::default());
    std::fs::write(dir.path().join("training.json"), r#"{"heat_sigma": 0.07}"#).unwrap();
    let c: Config = ck
        .config_with(&serde_json::json!({"projection": "svd"}))
        .unwrap();
    assert_eq!(c.training.heat_sigma, 0.07);
    let defaults = gaptdar::models::gaptdar::TrainingSettings::default();
    assert_eq!(c.training.gt_plane_candidates, defaults.gt_plane_candidates);
    assert_eq!(c.inference.projection, Projection::Svd);
}

#[test]
fn non_finite_weights_are_named_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(8);
    let (vm, _) = build(&cfg);
    // Poison one tensor and save the checkpoint.
    {
        let data = vm.data().lock().unwrap();
        let w = &data["head.weight"];
        let bad = (w.as_tensor() * f64::NAN).unwrap();
        w.set(&bad).unwrap();
    }
    save(dir.path(), &cfg, &vm, "card").unwrap();
    let ck = Checkpoint {
        dir: dir.path().to_path_buf(),
    };
    let (vm2, _) = build(&cfg);
    let e = ck.load_weights(&vm2).unwrap_err();
    assert!(
        matches!(&e, Error::CorruptWeights { reason, .. } if reason.contains("head.weight") && reason.contains("NaN")),
        "{e}"
    );
}
