//! Checkpoints: HuggingFace-style folders (`config.json`, `model.safetensors`, `README.md` model card), found
//! offline, checked against the model before loading.
//!
//! [`resolve`] looks for a checkpoint name (e.g. `garmenttracking-shirt`) or path in this order:
//! 1. a directory at that path;
//! 2. the crate's own `checkpoints/<name>/`;
//! 3. the HuggingFace cache: `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `~/.cache/huggingface/hub`, in the
//!    layout `models--gaptdar--<name>/refs/main` → `snapshots/<sha>/` (a `<name>@<rev>` suffix picks another
//!    ref or a 40-hex commit);
//! 4. only with the `hub-download` cargo feature (off by default): a download from the Hub into that cache.
//!
//! Nothing here touches the network unless that feature is on and the first three places miss.
//!
//! ```no_run
//! use candle_nn::VarMap;
//! let ckpt = gaptdar::hub::resolve("garmenttracking-shirt")?;
//! let varmap = VarMap::new();
//! // ... build the model from ckpt.config::<C>()? on a VarBuilder over `varmap` ...
//! ckpt.load_weights(&varmap)?; // names the missing, unexpected and mis-shaped tensors if they disagree
//! # Ok::<(), gaptdar::Error>(())
//! ```

use crate::{Error, Result};
use candle_nn::VarMap;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The Hub organisation of gaptdar's checkpoints.
pub const HUB_ORG: &str = "gaptdar";

/// A resolved checkpoint folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Checkpoint {
    /// The folder holding `config.json` and `model.safetensors`.
    pub dir: PathBuf,
}

impl Checkpoint {
    /// `config.json`.
    pub fn config_path(&self) -> PathBuf {
        self.dir.join("config.json")
    }

    /// `model.safetensors`.
    pub fn weights_path(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }

    /// `README.md`, the model card.
    pub fn card_path(&self) -> PathBuf {
        self.dir.join("README.md")
    }

    /// The `"model"` field of `config.json` (which model of the zoo the checkpoint is for).
    pub fn model_name(&self) -> Result<String> {
        let path = self.config_path();
        read_json(&path)?
            .get("model")
            .and_then(|m| m.as_str())
            .map(str::to_string)
            .ok_or_else(|| Error::Config(format!("{}: no \"model\" field", path.display())))
    }

    /// `training.json`: the training settings of the run that wrote the checkpoint (absent in older ones).
    pub fn training_path(&self) -> PathBuf {
        self.dir.join("training.json")
    }

    /// Parses `config.json` (and `training.json` where present) into `C`, checking that its `"model"` field
    /// names `C::MODEL` (so a GaPT-DAR checkpoint handed to GarmentTracking is a clear error rather than a shape
    /// mismatch). Older, flat files load too ([`parse_config`]).
    pub fn config<C: ModelConfig>(&self) -> Result<C> {
        self.config_with(&serde_json::Value::Null)
    }

    /// [`Checkpoint::config`] with inference options overridden: `inference` is a JSON object whose keys replace
    /// those of the checkpoint's `"inference"` section (`Null` = none).
    pub fn config_with<C: ModelConfig>(&self, inference: &serde_json::Value) -> Result<C> {
        let path = self.config_path();
        let value = read_json(&path)?;
        let tpath = self.training_path();
        let training = if tpath.is_file() {
            Some(read_json(&tpath)?)
        } else {
            None
        };
        parse_config(value, training, inference, &path)
    }

    /// Checks `model.safetensors` against the variables of `varmap` (built from the config), then loads them.
    pub fn load_weights(&self, varmap: &VarMap) -> Result<()> {
        load_weights(varmap, &self.weights_path())
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text)
        .map_err(|e| Error::Config(format!("{}: not JSON: {e}", path.display())))
}

/// A model's configuration as its checkpoint stores it, in three parts by purpose:
/// - the **architecture** — everything that determines the weights and what the network computes with them — at
///   the top level of `config.json`; checked on load (the weights must match) and on `train --resume`;
/// - the **inference options** (how tracking decodes, ablation switches) under `"inference"` in `config.json`:
///   the checkpoint's defaults, overridable per run ([`Checkpoint::config_with`]);
/// - the **training settings** (loss weights, target sampling) in `training.json` beside it, never in
///   `config.json`.
///
/// Older checkpoints kept all three flat at the top level of `config.json`; [`parse_config`] moves the keys
/// listed here to where they live now, so they load unchanged.
pub trait ModelConfig: serde::Serialize + serde::de::DeserializeOwned + Clone {
    /// The `"model"` field of `config.json`.
    const MODEL: &'static str;
    /// Top-level keys of older `config.json` files that are inference options now.
    const LEGACY_INFERENCE_KEYS: &'static [&'static str];
    /// Top-level keys of older `config.json` files that are training settings now.
    const LEGACY_TRAINING_KEYS: &'static [&'static str];
    /// The training settings, as written to `training.json`.
    fn training_json(&self) -> Result<serde_json::Value>;
}

