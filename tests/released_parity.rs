//! The `released()` models against the released code run by `scripts/released/golden.py` (GarmentTracking at
//! 83d3a08, GarmentNets at e6ba53d, with the stand-ins of `scripts/released/shims.py`): the fixture's reduced-
//! width weights are converted with the library's key mapping and every stage is compared at relative error
//! ≤ 1e-4 (max |ours − released| / max |released|).

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::models::fusion::Batch;
use gaptdar::models::garmenttracking::{released, GarmentTracking};
use gaptdar::nn::bins::{decode_bins, rows, to_rows};
use gaptdar::nn::dense3d::UNet3D;
use gaptdar::nn::grid::{grid_index, scatter_max_volume};
use gaptdar::nn::point::{MlpOrder, PointNet2, SharedMlp};
use gaptdar::nn::resunet::SparseResUNet;
use gaptdar::nn::sparse::{VoxelReduce, Voxelization};
use gaptdar::nn::torch_import::{check_against, read_lightning_checkpoint, StateDict};

const TOL: f64 = 1e-4;

fn fixture_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/released/golden.safetensors")
}

struct Fixture {
    tensors: HashMap<String, Tensor>,
    meta: serde_json::Value,
}

fn fixture() -> Fixture {
    let bytes = std::fs::read(fixture_path()).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().as_ref().unwrap()["golden"].clone();
    Fixture {
        tensors: candle_core::safetensors::load(fixture_path(), &Device::Cpu).unwrap(),
        meta: serde_json::from_str(&meta).unwrap(),
    }
}

impl Fixture {
    fn get(&self, name: &str) -> Tensor {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("fixture has no {name}"))
            .clone()
    }
    fn rows(&self, name: &str) -> Vec<[f32; 3]> {
        to_rows(&self.get(name).unsqueeze(0).unwrap()).unwrap()
    }
    /// The weights of `model` as a released state dict, read from the Lightning checkpoint the golden run saved
    /// (`<model>-tiny.ckpt`).
    fn state_dict(&self, model: &str) -> StateDict {
        let path = fixtures_dir().join(format!("{model}-tiny.ckpt"));
        StateDict::new(read_lightning_checkpoint(&path).unwrap().0).unwrap()
    }
    fn hparams(&self, model: &str) -> serde_json::Value {
        serde_json::from_str(self.meta[model].as_str().unwrap()).unwrap()
    }
}

/// max |a − b| / max |b| over equal shapes.
fn rel_err(ours: &Tensor, theirs: &Tensor) -> f64 {
    let a = ours.flatten_all().unwrap().to_dtype(DType::F64).unwrap();
    let b = theirs.flatten_all().unwrap().to_dtype(DType::F64).unwrap();
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let d = (a - &b)
        .unwrap()
        .abs()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    d / b
        .abs()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
        .max(1e-30)
}

fn assert_close(stage: &str, ours: &Tensor, theirs: &Tensor) {
    let e = rel_err(ours, theirs);
    println!("{stage}: relative error {e:.2e}");
    assert!(e <= TOL, "{stage}: relative error {e:.3e} > {TOL:e}");
}

/// Names and shapes of the tensors a model asks its VarBuilder for.
fn expected_names(build: impl FnOnce(VarBuilder)) -> HashMap<String, Vec<usize>> {
    let vm = VarMap::new();
    build(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu));
    let d = vm.data().lock().unwrap();
    d.iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect()
}

/// The golden run's GarmentTracking input: two frame pairs.
fn gt_batch(fx: &Fixture) -> Batch {
    Batch {
        batch_size: 2,
        pos1: fx.rows("garmenttracking.in.pos1"),
        rgb1: fx.rows("garmenttracking.in.rgb1"),
        nocs1: fx.rows("garmenttracking.in.nocs1"),
        pos2: fx.rows("garmenttracking.in.pos2"),
        rgb2: fx.rows("garmenttracking.in.rgb2"),
        mesh_nocs: fx.rows("garmenttracking.in.mesh_nocs"),
        ..Default::default()
    }
}

