//! placeholder: filled by the mln work
