//! Output through the VR-Folding writer ([`crate::data::vrfolding::Writer`]), so one reader serves real and
//! synthetic data.

use std::path::Path;

use crate::data::vrfolding::{sample_key, Frame, Mesh, SampleAttrs, Writer};
use crate::data::{Category, WindingVolume};
use crate::synth::garment::canonical_box;
use crate::synth::SynthVideo;
use crate::Result;

/// Creates a category root at `root` whose `summary/cloth_canonical_aabb_union` is the category's constant box.
pub fn open_writer(root: &Path, category: Category) -> Result<Writer> {
    Writer::create(root, canonical_box(category))
}

/// The VR-Folding frames of `video`. Keys are `<instance>_<Cat>_<video>_<frame>` with consecutive frame ids;
/// `scale` is 1 (synthetic garments are in metres); no hand poses are stored (there are no VR hands).
pub fn to_frames(video: &SynthVideo) -> Vec<Frame> {
    let g = &video.garment;
    video
        .frames
        .iter()
        .map(|f| {
            let key = sample_key(video.instance, g.category, video.video, f.index as u32);
            Frame {
                attrs: SampleAttrs::new(&key, video.video, video.instance, &g.name, 1.0),
                key,
                points: f.cloud.points.clone(),
                nocs: f.cloud.nocs.clone(),
                rgb: f.cloud.rgb.clone(),
                cls: f.cloud.cls.clone(),
                sizes: f.cloud.sizes.clone(),
                mesh: Mesh {
                    verts: f.sim.verts.clone(),
                    nocs_verts: g.nocs.clone(),
                    faces: g.faces.clone(),
                },
                left_grip: f.sim.grips[0].clone(),
                right_grip: f.sim.grips[1].clone(),
                hand_pose: None,
            }
        })
        .collect()
}

/// Writes `videos` into a new category root at `root` (summary included) — a whole generated data set.
pub fn write_root(root: &Path, category: Category, videos: &[SynthVideo]) -> Result<()> {
    let mut w = open_writer(root, category)?;
    for v in videos {
        write_video(&mut w, v)?;
    }
    w.finish()?;
    Ok(())
}

/// Resolution of the winding-number volume written per instance (GarmentNets' target; the original's is 128³,
/// 64³ keeps a generated root small and matches the `tiny()` decoding grid).
pub const WINDING_VOLUME_RES: usize = 64;

/// Writes every frame of `video`, and its instance's winding-number volume
/// (`instances/<id>/volume/nocs_winding_number_field/64`) unless the root already has it.
pub fn write_video(w: &mut Writer, video: &SynthVideo) -> Result<()> {
    let frames = to_frames(video);
    for f in &frames {
        w.write_frame(f)?;
    }
    if let Some(f) = frames.first() {
        let instance = crate::data::vrfolding::parse_sample_key(&f.key)?
            .instance
            .to_string();
        if !w.has_winding_volume(&instance) {
            let v =
                WindingVolume::from_mesh(&f.mesh.nocs_verts, &f.mesh.faces, WINDING_VOLUME_RES)?;
            w.write_winding_volume(&instance, &v)?;
        }
    }
    Ok(())
}