#[test]
fn garmenttracking_matches_the_released_code_stage_by_stage() {
    let fx = fixture();
    let dev = Device::Cpu;
    let mut cfg = released::config_from_hparams(&fx.hparams("garmenttracking")).unwrap();
    let (b, n) = (2, cfg.fusion.num_points);
    cfg.fusion.num_mesh_queries = fx.get("garmenttracking.in.mesh_nocs").dim(0).unwrap() / b;
    let mut sd = fx.state_dict("garmenttracking");
    let (weights, unknown) = released::convert_state_dict(&mut sd).unwrap();
    let expected = expected_names(|vb| {
        GarmentTracking::new(&cfg, vb).unwrap();
    });
    check_against(&fixture_path(), &weights, &expected, unknown).unwrap();
    let vb = VarBuilder::from_tensors(weights, DType::F32, &dev);
    let model = GarmentTracking::new(&cfg, vb.clone()).unwrap();

    let x = gt_batch(&fx);
    // backbone, per frame, in point order
    let backbone = SparseResUNet::new(&cfg.fusion.backbone, vb.pp("predictor.backbone")).unwrap();
    let batch: Vec<u32> = (0..b * n).map(|i| (i / n) as u32).collect();
    for (frame, pos, rgb) in [(1, &x.pos1, &x.rgb1), (2, &x.pos2, &x.rgb2)] {
        let feats = rows(rgb, 1, &dev).unwrap().squeeze(0).unwrap();
        let vox = Voxelization::new(
            pos,
            Some(&batch),
            &feats,
            cfg.fusion.voxel_size,
            [0.0; 3],
            VoxelReduce::Mean,
        )
        .unwrap();
        assert_eq!(
            vox.tensor().len(),
            b * n,
            "one point per voxel, as the released input"
        );
        let out = backbone.forward_t(vox.tensor(), false).unwrap();
        let f = vox.to_points(out.features()).unwrap();
        assert_close(
            &format!("backbone frame {frame}"),
            &f,
            &fx.get(&format!("garmenttracking.out.backbone{frame}")),
        );
    }
    let out = model.forward(&x, false).unwrap();
    let bins = cfg.fusion.nocs_bins;
    assert_close(
        "fused features",
        &out.features,
        &fx.get("garmenttracking.out.features"),
    );
    // released logits (B·N, bins·3), flat index bin·3 + axis
    let shape = (b, n, bins, 3);
    assert_close(
        "logits",
        &out.logits,
        &fx.get("garmenttracking.out.logits").reshape(shape).unwrap(),
    );
    assert_close(
        "refined logits",
        &out.refined_logits,
        &fx.get("garmenttracking.out.refined_logits")
            .reshape(shape)
            .unwrap(),
    );
    assert_close(
        "refined mesh NOCS",
        &out.refined_mesh_nocs,
        &fx.get("garmenttracking.out.refined_mesh_nocs")
            .reshape((b, (), 3))
            .unwrap(),
    );
    let nocs = to_rows(&decode_bins(&out.refined_logits).unwrap()).unwrap();
    assert_eq!(
        nocs,
        fx.rows("garmenttracking.out.refined_nocs"),
        "argmax decoding"
    );
    // stage 3 piece by piece: per-point MLP + scatter-max, UNet3D, then the whole warp field
    let d = cfg.warp.volume_size;
    let point_mlp = SharedMlp::new(
        &[
            cfg.fusion.feature_dim + 6,
            cfg.warp.volume_hidden,
            cfg.warp.unet.in_channels,
        ],
        MlpOrder::BnRelu,
        true,
        vb.pp("warp.point_mlp"),
    )
    .unwrap();
    let offsets: Vec<[f32; 3]> = nocs
        .iter()
        .map(|p| p.map(|v| v - gaptdar::nn::bins::nocs_bin(v, d) as f32 / (d - 1) as f32))
        .collect();
    let per_point = Tensor::cat(
        &[
            out.features.clone(),
            rows(&offsets, b, &dev).unwrap(),
            rows(&x.pos2, b, &dev).unwrap(),
        ],
        2,
    )
    .unwrap();
    let h = point_mlp.forward_t(&per_point, false).unwrap();
    let c = h.dim(2).unwrap();
    let index = grid_index(&nocs, Some(&batch), d).unwrap();
    let volume = scatter_max_volume(&h.reshape((b * n, c)).unwrap(), &index, b, d).unwrap();
    assert_close(
        "scatter-max volume",
        &volume,
        &fx.get("garmenttracking.out.volume"),
    );
    let unet = UNet3D::new(&cfg.warp.unet, vb.pp("warp.unet")).unwrap();
    assert_close(
        "UNet3D",
        &unet.forward(&volume).unwrap(),
        &fx.get("garmenttracking.out.unet"),
    );
    let queries = to_rows(&out.refined_mesh_nocs).unwrap();
    let warp = model
        .warp(&out.features, &nocs, &x.pos2, &queries, false)
        .unwrap();
    assert_close("warp", &warp, &fx.get("garmenttracking.out.warp"));
}