/// The architecture part of a config: its JSON without the inference options (the training settings are never
/// serialised into it). Two configs with equal architecture load each other's weights.
pub fn architecture_json<C: ModelConfig>(config: &C) -> Result<serde_json::Value> {
    let mut v = serde_json::to_value(config)?;
    if let Some(o) = v.as_object_mut() {
        o.remove("inference");
        o.remove("training");
    }
    Ok(v)
}

/// Parses a config from the JSON of `config.json` (`path` names it in errors), the JSON of `training.json` if
/// any, and inference overrides (an object, or `Null`). Moves the legacy flat keys of
/// [`ModelConfig::LEGACY_INFERENCE_KEYS`] / [`ModelConfig::LEGACY_TRAINING_KEYS`] under `"inference"` /
/// `"training"`; `training.json` wins over legacy keys, overrides over the file's inference options.
pub fn parse_config<C: ModelConfig>(
    mut value: serde_json::Value,
    training: Option<serde_json::Value>,
    inference: &serde_json::Value,
    path: &Path,
) -> Result<C> {
    use serde_json::{Map, Value};
    let bad = |m: String| Error::Config(format!("{}: {m}", path.display()));
    let obj = value
        .as_object_mut()
        .ok_or_else(|| bad("not a JSON object".into()))?;
    match obj.get("model").and_then(Value::as_str) {
        Some(m) if m == C::MODEL => {}
        Some(m) => return Err(bad(format!("a {m:?} checkpoint, not {:?}", C::MODEL))),
        None => return Err(bad("no \"model\" field".into())),
    }
    let inference = match inference {
        Value::Object(o) if o.is_empty() => &Value::Null,
        other => other,
    };
    let mut section = |name: &str, legacy: &[&str]| -> Result<Map<String, Value>> {
        let mut s = match obj.remove(name) {
            None => Map::new(),
            Some(Value::Object(m)) => m,
            Some(other) => return Err(bad(format!("\"{name}\" must be an object, got {other}"))),
        };
        for k in legacy {
            if let Some(v) = obj.remove(*k) {
                s.entry(k.to_string()).or_insert(v);
            }
        }
        Ok(s)
    };
    let mut inf = section("inference", C::LEGACY_INFERENCE_KEYS)?;
    let mut tr = section("training", C::LEGACY_TRAINING_KEYS)?;
    if let Some(t) = training {
        let Value::Object(t) = t else {
            return Err(bad("training.json must hold a JSON object".into()));
        };
        tr.extend(t);
    }
    match inference {
        Value::Null => {}
        Value::Object(o) => inf.extend(o.clone()),
        other => {
            return Err(bad(format!(
                "inference overrides must be an object, got {other}"
            )))
        }
    }
    // Absent sections take the model's defaults (`#[serde(default)]`); present ones may be partial.
    if !inf.is_empty() {
        obj.insert("inference".into(), Value::Object(inf));
    }
    if !tr.is_empty() {
        obj.insert("training".into(), Value::Object(tr));
    }
    let cfg: C = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
    // An override the model does not know (a typo) is an error, not silently ignored.
    if let Value::Object(o) = inference {
        let known = serde_json::to_value(&cfg)?
            .get("inference")
            .and_then(Value::as_object)
            .map(|m| m.keys().cloned().collect::<Vec<_>>())
            .unwrap_or_default();
        if let Some(k) = o.keys().find(|k| !known.contains(k)) {
            return Err(bad(format!(
                "unknown inference option {k:?} for {} (known: {})",
                C::MODEL,
                known.join(", ")
            )));
        }
    }
    Ok(cfg)
}

/// The tensor names and shapes stored in a safetensors file.
pub fn tensor_shapes(path: &Path) -> Result<BTreeMap<String, Vec<usize>>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| Error::CorruptWeights {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec()))
        .collect())
}

