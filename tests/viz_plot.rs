//! The pictures a person reads (labelled frames: titles, key, errors, legend, scale bar, the video's fixed view)
//! and the plots (per-frame errors, Table-1 bars, robustness curves): drawn text lands where it should, the
//! pictures change with what they show, sizes are as documented, bad input is a typed error, output is
//! deterministic.

use gaptdar::contracts::{PlaneView, Prediction, Surface};
use gaptdar::data::sample::SampledFrame;
use gaptdar::metrics::FrameRecord;
use gaptdar::plot::{self, BarChart, LineChart, Series};
use gaptdar::track::TrackedFrame;
use gaptdar::viz::{self, FrameCaption, VideoView, HEADER_H, LEGEND_H, PANEL_H, PANEL_W, TITLE_H};
use image::RgbImage;

/// A 40 × 30 cm sheet of points 1 m above the floor, NOCS = its normalised grid coordinates.
fn sheet(offset: f32) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut p = Vec::new();
    let mut n = Vec::new();
    for i in 0..40 {
        for j in 0..30 {
            p.push([i as f32 * 0.01 + offset, 1.0, j as f32 * 0.01]);
            n.push([i as f32 / 39.0, 0.5, j as f32 / 29.0]);
        }
    }
    (p, n)
}

fn frame(extras: bool) -> TrackedFrame {
    let (points, nocs) = sheet(0.0);
    let (pred, _) = sheet(0.02);
    let prediction = Prediction {
        nocs: nocs.clone(),
        mesh_points: pred,
        plane_view: extras.then(|| PlaneView {
            observed: vec![[0.0, 0.0], [0.5, 0.5]],
            mesh_before: vec![[0.1, 0.1]],
            mesh_after: vec![[0.2, 0.2]],
            normal: [0.0, 1.0, 0.0],
            queries_outside: 0,
        }),
        surface: extras.then(|| Surface {
            verts: vec![[0.0, 1.0, 0.0], [0.4, 1.0, 0.0], [0.0, 1.0, 0.3]],
            faces: vec![[0, 1, 2]],
            nocs: vec![[0.0, 0.5, 0.0], [1.0, 0.5, 0.0], [0.0, 0.5, 1.0]],
        }),
        ..Prediction::default()
    };
    TrackedFrame {
        input: SampledFrame {
            key: "00000_Tshirt_000000_000004".into(),
            points: points.clone(),
            rgb: vec![[0.5; 3]; points.len()],
            gt_nocs: nocs.clone(),
        },
        prediction,
        mesh_nocs: nocs,
        gt_mesh_points: points,
        seconds: 0.01,
        gt_plane_normal: Some([0.0, 1.0, 0.0]),
    }
}

fn record(key: &str, d: f64) -> FrameRecord {
    FrameRecord {
        key: key.into(),
        d_nocs: d,
        d_nocs_mirror: d,
        d_chamf: d / 4.0,
        d_corr: 2.0 * d,
        surface_chamf: Some(0.012),
        plane_angle_deg: Some(12.5),
        queries_outside: Some(0),
    }
}

const CAPTION: FrameCaption<'static> = FrameCaption {
    model: "GarmentTracking",
    step: 0,
    steps: 5,
};

/// Pixels of `img` in rows `y0..y1`, columns `x0..x1` that are neither white nor the header band's grey.
fn inked(img: &RgbImage, (x0, x1): (u32, u32), (y0, y1): (u32, u32)) -> usize {
    (y0..y1)
        .flat_map(|y| (x0..x1).map(move |x| (x, y)))
        .filter(|&(x, y)| {
            let p = img.get_pixel(x, y).0;
            p != [255, 255, 255] && p != [242, 242, 242]
        })
        .count()
}

#[test]
fn the_embedded_font_parses() {
    assert!(viz::font().is_ok());
    assert!(viz::FONT_TTF.len() > 100_000);
    assert!(viz::label_width(14.0, "D_corr 7.33 cm").unwrap() > 40);
}