#[test]
fn each_garmenttracking_fix_changes_the_output() {
    // the same weights with one of our fixes back on miss the released outputs by more than the tolerance: the
    // switches are what makes the parity above
    let fx = fixture();
    let mut base = released::config_from_hparams(&fx.hparams("garmenttracking")).unwrap();
    base.fusion.num_mesh_queries = 300;
    let x = gt_batch(&fx);
    let run = |cfg: &gaptdar::models::garmenttracking::Config| {
        let (weights, _) =
            released::convert_state_dict(&mut fx.state_dict("garmenttracking")).unwrap();
        let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
        let model = GarmentTracking::new(cfg, vb).unwrap();
        let out = model.forward(&x, false).unwrap();
        let nocs = to_rows(&decode_bins(&out.refined_logits).unwrap()).unwrap();
        let queries = to_rows(&out.refined_mesh_nocs).unwrap();
        let warp = model
            .warp(&out.features, &nocs, &x.pos2, &queries, false)
            .unwrap();
        let mesh = fx
            .get("garmenttracking.out.refined_mesh_nocs")
            .reshape((2, (), 3))
            .unwrap();
        (
            rel_err(&out.refined_mesh_nocs, &mesh),
            rel_err(&warp, &fx.get("garmenttracking.out.warp")),
        )
    };
    assert!(run(&base).1 <= TOL);
    let mut axes = base.clone();
    axes.warp.released_volume_axes = false;
    let e = run(&axes).1;
    println!("warp with our axes: {e:.2e}");
    assert!(e > 1e-3, "volume axes");
    let mut bn3 = base.clone();
    bn3.fusion.refiner_last_bn = false;
    let e = run(&bn3).0;
    println!("refined mesh NOCS without the refiner's bn3: {e:.2e}");
    assert!(e > 1e-3, "refiner bn3");
}

#[test]
fn garmentnets_matches_the_released_code_stage_by_stage() {
    use gaptdar::models::garmentnets::{self, bin_confidence, GarmentNets};
    let fx = fixture();
    let mut cfg = gn_config(&fx);
    let b = 2;
    let pos = fx.rows("garmentnets.in.pos");
    let rgb = fx.rows("garmentnets.in.rgb");
    cfg.num_points = pos.len() / b;
    let (weights, unknown) =
        garmentnets::released::convert_state_dict(&mut fx.state_dict("garmentnets")).unwrap();
    let expected = expected_names(|vb| {
        GarmentNets::new(&cfg, vb).unwrap();
    });
    check_against(&fixture_path(), &weights, &expected, unknown).unwrap();
    let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
    let model = GarmentNets::new(&cfg, vb.clone()).unwrap();

    let starts = fps_starts(&fx);
    // PointNet++ alone: FP1's per-point output and the global feature (SA3)
    let backbone = PointNet2::new(&cfg.pointnet2, vb.pp("canonical.backbone")).unwrap();
    let (h1, global) = backbone
        .forward_with_starts_t(
            &rows(&rgb, 1, &Device::Cpu).unwrap().squeeze(0).unwrap(),
            &pos,
            &[pos.len() / b; 2],
            Some(&starts),
            false,
        )
        .unwrap();
    assert_close("PointNet++ FP1", &h1, &fx.get("garmentnets.out.fp1"));
    assert_close(
        "PointNet++ global feature",
        &global,
        &fx.get("garmentnets.out.global"),
    );
    let c = model
        .canonical_with_fps_starts(&pos, &rgb, b, Some(&starts), false)
        .unwrap();
    let n = cfg.num_points;
    assert_close(
        "per-point features",
        &c.features,
        &fx.get("garmentnets.out.features")
            .reshape((b, n, ()))
            .unwrap(),
    );
    let bins = cfg.nocs_bins;
    assert_close(
        "logits",
        &c.logits,
        &fx.get("garmentnets.out.logits")
            .reshape((b, n, bins, 3))
            .unwrap(),
    );
    assert_close(
        "grip logits",
        c.grip_logits.as_ref().unwrap(),
        &fx.get("garmentnets.out.global_logits")
            .reshape((b, bins, 3))
            .unwrap(),
    );
    let nocs = to_rows(&decode_bins(&c.logits).unwrap()).unwrap();
    assert_eq!(nocs, fx.rows("garmentnets.out.nocs"), "argmax decoding");
    let confidence = bin_confidence(&c.logits).unwrap();
    assert_close(
        "confidence",
        &confidence,
        &fx.get("garmentnets.out.confidence")
            .reshape((b, n, 3))
            .unwrap(),
    );
    // the per-point MLP and the scatter-max, as the feature volume computes them before its UNet3D
    let d = cfg.volume_size;
    let offsets: Vec<[f32; 3]> = nocs
        .iter()
        .map(|p| p.map(|v| v - gaptdar::nn::bins::nocs_bin(v, d) as f32 / (d - 1) as f32))
        .collect();
    let dev = Device::Cpu;
    let per_point = Tensor::cat(
        &[
            c.features.clone(),
            rows(&offsets, b, &dev).unwrap(),
            rows(&pos, b, &dev).unwrap(),
            confidence.clone(),
        ],
        2,
    )
    .unwrap();
    let point_mlp = SharedMlp::new(
        &[cfg.feature_dim + 9, cfg.volume_hidden, cfg.unet.in_channels],
        MlpOrder::ReluBn,
        false,
        vb.pp("volume.point_mlp"),
    )
    .unwrap();
    let h = point_mlp.forward_t(&per_point, false).unwrap();
    let ch = h.dim(2).unwrap();
    let batch: Vec<u32> = (0..b * n).map(|i| (i / n) as u32).collect();
    let index = grid_index(&nocs, Some(&batch), d).unwrap();
    let scattered = scatter_max_volume(&h.reshape((b * n, ch)).unwrap(), &index, b, d).unwrap();
    assert_close(
        "scatter-max volume",
        &scattered,
        &fx.get("garmentnets.out.volume"),
    );
    let volume = model.feature_volume(&c, &nocs, &confidence, false).unwrap();
    assert_close("UNet3D", &volume, &fx.get("garmentnets.out.unet"));
    let wnf = model
        .winding_number(&volume, &fx.rows("garmentnets.in.volume_queries"), false)
        .unwrap();
    assert_close("winding number", &wnf, &fx.get("garmentnets.out.wnf"));
    let warp = model
        .warp(
            &volume,
            &fx.rows("garmentnets.in.surf_queries"),
            &c.frames,
            false,
        )
        .unwrap();
    assert_close("warp", &warp, &fx.get("garmentnets.out.warp"));
}

