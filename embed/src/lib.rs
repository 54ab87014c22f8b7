//! placeholder: filled by the embed work
