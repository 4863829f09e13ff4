//! The released GarmentNets' checkpoints (`columbia-ai-robotics/garmentnets` at `e6ba53d`, PyTorch Lightning
//! `.ckpt`: a stage-1 `PointNet2NOCS` and a stage-2 `ConvImplicitWNFPipeline` per category): their
//! hyper-parameters as a [`Config::released`] ([`config_from_hparams`]) and their state dicts under our tensor
//! names ([`convert_state_dict`]); docs/compatibility.md.

use std::collections::HashMap;

use candle_core::Tensor;
use serde_json::Value;

use super::Config;
use crate::hub::Checkpoint;
use crate::nn::dense3d::UNet3DConfig;
use crate::nn::torch_import::{
    checked_varmap, read_lightning_checkpoint, released_card, StateDict, Transform,
};
use crate::{Error, Result};
use std::path::Path;

fn bad(msg: String) -> Error {
    Error::Config(format!("released GarmentNets hyper-parameters: {msg}"))
}

fn field<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    path.split('.').try_fold(v, |v, k| v.get(k))
}

fn num(v: &Value, path: &str) -> Result<f64> {
    field(v, path)
        .and_then(Value::as_f64)
        .ok_or_else(|| bad(format!("{path} is missing or not a number")))
}

fn list(v: &Value, path: &str) -> Result<Vec<usize>> {
    field(v, path)
        .and_then(Value::as_array)
        .ok_or_else(|| bad(format!("{path} is missing or not a list")))?
        .iter()
        .map(|x| {
            x.as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| bad(format!("{path} holds {x}")))
        })
        .collect()
}

/// The [`Config::released`] for the released hyper-parameters: `pointnet2` is the stage-1 model's
/// (`PointNet2NOCS`: `feature_dim`, `nocs_bins`, the SA ratios and radii, the FP k; its MLP widths are fixed in the
/// released code) and `pipeline` the stage-2 model's (`volume_agg_params`, `unet3d_params`, the decoders'
/// `nn_channels`). Settings this crate does not implement (regression NOCS, mirror symmetry, mean scatter,
/// task-space volumes, the hole-classifier decoder) are refused with the key's name.
pub fn config_from_hparams(pointnet2: &Value, pipeline: &Value) -> Result<Config> {
    let mut c = Config::released();
    if field(pointnet2, "nocs_bins").is_some_and(Value::is_null) {
        return Err(bad("nocs_bins = null (regression) is not supported".into()));
    }
    if field(pointnet2, "symmetry_axis").is_some_and(|v| !v.is_null()) {
        return Err(bad("symmetry_axis is not supported".into()));
    }
    c.nocs_bins = num(pointnet2, "nocs_bins")? as usize;
    c.feature_dim = num(pointnet2, "feature_dim")? as usize;
    if field(pointnet2, "dropout") == Some(&Value::Bool(false)) {
        c.dropout = 0.0;
    }
    let p = &mut c.pointnet2;
    p.sa1.ratio = num(pointnet2, "sa1_ratio")? as f32;
    p.sa1.radius = num(pointnet2, "sa1_r")? as f32;
    p.sa2.ratio = num(pointnet2, "sa2_ratio")? as f32;
    p.sa2.radius = num(pointnet2, "sa2_r")? as f32;
    for (k, want) in [("fp3_k", 1.0), ("fp2_k", 3.0), ("fp1_k", 3.0)] {
        if num(pointnet2, k)? != want {
            return Err(bad(format!("{k} must be {want}")));
        }
    }
    for (k, ok) in [
        ("volume_agg_params.reduce_method", Value::from("max")),
        ("volume_agg_params.include_point_feature", Value::Bool(true)),
        (
            "volume_agg_params.include_confidence_feature",
            Value::Bool(true),
        ),
        ("unet3d_params.layer_order", Value::from("gcr")),
        ("volume_task_space", Value::Bool(false)),
        ("volume_classification", Value::Bool(false)),
    ] {
        if let Some(v) = field(pipeline, k) {
            if *v != ok {
                return Err(bad(format!("{k} = {v}; only {ok} is supported")));
            }
        }
    }
    if field(pipeline, "mc_surface_loss_weight")
        .and_then(Value::as_f64)
        .unwrap_or(0.0)
        > 0.0
    {
        return Err(bad(
            "mc_surface_loss_weight > 0 (the hole decoder) is not supported".into(),
        ));
    }
    let grid = list(pipeline, "volume_agg_params.grid_shape")?;
    if grid.len() != 3 || grid.iter().any(|&g| g != grid[0]) {
        return Err(bad(format!("grid_shape {grid:?} is not a cube")));
    }
    c.volume_size = grid[0];
    match list(pipeline, "volume_agg_params.nn_channels")?.as_slice() {
        [_, hidden, _] => c.volume_hidden = *hidden,
        other => return Err(bad(format!("volume_agg_params.nn_channels {other:?}"))),
    }
    let u = |k: &str| num(pipeline, &format!("unet3d_params.{k}")).map(|v| v as usize);
    c.unet = UNet3DConfig {
        in_channels: u("in_channels")?,
        out_channels: u("out_channels")?,
        f_maps: u("f_maps")?,
        num_levels: u("num_levels")?,
        num_groups: u("num_groups")?,
    };
    let wnf = list(pipeline, "volume_decoder_params.nn_channels")?;
    let warp = list(pipeline, "surface_decoder_params.nn_channels")?;
    match (wnf.as_slice(), warp.as_slice()) {
        ([_, a, b, 1], [_, c2, d, 3]) if a == c2 && b == d => c.decoder_hidden = [*a, *b],
        _ => return Err(bad(format!("decoder nn_channels {wnf:?} / {warp:?}"))),
    }
    c.check()?;
    Ok(c)
}