#[test]
fn a_labelled_frame_has_titles_key_errors_and_legend() {
    let view = VideoView::fit(&frame(false).gt_mesh_points).unwrap();
    let f = frame(false);
    let img = viz::frame_picture(
        &f,
        &record("00000_Tshirt_000000_000004", 0.05),
        &view,
        CAPTION,
    )
    .unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (3 * PANEL_W, HEADER_H + TITLE_H + PANEL_H + LEGEND_H)
    );
    // Text in the header (key, errors), in every panel's title band and in the legend band.
    assert!(inked(&img, (0, 3 * PANEL_W), (0, HEADER_H)) > 300);
    for k in 0..3 {
        let t = inked(
            &img,
            (k * PANEL_W + 1, (k + 1) * PANEL_W),
            (HEADER_H, HEADER_H + TITLE_H - 1),
        );
        assert!(t > 100, "panel {k}: {t} title pixels");
    }
    let y = HEADER_H + TITLE_H + PANEL_H;
    assert!(inked(&img, (0, 3 * PANEL_W), (y, y + LEGEND_H)) > 300);
    // The scale bar's label in the bottom-left corner of each 3D panel.
    let y = HEADER_H + TITLE_H + PANEL_H;
    assert!(inked(&img, (5, 80), (y - 30, y - 4)) > 30);

    // Another key, or other errors, change the header and nothing below it.
    let other = viz::frame_picture(
        &f,
        &record("00000_Tshirt_000000_000005", 0.05),
        &view,
        CAPTION,
    )
    .unwrap();
    let worse = viz::frame_picture(
        &f,
        &record("00000_Tshirt_000000_000004", 0.09),
        &view,
        CAPTION,
    )
    .unwrap();
    for changed in [&other, &worse] {
        assert_ne!(changed.as_raw(), img.as_raw());
        let below = |i: &RgbImage| i.as_raw()[(HEADER_H * i.width() * 3) as usize..].to_vec();
        assert_eq!(below(changed), below(&img));
    }
    // Deterministic.
    let again = viz::frame_picture(
        &f,
        &record("00000_Tshirt_000000_000004", 0.05),
        &view,
        CAPTION,
    )
    .unwrap();
    assert_eq!(again.as_raw(), img.as_raw());
}

#[test]
fn plane_and_surface_panels_are_added_and_titled() {
    let f = frame(true);
    let view = VideoView::fit(&f.gt_mesh_points).unwrap();
    let img = viz::frame_picture(&f, &record("k", 0.05), &view, CAPTION).unwrap();
    assert_eq!(img.width(), 5 * PANEL_W);
    for k in 3..5 {
        let t = inked(
            &img,
            (k * PANEL_W + 1, (k + 1) * PANEL_W),
            (HEADER_H, HEADER_H + TITLE_H - 1),
        );
        assert!(t > 100, "panel {k}: {t} title pixels");
    }
}

#[test]
fn the_video_view_keeps_the_ground_truth_in_frame_and_ignores_the_prediction() {
    let (gt, _) = sheet(0.0);
    let view = VideoView::fit(&gt).unwrap();
    for &p in &gt {
        let c = view.camera.to_camera(p);
        let [u, v] = view.camera.project(c);
        assert!(c[2] > 0.0);
        assert!(
            (0.0..PANEL_W as f32).contains(&u) && (0.0..PANEL_H as f32).contains(&v),
            "{u} {v}"
        );
    }
    // Fit tightly: the sheet spans a good part of the panel's width.
    let us: Vec<f32> = gt
        .iter()
        .map(|&p| view.camera.project(view.camera.to_camera(p))[0])
        .collect();
    let span =
        us.iter().cloned().fold(f32::MIN, f32::max) - us.iter().cloned().fold(f32::MAX, f32::min);
    assert!(span > 0.5 * PANEL_W as f32, "span {span}");
    // The scale bar: 10 cm, drawn at the view's pixels per metre.
    let (m, px) = view.scale_bar();
    assert_eq!(m, 0.1);
    assert!((px - 0.1 * view.px_per_m).abs() < 1e-3);
    // The same view whatever the prediction: frame_picture takes it as given, two models' frames share it.
    let mut f = frame(false);
    f.prediction
        .mesh_points
        .iter_mut()
        .for_each(|p| p[0] += 5.0);
    let a = viz::frame_picture(&frame(false), &record("k", 0.05), &view, CAPTION).unwrap();
    let b = viz::frame_picture(&f, &record("k", 0.05), &view, CAPTION).unwrap();
    let gt_panel = |i: &RgbImage| {
        image::imageops::crop_imm(i, 2 * PANEL_W, HEADER_H + TITLE_H, PANEL_W, PANEL_H)
            .to_image()
            .into_raw()
    };
    assert_eq!(gt_panel(&a), gt_panel(&b));
    // No finite point is an error, not a panic.
    assert!(matches!(
        VideoView::fit(&[[f32::NAN; 3]]),
        Err(gaptdar::Error::InvalidInput(_))
    ));
    assert!(VideoView::fit(&[]).is_err());
    assert!(viz::labelled(&[], &[], true).is_err());
}