#[test]
fn each_pyg_behaviour_changes_garmentnets_output() {
    // without the self loop, or with FPS from row 0 instead of the released code's random starts, the same weights
    // miss the released outputs by more than the tolerance (measured: 5.4e-4 each); the strict radius only
    // matters for a point at exactly r, which the fixture lacks
    use gaptdar::models::garmentnets::{self, GarmentNets};
    let fx = fixture();
    let mut cfg = gn_config(&fx);
    let (pos, rgb) = (fx.rows("garmentnets.in.pos"), fx.rows("garmentnets.in.rgb"));
    cfg.num_points = pos.len() / 2;
    let starts = fps_starts(&fx);
    let want = fx
        .get("garmentnets.out.features")
        .reshape((2, cfg.num_points, ()))
        .unwrap();
    let run = |cfg: &garmentnets::Config, starts: Option<&[usize]>| {
        let (weights, _) =
            garmentnets::released::convert_state_dict(&mut fx.state_dict("garmentnets")).unwrap();
        let model = GarmentNets::new(
            cfg,
            VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let c = model
            .canonical_with_fps_starts(&pos, &rgb, 2, starts, false)
            .unwrap();
        let grip = fx
            .get("garmentnets.out.global_logits")
            .reshape((2, (), 3))
            .unwrap();
        rel_err(&c.features, &want).max(rel_err(c.grip_logits.as_ref().unwrap(), &grip))
    };
    assert!(run(&cfg, Some(&starts)) <= TOL);
    let e = run(&cfg, Some(&[0, 0, 0, 0]));
    println!("FPS from row 0: {e:.2e}");
    assert!(e > TOL, "FPS start");
    let mut no_loop = cfg.clone();
    no_loop.pointnet2.pyg.self_loop = false;
    let e = run(&no_loop, Some(&starts));
    println!("without the self loop: {e:.2e}");
    assert!(e > TOL, "self loop");
}

fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/released")
}

