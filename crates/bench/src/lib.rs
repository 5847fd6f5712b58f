//! The principal functions in this crate measure what bounds Voxcast on a machine: memory
//! bandwidth ([`memory_bandwidth`]), a cold sequential file read ([`cold_read`], after
//! [`evict`] has dropped the file from the page cache and `mincore` confirmed it), and the
//! trilinear sampling rate of a tight loop on an in-cache brick ([`sampler_throughput`]).
//!
//! Every figure in docs/benchmarks.md is reported against these limits. Benchmarks are not
//! tests: nothing here asserts a speed.

use serde::Serialize;
use std::fs::File;
use std::hint::black_box;
use std::io::Read;
use std::os::unix::io::AsRawFd;
use std::path::Path;
use std::time::Instant;
use voxcast_format::{BrickIndexer, Layout};
use voxcast_volume::isa::Isa;
use voxcast_volume::sampler::sample_brick;
use voxcast_volume::simd::sample_brick_lanes_with;
use voxcast_volume::MappedFile;

/// Median of a non-empty list.
pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Memory read bandwidth in GB/s: sums a 1 GiB buffer with `threads` threads, median of `runs`.
pub fn memory_bandwidth(threads: usize, runs: usize) -> f64 {
    let words = (1usize << 30) / 8;
    let buf: Vec<u64> = (0..words as u64).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let chunk = words / threads;
    let mut rates: Vec<f64> = (0..runs)
        .map(|_| {
            let t0 = Instant::now();
            let total: u64 = pool.install(|| {
                use rayon::prelude::*;
                buf.par_chunks(chunk)
                    .map(|c| c.iter().fold(0u64, |a, &b| a.wrapping_add(b)))
                    .sum()
            });
            black_box(total);
            (words * 8) as f64 / t0.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    median(&mut rates)
}

/// Drop a file's pages from the page cache (`posix_fadvise(DONTNEED)` after `fsync`), and return
/// the bytes still resident according to `mincore` (0 when the eviction worked).
pub fn evict(path: &Path) -> std::io::Result<u64> {
    let f = File::open(path)?;
    let _ = f.sync_all();
    // A page that is locked at that moment (in flight, or being reclaimed) is skipped by
    // DONTNEED: a few more tries, a fifth of a second apart, before reporting what stayed.
    let mut left = 0;
    for attempt in 0..5 {
        if attempt > 0 {
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
        // SAFETY: plain syscall on an open descriptor.
        let rc = unsafe { libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
        if rc != 0 {
            return Err(std::io::Error::from_raw_os_error(rc));
        }
        left = resident(path)?;
        if left == 0 {
            break;
        }
    }
    Ok(left)
}

/// Bytes of a file resident in the page cache (mincore over a fresh mapping).
pub fn resident(path: &Path) -> std::io::Result<u64> {
    let map = MappedFile::open(path).map_err(|e| std::io::Error::other(e.to_string()))?;
    Ok(map.resident_bytes(0, map.len()))
}

/// Result of a cold sequential read.
#[derive(Debug, Clone, Serialize)]
pub struct ColdRead {
    pub bytes: u64,
    pub resident_before: u64,
    pub seconds: f64,
    pub gb_per_s: f64,
}

/// Evict `path`, then read it front to back with 8 MiB `read` calls.
pub fn cold_read(path: &Path) -> std::io::Result<ColdRead> {
    let resident_before = evict(path)?;
    let mut f = File::open(path)?;
    let mut buf = vec![0u8; 8 << 20];
    let t0 = Instant::now();
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        bytes += n as u64;
    }
    let seconds = t0.elapsed().as_secs_f64();
    Ok(ColdRead {
        bytes,
        resident_before,
        seconds,
        gb_per_s: bytes as f64 / seconds / 1e9,
    })
}

/// A timed closure returning a checksum (so the work is not optimised away).
type Kernel<'a> = Box<dyn Fn() -> f32 + 'a>;

/// Samples per second of one kernel.
#[derive(Debug, Clone, Serialize)]
pub struct SamplerRate {
    pub kernel: String,
    pub layout: String,
    pub msamples_per_s: f64,
}

/// Trilinear samples/s on one in-cache 64^3 u16 brick, one thread, positions stepping along 16
/// parallel rays (coherent, like a ray caster's), median of `runs`; the scalar sampler, a tight
/// hand-inlined loop (the limit), and each vector kernel this CPU has.
pub fn sampler_throughput(runs: usize) -> Vec<SamplerRate> {
    let edge = 64usize;
    let n = edge * edge * edge;
    let data: Vec<u16> = (0..n as u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 16) as u16)
        .collect();
    let m = (edge - 1) as f32;
    let steps = 100usize;
    let mut pos = vec![([0f32; 16], [0f32; 16], [0f32; 16]); steps];
    for (s, p) in pos.iter_mut().enumerate() {
        for l in 0..16 {
            let t = s as f32 * 0.5 / 1.7;
            p.0[l] = (1.0 + t + l as f32 * 0.9).min(m);
            p.1[l] = (2.0 + t * 0.8).min(m);
            p.2[l] = (3.0 + t * 0.6 + l as f32 * 0.1).min(m);
        }
    }
    let reps = 2000;
    let samples = (reps * steps * 16) as f64;
    let mut out = Vec::new();
    for layout in [Layout::Morton, Layout::Linear] {
        let ix = BrickIndexer::new(edge as u32, layout);
        let mut kernels: Vec<(&str, Kernel)> = vec![
            (
                "scalar",
                Box::new(|| {
                    let mut acc = 0f32;
                    for _ in 0..reps {
                        for p in &pos {
                            for l in 0..16 {
                                acc += sample_brick(&data, &ix, edge, [p.0[l], p.1[l], p.2[l]]);
                            }
                        }
                    }
                    acc
                }),
            ),
            ("tight", Box::new(|| tight_loop(&data, &ix, &pos, reps))),
        ];
        // The vector kernels are `voxcast_volume::lanes::trilinear`, the sample the renderer's
        // brick loops run.
        for level in [Isa::Avx2, Isa::Avx512] {
            if level <= Isa::detect() {
                let (data, ix, pos) = (&data, &ix, &pos);
                kernels.push((
                    level.name(),
                    Box::new(move || {
                        let mut o = [0f32; 16];
                        let mut acc = 0f32;
                        for _ in 0..reps {
                            for p in pos {
                                sample_brick_lanes_with(level, data, ix, edge, &p.0, &p.1, &p.2, &mut o);
                                acc += o[0] + o[15];
                            }
                        }
                        acc
                    }),
                ));
            }
        }
        for (name, k) in &kernels {
            let mut rates: Vec<f64> = (0..runs)
                .map(|_| {
                    let t0 = Instant::now();
                    black_box(k());
                    samples / t0.elapsed().as_secs_f64() / 1e6
                })
                .collect();
            out.push(SamplerRate {
                kernel: name.to_string(),
                layout: layout.name().into(),
                msamples_per_s: median(&mut rates),
            });
        }
    }
    out
}

/// The limit: trilinear interpolation inlined by hand, no bounds checks, no clamps, with the
/// brick's tables, positions known to be inside.
fn tight_loop(data: &[u16], ix: &BrickIndexer, pos: &[([f32; 16], [f32; 16], [f32; 16])], reps: usize) -> f32 {
    let mut acc = 0f32;
    for _ in 0..reps {
        for p in pos {
            for l in 0..16 {
                let (x, y, z) = (p.0[l].min(62.0), p.1[l].min(62.0), p.2[l].min(62.0));
                let (u, v, w) = (x as usize, y as usize, z as usize);
                let (fx, fy, fz) = (x - u as f32, y - v as f32, z - w as f32);
                // SAFETY: u, v, w <= 62 so u+1 etc. index the 64-entry tables, and table sums are
                // below 64^3 = data.len().
                let at = |a: usize, b: usize, c: usize| unsafe {
                    *data.get_unchecked(
                        (ix.x().get_unchecked(a) + ix.y().get_unchecked(b) + ix.z().get_unchecked(c)) as usize,
                    ) as f32
                };
                let c00 = at(u, v, w) + (at(u + 1, v, w) - at(u, v, w)) * fx;
                let c10 = at(u, v + 1, w) + (at(u + 1, v + 1, w) - at(u, v + 1, w)) * fx;
                let c01 = at(u, v, w + 1) + (at(u + 1, v, w + 1) - at(u, v, w + 1)) * fx;
                let c11 = at(u, v + 1, w + 1) + (at(u + 1, v + 1, w + 1) - at(u, v + 1, w + 1)) * fx;
                let c0 = c00 + (c10 - c00) * fy;
                let c1 = c01 + (c11 - c01) * fy;
                acc += c0 + (c1 - c0) * fz;
            }
        }
    }
    acc
}

/// A one-line description of this machine: CPU model, cores, memory, kernel.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .next()
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|k| k.parse::<u64>().ok())
        })
        .map(|kb| format!("{:.1} GiB", kb as f64 / (1 << 20) as f64))
        .unwrap_or_default();
    let simd = Isa::detect().name();
    format!("{cpu}, {cores} cores, {mem} RAM, SIMD {simd}")
}