/// `Sequential(Linear, ReLU, BatchNorm1d)` layers `{i}.0.*` / `{i}.2.*` → `{ours}.layers.{i}[.bn].*`.
fn seq_mlp(rest: &str, ours: &str) -> Option<String> {
    let p: Vec<&str> = rest.split('.').collect();
    match p.as_slice() {
        [i, "0", leaf] => Some(format!("{ours}.layers.{i}.{leaf}")),
        [i, "2", leaf] => Some(format!("{ours}.layers.{i}.bn.{leaf}")),
        _ => None,
    }
}

fn rename(name: &str) -> Option<String> {
    if let Some(r) = name.strip_prefix("pointnet2_nocs.") {
        return rename_pointnet2(r);
    }
    for (theirs, ours) in [
        ("volume_agg.local_nn.", "volume.point_mlp"),
        ("volume_decoder.mlp.", "volume.wnf_decoder"),
        ("surface_decoder.mlp.", "volume.warp_decoder"),
    ] {
        if let Some(r) = name.strip_prefix(theirs) {
            return seq_mlp(r, ours);
        }
    }
    if let Some(r) = name.strip_prefix("unet_3d.abstract_3d_unet.") {
        return Some(format!("volume.unet.{r}"));
    }
    rename_pointnet2(name)
}

/// A stage-1 (`PointNet2NOCS`) name without the pipeline's `pointnet2_nocs.` prefix.
fn rename_pointnet2(r: &str) -> Option<String> {
    let b = "canonical.backbone";
    for (theirs, ours) in [
        ("sa1_module.conv.local_nn.", "sa1.mlp"),
        ("sa2_module.conv.local_nn.", "sa2.mlp"),
        ("sa3_module.nn.", "sa3.mlp"),
        ("fp3_module.nn.", "fp3.mlp"),
        ("fp2_module.nn.", "fp2.mlp"),
        ("fp1_module.nn.", "fp1.mlp"),
    ] {
        if let Some(rest) = r.strip_prefix(theirs) {
            return seq_mlp(rest, &format!("{b}.{ours}"));
        }
    }
    let (module, leaf) = r.split_once('.')?;
    let ours = match module {
        "lin1" => "head.0",
        "lin2" => "head.1",
        "lin3" => "nocs_head",
        "global_lin1" => "grip_head.0",
        "global_lin2" => "grip_head.1",
        _ => return None,
    };
    Some(format!("canonical.{ours}.{leaf}"))
}

/// A released state dict (a pipeline's, which holds its frozen stage 1 under `pointnet2_nocs.`, or a stage-1
/// model's alone) under our names ([`super::GarmentNets`]'s tensors), and the released names no rule knows.
/// BatchNorm counters are dropped.
pub fn convert_state_dict(sd: &mut StateDict) -> Result<(HashMap<String, Tensor>, Vec<String>)> {
    let names: Vec<String> = sd.names().map(String::from).collect();
    let mut out = HashMap::new();
    for name in &names {
        if name.ends_with("num_batches_tracked") {
            sd.skip(name);
            continue;
        }
        if let Some(ours) = rename(name) {
            let x = sd.get(name).ok_or_else(|| bad(format!("no {name}")))?;
            out.insert(ours, Transform::Same.apply(name, &x)?);
        }
    }
    Ok((out, sd.left_over()))
}

/// Converts a released GarmentNets stage-2 Lightning checkpoint (`from`, a `ConvImplicitWNFPipeline`, which holds
/// its frozen stage 1) into a checkpoint folder `out` (`config.json` with the [`Config::released`] its
/// hyper-parameters describe — the released YAML defaults where the file holds none in plain form —,
/// `model.safetensors`, a model card naming the source). Unknown, missing and mis-shaped tensors are a
/// [`Error::WeightsMismatch`] naming them.
pub fn convert_checkpoint(from: &Path, out: &Path) -> Result<Checkpoint> {
    convert_checkpoint_as(from, out, None)
}

/// [`convert_checkpoint`] with the config given instead of read from the checkpoint (`None`: read it). The
/// released `PointNet2NOCS` hard-codes its MLP widths, so a checkpoint of a narrower build (the golden run's)
/// cannot describe itself; the official ones have the released widths.
pub fn convert_checkpoint_as(
    from: &Path,
    out: &Path,
    config: Option<Config>,
) -> Result<Checkpoint> {
    let (tensors, hparams) = read_lightning_checkpoint(from)?;
    let sections = hparams
        .as_ref()
        .and_then(|h| Some((h.get("pointnet2_params")?, h)));
    let (cfg, note) = match (config, sections) {
        (Some(c), _) => (c, "given to the converter"),
        (None, Some((p, h))) => (
            config_from_hparams(p, h)?,
            "from the checkpoint's hyper-parameters",
        ),
        (None, None) => (
            Config::released(),
            "the released YAML defaults; the checkpoint's hyper-parameters were not plain values",
        ),
    };
    let (weights, unknown) = convert_state_dict(&mut StateDict::new(tensors)?)?;
    let varmap = checked_varmap(from, weights, unknown, |vb| {
        super::GarmentNets::new(&cfg, vb).map(|_| ())
    })?;
    let card = released_card(
        "GarmentNets",
        from,
        "columbia-ai-robotics/garmentnets at e6ba53d",
        note,
    );
    crate::hub::save(out, &cfg, &varmap, &card)
}
