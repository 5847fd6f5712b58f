//! Read an importable volume the way the converter does (whole z-slabs of at most 64 slices, in
//! increasing z) and report the time to open, the read throughput and the peak resident memory.
//!
//! `cargo run --release -p voxcast-io --example import_bench -- INPUT [--time T] [--channel C] [--forward]`
//!
//! `--forward`: open as `voxcast convert` does (a gzip stream read as it decompresses, no
//! temporary copy); without it, as every other reader does (the copy).

use std::time::Instant;
use voxcast_io::ImportOptions;

fn peak_rss_kib() -> i64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `ru` is a properly sized out-parameter for getrusage.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    ru.ru_maxrss
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(input) = args.first() else {
        eprintln!("usage: import_bench INPUT [--time T] [--channel C] [--forward]");
        std::process::exit(2);
    };
    let mut opts = ImportOptions::default();
    let mut it = args.iter().skip(1);
    while let Some(a) = it.next() {
        if a == "--forward" {
            opts.forward = Some(voxcast_io::SlabBudget {
                brick: 64,
                budget: u64::MAX,
            });
            continue;
        }
        let v = it.next().and_then(|v| v.parse().ok());
        match a.as_str() {
            "--time" => opts.time = v,
            "--channel" => opts.channel = v,
            other => {
                eprintln!("unknown option {other}");
                std::process::exit(2);
            }
        }
    }
    let t0 = Instant::now();
    let src = match voxcast_io::open(std::path::Path::new(input), &opts) {
        Ok(Some(s)) => s,
        Ok(None) => {
            eprintln!("{input}: not a recognised format");
            std::process::exit(1);
        }
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1);
        }
    };
    let open_s = t0.elapsed().as_secs_f64();
    let d = src.dims();
    let slab = 64.min(d[2]);
    let mut buf = vec![0u8; (d[0] * d[1] * slab) as usize * src.dtype().size()];
    let t1 = Instant::now();
    let mut z = 0;
    while z < d[2] {
        let n = slab.min(d[2] - z);
        let len = (d[0] * d[1] * n) as usize * src.dtype().size();
        if let Err(e) = src.read_box([0, 0, z], [d[0], d[1], n], &mut buf[..len]) {
            eprintln!("{e}");
            std::process::exit(1);
        }
        z += n;
    }
    let read_s = t1.elapsed().as_secs_f64();
    let bytes = d.iter().product::<u64>() as f64 * src.dtype().size() as f64;
    println!(
        "{{\"input\": {input:?}, \"dims\": {d:?}, \"dtype\": \"{}\", \"spacing\": {:?}, \"open_s\": {open_s:.3}, \"read_s\": {read_s:.3}, \"read_mb_s\": {:.1}, \"peak_rss_mib\": {:.1}}}",
        src.dtype(),
        src.spacing(),
        bytes / read_s / 1e6,
        peak_rss_kib() as f64 / 1024.0
    );
}
