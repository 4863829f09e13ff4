//! The HuggingFace model card of a training run.

use super::TrainReport;

/// What a model card records about a training run.
#[derive(Debug, Clone)]
pub struct CardInfo<'a> {
    /// `garmenttracking`, `gaptdar`, ...
    pub model: &'a str,
    /// `tiny`, `paper`, ...
    pub preset: &'a str,
    /// The garment category trained on.
    pub category: crate::data::Category,
    /// One line per training root: path, provenance attrs, videos, frames, pairs.
    pub data: Vec<String>,
    /// The exact command that produced the checkpoint.
    pub command: &'a str,
    /// The run (the last stage's, with steps and wall time summed over stages).
    pub report: &'a TrainReport,
    /// For models trained in stages (GarmentNets): each stage's name and report, one table row each; empty
    /// for single-stage training (`report` is the row).
    pub stages: Vec<(String, TrainReport)>,
    /// Trainable parameters.
    pub parameters: usize,
    /// What it ran on (e.g. `CPU, 2 threads`).
    pub hardware: String,
    /// The training settings (`training.json`, compact JSON), quoted in the card.
    pub training: String,
    /// Test-split metrics of this checkpoint, from this run.
    pub metrics: Option<&'a crate::metrics::Summary>,
    /// How the metrics were measured (split, videos, GT protocol, options).
    pub metrics_protocol: String,
}

/// A HuggingFace model card (YAML front matter, then the run's facts and numbers).
pub fn model_card(c: &CardInfo) -> String {
    let mut s = String::new();
    let slug = c.category.slug();
    s += &format!(
        "---\nlibrary_name: gaptdar\ntags:\n- garment-tracking\n- point-cloud\n- nocs\n- {}\n- candle\ndatasets:\n- synthetic-vr-folding\nlicense: mit\n---\n\n",
        c.model
    );
    s += &format!("# {}-{slug}\n\n", c.model);
    s += &format!(
        "A `{}` checkpoint for the **{}** category, preset `{}` ({} parameters), trained by gaptdar on CPU.\n\n",
        c.model, c.category, c.preset, c.parameters
    );
    s += "## Training data\n\n";
    for d in &c.data {
        s += &format!("- {d}\n");
    }
    let r = c.report;
    s += &format!(
        "\n{} training pairs{}, {} validation pairs ({}).\n\n",
        r.train_pairs,
        if r.options.max_stride > 1 {
            format!(" (frame strides 1–{})", r.options.max_stride)
        } else {
            String::new()
        },
        r.val_pairs,
        if r.val_from_split {
            "the val split"
        } else {
            "held out of the train split: the roots have no val split"
        }
    );
    s += "## Training\n\n";
    s += &format!("```sh\n{}\n```\n\n", c.command);
    s += "| stage | steps | wall time | batch | peak lr | weight decay | warm-up | augmentation | final train loss | hardware |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    let single = [("all".to_string(), r.clone())];
    let stages: &[(String, TrainReport)] = if c.stages.is_empty() {
        &single
    } else {
        &c.stages
    };
    for (name, r) in stages {
        s += &format!(
            "| {name} | {} | {:.1} min | {} | {} | {} | {} | {} | {:.4} | {} |\n",
            r.steps,
            r.wall_seconds / 60.0,
            r.options.batch_size,
            r.options.lr,
            r.options.weight_decay,
            r.options.warmup_steps,
            r.options.augment,
            r.final_train_loss,
            c.hardware
        );
    }
    s += "\n";
    if r.shards > 1 {
        s += &format!(
            "Each step's pairs were split over {} threads, one model replica each (`gaptdar::train::parallel`: \
             BatchNorm statistics per shard, the shards' gradients averaged).\n\n",
            r.shards
        );
    }
    for (name, r) in stages {
        if !r.val_history.is_empty() {
            s += &format!("Validation loss ({name}): ");
            s += &r
                .val_history
                .iter()
                .map(|(st, v)| format!("{v:.4} @ {st}"))
                .collect::<Vec<_>>()
                .join(", ");
            s += "\n\n";
        }
    }
    if !c.training.is_empty() {
        s += &format!("Training settings (`training.json`): `{}`\n\n", c.training);
    }
    s += "## Metrics\n\n";
    match c.metrics {
        Some(m) => {
            s += &format!("{}\n\n", c.metrics_protocol);
            if let Some(sc) = m.surface_chamf_cm {
                s += &format!(
                    "Reconstructed-surface Chamfer distance to the GT mesh: {sc:.2} cm.\n\n"
                );
            }
            s += "| frames | D_nocs (cm) | D_chamf (cm) | D_corr (cm) | A@3cm | A@5cm | A@8cm | A@10cm | A@15cm |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
            let a = |k: &str| m.accuracy.get(k).copied().unwrap_or(f64::NAN);
            s += &format!(
                "| {} | {:.2} | {:.2} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                m.frames,
                m.d_nocs_cm,
                m.d_chamf_cm,
                m.d_corr_cm,
                a("A@3cm"),
                a("A@5cm"),
                a("A@8cm"),
                a("A@10cm"),
                a("A@15cm")
            );
        }
        None => s += "Not measured in this run.\n",
    }
    s
}
