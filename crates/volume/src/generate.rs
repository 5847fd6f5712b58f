//! Deterministic synthetic volumes (in progress).
