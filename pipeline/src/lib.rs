//! placeholder: filled by the pipeline work
