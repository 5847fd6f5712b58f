//! `voxcast bench ...`: the measurements behind docs/benchmarks.md. Each prints a table and, with
//! `--json FILE`, writes the raw results.

use anyhow::{Context, Result};
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Bench {
    /// Machine limits: memory bandwidth, cold sequential read of a file, tight trilinear loop.
    Limits(LimitsArgs),
    /// Drop a dataset's (or any file's) pages from the page cache and confirm with mincore.
    Evict(PathArgs),
    /// Bytes of a dataset (or any file) resident in the page cache (mincore).
    Resident(PathArgs),
}

#[derive(clap::Args)]
pub struct PathArgs {
    /// A dataset directory or a file.
    path: PathBuf,
}

/// The files of a dataset directory, or the file itself.
fn files_of(path: &std::path::Path) -> Vec<PathBuf> {
    if path.is_dir() {
        let d = voxcast_volume::DatasetPaths::new(path);
        vec![d.meta(), d.data()]
    } else {
        vec![path.to_path_buf()]
    }
}

#[derive(clap::Args)]
pub struct LimitsArgs {
    /// A large file to read cold (evicted from the page cache first); without it the cold-read
    /// figure is skipped (and says so).
    #[arg(long)]
    file: Option<PathBuf>,
    /// Runs per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(b: Bench) -> Result<()> {
    match b {
        Bench::Limits(a) => limits(a),
        Bench::Evict(a) => {
            let mut left = 0;
            for f in files_of(&a.path) {
                left += voxcast_bench::evict(&f).with_context(|| format!("evicting {}", f.display()))?;
            }
            println!("{left} bytes still resident");
            if left > 0 {
                anyhow::bail!(
                    "{left} bytes of {} stayed in the page cache (dirty or locked pages?)",
                    a.path.display()
                );
            }
            Ok(())
        }
        Bench::Resident(a) => {
            let mut total = 0;
            for f in files_of(&a.path) {
                total += voxcast_bench::resident(&f).with_context(|| format!("mincore on {}", f.display()))?;
            }
            println!("{total}");
            Ok(())
        }
    }
}

fn limits(a: LimitsArgs) -> Result<()> {
    if let Some(path) = &a.json {
        crate::paths::check_output_file(path, "JSON results file")?;
    }
    if let Some(f) = &a.file {
        if !f.is_file() {
            anyhow::bail!("--file {}: not a file (give a large file to read cold)", f.display());
        }
    }
    let threads = rayon_threads();
    let bw1 = voxcast_bench::memory_bandwidth(1, a.runs);
    let bwn = voxcast_bench::memory_bandwidth(threads, a.runs);
    println!("memory read bandwidth: {bw1:.1} GB/s (1 thread), {bwn:.1} GB/s ({threads} threads)");
    let cold = match &a.file {
        Some(f) => {
            let r = voxcast_bench::cold_read(f).with_context(|| format!("cold read of {}", f.display()))?;
            println!(
                "cold sequential read: {:.2} GB/s ({} bytes in {:.2} s; {} bytes resident before)",
                r.gb_per_s, r.bytes, r.seconds, r.resident_before
            );
            Some(r)
        }
        None => {
            println!("cold sequential read: skipped (give --file FILE, a large file, to measure it)");
            None
        }
    };
    let rates = voxcast_bench::sampler_throughput(a.runs);
    for r in &rates {
        println!(
            "trilinear u16 64^3 in cache, 1 thread, {:>6} {:>7}: {:8.1} M samples/s",
            r.layout, r.kernel, r.msamples_per_s
        );
    }
    if let Some(path) = a.json {
        let v = json!({
            "machine": voxcast_bench::machine(),
            "memory_gb_per_s": { "1": bw1, threads.to_string(): bwn },
            "cold_read": cold,
            "sampler": rates,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
