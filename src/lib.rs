//! safeauto-db: a multimodal retrieval database for driving experiences.
