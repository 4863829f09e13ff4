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
//! // ... build the model from ckpt.config_json()? on a VarBuilder over `varmap` ...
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
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::Config(format!("{}: not JSON: {e}", path.display())))?;
        value
            .get("model")
            .and_then(|m| m.as_str())
            .map(str::to_string)
            .ok_or_else(|| Error::Config(format!("{}: no \"model\" field", path.display())))
    }

    /// Parses `config.json`, checking that its `"model"` field names `model` (so a GaPT-DAR checkpoint handed
    /// to GarmentTracking is a clear error rather than a shape mismatch).
    pub fn config<T: serde::de::DeserializeOwned>(&self, model: &str) -> Result<T> {
        let path = self.config_path();
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::Config(format!("{}: not JSON: {e}", path.display())))?;
        match value.get("model").and_then(|m| m.as_str()) {
            Some(m) if m == model => {}
            Some(m) => {
                return Err(Error::Config(format!(
                    "{}: a {m:?} checkpoint, not {model:?}",
                    path.display()
                )))
            }
            None => {
                return Err(Error::Config(format!(
                    "{}: no \"model\" field",
                    path.display()
                )))
            }
        }
        serde_json::from_value(value).map_err(|e| Error::Config(format!("{}: {e}", path.display())))
    }

    /// Checks `model.safetensors` against the variables of `varmap` (built from the config), then loads them.
    pub fn load_weights(&self, varmap: &VarMap) -> Result<()> {
        load_weights(varmap, &self.weights_path())
    }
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
    let missing: Vec<String> = expected
        .keys()
        .filter(|k| !found.contains_key(*k))
        .cloned()
        .collect();
    let unexpected: Vec<String> = found
        .keys()
        .filter(|k| !expected.contains_key(*k))
        .cloned()
        .collect();
    let mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)> = expected
        .iter()
        .filter_map(|(k, e)| {
            found
                .get(k)
                .filter(|f| *f != e)
                .map(|f| (k.clone(), e.clone(), f.clone()))
        })
        .collect();
    if missing.is_empty() && unexpected.is_empty() && mis_shaped.is_empty() {
        return Ok(());
    }
    Err(Error::WeightsMismatch {
        path: path.to_path_buf(),
        missing,
        unexpected,
        mis_shaped,
    })
}

/// [`check_weights`], then copies the stored values into the variables.
pub fn load_weights(varmap: &VarMap, path: &Path) -> Result<()> {
    check_weights(varmap, path)?;
    let mut vm = varmap.clone();
    vm.load(path).map_err(|e| Error::CorruptWeights {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// Builds a model from a checkpoint by name or path ([`resolve`]): parses its config (checking the `"model"`
/// field names `model`), builds the network with `build` on fresh variables, then loads and checks the weights.
pub fn load_model<C, M>(
    name: &str,
    model: &str,
    device: &candle_core::Device,
    build: impl FnOnce(&C, candle_nn::VarBuilder) -> Result<M>,
) -> Result<M>
where
    C: serde::de::DeserializeOwned,
{
    let ckpt = resolve(name)?;
    let cfg: C = ckpt.config(model)?;
    let varmap = VarMap::new();
    let built = build(
        &cfg,
        candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device),
    )?;
    ckpt.load_weights(&varmap)?;
    Ok(built)
}

/// Writes a checkpoint folder: `config.json` (pretty), `model.safetensors` (every variable), `README.md`.
pub fn save(
    dir: &Path,
    config: &impl serde::Serialize,
    varmap: &VarMap,
    model_card: &str,
) -> Result<Checkpoint> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let c = dir.join("config.json");
    std::fs::write(&c, serde_json::to_string_pretty(config)? + "\n")
        .map_err(|e| Error::io(&c, e))?;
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
        if let Some(dir) = download(&repo_id, revision, cache) {
            return complete(dir);
        }
        searched.push(PathBuf::from(format!("https://huggingface.co/{repo_id}")));
    }
    Err(Error::CheckpointNotFound {
        name: name_or_path.to_string(),
        searched,
    })
}

#[cfg(feature = "hub-download")]
fn download(repo_id: &str, revision: &str, cache: Option<&Path>) -> Option<PathBuf> {
    use hf_hub::api::sync::ApiBuilder;
    let mut b = ApiBuilder::new().with_progress(true);
    if let Some(c) = cache {
        b = b.with_cache_dir(c.to_path_buf());
    }
    let api = b.build().ok()?;
    let repo = api.repo(hf_hub::Repo::with_revision(
        repo_id.to_string(),
        hf_hub::RepoType::Model,
        revision.to_string(),
    ));
    let config = repo.get("config.json").ok()?;
    repo.get("model.safetensors").ok()?;
    let _ = repo.get("README.md");
    config.parent().map(Path::to_path_buf)
}
