//! The released GarmentTracking's checkpoints (`xiaoxiaoxh/GarmentTracking` at `83d3a08`, PyTorch Lightning
//! `.ckpt`): its hyper-parameters as a [`Config::released`] ([`config_from_hparams`]) and its state dict under
//! our tensor names ([`convert_state_dict`]). `examples/convert.rs` writes a checkpoint folder from them;
//! `tests/released_parity.rs` runs the converted weights against the released code's outputs
//! (docs/compatibility.md).

use std::collections::HashMap;

use candle_core::{DType, Tensor};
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
    Error::Config(format!("released GarmentTracking hyper-parameters: {msg}"))
}

fn field<'a>(v: &'a Value, path: &str) -> Result<&'a Value> {
    path.split('.')
        .try_fold(v, |v, k| v.get(k))
        .ok_or_else(|| bad(format!("no {path}")))
}

fn usize_at(v: &Value, path: &str) -> Result<usize> {
    field(v, path)?
        .as_u64()
        .map(|x| x as usize)
        .ok_or_else(|| bad(format!("{path} is not a count")))
}

/// The integer entries of the list at `path`, skipping a leading `None`/null (the released `CHANNELS` lists
/// start with one).
fn list_at(v: &Value, path: &str) -> Result<Vec<usize>> {
    let arr = field(v, path)?
        .as_array()
        .ok_or_else(|| bad(format!("{path} is not a list")))?;
    arr.iter()
        .filter(|x| !(x.is_null() || x.as_str() == Some("None")))
        .map(|x| {
            x.as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| bad(format!("{path} holds {x}")))
        })
        .collect()
}

fn list_or(v: &Value, path: &str, default: &[usize]) -> Result<Vec<usize>> {
    match field(v, path) {
        Ok(_) => list_at(v, path),
        Err(_) => Ok(default.to_vec()),
    }
}

fn expect(v: &Value, path: &str, want: Value) -> Result<()> {
    match field(v, path) {
        Ok(x) if *x != want => Err(bad(format!("{path} = {x}; only {want} is supported"))),
        _ => Ok(()),
    }
}

fn fixed<const K: usize>(v: Vec<usize>, what: &str) -> Result<[usize; K]> {
    v.clone()
        .try_into()
        .map_err(|_| bad(format!("{what} has {} entries, expected {K}", v.len())))
}

