//! The metrics against hand-computed values.

// Axis loops index several arrays at once; iterators would hide that.
#![allow(clippy::needless_range_loop)]

use gaptdar::metrics::*;

const AABB: [[f32; 3]; 2] = [[-0.3, -0.05, -0.35], [0.3, 0.05, 0.35]];

#[test]
fn nocs_maps_with_longest_edge_and_centre() {
    // L = 0.7 (z edge), c = 0.
    let p = nocs_to_metric([0.5, 0.5, 0.5], &AABB);
    assert!(p.iter().all(|x| x.abs() < 1e-7));
    let p = nocs_to_metric([1.0, 0.0, 0.5], &AABB);
    assert!((p[0] - 0.35).abs() < 1e-7 && (p[1] + 0.35).abs() < 1e-7 && p[2].abs() < 1e-7);
    // An off-centre box shifts by its centre.
    let b = [[1.0, 2.0, 3.0], [2.0, 2.5, 3.2]];
    let p = nocs_to_metric([0.5, 0.5, 0.5], &b);
    assert!((p[0] - 1.5).abs() < 1e-7 && (p[1] - 2.25).abs() < 1e-7 && (p[2] - 3.1).abs() < 1e-7);
}

#[test]
fn d_nocs_hand_computed() {
    // Errors of 0.1 and 0.2 NOCS units along x → 0.07 m and 0.14 m with L = 0.7; mean 0.105 m.
    let gt = [[0.5, 0.5, 0.5], [0.2, 0.3, 0.4]];
    let pred = [[0.6, 0.5, 0.5], [0.2, 0.5, 0.4]];
    let d = d_nocs(&pred, &gt, &AABB).unwrap();
    assert!((d - 0.105).abs() < 1e-6, "{d}");
    assert!(d_nocs(&pred[..1], &gt, &AABB).is_err());
    assert!(d_nocs(&[], &[], &AABB).is_err());
}

#[test]
fn d_nocs_mirror_takes_the_nearest_mirror_image() {
    let gt = [[0.2, 0.5, 0.5], [0.7, 0.3, 0.9]];
    // The left/right mirror image of the labelling (x ↦ 1 − x): D_nocs (0.6 + 0.4)·0.7 / 2 = 0.35 m, mirrored 0.
    let mirror_x = [[0.8, 0.5, 0.5], [0.3, 0.3, 0.9]];
    assert!((d_nocs(&mirror_x, &gt, &AABB).unwrap() - 0.35).abs() < 1e-6);
    assert!(d_nocs_mirror(&mirror_x, &gt, &AABB).unwrap() < 1e-6);
    // Both mirrors at once, plus a 0.1 error along y on one point: 0.07 m / 2.
    let mirror_xz = [[0.8, 0.6, 0.5], [0.3, 0.3, 0.1]];
    let d = d_nocs_mirror(&mirror_xz, &gt, &AABB).unwrap();
    assert!((d - 0.035).abs() < 1e-6, "{d}");
    // The top/bottom mirror is not a symmetry: y ↦ 1 − y stays an error (0.4·0.7 / 2 on the second point).
    let mirror_y = [[0.2, 0.5, 0.5], [0.7, 0.7, 0.9]];
    let d = d_nocs_mirror(&mirror_y, &gt, &AABB).unwrap();
    assert!((d - 0.14).abs() < 1e-6, "{d}");
    // Never above D_nocs, and the same off-centre (the mirror planes go through the box centre).
    let pred = [[0.25, 0.45, 0.6], [0.4, 0.2, 0.7]];
    assert!(d_nocs_mirror(&pred, &gt, &AABB).unwrap() <= d_nocs(&pred, &gt, &AABB).unwrap());
    let off = [[1.0, 2.0, 3.0], [2.0, 2.5, 3.2]];
    assert!(d_nocs_mirror(&mirror_x, &gt, &off).unwrap() < 1e-6);
    assert!(d_nocs_mirror(&pred[..1], &gt, &AABB).is_err());
}

#[test]
fn d_corr_hand_computed() {
    let gt = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]];
    let pred = [[0.03, 0.04, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.12]];
    // (0.05 + 0 + 0.12) / 3
    assert!((d_corr(&pred, &gt).unwrap() - 0.17 / 3.0).abs() < 1e-7);
}

