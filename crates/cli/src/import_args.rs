//! Command-line options for the importers, flattened into `voxcast convert`.

/// Options that select what to read from a structured input (owned by the importers).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ImportArgs {}

impl ImportArgs {
    pub fn options(&self) -> voxcast_io::ImportOptions {
        voxcast_io::ImportOptions::default()
    }
}