/// The [`Config::released`] described by the `hyper_parameters` of a released checkpoint (or the
/// `garment_tracking_model` section of `config/train_tracking_default.yaml`): widths from the parameters,
/// everything else as released. Settings this crate does not implement (regression NOCS, normalised backbone
/// features, swapped template and search, unequal key and model widths, …) are refused with the key's name.
pub fn config_from_hparams(h: &Value) -> Result<Config> {
    let mut c = Config::released();
    let e = "sparse_unet3d_encoder_params";
    expect(h, &format!("{e}.normalize_feature"), Value::Bool(false))?;
    expect(h, &format!("{e}.predict_segm"), Value::Bool(false))?;
    let f = &mut c.fusion;
    f.backbone.in_channels = usize_at(h, &format!("{e}.in_channels"))?;
    f.backbone.out_channels = usize_at(h, &format!("{e}.out_channels"))?;
    f.backbone.conv1_kernel = usize_at(h, &format!("{e}.conv1_kernel_size"))?;
    f.backbone.channels = fixed(list_at(h, &format!("{e}.CHANNELS"))?, "CHANNELS")?;
    f.backbone.tr_channels = fixed(list_at(h, &format!("{e}.TR_CHANNELS"))?, "TR_CHANNELS")?;
    let t = "transformer_params";
    for (k, v) in [
        ("with_pos_embed", Value::Bool(true)),
        ("inverse_source_template", Value::Bool(false)),
        ("encoder_pos_embed_input_dim", Value::from(6)),
        ("decoder_pos_embed_input_dim", Value::from(3)),
        ("num_layers", Value::from(1)),
        ("feat_slim_last_layer", Value::Bool(true)),
        ("nocs_slim_last_layer", Value::Bool(true)),
    ] {
        expect(h, &format!("{t}.{k}"), v)?;
    }
    f.num_points = usize_at(h, &format!("{t}.input_size"))?;
    f.d_model = usize_at(h, &format!("{t}.d_model"))?;
    f.ffn_hidden = usize_at(h, &format!("{t}.key_feature_dim"))?;
    if f.ffn_hidden != f.d_model {
        return Err(bad(format!(
            "key_feature_dim {} differs from d_model {}",
            f.ffn_hidden, f.d_model
        )));
    }
    f.nocs_bins = usize_at(h, &format!("{t}.nocs_bins"))?;
    let fea = list_at(h, &format!("{t}.fea_channels"))?;
    let nocs = list_at(h, &format!("{t}.nocs_channels"))?;
    f.feature_dim = *fea.last().unwrap_or(&0);
    if fea != [f.d_model, f.feature_dim, f.feature_dim]
        || nocs != [f.feature_dim, f.feature_dim, f.feature_dim, 3 * f.nocs_bins]
    {
        return Err(bad(format!(
            "fea_channels {fea:?} / nocs_channels {nocs:?} are not [d, f, f] / [f, f, f, 3·bins]"
        )));
    }
    let r = "nocs_refiner_params";
    let point = list_or(
        h,
        &format!("{r}.pc_pointnet_channels"),
        &[326, 256, 256, 1024],
    )?;
    let mesh = list_or(
        h,
        &format!("{r}.mesh_pointnet_channels"),
        &[3, 64, 128, 1024],
    )?;
    let mesh_global = list_or(
        h,
        &format!("{r}.mesh_refine_pointnet_channels"),
        &[2112, 512, 512, 1024],
    )?;
    let point_head = list_or(
        h,
        &format!("{r}.pc_refine_mlp_channels"),
        &[2304, 1024, 512, 192],
    )?;
    let mesh_head = list_or(
        h,
        &format!("{r}.mesh_refine_mlp_channels"),
        &[1024, 512, 256, 6],
    )?;
    let [_, p1, p2, p3] = fixed::<4>(point, "pc_pointnet_channels")?;
    let [_, m1, m2, m3] = fixed::<4>(mesh, "mesh_pointnet_channels")?;
    let [_, g1, g2, g3] = fixed::<4>(mesh_global, "mesh_refine_pointnet_channels")?;
    let [_, h1, h2, _] = fixed::<4>(point_head, "pc_refine_mlp_channels")?;
    let [_, k1, k2, _] = fixed::<4>(mesh_head, "mesh_refine_mlp_channels")?;
    f.refiner_point = [p1, p2, p3];
    f.refiner_mesh = [m1, m2, m3];
    f.refiner_mesh_global = [g1, g2, g3];
    f.refiner_point_head = [h1, h2];
    f.refiner_mesh_head = [k1, k2];
    let a = "volume_agg_params";
    expect(h, &format!("{a}.reduce_method"), Value::from("max"))?;
    expect(h, &format!("{a}.use_mlp_v2"), Value::Bool(true))?;
    let grid = list_at(h, &format!("{a}.grid_shape"))?;
    if grid.len() != 3 || grid.iter().any(|&g| g != grid[0]) {
        return Err(bad(format!("grid_shape {grid:?} is not a cube")));
    }
    c.warp.volume_size = grid[0];
    let agg = list_at(h, &format!("{a}.nn_channels"))?;
    let [_, hidden, _] = fixed::<3>(agg, "volume_agg_params.nn_channels")?;
    c.warp.volume_hidden = hidden;
    let u = "unet3d_params";
    expect(h, &format!("{u}.layer_order"), Value::from("gcr"))?;
    c.warp.unet = UNet3DConfig {
        in_channels: usize_at(h, &format!("{u}.in_channels"))?,
        out_channels: usize_at(h, &format!("{u}.out_channels"))?,
        f_maps: usize_at(h, &format!("{u}.f_maps"))?,
        num_levels: usize_at(h, &format!("{u}.num_levels"))?,
        num_groups: usize_at(h, &format!("{u}.num_groups"))?,
    };
    let dec = list_at(h, "surface_decoder_params.nn_channels")?;
    let [_, w1, w2, _] = fixed::<4>(dec, "surface_decoder_params.nn_channels")?;
    c.warp.warp_hidden = [w1, w2];
    c.check()?;
    Ok(c)
}

