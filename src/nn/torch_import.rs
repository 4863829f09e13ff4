//! Importing PyTorch state dicts of the released GarmentTracking and GarmentNets code: the tensor layout changes
//! between their modules and ours ([`Transform`]), and a [`StateDict`] that hands out each released tensor once
//! and reports what was left over, so that a converter can name unknown, missing and mis-shaped keys
//! ([`crate::Error::WeightsMismatch`]).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use candle_core::{DType, Tensor};

use super::sparse::kernel_offsets;
use crate::{Error, Result};

/// How one released tensor becomes one of ours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transform {
    /// Unchanged.
    Same,
    /// A `Conv1d` (or `Conv3d`-free 1×1) weight (O, I, 1) → (O, I).
    Conv1d,
    /// A MinkowskiEngine kernel: (k³, Cin, Cout) with ME's offset order (x fastest) → ours (z fastest,
    /// [`kernel_offsets`]); a k = 1 kernel (Cin, Cout) stays as it is.
    MinkowskiKernel,
    /// A MinkowskiEngine bias (1, C) → (C).
    MinkowskiBias,
}

/// The permutation of ME's kernel rows into ours: `ours[kk] = me[perm[kk]]` for a kernel of size `k`, with ME's
/// offset `kk = ix + k·iy + k²·iz` and ours `kk = (ix·k + iy)·k + iz` (offset `i − k/2` per axis).
pub fn minkowski_kernel_order(k: usize) -> Vec<u32> {
    let r = (k / 2) as i32;
    let k = k as i32;
    kernel_offsets(k as usize)
        .into_iter()
        .map(|[dx, dy, dz]| ((dx + r) + k * (dy + r) + k * k * (dz + r)) as u32)
        .collect()
}

impl Transform {
    /// Applies the transform (`name` only labels errors).
    pub fn apply(self, name: &str, t: &Tensor) -> Result<Tensor> {
        let bad = |want: &str| {
            Error::Config(format!(
                "released tensor {name}: expected {want}, found shape {:?}",
                t.dims()
            ))
        };
        Ok(match self {
            Transform::Same => t.clone(),
            Transform::Conv1d => match t.dims() {
                [_, _, 1] => t.squeeze(2)?,
                _ => return Err(bad("a Conv1d weight (O, I, 1)")),
            },
            Transform::MinkowskiKernel => match t.dims() {
                [_, _] => t.clone(),
                &[kvol, _, _] => {
                    let k = (1..=7)
                        .find(|k| k * k * k == kvol)
                        .ok_or_else(|| bad("k³ rows"))?;
                    let perm = Tensor::new(minkowski_kernel_order(k).as_slice(), t.device())?;
                    t.index_select(&perm, 0)?
                }
                _ => return Err(bad("a MinkowskiEngine kernel")),
            },
            Transform::MinkowskiBias => match t.dims() {
                [1, _] => t.squeeze(0)?,
                _ => return Err(bad("a MinkowskiEngine bias (1, C)")),
            },
        })
    }
}

/// A released state dict (name → tensor, f32), taken from key by key.
#[derive(Debug, Clone)]
pub struct StateDict {
    tensors: BTreeMap<String, Tensor>,
    taken: BTreeSet<String>,
}

impl StateDict {
    /// Wraps `tensors`, converting floating-point tensors to f32 (integer counters such as
    /// `num_batches_tracked` stay as they are).
    pub fn new(tensors: HashMap<String, Tensor>) -> Result<Self> {
        let mut out = BTreeMap::new();
        for (k, t) in tensors {
            let t = match t.dtype() {
                DType::F16 | DType::BF16 | DType::F64 => t.to_dtype(DType::F32)?,
                _ => t,
            };
            out.insert(k, t);
        }
        Ok(Self {
            tensors: out,
            taken: BTreeSet::new(),
        })
    }

    /// The names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The tensor `name` (marking it used), or `None`.
    pub fn get(&mut self, name: &str) -> Option<Tensor> {
        let t = self.tensors.get(name)?.clone();
        self.taken.insert(name.to_string());
        Some(t)
    }

    /// Marks `name` as accounted for without using it (a released tensor with no counterpart: unused modules,
    /// BatchNorm counters, duplicates of shared modules).
    pub fn skip(&mut self, name: &str) {
        if self.tensors.contains_key(name) {
            self.taken.insert(name.to_string());
        }
    }

