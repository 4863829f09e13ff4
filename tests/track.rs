//! The tracking loop's protocol: which frames, what the tracker sees, what is carried, how it is scored.

use gaptdar::contracts::{Observation, PoseTracker, Prediction};
use gaptdar::data::sample::sample_frame;
use gaptdar::data::{Dataset, Writer};
use gaptdar::models::NearestNeighborTracker;
use gaptdar::track::*;
use gaptdar::Error;
use std::path::PathBuf;

fn fixture() -> Dataset {
    Dataset::open(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt"),
    )
    .unwrap()
}

fn opts() -> TrackOptions {
    TrackOptions {
        num_points: 500,
        num_mesh_queries: 300,
        ..TrackOptions::default()
    }
}

/// Records what it was shown; predicts a fixed shift of the inputs and "refines" the queries by a fixed shift.
/// (previous NOCS, mesh NOCS, points, refine flag) of one step.
type Seen = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[f32; 3]>, bool);

#[derive(Default)]
struct Recorder {
    seen: Vec<Seen>,
    outputs: Vec<Prediction>,
}

impl PoseTracker for Recorder {
    fn name(&self) -> &str {
        "recorder"
    }
    fn step(&mut self, obs: &Observation) -> gaptdar::Result<Prediction> {
        self.seen.push((
            obs.prev_nocs.to_vec(),
            obs.mesh_nocs.to_vec(),
            obs.points.to_vec(),
            obs.refine_mesh,
        ));
        let p = Prediction {
            nocs: obs.points.iter().map(|p| [p[0] + 0.5, 0.5, 0.5]).collect(),
            mesh_points: obs.mesh_nocs.iter().map(|q| [q[0], q[1], 0.0]).collect(),
            refined_mesh_nocs: Some(
                obs.mesh_nocs
                    .iter()
                    .map(|q| [q[0] + 0.01, q[1], q[2]])
                    .collect(),
            ),
            // Even steps (0, 2, …) ask for other NOCS to be carried than they report.
            carried_nocs: (self.seen.len() % 2 == 1)
                .then(|| obs.points.iter().map(|p| [0.25, p[1], 0.75]).collect()),
            plane_view: None,
            surface: None,
        };
        self.outputs.push(p.clone());
        Ok(p)
    }
}

#[test]
fn visits_grip_interval_frames_and_carries_predictions() {
    let ds = fixture();
    let mut rec = Recorder::default();
    let o = TrackOptions {
        max_refine_mesh_step: 1,
        ..opts()
    };
    let run = track_video(&ds, &ds.videos()[0], &mut rec, &o).unwrap();
    // Video 000000: frame 0 is outside the interval; frames 5, 10, 15 are tracked → 2 steps.
    let keys: Vec<&str> = run.records.iter().map(|r| r.key.as_str()).collect();
    assert_eq!(
        keys,
        ["00001_Tshirt_000000_000010", "00001_Tshirt_000000_000015"]
    );
    assert_eq!(run.first.key, "00001_Tshirt_000000_000005");
    // Step 0 sees the first frame's GT NOCS (noise level 0); step 1 sees what step 0 asked to carry, where it
    // asked (`carried_nocs`), else what it reported; the reported NOCS are what is scored.
    assert_eq!(rec.seen[0].0, run.first.gt_nocs);
    let carried = rec.outputs[0].carried_nocs.as_ref().unwrap();
    assert_eq!(&rec.seen[1].0, carried);
    assert_ne!(carried, &rec.outputs[0].nocs);
    assert_eq!(run.frames[0].prediction.nocs, rec.outputs[0].nocs);
    // Refinement is carried for max_refine_mesh_step = 1 step only.
    assert!(rec.seen[0].3 && !rec.seen[1].3);
    assert_eq!(
        &rec.seen[1].1,
        rec.outputs[0].refined_mesh_nocs.as_ref().unwrap()
    );
    assert_eq!(
        run.frames[1].mesh_nocs,
        *rec.outputs[1].refined_mesh_nocs.as_ref().unwrap()
    );
    // The inputs are the frames' sampled garment points.
    assert_eq!(rec.seen[0].2.len(), 500);
    assert_eq!(rec.seen[0].2, run.frames[0].input.points);
    // Same seed, same run.
    let mut rec2 = Recorder::default();
    let run2 = track_video(&ds, &ds.videos()[0], &mut rec2, &o).unwrap();
    assert_eq!(run.records, run2.records);
    // Streaming: every frame is shown to the callback with its record, in order; only the kept ones stay.
    let mut shown = Vec::new();
    let mut rec3 = Recorder::default();
    let run3 = track_video_each(&ds, &ds.videos()[0], &mut rec3, &o, |frame, record| {
        shown.push((frame.clone(), record.clone()));
        record.key.ends_with("15")
    })
    .unwrap();
    assert_eq!(run3.records, run.records);
    assert_eq!(shown.len(), 2);
    // Frames compare but for the step's wall time.
    let same = |a: &TrackedFrame, b: &TrackedFrame| {
        a.input == b.input
            && a.prediction == b.prediction
            && a.mesh_nocs == b.mesh_nocs
            && a.gt_mesh_points == b.gt_mesh_points
    };
    for (k, (frame, record)) in shown.iter().enumerate() {
        assert!(same(frame, &run.frames[k]), "frame {k} differs");
        assert!(record == &run.records[k], "record {k} differs");
    }
    assert_eq!(run3.frames.len(), 1);
    assert!(same(&run3.frames[0], &run.frames[1]));
}

