//! `voxcast compare A.png B.png`: PSNR (thesis equation 6.1) and SSIM between two images.

use anyhow::Result;
use std::path::PathBuf;
use voxcast_render::{psnr, ssim, Image};

#[derive(clap::Args)]
pub struct Args {
    /// The reference image (e.g. the lossless render).
    pub a: PathBuf,
    /// The image to judge.
    pub b: PathBuf,
    /// Also write an amplified difference image here.
    #[arg(long, value_name = "DIFF.png")]
    pub diff: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<()> {
    if let Some(d) = &a.diff {
        crate::paths::check_output_png(d, "difference image")?;
    }
    let x = Image::read_png(&a.a)?;
    let y = Image::read_png(&a.b)?;
    let p = psnr(&x, &y)?;
    let s = ssim(&x, &y)?;
    if p.is_infinite() {
        println!("PSNR inf dB (identical)");
    } else {
        println!("PSNR {p:.2} dB");
    }
    println!("SSIM {s:.4}");
    if let Some(d) = &a.diff {
        crate::paths::write_png(&x.diff(&y)?, d)?;
        println!("wrote {}", d.display());
    }
    Ok(())
}
