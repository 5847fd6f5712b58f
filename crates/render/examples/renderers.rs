//! Scalar vs SIMD vs packlet throughput, side by side in one run (medians of interleaved runs).
//!
//! `cargo run --release -p voxcast-render --example renderers -- [DIR] [N] [RUNS]`
//! builds a N^3 u16 `ct` and `em` dataset (64^3 bricks) under DIR (default /tmp/voxcast-renderers,
//! N = 256), then renders each 256x256, lossless, with every renderer on 1 thread and on all cores.

use std::path::PathBuf;
use voxcast_render::{render, Camera, Lod, RenderSettings, RendererKind, TransferFunction};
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
    let runs: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(5);
    std::fs::create_dir_all(&dir).unwrap();
    let cores = std::thread::available_parallelism().map(|c| c.get()).unwrap_or(1);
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
            let kinds = [RendererKind::Scalar, RendererKind::Simd, RendererKind::Packlet];
            let mut rates = vec![Vec::new(); 3];
            let mut times = vec![Vec::new(); 3];
            let mut samples = [0u64; 3];
            for _ in 0..runs {
                for (k, &renderer) in kinds.iter().enumerate() {
                    let s = RenderSettings {
                        width: 256,
                        height: 256,
                        lod: Lod::Lossless,
                        renderer,
                        threads: Some(threads),
                        ..Default::default()
                    };
                    let (_, st) = render(&vol, &Camera::default(), &tf, &s).unwrap();
                    rates[k].push(st.samples_per_s / 1e6);
                    times[k].push(st.time_s);
                    samples[k] = st.samples;
                }
            }
            for (k, renderer) in kinds.iter().enumerate() {
                println!(
                    "{kind} {n}^3 u16, {threads} thread(s), {renderer:?}: median {:.1} M samples/s, {:.4} s, {} samples",
                    median(rates[k].clone()),
                    median(times[k].clone()),
                    samples[k]
                );
            }
        }
    }
}