#[test]
fn nn_baseline_scores_under_both_gt_protocols() {
    // The NN baseline on frames 0→... of video 000001 (two frames, both gripped): metrics are finite and the two
    // GT protocols measure the same predictions within the sampling density.
    let ds = fixture();
    let mut t = NearestNeighborTracker;
    let near = track_video(&ds, &ds.videos()[1], &mut t, &opts()).unwrap();
    let exact = track_video(
        &ds,
        &ds.videos()[1],
        &mut t,
        &TrackOptions {
            gt: GtCorrespondence::Exact,
            ..opts()
        },
    )
    .unwrap();
    assert_eq!(near.records.len(), 1);
    let (n, e) = (&near.records[0], &exact.records[0]);
    assert!(n.d_corr.is_finite() && e.d_corr.is_finite() && n.d_nocs.is_finite());
    assert_eq!(n.d_nocs, e.d_nocs);
    assert!(
        (n.d_corr - e.d_corr).abs() < 0.02,
        "{} vs {}",
        n.d_corr,
        e.d_corr
    );
    // The baseline is a real tracker: its NOCS error on this slow sheet is small (< 3 cm).
    assert!(n.d_nocs < 0.03, "{}", n.d_nocs);
    assert!(near.fps() > 0.0);
}

#[test]
fn noise_and_frame_keep_are_options() {
    let ds = fixture();
    let mut rec = Recorder::default();
    let run = track_video(
        &ds,
        &ds.videos()[0],
        &mut rec,
        &TrackOptions {
            noise_level: 2,
            ..opts()
        },
    )
    .unwrap();
    assert_ne!(
        rec.seen[0].0, run.first.gt_nocs,
        "level 2 noise changes the first-frame NOCS"
    );
    // Keeping half of 3 frames keeps 2 (first and last): one step, scored on the last frame.
    let mut rec = Recorder::default();
    let run = track_video(
        &ds,
        &ds.videos()[0],
        &mut rec,
        &TrackOptions {
            frame_keep: 0.5,
            ..opts()
        },
    )
    .unwrap();
    assert_eq!(run.records.len(), 1);
    assert_eq!(run.records[0].key, "00001_Tshirt_000000_000015");
    assert!(track_video(
        &ds,
        &ds.videos()[0],
        &mut rec,
        &TrackOptions {
            noise_level: 7,
            ..opts()
        }
    )
    .is_err());
}

struct Broken;
impl PoseTracker for Broken {
    fn name(&self) -> &str {
        "broken"
    }
    fn step(&mut self, obs: &Observation) -> gaptdar::Result<Prediction> {
        Ok(Prediction {
            nocs: vec![[0.5; 3]; obs.points.len() - 1],
            ..Default::default()
        })
    }
}