#[test]
fn converter_round_trips_the_lightning_checkpoint() {
    // the .ckpt golden.py saved the way Lightning does (state_dict, optimizer state, hyper-parameters)
    let fx = fixture();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("garmenttracking-official");
    let ckpt = released::convert_checkpoint(
        &fixtures_dir().join("garmenttracking-tiny.ckpt"),
        &out,
        Some(300),
    )
    .unwrap();
    let card = std::fs::read_to_string(ckpt.card_path()).unwrap();
    assert!(
        card.contains("garmenttracking-tiny.ckpt") && card.contains("83d3a08"),
        "{card}"
    );
    assert!(
        card.contains("from the checkpoint's hyper-parameters"),
        "config taken from the file: {card}"
    );
    let model = GarmentTracking::from_pretrained(out.to_str().unwrap(), &Device::Cpu).unwrap();
    assert!(model.config().warp.released_volume_axes && model.config().fusion.refiner_last_bn);
    let x = gt_batch(&fx);
    let o = model.forward(&x, false).unwrap();
    let nocs = to_rows(&decode_bins(&o.refined_logits).unwrap()).unwrap();
    let warp = model
        .warp(
            &o.features,
            &nocs,
            &x.pos2,
            &to_rows(&o.refined_mesh_nocs).unwrap(),
            false,
        )
        .unwrap();
    assert_close(
        "converted checkpoint: warp",
        &warp,
        &fx.get("garmenttracking.out.warp"),
    );
}

/// A state dict of zeros with the full-size (released YAML) names and shapes of `manifest.json`.
fn full_size(model: &str) -> HashMap<String, Tensor> {
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures_dir().join("manifest.json")).unwrap(),
    )
    .unwrap();
    m["state_dicts"][model]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, s)| {
            let shape: Vec<usize> = s
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            let dt = if k.ends_with("num_batches_tracked") {
                DType::I64
            } else {
                DType::F32
            };
            (k.clone(), Tensor::zeros(shape, dt, &Device::Cpu).unwrap())
        })
        .collect()
}

#[test]
fn full_size_released_state_dicts_map_onto_released_configs() {
    use gaptdar::models::garmentnets::{self, GarmentNets};
    let src = fixtures_dir().join("manifest.json");
    let cfg = gaptdar::models::garmenttracking::Config::released();
    let (w, unknown) =
        released::convert_state_dict(&mut StateDict::new(full_size("garmenttracking")).unwrap())
            .unwrap();
    let want = expected_names(|vb| {
        GarmentTracking::new(&cfg, vb).unwrap();
    });
    check_against(&src, &w, &want, unknown).unwrap();
    let cfg = garmentnets::Config::released();
    let (w, unknown) = garmentnets::released::convert_state_dict(
        &mut StateDict::new(full_size("garmentnets")).unwrap(),
    )
    .unwrap();
    let want = expected_names(|vb| {
        GarmentNets::new(&cfg, vb).unwrap();
    });
    check_against(&src, &w, &want, unknown).unwrap();
    // a stage-1 checkpoint alone (PointNet2NOCS, no `pointnet2_nocs.` prefix) maps onto the `canonical.*` tensors
    let (w, unknown) = garmentnets::released::convert_state_dict(
        &mut StateDict::new(full_size("garmentnets_pointnet2")).unwrap(),
    )
    .unwrap();
    assert!(unknown.is_empty(), "{unknown:?}");
    let stage1: Vec<&String> = want
        .keys()
        .filter(|k| k.starts_with("canonical."))
        .collect();
    assert_eq!(w.len(), stage1.len());
    assert!(stage1.iter().all(|k| w[*k].dims() == want[*k].as_slice()));
}

