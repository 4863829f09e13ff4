//! The released GarmentNets' grip-point loss (`Config::grip_head`): the trainer's grip targets, the CE term
//! against a hand computation, nothing changed without the head, and the term's gradient reaching the backbone.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::contracts::{GripTarget, PairBatch, Trainable};
use gaptdar::data::Dataset;
use gaptdar::models::garmentnets::{grip_cross_entropy, Config, GarmentNets, Stage};
use gaptdar::nn::bins::bin_cross_entropy;
use gaptdar::train::{pair_batch_between, Augment};
use std::path::PathBuf;

fn fixture() -> Dataset {
    Dataset::open(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt"),
    )
    .unwrap()
}

/// `Config::tiny()` at fixture size (no dropout: the train-mode loss is deterministic), grip head as asked.
fn config(grip_head: bool) -> Config {
    let mut c = Config::tiny();
    c.num_points = 256;
    c.num_mesh_queries = 256;
    c.training.volume_queries.count = 256;
    c.grip_head = grip_head;
    c
}

fn model(cfg: &Config) -> (GarmentNets, VarMap) {
    let vm = VarMap::new();
    let m = GarmentNets::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    (m, vm)
}

#[test]
fn only_the_grip_head_asks_for_grip_targets_and_old_settings_load() {
    assert_eq!(Config::paper().pair_sizes().grip, None);
    assert_eq!(Config::tiny().pair_sizes().grip, None);
    assert_eq!(
        Config::released().pair_sizes().grip,
        Some(GripTarget::FirstVertex)
    );
    assert_eq!(Config::released().training.grip_loss_weight, 1.0);
    // Stage 2 trains with stage 1 frozen: no grip targets.
    let (mut m, _) = model(&config(true));
    assert_eq!(m.pair_sizes().grip, Some(GripTarget::FirstVertex));
    m.set_stage(Stage::Volume);
    assert_eq!(m.pair_sizes().grip, None);
    // A training.json written before the grip loss existed loads with the released weight and target.
    let old = r#"{"volume_queries":{"count":2000,"near_surface_fraction":0.5,"near_surface_sigma":0.02,"resolution":64},"loss_weights":[1.0,1.0,10.0]}"#;
    let t: gaptdar::models::garmentnets::TrainingSettings = serde_json::from_str(old).unwrap();
    assert_eq!(t, Config::tiny().training);
    assert_eq!(t.grip_loss_weight, 1.0);
    assert_eq!(t.grip_target, GripTarget::FirstVertex);
    // The bundled checkpoint (config.json in the flat layout, no training.json) is still the tiny preset.
    let shirt: Config = gaptdar::hub::resolve("garmentnets-shirt")
        .unwrap()
        .config()
        .unwrap();
    assert_eq!(shirt, Config::tiny());
}

#[test]
fn grip_targets_match_a_naive_reading_of_the_frames() {
    let ds = fixture();
    let mut sizes = config(true).pair_sizes();
    sizes.volume = None;
    // (k, k2) pairs; frame k2's grips in the fixture: 1 left [12]; 2 left [12] + right [287]; 3 none;
    // 5 right [40, 41] (expected.json).
    let frame = |i: usize| ds.read_frame(i).unwrap();
    for (k, k2) in [(0, 1), (1, 2), (2, 3), (4, 5)] {
        let f = frame(k2);
        let nocs = &f.mesh.nocs_verts;
        let get = |rule| {
            let mut s = sizes;
            s.grip = Some(rule);
            pair_batch_between(&ds, k, k2, s, 3, Augment::RELEASED)
                .unwrap()
                .gt_grip_nocs
        };
        // The released code's rule on VR-Folding: vertex 0, gripped or not.
        assert_eq!(get(GripTarget::FirstVertex), vec![Some(nocs[0])], "{k2}");
        // The held point: the left hand first, the mean of the hand's vertices, nothing when no hand grips.
        let held = match k2 {
            1 | 2 => Some(nocs[12]),
            3 => None,
            5 => Some([0, 1, 2].map(|a| ((nocs[40][a] as f64 + nocs[41][a] as f64) / 2.0) as f32)),
            _ => unreachable!(),
        };
        assert_eq!(get(GripTarget::Held), vec![held], "{k2}");
    }
    // Without the request (GarmentTracking, GaPT-DAR, GarmentNets without the head) the batch has none.
    sizes.grip = None;
    let b = pair_batch_between(&ds, 0, 1, sizes, 3, Augment::RELEASED).unwrap();
    assert!(b.gt_grip_nocs.is_empty());
    // Batches concatenate their targets.
    let mut both = PairBatch::default();
    for (k, k2) in [(0, 1), (2, 3)] {
        let mut s = sizes;
        s.grip = Some(GripTarget::Held);
        both.extend(pair_batch_between(&ds, k, k2, s, 3, Augment::NONE).unwrap());
    }
    assert_eq!(
        both.gt_grip_nocs,
        vec![Some(frame(1).mesh.nocs_verts[12]), None]
    );
}

