//! The streaming converter (in progress).
