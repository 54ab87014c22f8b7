//! A trained ranking projector (crate `safeauto-embed`) serving as a collection's [`Embedder`].

use safeauto_embed::{Inputs, ModalityInput, Projector};
use safeauto_storage::Schema;

use super::{EmbedError, EmbedInput, Embedder, EmbedderSpec};

/// A trained projector serving as an [`Embedder`].
pub struct ProjectorEmbedder {
    pub id: String,
    model: Projector,
    /// Positions of `video` and `control` in the schema's modality order.
    video_at: Option<usize>,
    control_at: Option<usize>,
    num_predicates: usize,
    video_dim: usize,
    control_dim: usize,
}

impl ProjectorEmbedder {
    pub fn new(id: String, model: Projector, schema: &Schema) -> ProjectorEmbedder {
        let pos = |m: &str| schema.modality_names().position(|n| n == m);
        let cfg = model.config().clone();
        ProjectorEmbedder {
            id,
            video_at: pos("video"),
            control_at: pos("control"),
            num_predicates: schema.predicates.len(),
            video_dim: cfg.video_dim,
            control_dim: cfg.control_dim,
            model,
        }
    }

    pub fn model(&self) -> &Projector {
        &self.model
    }
}

/// Build the embed crate's matrices from rows (absent modalities are zeros, masked out).
pub fn to_inputs(
    rows: &[EmbedInput<'_>],
    video_at: Option<usize>,
    control_at: Option<usize>,
    video_dim: usize,
    control_dim: usize,
    num_predicates: usize,
) -> Inputs {
    let n = rows.len();
    let modality = |at: Option<usize>, dim: usize| -> ModalityInput {
        let mut values = vec![0f32; n * dim];
        let mut present = vec![false; n];
        if let Some(at) = at {
            for (i, r) in rows.iter().enumerate() {
                if let Some(Some(v)) = r.vectors.get(at) {
                    if v.len() == dim {
                        values[i * dim..(i + 1) * dim].copy_from_slice(v);
                        present[i] = true;
                    }
                }
            }
        }
        ModalityInput { values, present }
    };
    let mut pv = vec![0f32; n * num_predicates];
    let mut pp = vec![false; n];
    for (i, r) in rows.iter().enumerate() {
        if let Some(bits) = r.predicates {
            pp[i] = true;
            for j in 0..num_predicates {
                if bits.get(j / 64).is_some_and(|w| w & (1 << (j % 64)) != 0) {
                    pv[i * num_predicates + j] = 1.0;
                }
            }
        }
    }
    Inputs {
        n,
        video: Some(modality(video_at, video_dim)),
        control: Some(modality(control_at, control_dim)),
        predicates: Some(ModalityInput {
            values: pv,
            present: pp,
        }),
    }
}

impl Embedder for ProjectorEmbedder {
    fn name(&self) -> String {
        format!("projector:{}", self.id)
    }

    fn dim(&self) -> usize {
        self.model.dim()
    }

    fn embed_into(&self, rows: &[EmbedInput<'_>], out: &mut Vec<f32>) -> Result<(), EmbedError> {
        let d = self.dim();
        let cfg = self.model.config();
        let has = |r: &EmbedInput<'_>, at: Option<usize>| {
            at.and_then(|i| r.vectors.get(i).copied().flatten())
                .is_some()
        };
        // A row with none of the modalities the model uses embeds as zeros, like the baseline.
        let usable: Vec<bool> = rows
            .iter()
            .map(|r| {
                (cfg.use_video && has(r, self.video_at))
                    || (cfg.use_control && has(r, self.control_at))
                    || (cfg.use_predicates && r.predicates.is_some())
            })
            .collect();
        let keep: Vec<EmbedInput> = rows
            .iter()
            .zip(&usable)
            .filter(|(_, u)| **u)
            .map(|(r, _)| *r)
            .collect();
        let emb = if keep.is_empty() {
            Vec::new()
        } else {
            let inputs = to_inputs(
                &keep,
                self.video_at,
                self.control_at,
                self.video_dim,
                self.control_dim,
                self.num_predicates,
            );
            self.model
                .embed(&inputs)
                .map_err(|source| EmbedError::Model {
                    model: self.id.clone(),
                    source,
                })?
        };
        let start = out.len();
        out.resize(start + rows.len() * d, 0.0);
        let mut it = emb.chunks_exact(d);
        for (i, u) in usable.iter().enumerate() {
            if *u {
                if let Some(src) = it.next() {
                    out[start + i * d..start + (i + 1) * d].copy_from_slice(src);
                }
            }
        }
        Ok(())
    }

    fn spec(&self) -> EmbedderSpec {
        EmbedderSpec::Projector {
            model: self.id.clone(),
        }
    }
}