#[test]
fn bad_predictions_and_bad_frames_are_typed_errors() {
    let ds = fixture();
    let e = track_video(&ds, &ds.videos()[0], &mut Broken, &opts()).unwrap_err();
    assert!(
        matches!(e, Error::InvalidInput(ref m) if m.contains("broken")),
        "{e}"
    );
    // A frame whose points are NaN, and one with no garment points.
    for damage in ["nan", "empty"] {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("Tshirt");
        let mut w = Writer::create(&root, ds.canonical_aabb()).unwrap();
        for i in 0..ds.len() {
            let mut f = ds.read_frame(i).unwrap();
            if i == 2 {
                match damage {
                    "nan" => f.points[7] = [f32::NAN, 0.0, 0.0],
                    _ => f.cls.iter_mut().for_each(|c| *c = 1),
                }
            }
            w.write_frame(&f).unwrap();
        }
        w.finish().unwrap();
        let bad = Dataset::open(&root).unwrap();
        let e =
            track_video(&bad, &bad.videos()[0], &mut NearestNeighborTracker, &opts()).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(e, Error::InvalidInput(_)) && msg.contains("00001_Tshirt_000000_000010"),
            "{msg}"
        );
        assert!(
            msg.contains(if damage == "nan" {
                "not finite"
            } else {
                "no garment points"
            }),
            "{msg}"
        );
    }
}

#[test]
fn observation_validation() {
    let p = [[0.0f32; 3]; 4];
    let rgb = [[0.0f32; 3]; 4];
    let ok = Observation {
        step: 0,
        points: &p,
        rgb: &rgb,
        prev_points: &p,
        prev_rgb: &rgb,
        prev_nocs: &p,
        mesh_nocs: &p,
        refine_mesh: false,
    };
    ok.validate().unwrap();
    assert!(Observation {
        points: &[],
        rgb: &[],
        ..ok
    }
    .validate()
    .is_err());
    assert!(Observation {
        prev_nocs: &p[..3],
        ..ok
    }
    .validate()
    .is_err());
    let nan = [[f32::NAN; 3]; 4];
    assert!(Observation {
        mesh_nocs: &nan,
        ..ok
    }
    .validate()
    .is_err());
}