#[test]
fn chamfer_hand_computed() {
    // pred: two points; gt: three points on a line.
    let pred = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
    let gt = [[0.0, 0.1, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
    // pred→gt: 0.1, 0 → mean 0.05. gt→pred: 0.1, 0, 2 → mean 0.7. CD = ½(0.05 + 0.7) = 0.375.
    let d = d_chamfer(&pred, &gt).unwrap();
    assert!((d - 0.375).abs() < 1e-7, "{d}");
    assert_eq!(d, d_chamfer(&gt, &pred).unwrap());
    assert_eq!(d_chamfer(&gt, &gt).unwrap(), 0.0);
    assert!(d_chamfer(&[[f32::NAN, 0.0, 0.0]], &gt).unwrap().is_nan());
}

#[test]
fn chamfer_matches_brute_force() {
    let mut s = 12345u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let a: Vec<[f32; 3]> = (0..500).map(|_| [next(), next(), next()]).collect();
    let b: Vec<[f32; 3]> = (0..300).map(|_| [next(), next(), next() * 0.5]).collect();
    let brute = |x: &[[f32; 3]], y: &[[f32; 3]]| {
        x.iter()
            .map(|p| {
                y.iter()
                    .map(|q| gaptdar::geom::knn::dist(*p, *q))
                    .fold(f64::MAX, f64::min)
            })
            .sum::<f64>()
            / x.len() as f64
    };
    let want = 0.5 * (brute(&a, &b) + brute(&b, &a));
    assert!((d_chamfer(&a, &b).unwrap() - want).abs() < 1e-12);
}

#[test]
fn accuracy_is_inclusive_and_counts_nan_as_failure() {
    let d = [0.03, 0.05, 0.0800001, f64::NAN];
    assert_eq!(accuracy(&d, 0.03), 0.25); // ≤ boundary
    assert_eq!(accuracy(&d, 0.05), 0.5);
    assert_eq!(accuracy(&d, 0.08), 0.5);
    assert_eq!(accuracy(&d, 0.15), 0.75); // the NaN frame stays in the denominator
}

#[test]
fn report_summarises_like_pandas() {
    let rec = |key: &str, n: f64, c: f64, r: f64| FrameRecord {
        key: key.into(),
        d_nocs: n,
        d_nocs_mirror: n / 2.0,
        d_chamf: c,
        d_corr: r,
        surface_chamf: None,
        plane_angle_deg: None,
        queries_outside: None,
    };
    let report = Report::new(vec![
        rec("a", 0.01, 0.02, 0.03),
        rec("b", 0.03, 0.04, 0.12),
        rec("c", f64::NAN, f64::NAN, f64::NAN),
    ]);
    let s = &report.summary;
    assert_eq!(s.frames, 3);
    assert_eq!(s.nan_frames, 1);
    // Means skip NaN: (0.01 + 0.03) / 2 m = 2 cm.
    assert!((s.d_nocs_cm - 2.0).abs() < 1e-9);
    assert!((s.d_nocs_mirror_cm - 1.0).abs() < 1e-9);
    assert!((s.d_chamf_cm - 3.0).abs() < 1e-9);
    assert!((s.d_corr_cm - 7.5).abs() < 1e-9);
    // Accuracies keep the NaN frame in the denominator.
    assert_eq!(s.accuracy["A@3cm"], 1.0 / 3.0);
    assert_eq!(s.accuracy["A@10cm"], 1.0 / 3.0);
    assert_eq!(s.accuracy["A@15cm"], 2.0 / 3.0);
    assert_eq!(s.accuracy.len(), 5);
    let json = report.to_json().unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["records"][2]["d_corr"], serde_json::Value::Null);
    assert_eq!(v["summary"]["accuracy"]["A@8cm"], 1.0 / 3.0);
    // no plane angles recorded: no plane field
    assert!(s.plane_angle_deg.is_none() && v["summary"].get("plane_angle_deg").is_none());
    let with_planes = Report::new(vec![
        FrameRecord {
            plane_angle_deg: Some(10.0),
            ..rec("a", 0.01, 0.02, 0.03)
        },
        FrameRecord {
            plane_angle_deg: Some(f64::NAN),
            ..rec("b", 0.01, 0.02, 0.03)
        },
        FrameRecord {
            plane_angle_deg: Some(30.0),
            ..rec("c", 0.01, 0.02, 0.03)
        },
    ]);
    assert_eq!(with_planes.summary.plane_angle_deg, Some(20.0));
}

#[test]
fn plane_angles_are_sign_free() {
    use gaptdar::metrics::plane_angle_deg;
    assert!(plane_angle_deg([0.0, 1.0, 0.0], [0.0, 1.0, 0.0]).abs() < 1e-9);
    // a plane has no sign: n and −n are the same plane
    assert!(plane_angle_deg([0.0, 1.0, 0.0], [0.0, -1.0, 0.0]).abs() < 1e-9);
    assert!((plane_angle_deg([0.0, 1.0, 0.0], [1.0, 0.0, 0.0]) - 90.0).abs() < 1e-9);
    // lengths do not matter; 45° either way
    assert!((plane_angle_deg([0.0, 2.0, 0.0], [1.0, -1.0, 0.0]) - 45.0).abs() < 1e-6);
    assert!(plane_angle_deg([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]).is_nan());
}

#[test]
fn frame_record_combines() {
    let nocs = [[0.5, 0.5, 0.5]];
    let pts = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]];
    let gt_pts = [[0.0, 0.0, 0.02], [0.1, 0.0, 0.0]];
    let r = FrameRecord::compute("k", &nocs, &nocs, &pts, &gt_pts, &AABB).unwrap();
    assert_eq!(r.d_nocs, 0.0);
    assert_eq!(r.d_nocs_mirror, 0.0);
    assert!((r.d_corr - 0.01).abs() < 1e-7);
    assert!((r.d_chamf - 0.01).abs() < 1e-7);
}

#[test]
fn standard_error_hand_computed() {
    // 2, 4, 9: mean 5, squared deviations 9 + 1 + 16 = 26, sample variance 13, s.e. √(13 / 3).
    let se = standard_error(&[2.0, 4.0, 9.0]).unwrap();
    assert!((se - (13.0f64 / 3.0).sqrt()).abs() < 1e-12, "{se}");
    // Equal values: no spread; one value: no estimate.
    assert_eq!(standard_error(&[7.5; 4]), Some(0.0));
    assert_eq!(standard_error(&[7.5]), None);
    assert_eq!(standard_error(&[]), None);
    assert!(standard_error(&[1.0, f64::NAN]).unwrap().is_nan());
}
