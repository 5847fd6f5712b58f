//! Vectorised trilinear samplers (in progress).