    /// The names not taken or skipped yet.
    pub fn left_over(&self) -> Vec<String> {
        self.tensors
            .keys()
            .filter(|k| !self.taken.contains(*k))
            .cloned()
            .collect()
    }
}

/// Checks converted tensors against the names and shapes a model built from its config expects (`expected`, e.g.
/// from a [`candle_nn::VarMap`]) and the released tensors no rule used (`unknown`): any difference is a
/// [`Error::WeightsMismatch`] naming the missing, unknown and mis-shaped keys (`path` names the source).
pub fn check_against(
    path: &Path,
    ours: &HashMap<String, Tensor>,
    expected: &HashMap<String, Vec<usize>>,
    unknown: Vec<String>,
) -> Result<()> {
    let found: BTreeMap<String, Vec<usize>> = ours
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    let expected: BTreeMap<String, Vec<usize>> = expected
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    Error::check_weight_shapes(path, &expected, &found, unknown)
}

/// The bytes of the stored (uncompressed, as `torch.save` writes them) entry of a zip archive whose name ends in
/// `suffix`; the archive's central directory is read from its end record.
fn zip_entry(bytes: &[u8], suffix: &str, path: &Path) -> Result<Vec<u8>> {
    let bad = |m: &str| Error::CorruptWeights {
        path: path.to_path_buf(),
        reason: m.to_string(),
    };
    let u16_at = |o: usize| -> Result<usize> {
        let b = bytes.get(o..o + 2).ok_or_else(|| bad("truncated zip"))?;
        Ok(u16::from_le_bytes([b[0], b[1]]) as usize)
    };
    let u32_at = |o: usize| -> Result<usize> {
        let b = bytes.get(o..o + 4).ok_or_else(|| bad("truncated zip"))?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    let eocd = (0..bytes.len().saturating_sub(21))
        .rev()
        .find(|&o| bytes[o..].starts_with(&[0x50, 0x4b, 0x05, 0x06]))
        .ok_or_else(|| bad("not a zip archive (a PyTorch ≥ 1.6 checkpoint)"))?;
    let (entries, mut o) = (u16_at(eocd + 10)?, u32_at(eocd + 16)?);
    for _ in 0..entries {
        if u32_at(o)? != 0x0201_4b50 {
            return Err(bad("bad central directory"));
        }
        let (method, size) = (u16_at(o + 10)?, u32_at(o + 20)?);
        let (name_len, extra, comment) = (u16_at(o + 28)?, u16_at(o + 30)?, u16_at(o + 32)?);
        let local = u32_at(o + 42)?;
        let name = bytes
            .get(o + 46..o + 46 + name_len)
            .ok_or_else(|| bad("truncated zip"))?;
        if name.ends_with(suffix.as_bytes()) {
            if method != 0 {
                return Err(bad(
                    "compressed data.pkl (torch.save stores entries uncompressed)",
                ));
            }
            let start = local + 30 + u16_at(local + 26)? + u16_at(local + 28)?;
            return Ok(bytes
                .get(start..start + size)
                .ok_or_else(|| bad("truncated zip entry"))?
                .to_vec());
        }
        o += 46 + name_len + extra + comment;
    }
    Err(bad(&format!("no {suffix} in the archive")))
}

/// A pickled object of plain values (dicts, lists, tuples, strings, numbers, booleans, None) as JSON; `None`
/// for anything else (classes, tensors, OmegaConf containers).
fn to_json(o: &candle_core::pickle::Object) -> Option<serde_json::Value> {
    use candle_core::pickle::Object as O;
    use serde_json::Value as V;
    Some(match o {
        O::Int(i) => V::from(*i),
        O::Long(i) => V::from(*i),
        O::Float(f) => V::from(*f),
        O::Unicode(s) => V::from(s.as_str()),
        O::Bool(b) => V::Bool(*b),
        O::None => V::Null,
        O::List(v) | O::Tuple(v) => V::Array(v.iter().map(to_json).collect::<Option<_>>()?),
        O::Dict(kv) => V::Object(
            kv.iter()
                .map(|(k, v)| match k {
                    O::Unicode(k) => Some((k.clone(), to_json(v)?)),
                    _ => None,
                })
                .collect::<Option<_>>()?,
        ),
        O::Build { callable, args } => return omegaconf_json(callable, args),
        _ => return None,
    })
}

/// An OmegaConf container or node as pickled (`NEWOBJ` of its class, then `BUILD` with its state): a
/// `DictConfig` / `ListConfig` is its state's `_content`, a value node its `_val`. Hydra-trained checkpoints
/// hold their hyper-parameter sections this way.
fn omegaconf_json(
    callable: &candle_core::pickle::Object,
    state: &candle_core::pickle::Object,
) -> Option<serde_json::Value> {
    use candle_core::pickle::Object as O;
    let module = match callable {
        O::Reduce { callable, .. } => match callable.as_ref() {
            O::Class { module_name, .. } => module_name,
            _ => return None,
        },
        _ => return None,
    };
    if !module.starts_with("omegaconf") {
        return None;
    }
    let O::Dict(kv) = state else { return None };
    let get = |name: &str| {
        kv.iter()
            .find(|(k, _)| *k == O::Unicode(name.into()))
            .map(|(_, v)| v)
    };
    to_json(get("_content").or_else(|| get("_val"))?)
}

/// A PyTorch Lightning checkpoint (`.ckpt`, written by `torch.save`): its `state_dict` tensors (read with
/// `candle_core::pickle`) and its `hyper_parameters` as JSON where they are plain values (`None` where they
/// are absent or hold objects, e.g. OmegaConf containers — the caller then falls back on the released defaults).
pub fn read_lightning_checkpoint(
    path: &Path,
) -> Result<(HashMap<String, Tensor>, Option<serde_json::Value>)> {
    let tensors: HashMap<String, Tensor> =
        candle_core::pickle::read_all_with_key(path, Some("state_dict"))?
            .into_iter()
            .collect();
    if tensors.is_empty() {
        return Err(Error::CorruptWeights {
            path: path.to_path_buf(),
            reason: "no tensors under state_dict".into(),
        });
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let pkl = zip_entry(&bytes, "data.pkl", path)?;
    let mut stack = candle_core::pickle::Stack::empty();
    stack.read_loop(&mut std::io::BufReader::new(pkl.as_slice()))?;
    let hparams = match stack.finalize()? {
        candle_core::pickle::Object::Dict(kv) => kv
            .iter()
            .find(|(k, _)| *k == candle_core::pickle::Object::Unicode("hyper_parameters".into()))
            .and_then(|(_, v)| to_json(v)),
        _ => None,
    };
    Ok((tensors, hparams))
}

/// A [`candle_nn::VarMap`] holding the converted `weights` of the model `build` makes: `build` runs on a fresh
/// map (which records the names and shapes the model needs), the weights are checked against them
/// ([`check_against`], naming `source`) and then set.
pub fn checked_varmap(
    source: &Path,
    weights: HashMap<String, Tensor>,
    unknown: Vec<String>,
    build: impl FnOnce(candle_nn::VarBuilder) -> Result<()>,
) -> Result<candle_nn::VarMap> {
    let mut varmap = candle_nn::VarMap::new();
    build(candle_nn::VarBuilder::from_varmap(
        &varmap,
        DType::F32,
        &candle_core::Device::Cpu,
    ))?;
    let expected: HashMap<String, Vec<usize>> = {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| Error::invalid("VarMap lock poisoned"))?;
        data.iter()
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect()
    };
    check_against(source, &weights, &expected, unknown)?;
    for (k, t) in weights {
        varmap.set_one(k, t.to_dtype(DType::F32)?)?;
    }
    Ok(varmap)
}

/// The model card of a converted released checkpoint: where the weights came from and how they were converted.
pub fn released_card(model: &str, source: &Path, repo_commit: &str, config_note: &str) -> String {
    let file = source.file_name().map_or_else(
        || source.display().to_string(),
        |f| f.to_string_lossy().into_owned(),
    );
    format!(
        "---\nlibrary_name: gaptdar\ntags:\n- {model}\n- converted\n---\n\n# {model} (official weights, converted)\n\n\
         Weights of the released {model} code ({repo_commit}), converted from the PyTorch Lightning checkpoint \
         `{file}` by `cargo run --release --example convert`. Not trained by this crate: the authors trained \
         them; see their repository for the data, schedule and licence.\n\n\
         - config: `released()` preset ({config_note}); it reproduces the released computation \
         (docs/compatibility.md).\n\
         - conversion: tensor names mapped, Conv1d kernels (O, I, 1) → (O, I), MinkowskiEngine kernels \
         reordered to this crate's offset order and its biases (1, C) → (C); BatchNorm counters and \
         duplicates of shared modules dropped.\n"
    )
}
