//! Sort-last parallel rendering over MPI. The principal function is [`render`]: every rank of a
//! job renders the part of the volume in its own box of a [`Decomposition`] (a kd split along
//! voxel planes, brick boundaries where they balance, weighed by the bricks the view reaches), then the ranks composite their
//! premultiplied parts in visibility order (binary swap for powers of two, radix-k over the
//! prime factors of any other count) and rank 0 assembles the image and the summed stats.
//!
//! The ranks talk through a [`Transport`]: [`LocalGroup`] runs them as threads of one process
//! (the tests), and with the feature `mpi` the MPI transport (module `mpi_transport`) runs them as the
//! processes of an MPI job. Every step waits for a peer at most [`Transport::timeout`]; see
//! `docs/mpi.md`.

pub mod composite;
pub mod convert;
pub mod decompose;
mod error;
pub mod frame;
#[cfg(feature = "mpi")]
pub mod mpi_transport;
pub mod transport;

pub use convert::convert;
pub use decompose::Decomposition;
pub use error::MpiError;
pub use frame::{render, render_opened, MpiStats};
pub use transport::{LocalGroup, Transport};