#[test]
fn grip_ce_matches_a_hand_computed_cross_entropy() {
    let (b, bins) = (3usize, 4usize);
    // logits[f][bin][axis]: distinct values.
    let v: Vec<f32> = (0..b * bins * 3)
        .map(|i| ((i * 7) % 11) as f32 * 0.3 - 1.0)
        .collect();
    let logits = Tensor::from_vec(v.clone(), (b, bins, 3), &Device::Cpu).unwrap();
    // Released binning: trunc(p·(bins − 1)) clamped, so 0.34 → bin 1, 0.99 → 2, 1.0 → 3, −0.2 → 0.
    let targets = [Some([0.34, 0.99, 1.0]), None, Some([-0.2, 0.5, 0.67])];
    let bins_of = [[1usize, 2, 3], [0, 0, 0], [0, 1, 2]];
    let mut want = 0f64;
    for f in [0usize, 2] {
        for a in 0..3 {
            let l = |j: usize| v[(f * bins + j) * 3 + a] as f64;
            let lse = (0..bins).map(|j| l(j).exp()).sum::<f64>().ln();
            want += lse - l(bins_of[f][a]);
        }
    }
    want /= 6.0; // two frames with a target × three axes
    let got = grip_cross_entropy(&logits, &targets)
        .unwrap()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    // No frame with a target: no term; a target count other than the batch's: an error.
    assert!(grip_cross_entropy(&logits, &[None, None, None])
        .unwrap()
        .is_none());
    assert!(grip_cross_entropy(&logits, &targets[..2]).is_err());
}

#[test]
fn grip_head_off_leaves_the_loss_as_it_was_and_on_adds_the_weighted_term() {
    let ds = fixture();
    let mut sizes = config(true).pair_sizes();
    sizes.volume = None;
    // The same batch, with grip targets, for both models.
    let batch = pair_batch_between(&ds, 1, 2, sizes, 5, Augment::RELEASED).unwrap();
    assert_eq!(batch.gt_grip_nocs.len(), 1);

    let (off, _) = model(&config(false));
    let (total, terms) = off.loss(&batch).unwrap();
    let c = off.canonical(&batch.pos2, &batch.rgb2, 1, true).unwrap();
    assert!(c.grip_logits.is_none());
    let ce = bin_cross_entropy(&c.logits, &batch.gt_nocs2).unwrap();
    let w = config(false).training.loss_weights[0];
    let want = (ce * w).unwrap().to_scalar::<f32>().unwrap();
    // Bit for bit: the NOCS CE times its weight, one term, as before the grip loss.
    assert_eq!(total.to_scalar::<f32>().unwrap().to_bits(), want.to_bits());
    assert_eq!(terms.len(), 1);
    assert_eq!(terms[0].0, "ce");
    assert_eq!(terms[0].1.to_bits(), want.to_bits());

    let mut cfg = config(true);
    cfg.training.grip_loss_weight = 0.25;
    let (on, _) = model(&cfg);
    let (total, terms) = on.loss(&batch).unwrap();
    let c = on.canonical(&batch.pos2, &batch.rgb2, 1, true).unwrap();
    let ce = bin_cross_entropy(&c.logits, &batch.gt_nocs2)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let grip = grip_cross_entropy(c.grip_logits.as_ref().unwrap(), &batch.gt_grip_nocs)
        .unwrap()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let names: Vec<&str> = terms.iter().map(|t| t.0).collect();
    assert_eq!(names, ["ce", "grip"]);
    assert_eq!(terms[0].1, ce);
    assert_eq!(terms[1].1, grip);
    let total = total.to_scalar::<f32>().unwrap();
    assert!((total - (ce + 0.25 * grip)).abs() < 1e-5, "{total}");
    // The head needs its targets: a batch built without them is refused.
    let mut bare = batch.clone();
    bare.gt_grip_nocs.clear();
    assert!(on.loss(&bare).is_err());
}

