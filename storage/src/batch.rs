//! [`ValidBatch`]: a batch of experiences that has passed validation against a schema.

use std::collections::HashMap;

use crate::experience::{
    check_id, check_vector, validate, Experience, ExperienceDraft, FieldError,
};
use crate::schema::Schema;

/// Experiences validated against a schema, ids unique: only validation makes one, so no write
/// can skip it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ValidBatch(Vec<Experience>);

impl ValidBatch {
    /// Validate drafts as one batch; errors name `experiences[i].field`.
    pub fn from_drafts(drafts: Vec<ExperienceDraft>, schema: &Schema) -> Result<Self, FieldError> {
        Self::from_drafts_at(drafts, schema, 0)
    }

    /// Validate drafts that are rows `first..` of a longer input (a file read batch by batch),
    /// so errors name the row of the input.
    pub fn from_drafts_at(
        drafts: Vec<ExperienceDraft>,
        schema: &Schema,
        first: usize,
    ) -> Result<Self, FieldError> {
        Self::from_read_drafts(drafts.into_iter().map(Ok), schema, first)
    }

    /// Validate drafts as they are read, rows `first..` of the input: the first row that fails,
    /// in reading or in validation, is the error.
    pub fn from_read_drafts(
        drafts: impl IntoIterator<Item = Result<ExperienceDraft, FieldError>>,
        schema: &Schema,
        first: usize,
    ) -> Result<Self, FieldError> {
        let batch: Vec<Experience> = drafts
            .into_iter()
            .enumerate()
            .map(|(i, d)| validate(d?, &format!("experiences[{}]", first + i), schema))
            .collect::<Result<_, _>>()?;
        reject_duplicate_ids(&batch, first)?;
        Ok(ValidBatch(batch))
    }

    /// Check experiences built without drafts against `schema`: the id, every vector (a
    /// modality of the schema, its dimension, finite numbers), the predicate bits (none past
    /// the schema's predicates) and ids unique in the batch. Errors name `experiences[i].field`.
    pub fn check(schema: &Schema, batch: Vec<Experience>) -> Result<Self, FieldError> {
        for (i, e) in batch.iter().enumerate() {
            check_one(e, &format!("experiences[{i}]"), schema)?;
        }
        reject_duplicate_ids(&batch, 0)?;
        Ok(ValidBatch(batch))
    }

    /// Valid batches as one, refused when an id is in two of them; errors name the row of the
    /// whole.
    pub fn concat(parts: Vec<ValidBatch>) -> Result<Self, FieldError> {
        let mut all = Vec::with_capacity(parts.iter().map(ValidBatch::len).sum());
        for p in parts {
            all.extend(p.0);
        }
        reject_duplicate_ids(&all, 0)?;
        Ok(ValidBatch(all))
    }

    /// The batch cut into batches of at most `size` (at least 1) experiences, in order; each is
    /// valid, being part of a valid batch.
    pub fn into_chunks(self, size: usize) -> impl Iterator<Item = ValidBatch> {
        let size = size.max(1);
        let mut rest = self.0.into_iter().peekable();
        std::iter::from_fn(move || {
            rest.peek()?;
            Some(ValidBatch(rest.by_ref().take(size).collect()))
        })
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn as_slice(&self) -> &[Experience] {
        &self.0
    }

    pub fn iter(&self) -> std::slice::Iter<'_, Experience> {
        self.0.iter()
    }

    pub fn into_inner(self) -> Vec<Experience> {
        self.0
    }
}

impl<'a> IntoIterator for &'a ValidBatch {
    type Item = &'a Experience;
    type IntoIter = std::slice::Iter<'a, Experience>;
    fn into_iter(self) -> Self::IntoIter {
        self.0.iter()
    }
}

fn join(prefix: &str, field: &str) -> String {
    format!("{prefix}.{field}")
}