#[test]
fn errors_png_is_written_and_decodes_at_its_size() {
    let dir = tempfile::tempdir().unwrap();
    let model: Vec<FrameRecord> = (0..12)
        .map(|i| record(&format!("k{i}"), 0.01 * i as f64))
        .collect();
    let base: Vec<FrameRecord> = (0..12)
        .map(|i| record(&format!("k{i}"), 0.02 * i as f64))
        .collect();
    let img = plot::errors_chart("test", &[("model", &model), ("nn-propagation", &base)]).unwrap();
    let path = dir.path().join("errors.png");
    viz::save_png(&img, &path).unwrap();
    let back = image::open(&path).unwrap().to_rgb8();
    assert_eq!(
        (back.width(), back.height()),
        (plot::ERRORS_W, plot::ERRORS_H)
    );
    assert_eq!(back.as_raw(), img.as_raw());
    // Curves and text: many coloured pixels, and the baseline adds some.
    let coloured = |i: &RgbImage| {
        i.pixels()
            .filter(|p| {
                let [r, g, b] = p.0;
                r.max(g).max(b) - r.min(g).min(b) > 60
            })
            .count()
    };
    let alone = plot::errors_chart("test", &[("model", &model)]).unwrap();
    assert!(coloured(&alone) > 1000);
    assert!(coloured(&img) > coloured(&alone));
    // Deterministic.
    let again =
        plot::errors_chart("test", &[("model", &model), ("nn-propagation", &base)]).unwrap();
    assert_eq!(again.as_raw(), img.as_raw());
    assert!(matches!(
        plot::errors_chart("test", &[]),
        Err(gaptdar::Error::InvalidInput(_))
    ));
    assert!(plot::errors_chart("test", &[("model", &[])]).is_err());
}

fn bars(series: Vec<(String, Vec<f64>)>, groups: usize) -> BarChart {
    BarChart {
        title: "shirt folding".into(),
        y_label: "cm".into(),
        groups: ["D_corr", "D_chamf", "D_nocs"][..groups]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        series,
        width: 960,
        height: 420,
    }
}

#[test]
fn the_bar_chart_draws_and_rejects_bad_input_with_a_typed_error() {
    let ok = bars(
        vec![
            ("gaptdar".into(), vec![7.3, 1.6, 5.0]),
            ("nn".into(), vec![9.2, f64::NAN, 5.5]),
        ],
        3,
    );
    let img = plot::bar_chart(&ok).unwrap();
    assert_eq!((img.width(), img.height()), (960, 420));
    // The first palette colour fills the first model's bars.
    let c0 = plot::PALETTE[0];
    assert!(img.pixels().filter(|p| p.0 == c0).count() > 2000);
    assert_eq!(plot::bar_chart(&ok).unwrap().as_raw(), img.as_raw());

    let invalid = |c: BarChart| matches!(plot::bar_chart(&c), Err(gaptdar::Error::InvalidInput(_)));
    assert!(invalid(bars(vec![], 3)), "no series");
    assert!(invalid(bars(vec![("a".into(), vec![])], 0)), "no groups");
    assert!(
        invalid(bars(vec![("a".into(), vec![1.0, 2.0])], 3)),
        "too few values"
    );
    assert!(
        invalid(bars(vec![("a".into(), vec![1.0, f64::INFINITY, 2.0])], 3)),
        "infinite"
    );
    assert!(
        invalid(bars(vec![("a".into(), vec![f64::NAN; 3])], 3)),
        "nothing finite"
    );
    let mut tiny = ok.clone();
    tiny.width = 0;
    assert!(invalid(tiny), "zero width");
}

#[test]
fn the_line_chart_skips_non_finite_points_and_rejects_empty_charts() {
    let chart = |points: Vec<(f64, f64)>| LineChart {
        title: "robustness".into(),
        x_label: "noise level".into(),
        y_label: "cm".into(),
        series: vec![Series {
            label: "gaptdar D_corr".into(),
            points,
            color: plot::PALETTE[1],
            dashed: false,
            markers: true,
        }],
        width: 800,
        height: 400,
    };
    let img = plot::line_chart(&chart(vec![
        (0.0, 7.0),
        (1.0, f64::NAN),
        (2.0, 9.0),
        (3.0, 12.0),
    ]))
    .unwrap();
    assert_eq!((img.width(), img.height()), (800, 400));
    assert!(img.pixels().filter(|p| p.0 == plot::PALETTE[1]).count() > 200);
    // A single point (a degenerate range) still draws.
    assert!(plot::line_chart(&chart(vec![(1.0, 1.0)])).is_ok());
    for empty in [vec![], vec![(f64::NAN, 1.0)]] {
        assert!(matches!(
            plot::line_chart(&chart(empty)),
            Err(gaptdar::Error::InvalidInput(_))
        ));
    }
    let mut no_series = chart(vec![(0.0, 1.0)]);
    no_series.series.clear();
    assert!(plot::line_chart(&no_series).is_err());
}
