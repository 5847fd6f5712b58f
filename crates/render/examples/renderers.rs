//! Scalar vs SIMD vs packlet throughput, side by side in one run (medians of interleaved runs).
//!
//! `cargo run --release -p voxcast-render --example renderers -- [DIR] [N] [RUNS]`
//! builds a N^3 u16 `ct` and `em` dataset (64^3 bricks) under DIR (default /tmp/voxcast-renderers,
//! N = 256), then renders each 256x256, lossless, with every renderer (and, on AVX-512 hosts,
//! the SIMD renderer with AVX2 kernels too) on 1 thread and on all cores. Runs are interleaved
//! (every configuration once per round) so machine noise spreads over all of them; the table
//! gives the median samples/s of RUNS rounds (default 5) and the SIMD / scalar ratio.

use std::path::PathBuf;
use voxcast_render::{render, Camera, Isa, Lod, RenderSettings, RendererKind, TransferFunction};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::format::DType;
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::TreeVolume;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(args.get(1).cloned().unwrap_or("/tmp/voxcast-renderers".into()));
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(256);
    let runs: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(5).max(1);
    std::fs::create_dir_all(&dir).unwrap();
    let cores = std::thread::available_parallelism().map(|c| c.get()).unwrap_or(1);
    let isa = Isa::detect();
    // (column name, renderer, instruction set)
    let mut configs = vec![
        ("scalar", RendererKind::Scalar, isa),
        ("simd", RendererKind::Simd, isa),
        ("packlet", RendererKind::Packlet, isa),
    ];
    if isa == Isa::Avx512 {
        configs.push(("simd-avx2", RendererKind::Simd, Isa::Avx2));
    }
    if isa != Isa::Portable {
        configs.push(("simd-portable", RendererKind::Simd, Isa::Portable));
    }
    println!(
        "M samples/s, 256x256 lossless, median of {runs} interleaved runs, isa {}",
        isa.name()
    );
    print!("{:<26}", "dataset, threads");
    for (name, _, _) in &configs {
        print!("{name:>14}");
    }
    println!("{:>14}{:>12}", "simd/scalar", "samples");
    for (kind, tf) in [(Kind::Ct, "bone"), (Kind::Em, "em")] {
        let out = dir.join(format!("{kind}-{n}"));
        if TreeVolume::open(&out).is_err() {
            let g = Generator::new(kind, [n; 3], DType::U16, 1).unwrap();
            let opts = ConvertOptions {
                force: true,
                ..Default::default()
            };
            convert(&g, &out, &opts, &NoProgress).unwrap();
        }
        let vol = TreeVolume::open(&out).unwrap();
        let tf = TransferFunction::preset(tf).unwrap();
        for threads in [1, cores] {
            let mut rates = vec![Vec::new(); configs.len()];
            let mut samples = 0u64;
            for _ in 0..runs {
                for (k, &(_, renderer, isa)) in configs.iter().enumerate() {
                    let s = RenderSettings {
                        width: 256,
                        height: 256,
                        lod: Lod::Lossless,
                        renderer,
                        isa: Some(isa),
                        threads: Some(threads),
                        ..Default::default()
                    };
                    let (_, st) = render(&vol, &Camera::default(), &tf, &s).unwrap();
                    rates[k].push(st.samples_per_s / 1e6);
                    samples = st.samples;
                }
            }
            let med: Vec<f64> = rates.into_iter().map(median).collect();
            print!("{:<26}", format!("{kind} {n}^3 u16, {threads}"));
            for m in &med {
                print!("{m:>14.1}");
            }
            println!("{:>14.2}{samples:>12}", med[1] / med[0]);
        }
    }
}
