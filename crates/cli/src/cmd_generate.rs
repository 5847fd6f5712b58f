//! `voxcast generate`: deterministic synthetic raw volumes of any size, written in parallel slabs.

use crate::progress::{human_bytes, parse_dims, parse_dtype};
use std::path::PathBuf;
use std::time::Instant;
use voxcast_volume::format::DType;
use voxcast_volume::generate::{generate, Kind};

#[derive(clap::Args)]
pub struct Args {
    /// What to make: ct (sparse objects in empty space), em (dense noise), ml (Marschner-Lobb),
    /// sparse (four small ct phantoms in a large empty volume).
    #[arg(value_parser = |s: &str| s.parse::<Kind>().map_err(|e| e.to_string()))]
    pub kind: Kind,
    /// Output raw file (x fastest, little-endian).
    #[arg(short = 'o', long = "output", value_name = "OUT.raw")]
    pub output: PathBuf,
    /// Voxels per axis, W,H,D.
    #[arg(long, value_name = "W,H,D", value_parser = parse_dims)]
    pub dims: [u64; 3],
    /// Voxel type (u8, i8, u16, i16, u32, f32).
    #[arg(long, value_parser = parse_dtype)]
    pub dtype: DType,
    /// Seed for the kinds that use one (ct, em, sparse).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    crate::paths::check_output_file(&a.output, "output raw file")?;
    let t = Instant::now();
    let bytes = generate(a.kind, a.dims, a.dtype, a.seed, &a.output)?;
    let s = t.elapsed().as_secs_f64();
    println!(
        "{}: {} {}x{}x{} {} ({}) in {:.2} s, {:.1} MB/s",
        a.output.display(),
        a.kind,
        a.dims[0],
        a.dims[1],
        a.dims[2],
        a.dtype,
        human_bytes(bytes),
        s,
        bytes as f64 / 1e6 / s.max(1e-9)
    );
    Ok(())
}
