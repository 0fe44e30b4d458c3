//! Shared helpers for the cross-crate suite.
