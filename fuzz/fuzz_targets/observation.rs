//! Fuzzes the tracker boundary: arbitrary point sets through `Observation::validate`, and the valid ones through
//! one step of the nearest-neighbour tracker and its prediction check. The harness is
//! `gaptdar::contracts::fuzz_observation`, shared with `tests/fuzz_regressions.rs` (`fuzz/regressions/observation/`).
#![no_main]

use gaptdar::contracts::{Observation, PoseTracker};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok([points, rgb, prev_points, prev_rgb, prev_nocs, mesh_nocs]) =
        gaptdar::contracts::fuzz_observation(data)
    {
        let obs = Observation {
            step: 0,
            points: &points,
            rgb: &rgb,
            prev_points: &prev_points,
            prev_rgb: &prev_rgb,
            prev_nocs: &prev_nocs,
            mesh_nocs: &mesh_nocs,
            refine_mesh: false,
        };
        let mut t = gaptdar::models::NearestNeighborTracker;
        if let Ok(p) = t.step(&obs) {
            p.check_against("nn-propagation", &obs).expect("the baseline answers its observation");
        }
    }
});