fn var(vm: &VarMap, prefix: &str) -> (String, Var) {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data
        .keys()
        .filter(|k| k.starts_with(prefix) && k.ends_with("weight"))
        .collect();
    names.sort();
    let name = names
        .first()
        .unwrap_or_else(|| panic!("no {prefix}*weight"));
    ((*name).clone(), data[*name].clone())
}

#[test]
fn the_grip_term_trains_the_backbone() {
    let ds = fixture();
    let mut sizes = config(true).pair_sizes();
    sizes.volume = None;
    let batch = pair_batch_between(&ds, 1, 2, sizes, 5, Augment::RELEASED).unwrap();
    // The NOCS CE weighted 0, so any backbone gradient comes from the grip term.
    let grad_norm = |grip_weight: f64, prefix: &str| {
        let mut cfg = config(true);
        cfg.training.loss_weights[0] = 0.0;
        cfg.training.grip_loss_weight = grip_weight;
        let (m, vm) = model(&cfg);
        let (name, v) = var(&vm, prefix);
        let grads = m.loss(&batch).unwrap().0.backward().unwrap();
        let n = grads.get(v.as_tensor()).map_or(0.0, |g| {
            g.sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        });
        (name, n)
    };
    for prefix in ["canonical.backbone.sa1", "canonical.grip_head"] {
        let (name, without) = grad_norm(0.0, prefix);
        let (_, with) = grad_norm(1.0, prefix);
        eprintln!("{name}: |grad|² {without} without the grip term, {with} with it");
        assert_eq!(without, 0.0, "{name}");
        assert!(with > 0.0 && with.is_finite(), "{name}: {with}");
    }
}

#[test]
fn the_trainer_builds_the_grip_targets_and_the_grip_term_falls() {
    use gaptdar::train::{train, TrainOptions};
    let cfg = config(true);
    let (m, vm) = model(&cfg);
    let opts = TrainOptions {
        steps: 30,
        batch_size: 2,
        lr: 3e-3,
        warmup_steps: 3,
        val_every: 10,
        val_pairs: 2,
        augment: Augment::NONE,
        ..TrainOptions::default()
    };
    let mut grip = Vec::new();
    train(&m, &vm, &[fixture()], &opts, |p| {
        let names: Vec<&str> = p.terms.iter().map(|t| t.0).collect();
        assert_eq!(names, ["ce", "grip"]);
        grip.push(p.terms[1].1);
    })
    .unwrap();
    assert_eq!(grip.len(), 30);
    // Vertex 0's NOCS is one point per instance: the head learns it quickly.
    let (early, late) = (
        grip[..3].iter().sum::<f32>(),
        grip[27..].iter().sum::<f32>(),
    );
    eprintln!("grip CE {early} -> {late} (sums of 3 steps)");
    assert!(late < early * 0.5, "{early} -> {late}");
}