/// Compares a safetensors file with the variables a model created; `Err(WeightsMismatch)` lists every
/// missing, unexpected and mis-shaped tensor.
pub fn check_weights(varmap: &VarMap, path: &Path) -> Result<()> {
    let found = tensor_shapes(path)?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::Config("variable map lock poisoned".into()))?;
    let expected: BTreeMap<String, Vec<usize>> = data
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().dims().to_vec()))
        .collect();
    drop(data);
    Error::check_weight_shapes(path, &expected, &found, Vec::new())
}

/// [`check_weights`], then copies the stored values into the variables.
pub fn load_weights(varmap: &VarMap, path: &Path) -> Result<()> {
    check_weights(varmap, path)?;
    let mut vm = varmap.clone();
    vm.load(path).map_err(|e| Error::CorruptWeights {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    // Non-finite weights would surface later as "point 0 is not finite", blaming the input: name them here.
    // BatchNorm running statistics are left out: they are buffers, not learned weights, and the bundled fusion
    // checkpoints carry NaN ones in `refiner.mesh_head` (validation ran single pairs in train mode; see
    // docs/bad-input.md) — refusing them would refuse every bundled tracker.
    let data = vm
        .data()
        .lock()
        .map_err(|_| Error::invalid("weights lock poisoned"))?;
    let mut names: Vec<&String> = data
        .keys()
        .filter(|k| !k.ends_with("running_mean") && !k.ends_with("running_var"))
        .collect();
    names.sort();
    for name in names {
        let finite = data[name]
            .as_tensor()
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?
            .iter()
            .all(|x| x.is_finite());
        if !finite {
            return Err(Error::CorruptWeights {
                path: path.to_path_buf(),
                reason: format!("tensor {name} holds NaN or infinite values"),
            });
        }
    }
    Ok(())
}

/// Builds a model from a checkpoint by name or path ([`resolve`]): parses its config (checking the `"model"`
/// field names `C::MODEL`), builds the network with `build` on fresh variables, then loads and checks the weights.
pub fn load_model<C: ModelConfig, M>(
    name: &str,
    device: &candle_core::Device,
    build: impl FnOnce(&C, candle_nn::VarBuilder) -> Result<M>,
) -> Result<M> {
    load_checkpoint(&resolve(name)?, device, &serde_json::Value::Null, build)
}

/// [`load_model`] on a resolved checkpoint, with its inference options overridden by the keys of `inference`
/// (a JSON object, or `Null`; [`Checkpoint::config_with`]).
pub fn load_checkpoint<C: ModelConfig, M>(
    ckpt: &Checkpoint,
    device: &candle_core::Device,
    inference: &serde_json::Value,
    build: impl FnOnce(&C, candle_nn::VarBuilder) -> Result<M>,
) -> Result<M> {
    let cfg: C = ckpt.config_with(inference)?;
    let varmap = VarMap::new();
    let built = build(
        &cfg,
        candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device),
    )?;
    ckpt.load_weights(&varmap)?;
    Ok(built)
}

/// Writes a checkpoint folder: `config.json` (architecture and inference options, pretty), `training.json` (the
/// training settings), `model.safetensors` (every variable), `README.md`.
pub fn save<C: ModelConfig>(
    dir: &Path,
    config: &C,
    varmap: &VarMap,
    model_card: &str,
) -> Result<Checkpoint> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let c = dir.join("config.json");
    std::fs::write(&c, serde_json::to_string_pretty(config)? + "\n")
        .map_err(|e| Error::io(&c, e))?;
    let t = dir.join("training.json");
    std::fs::write(
        &t,
        serde_json::to_string_pretty(&config.training_json()?)? + "\n",
    )
    .map_err(|e| Error::io(&t, e))?;
    let w = dir.join("model.safetensors");
    varmap.save(&w)?;
    let r = dir.join("README.md");
    std::fs::write(&r, model_card).map_err(|e| Error::io(&r, e))?;
    Ok(Checkpoint {
        dir: dir.to_path_buf(),
    })
}

/// The HuggingFace hub cache: `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `~/.cache/huggingface/hub`
/// (`$XDG_CACHE_HOME/huggingface/hub` when that is set), as huggingface_hub resolves it.
pub fn hf_cache_dir() -> Option<PathBuf> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    var("HF_HUB_CACHE")
        .or_else(|| var("HUGGINGFACE_HUB_CACHE"))
        .or_else(|| var("HF_HOME").map(|h| h.join("hub")))
        .or_else(|| var("XDG_CACHE_HOME").map(|x| x.join("huggingface/hub")))
        .or_else(|| var("HOME").map(|h| h.join(".cache/huggingface/hub")))
}