#[test]
fn converter_errors_name_unknown_missing_and_mis_shaped_keys() {
    let src = fixtures_dir().join("manifest.json");
    let mut sd = full_size("garmenttracking");
    sd.insert(
        "extra_head.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    sd.remove("surface_decoder.mlp.layers.2.conv.bias");
    sd.insert(
        "sparse_unet3d_encoder.final.bias".into(),
        Tensor::zeros((1, 32), DType::F32, &Device::Cpu).unwrap(),
    );
    let cfg = gaptdar::models::garmenttracking::Config::released();
    let (w, unknown) = released::convert_state_dict(&mut StateDict::new(sd).unwrap()).unwrap();
    let want = expected_names(|vb| {
        GarmentTracking::new(&cfg, vb).unwrap();
    });
    match check_against(&src, &w, &want, unknown) {
        Err(gaptdar::Error::WeightsMismatch {
            missing,
            unexpected,
            mis_shaped,
            ..
        }) => {
            assert_eq!(missing, vec!["warp.decoder.layers.2.bias".to_string()]);
            assert_eq!(unexpected, vec!["extra_head.weight".to_string()]);
            assert_eq!(
                mis_shaped,
                vec![(
                    "predictor.backbone.final.bias".to_string(),
                    vec![64],
                    vec![32]
                )]
            );
        }
        other => panic!("expected a WeightsMismatch, got {other:?}"),
    }
}

/// The FPS start rows the released run drew (SA1 per cloud, then SA2).
fn fps_starts(fx: &Fixture) -> Vec<usize> {
    let s = fx
        .get("garmentnets.in.fps_starts")
        .to_vec1::<i64>()
        .unwrap();
    s.iter().map(|&s| s as usize).collect()
}

/// The reduced GarmentNets of the golden run: `released()` from its hyper-parameters, with the PointNet++ widths
/// it built (the released `PointNet2NOCS` hard-codes them, so they are not among the hyper-parameters).
fn gn_config(fx: &Fixture) -> gaptdar::models::garmentnets::Config {
    let meta = fx.hparams("garmentnets");
    let mut cfg = gaptdar::models::garmentnets::released::config_from_hparams(
        &meta["pointnet2"],
        &meta["pipeline"],
    )
    .unwrap();
    let w = |released: &str| -> Vec<usize> {
        meta["pointnet2_mlp"][released].as_array().unwrap()[1..]
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect()
    };
    let p = &mut cfg.pointnet2;
    p.sa1.mlp = w("[6, 64, 64, 128]");
    p.sa2.mlp = w("[131, 128, 128, 256]");
    p.global_mlp = w("[259, 256, 512, 1024]");
    p.fp3 = w("[1280, 256, 256]");
    p.fp2 = w("[384, 256, 128]");
    p.fp1 = w("[131, 128, 128, 128]");
    cfg.feature_dim = meta["feature_dim"].as_u64().unwrap() as usize;
    cfg.num_points = fx.get("garmentnets.in.pos").dim(0).unwrap() / 2;
    cfg
}

#[test]
fn garmentnets_checkpoint_converts_and_its_hyper_parameters_parse() {
    use gaptdar::models::garmentnets::{self, GarmentNets};
    let fx = fixture();
    let from = fixtures_dir().join("garmentnets-tiny.ckpt");
    // the file's own hyper-parameters: released widths, which its reduced PointNet++ does not have
    let dir = tempfile::tempdir().unwrap();
    match garmentnets::released::convert_checkpoint(&from, &dir.path().join("a")) {
        Err(gaptdar::Error::WeightsMismatch { mis_shaped, .. }) => {
            assert!(
                mis_shaped
                    .iter()
                    .any(|(k, ..)| k.starts_with("canonical.backbone.sa1.")),
                "{mis_shaped:?}"
            )
        }
        other => panic!("expected mis-shaped PointNet++ tensors, got {other:?}"),
    }
    let (_, hp) = read_lightning_checkpoint(&from).unwrap();
    let hp = hp.expect("plain and DictConfig hyper-parameters parse");
    let parsed = garmentnets::released::config_from_hparams(&hp["pointnet2_params"], &hp).unwrap();
    let want = gn_config(&fx);
    assert_eq!(
        (
            &parsed.unet,
            parsed.volume_size,
            parsed.decoder_hidden,
            parsed.feature_dim
        ),
        (
            &want.unet,
            want.volume_size,
            want.decoder_hidden,
            want.feature_dim
        )
    );
    // with the golden run's widths given, the folder loads and computes the released warp
    let out = dir.path().join("b");
    garmentnets::released::convert_checkpoint_as(&from, &out, Some(want.clone())).unwrap();
    let model = GarmentNets::from_pretrained(out.to_str().unwrap(), &Device::Cpu).unwrap();
    let starts = fps_starts(&fx);
    let (pos, rgb) = (fx.rows("garmentnets.in.pos"), fx.rows("garmentnets.in.rgb"));
    let c = model
        .canonical_with_fps_starts(&pos, &rgb, 2, Some(&starts), false)
        .unwrap();
    let nocs = to_rows(&decode_bins(&c.logits).unwrap()).unwrap();
    let volume = model
        .feature_volume(
            &c,
            &nocs,
            &gaptdar::models::garmentnets::bin_confidence(&c.logits).unwrap(),
            false,
        )
        .unwrap();
    let warp = model
        .warp(
            &volume,
            &fx.rows("garmentnets.in.surf_queries"),
            &c.frames,
            false,
        )
        .unwrap();
    assert_close(
        "converted GarmentNets: warp",
        &warp,
        &fx.get("garmentnets.out.warp"),
    );
}