#[test]
fn frame_sampling_pipeline() {
    let ds = fixture();
    let f = ds.read_frame(1).unwrap();
    let s = sample_frame(&f, 8000, 0.0025, 700, 3).unwrap();
    assert_eq!(s.points.len(), 700);
    // Only garment points, with their own GT NOCS and colours.
    for (p, n) in s.points.iter().zip(&s.gt_nocs) {
        let i = f.points.iter().position(|q| q == p).unwrap();
        assert_eq!(f.cls[i], 0);
        assert_eq!(&f.nocs[i], n);
    }
    assert!(s.rgb.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
    assert_eq!(s, sample_frame(&f, 8000, 0.0025, 700, 3).unwrap());
    // A coarse voxel leaves few cells: their points repeat to fill the count.
    let coarse = sample_frame(&f, 8000, 0.1, 100, 3).unwrap();
    let distinct: std::collections::HashSet<_> =
        coarse.points.iter().map(|p| p.map(f32::to_bits)).collect();
    assert!(distinct.len() < 100 && coarse.points.len() == 100);
}

#[test]
fn propagation_matches_brute_force_and_checks_lengths() {
    // Deterministic pseudo-random clouds (an LCG), so the test needs no RNG crate.
    let mut s = 12345u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let src: Vec<[f32; 3]> = (0..300).map(|_| [next(), next(), next()]).collect();
    let vals: Vec<[f32; 3]> = (0..300).map(|i| [i as f32, 0.0, 1.0]).collect();
    let queries: Vec<[f32; 3]> = (0..200).map(|_| [next(), next(), next()]).collect();
    let got = gaptdar::geom::knn::propagate(&src, &vals, &queries).unwrap();
    for (q, g) in queries.iter().zip(&got) {
        let d = |p: &[f32; 3]| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>();
        let best = (0..src.len())
            .min_by(|&a, &b| d(&src[a]).total_cmp(&d(&src[b])))
            .unwrap();
        assert_eq!(g[0] as usize, best);
    }
    assert!(gaptdar::geom::knn::propagate(&src, &vals[1..], &queries).is_err());
    assert!(gaptdar::geom::knn::propagate(&[], &[], &queries).is_err());
}

struct BadCarry;
impl PoseTracker for BadCarry {
    fn name(&self) -> &str {
        "bad-carry"
    }
    fn step(&mut self, obs: &Observation) -> gaptdar::Result<Prediction> {
        Ok(Prediction {
            nocs: vec![[0.5; 3]; obs.points.len()],
            mesh_points: vec![[0.0; 3]; obs.mesh_nocs.len()],
            carried_nocs: Some(vec![[0.5; 3]; 3]),
            ..Default::default()
        })
    }
}

#[test]
fn carried_nocs_of_the_wrong_length_are_a_typed_error() {
    let ds = fixture();
    let e = track_video(&ds, &ds.videos()[0], &mut BadCarry, &opts()).unwrap_err();
    assert!(
        matches!(e, Error::InvalidInput(ref m) if m.contains("bad-carry") && m.contains("carried")),
        "{e}"
    );
}

#[test]
fn videos_tracked_on_threads_are_the_videos_tracked_one_by_one() {
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};
    use gaptdar::models::garmenttracking::{Config, GarmentTracking};
    let ds = fixture();
    let videos: Vec<&gaptdar::data::Video> = ds.videos().iter().collect();
    assert!(
        videos.len() >= 2,
        "the fixture has {} video(s)",
        videos.len()
    );
    let mut cfg = Config::tiny();
    cfg.fusion.num_points = 300;
    cfg.fusion.num_mesh_queries = 200;
    let opts = TrackOptions {
        num_points: 300,
        num_mesh_queries: 200,
        voxel_size: cfg.fusion.voxel_size,
        grip_intervals_only: false,
        ..TrackOptions::default()
    };
    // One set of seeded weights; every thread's tracker reads the same variables (inference only).
    let vm = VarMap::new();
    let _ = GarmentTracking::new(
        &cfg,
        gaptdar::nn::init::seeded_var_builder(&vm, 3, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let make = || -> gaptdar::Result<Box<dyn PoseTracker>> {
        Ok(Box::new(GarmentTracking::new(
            &cfg,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )?))
    };
    let finished = std::sync::atomic::AtomicUsize::new(0);
    let count = |_| {
        finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let digits = |runs: Vec<gaptdar::Result<TrackRun>>| -> Vec<Vec<(String, u64, u64, u64)>> {
        runs.into_iter()
            .map(|r| {
                r.unwrap()
                    .records
                    .iter()
                    .map(|f| {
                        (
                            f.key.clone(),
                            f.d_nocs.to_bits(),
                            f.d_corr.to_bits(),
                            f.d_chamf.to_bits(),
                        )
                    })
                    .collect()
            })
            .collect()
    };
    let one = digits(track_videos(&ds, &videos, make, &opts, 1, count).unwrap());
    let three = digits(track_videos(&ds, &videos, make, &opts, 3, count).unwrap());
    assert_eq!(finished.into_inner(), 2 * videos.len());
    assert_eq!(one.len(), videos.len());
    assert!(one.iter().all(|v| !v.is_empty()));
    assert_eq!(one, three, "threads changed a video's records");
    // Each video is what track_video gives it alone (at one rayon thread).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let last = pool.install(|| {
        let mut t = make().unwrap();
        track_video(&ds, videos[videos.len() - 1], t.as_mut(), &opts)
    });
    assert_eq!(digits(vec![last]), one[videos.len() - 1..].to_vec());
    // A tracker that cannot be built fails the whole call.
    let broken =
        || -> gaptdar::Result<Box<dyn PoseTracker>> { Err(Error::Config("no tracker".into())) };
    assert!(track_videos(&ds, &videos, broken, &opts, 2, |_| {}).is_err());
}
