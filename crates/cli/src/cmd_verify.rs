//! `voxcast verify`: check the metadata checksums (on open) and every brick's CRC32C.

use crate::progress::{human_bytes, Bar};
use std::path::PathBuf;
use std::time::Instant;
use voxcast_volume::convert::Progress;
use voxcast_volume::Access;

#[derive(clap::Args)]
pub struct Args {
    /// The dataset directory.
    pub dataset: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let t = Instant::now();
    let tv = crate::paths::open_dataset(&a.dataset, Access::Mmap)?;
    let bar = Bar::new("verifying");
    bar.set_total(tv.header().data_bytes);
    let result = tv.verify(&|n| bar.advance(n));
    bar.finish();
    let bytes = result?;
    let s = t.elapsed().as_secs_f64();
    let stored = tv.header().stored_bricks;
    println!(
        "{}: ok, metadata and {stored} stored bricks ({}) checked in {:.2} s, {:.2} GB/s",
        a.dataset.display(),
        human_bytes(bytes),
        s,
        bytes as f64 / 1e9 / s.max(1e-9)
    );
    Ok(())
}
