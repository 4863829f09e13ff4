//! Checkpoint resolution (path, bundled folder, HF cache layout) and weight checking — all offline.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::hub::{resolve_with, save, Checkpoint};
use gaptdar::Error;
use std::path::Path;

#[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
struct TinyConfig {
    model: String,
    hidden: usize,
}

fn build(cfg: &TinyConfig) -> (VarMap, impl Module) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let a = candle_nn::linear(3, cfg.hidden, vb.pp("enc")).unwrap();
    let b = candle_nn::linear(cfg.hidden, 2, vb.pp("head")).unwrap();
    (vm, candle_nn::seq().add(a).add(b))
}

fn write_ckpt(dir: &Path, hidden: usize) -> TinyConfig {
    let cfg = TinyConfig {
        model: "tiny".into(),
        hidden,
    };
    let (vm, _) = build(&cfg);
    save(dir, &cfg, &vm, "---\nlibrary_name: gaptdar\n---\n# tiny\n").unwrap();
    cfg
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = TinyConfig {
        model: "tiny".into(),
        hidden: 8,
    };
    let (vm, model) = build(&cfg);
    let x = Tensor::arange(0f32, 12., &Device::Cpu)
        .unwrap()
        .reshape((4, 3))
        .unwrap();
    let y = model.forward(&x).unwrap();
    let ck = save(&dir.path().join("c"), &cfg, &vm, "card").unwrap();
    let cfg2: TinyConfig = ck.config("tiny").unwrap();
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
    let (vm, _) = build(&TinyConfig {
        model: "tiny".into(),
        hidden: 16,
    });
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
        matches!(ck.config::<TinyConfig>("gaptdar"), Err(Error::Config(m)) if m.contains("\"tiny\" checkpoint"))
    );
    let w = ck.weights_path();
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let (vm, _) = build(&TinyConfig {
        model: "tiny".into(),
        hidden: 8,
    });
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