/// Our name and layout for a released tensor name; `None` for a name no rule knows.
fn rename(name: &str) -> Option<(String, Transform)> {
    let conv1d = |ours: String| Some((ours, Transform::Conv1d));
    let same = |ours: String| Some((ours, Transform::Same));
    let parts: Vec<&str> = name.split('.').collect();
    let leaf = *parts.last()?;
    if let Some(rest) = name.strip_prefix("sparse_unet3d_encoder.") {
        let t = match (rest, leaf) {
            ("final.bias", _) => Transform::MinkowskiBias,
            (_, "kernel") => Transform::MinkowskiKernel,
            _ => Transform::Same,
        };
        return Some((format!("predictor.backbone.{rest}"), t));
    }
    if let Some(rest) = name.strip_prefix("transformer_siamese.") {
        let tr = "predictor.transformer";
        let attn = |block: &str, rest: &str| -> Option<(String, Transform)> {
            let ours = match rest {
                "head.0.WQ.weight" => "WQ",
                "head.0.WK.weight" => "WK",
                "head.0.WV.weight" => "WV",
                "head.0.trans_conv.weight" => "WT",
                "extra_nonlinear.0.linear1.weight" => "ffn.linear1.weight",
                "extra_nonlinear.0.linear1.bias" => "ffn.linear1.bias",
                "extra_nonlinear.0.linear2.weight" => "ffn.linear2.weight",
                "extra_nonlinear.0.linear2.bias" => "ffn.linear2.bias",
                "extra_nonlinear.0.norm2.weight" => "ffn.norm.weight",
                "extra_nonlinear.0.norm2.bias" => "ffn.norm.bias",
                _ => return None,
            };
            same(format!("{tr}.{block}.{ours}"))
        };
        if let Some(r) = rest.strip_prefix("encoder.layers.0.self_attn.") {
            return attn("self_attn", r);
        }
        if let Some(r) = rest.strip_prefix("decoder.layers.0.cross_attn.") {
            return attn("decoder.cross_attn", r);
        }
        for (side, ours) in [("encoder", "encoder"), ("decoder", "decoder")] {
            let p = format!("{side}.layers.0.self_posembed.position_embedding_head.");
            if let Some(r) = rest.strip_prefix(p.as_str()) {
                let out = format!("{tr}.{ours}.self_posembed.position_embedding_head.{r}");
                return if r.ends_with("weight") && !r.starts_with("1.") {
                    conv1d(out)
                } else {
                    same(out)
                };
            }
        }
        // fea_layer / nocs_layer: Sequential(Linear, ReLU, BN) per layer -> layers.{i}[.bn]
        for mlp in ["fea_layer", "nocs_layer"] {
            if let Some(r) = rest.strip_prefix(&format!("{mlp}.")) {
                let p: Vec<&str> = r.split('.').collect();
                return match p.as_slice() {
                    [i, "0", leaf] => same(format!("predictor.{mlp}.layers.{i}.{leaf}")),
                    [i, "2", leaf] => same(format!("predictor.{mlp}.layers.{i}.bn.{leaf}")),
                    _ => None,
                };
            }
        }
        return None;
    }
    // MiniPointNetfeat: conv{j} / bn{j} -> layers.{j-1}[.bn]
    for (theirs, ours) in [
        ("nocs_refiner.pc_pointnet.", "refiner.point_net"),
        ("nocs_refiner.mesh_pointnet.", "refiner.mesh_net"),
        (
            "nocs_refiner.mesh_refine_pointnet.",
            "refiner.mesh_global_net",
        ),
    ] {
        if let Some(r) = name.strip_prefix(theirs) {
            let (module, leaf) = r.split_once('.')?;
            let j: usize = module.get(module.len() - 1..)?.parse().ok()?;
            return match &module[..module.len() - 1] {
                "conv" => {
                    let out = format!("{ours}.layers.{}.{leaf}", j - 1);
                    if leaf == "weight" {
                        conv1d(out)
                    } else {
                        same(out)
                    }
                }
                "bn" => same(format!("{ours}.layers.{}.bn.{leaf}", j - 1)),
                _ => None,
            };
        }
    }
    // MLP_V2: layers.{i}.conv / layers.{i}.norm -> layers.{i}[.bn]
    for (theirs, ours) in [
        ("nocs_refiner.pc_refine_mlp.", "refiner.point_head"),
        ("nocs_refiner.mesh_refine_mlp.", "refiner.mesh_head"),
        ("volume_agg.local_nn2.", "warp.point_mlp"),
        ("surface_decoder.mlp.", "warp.decoder"),
    ] {
        if let Some(r) = name.strip_prefix(theirs) {
            let p: Vec<&str> = r.split('.').collect();
            return match p.as_slice() {
                ["layers", i, "conv", "weight"] => conv1d(format!("{ours}.layers.{i}.weight")),
                ["layers", i, "conv", "bias"] => same(format!("{ours}.layers.{i}.bias")),
                ["layers", i, "norm", leaf] => same(format!("{ours}.layers.{i}.bn.{leaf}")),
                _ => None,
            };
        }
    }
    if let Some(r) = name.strip_prefix("unet_3d.abstract_3d_unet.") {
        return same(format!("warp.unet.{r}"));
    }
    None
}