/// The crate's bundled `checkpoints/` folder.
pub fn bundled_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("checkpoints")
}

fn is_checkpoint(dir: &Path) -> bool {
    dir.join("config.json").is_file()
}

fn complete(dir: PathBuf) -> Result<Checkpoint> {
    for file in ["config.json", "model.safetensors"] {
        if !dir.join(file).is_file() {
            return Err(Error::CheckpointFileMissing { dir, file });
        }
    }
    Ok(Checkpoint { dir })
}

/// A snapshot folder of `models--<org>--<name>` in a hub cache, for `revision` (a ref such as `main`, or a
/// 40-hex commit).
pub fn cache_snapshot(cache: &Path, repo_id: &str, revision: &str) -> Option<PathBuf> {
    let repo = cache.join(format!("models--{}", repo_id.replace('/', "--")));
    let is_sha = revision.len() == 40 && revision.bytes().all(|b| b.is_ascii_hexdigit());
    let sha = if is_sha {
        revision.to_string()
    } else {
        // Refs written by some tools end in a newline.
        std::fs::read_to_string(repo.join("refs").join(revision))
            .ok()?
            .trim()
            .to_string()
    };
    let snap = repo.join("snapshots").join(sha);
    snap.is_dir().then_some(snap)
}

/// Resolves a checkpoint name (`garmenttracking-shirt`, optionally `@<revision>`) or folder path; see the
/// module docs for the search order.
pub fn resolve(name_or_path: &str) -> Result<Checkpoint> {
    resolve_with(name_or_path, &bundled_dir(), hf_cache_dir().as_deref())
}

/// [`resolve`] with explicit bundled and cache folders (what tests use).
pub fn resolve_with(
    name_or_path: &str,
    bundled: &Path,
    cache: Option<&Path>,
) -> Result<Checkpoint> {
    let as_path = Path::new(name_or_path);
    if as_path.is_dir() {
        return complete(as_path.to_path_buf());
    }
    let mut searched = vec![as_path.to_path_buf()];
    let (name, revision) = name_or_path
        .split_once('@')
        .unwrap_or((name_or_path, "main"));
    let valid = !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.');
    if !valid {
        return Err(Error::CheckpointNotFound {
            name: name_or_path.to_string(),
            searched,
        });
    }
    let local = bundled.join(name);
    if is_checkpoint(&local) {
        return complete(local);
    }
    searched.push(local);
    let repo_id = format!("{HUB_ORG}/{name}");
    if let Some(cache) = cache {
        if let Some(snap) = cache_snapshot(cache, &repo_id, revision) {
            return complete(snap);
        }
        searched.push(cache.join(format!("models--{HUB_ORG}--{name}")));
    }
    #[cfg(feature = "hub-download")]
    {
        // A failed download is the error the user needs (network, auth, missing repo), not "not found".
        return complete(download(&repo_id, revision, cache)?);
    }
    #[cfg(not(feature = "hub-download"))]
    Err(Error::CheckpointNotFound {
        name: name_or_path.to_string(),
        searched,
    })
}

#[cfg(feature = "hub-download")]
fn download(repo_id: &str, revision: &str, cache: Option<&Path>) -> Result<PathBuf> {
    use hf_hub::api::sync::ApiBuilder;
    let fail = |e: &dyn std::fmt::Display| Error::Download {
        repo: format!("{repo_id}@{revision}"),
        reason: e.to_string(),
    };
    let mut b = ApiBuilder::new().with_progress(true);
    if let Some(c) = cache {
        b = b.with_cache_dir(c.to_path_buf());
    }
    let api = b.build().map_err(|e| fail(&e))?;
    let repo = api.repo(hf_hub::Repo::with_revision(
        repo_id.to_string(),
        hf_hub::RepoType::Model,
        revision.to_string(),
    ));
    let config = repo.get("config.json").map_err(|e| fail(&e))?;
    repo.get("model.safetensors").map_err(|e| fail(&e))?;
    // Optional files: older checkpoints have no training.json; a missing card does not stop loading.
    let _ = repo.get("training.json");
    let _ = repo.get("README.md");
    config
        .parent()
        .map(Path::to_path_buf)
        .ok_or_else(|| fail(&"the downloaded config.json has no folder"))
}
