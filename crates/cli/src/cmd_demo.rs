//! `voxcast demo`: generate a small CT-like volume, convert it, render `demo.png` here.

use crate::cmd_render::{print_stats, render_dataset, ViewArgs};
use anyhow::{Context, Result};
use std::path::PathBuf;
use std::time::Instant;
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::format::DType;
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::TreeVolume;

#[derive(clap::Args)]
pub struct Args {
    /// Output image (PNG: the name must end in .png).
    #[arg(short = 'o', long = "output", default_value = "demo.png")]
    pub output: PathBuf,
    /// Voxels per axis of the generated volume.
    #[arg(long, default_value_t = 192)]
    pub voxels: u64,
    /// Where the generated dataset goes (default: ./demo-out/ct-N).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[command(flatten)]
    pub view: ViewArgs,
}

pub fn run(a: Args) -> Result<()> {
    crate::paths::check_output_png(&a.output, "output image")?;
    let n = a.voxels.clamp(2, 1024);
    let dims = [n, n, n];
    let dir = a
        .dataset
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("demo-out/ct-{n}")));
    let start = Instant::now();
    // Reuse a dataset from an earlier run when it opens cleanly; otherwise make it.
    if TreeVolume::open(&dir).is_err() {
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
        }
        let g = Generator::new(Kind::Ct, dims, DType::U16, 1)?;
        let opts = ConvertOptions {
            brick: 32,
            force: true,
            ..Default::default()
        };
        let report =
            convert(&g, &dir, &opts, &NoProgress).with_context(|| format!("cannot write {}", dir.display()))?;
        println!(
            "generated a {n}^3 u16 CT-like volume and converted it in {:.2} s ({} levels)",
            report.seconds,
            report.levels.len()
        );
    }
    let stats = render_dataset(&dir, &a.view, &a.output)?;
    if a.view.stats_json {
        println!("{}", stats.to_json());
    } else if a.view.stats {
        print_stats(&stats);
    }
    let shown = std::fs::canonicalize(&a.output).unwrap_or(a.output.clone());
    println!(
        "rendered {}x{} in {:.3} s ({:.1} M samples/s, max level {}); total {:.2} s",
        a.view.size.0,
        a.view.size.1,
        stats.time_s,
        stats.samples_per_s / 1e6,
        stats.max_level,
        start.elapsed().as_secs_f64()
    );
    println!("dataset: {}", dir.display());
    println!("wrote {}", shown.display());
    Ok(())
}
