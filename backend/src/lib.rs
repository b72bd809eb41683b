//! Priority Pass backend.