/// Whether a released tensor has no counterpart by design: BatchNorm counters, the attention's unused
/// `after_norm`, and the decoder's copy of the self-attention it shares with the encoder (checked equal).
fn skipped(name: &str) -> bool {
    name.ends_with("num_batches_tracked")
        || name.contains(".after_norm.")
        || name.starts_with("transformer_siamese.decoder.layers.0.self_attn.")
}

/// The released state dict under our names ([`crate::models::garmenttracking::GarmentTracking`]'s tensors),
/// and the released names that no rule knows. The decoder's copy of the shared self-attention must equal the
/// encoder's (an error otherwise).
pub fn convert_state_dict(sd: &mut StateDict) -> Result<(HashMap<String, Tensor>, Vec<String>)> {
    let names: Vec<String> = sd.names().map(String::from).collect();
    let mut out = HashMap::new();
    for name in &names {
        if skipped(name) {
            if let Some(enc) = name.strip_prefix("transformer_siamese.decoder.layers.0.self_attn.")
            {
                let a = sd.get(name).ok_or_else(|| bad(format!("no {name}")))?;
                let b = sd
                    .get(&format!(
                        "transformer_siamese.encoder.layers.0.self_attn.{enc}"
                    ))
                    .ok_or_else(|| bad(format!("{name} has no encoder counterpart")))?;
                let (a, b) = (a.to_dtype(DType::F64)?, b.to_dtype(DType::F64)?);
                if a.dims() != b.dims()
                    || (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()? != 0.0
                {
                    return Err(bad(format!(
                        "{name} differs from the encoder's shared self-attention"
                    )));
                }
            }
            sd.skip(name);
            continue;
        }
        if let Some((ours, t)) = rename(name) {
            let x = sd.get(name).ok_or_else(|| bad(format!("no {name}")))?;
            out.insert(ours, t.apply(name, &x)?);
        }
    }
    Ok((out, sd.left_over()))
}

/// Converts a released GarmentTracking Lightning checkpoint (`from`) into a checkpoint folder `out`
/// (`config.json` with the [`Config::released`] its hyper-parameters describe — the released defaults where the
/// file holds none in plain form —, `model.safetensors`, a model card naming the source). `num_mesh_queries`
/// sets the tracking protocol's query count (a data setting, not in the checkpoint; 6000 released). Unknown,
/// missing and mis-shaped tensors are a [`Error::WeightsMismatch`] naming them.
pub fn convert_checkpoint(
    from: &Path,
    out: &Path,
    num_mesh_queries: Option<usize>,
) -> Result<Checkpoint> {
    let (tensors, hparams) = read_lightning_checkpoint(from)?;
    let (mut cfg, note) = match &hparams {
        Some(h) => (
            config_from_hparams(h)?,
            "from the checkpoint's hyper-parameters",
        ),
        None => (
            Config::released(),
            "the released YAML defaults; the checkpoint's hyper-parameters were not plain values",
        ),
    };
    if let Some(m) = num_mesh_queries {
        cfg.fusion.num_mesh_queries = m;
    }
    let (weights, unknown) = convert_state_dict(&mut StateDict::new(tensors)?)?;
    let varmap = checked_varmap(from, weights, unknown, |vb| {
        super::GarmentTracking::new(&cfg, vb).map(|_| ())
    })?;
    let card = released_card(
        "GarmentTracking",
        from,
        "xiaoxiaoxh/GarmentTracking at 83d3a08",
        note,
    );
    crate::hub::save(out, &cfg, &varmap, &card)
}