fn check_one(e: &Experience, prefix: &str, schema: &Schema) -> Result<(), FieldError> {
    check_id(&e.id, &join(prefix, "id"))?;
    for (name, v) in &e.vectors {
        let Some(spec) = schema.modalities.get(name) else {
            return Err(FieldError::new(
                "unknown_field",
                join(prefix, name),
                format!(
                    "unknown field; schema {:?} has modalities {:?}",
                    schema.name,
                    schema.modality_names().collect::<Vec<_>>()
                ),
            ));
        };
        check_vector(v, &join(prefix, name), Some(spec.dim))?;
    }
    if let Some(t) = &e.text_embedding {
        check_vector(t, &join(prefix, "text_embedding"), None)?;
    }
    let known = schema.predicates.len();
    for (w, word) in e.predicates.iter().enumerate() {
        // Bits at or past `known` in this word (all of them in a word past the last).
        let past = match known.checked_sub(w * 64) {
            Some(k) if k >= 64 => 0,
            Some(k) => !0u64 << k,
            None => !0,
        };
        if word & past != 0 {
            return Err(FieldError::new(
                "unknown_predicate",
                join(prefix, "predicates"),
                format!(
                    "predicate bit {} is past the {known} predicates of schema {:?}",
                    w * 64 + (word & past).trailing_zeros() as usize,
                    schema.name
                ),
            ));
        }
    }
    Ok(())
}

/// One id twice in a batch is refused: with last-wins, a batch of 2 would store 1 and the
/// client would never learn which of its two experiences it lost.
fn reject_duplicate_ids(batch: &[Experience], first: usize) -> Result<(), FieldError> {
    let mut seen = HashMap::with_capacity(batch.len());
    for (i, e) in batch.iter().enumerate() {
        let i = first + i;
        if let Some(first) = seen.insert(e.id.as_str(), i) {
            return Err(FieldError::new(
                "duplicate_id",
                format!("experiences[{i}].id"),
                format!(
                    "id {:?} is at experiences[{first}] and experiences[{i}]; an id may appear once per batch",
                    e.id
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn exp(id: &str, control: Vec<f32>, predicates: Vec<u64>) -> Experience {
        Experience {
            id: id.into(),
            vectors: BTreeMap::from([("control".to_string(), control)]),
            predicates,
            text: None,
            text_embedding: None,
            payload: "{}".into(),
        }
    }

    #[test]
    fn check_refuses_what_validation_refuses() {
        let s = Schema::builtin("bddx").unwrap();
        let dim = s.modalities["control"].dim;
        let words = s.predicate_words();
        let ok = |id: &str| exp(id, vec![0.5; dim], vec![0; words]);
        assert_eq!(
            ValidBatch::check(&s, vec![ok("a"), ok("b")]).unwrap().len(),
            2
        );
        let code = |b: Vec<Experience>| {
            let e = ValidBatch::check(&s, b).unwrap_err();
            (e.code, e.field)
        };
        assert_eq!(
            code(vec![ok("a"), ok("a")]),
            ("duplicate_id", "experiences[1].id".into())
        );
        assert_eq!(
            code(vec![ok("a"), exp("b", vec![0.5; dim + 1], vec![0; words])]),
            ("dimension_mismatch", "experiences[1].control".into())
        );
        let mut nan = vec![0.5; dim];
        nan[3] = f32::NAN;
        assert_eq!(
            code(vec![exp("a", nan, vec![0; words])]),
            ("non_finite", "experiences[0].control[3]".into())
        );
        assert_eq!(
            code(vec![ok("")]),
            ("invalid_id", "experiences[0].id".into())
        );
        let mut past = vec![0; words + 1];
        past[words] = 1;
        assert_eq!(
            code(vec![exp("a", vec![0.5; dim], past)]),
            ("unknown_predicate", "experiences[0].predicates".into())
        );
        let mut other = ok("a");
        other.vectors.insert("nope".into(), vec![1.0]);
        assert_eq!(
            code(vec![other]),
            ("unknown_field", "experiences[0].nope".into())
        );
    }

    #[test]
    fn chunks_keep_every_row_in_order() {
        let s = Schema::builtin("bddx").unwrap();
        let dim = s.modalities["control"].dim;
        let rows: Vec<_> = (0..7)
            .map(|i| {
                exp(
                    &format!("e{i}"),
                    vec![0.5; dim],
                    vec![0; s.predicate_words()],
                )
            })
            .collect();
        let b = ValidBatch::check(&s, rows.clone()).unwrap();
        let chunks: Vec<_> = b.into_chunks(3).map(|c| c.len()).collect();
        assert_eq!(chunks, [3, 3, 1]);
        let whole = ValidBatch::concat(
            ValidBatch::check(&s, rows.clone())
                .unwrap()
                .into_chunks(2)
                .collect(),
        )
        .unwrap();
        assert_eq!(whole.into_inner(), rows);
    }
}
