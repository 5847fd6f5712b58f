//! In-cache trilinear sampling throughput of one 64^3 u16 brick: the scalar sampler against the
//! vectorised one at every kernel level this CPU has. Positions walk along rays (coherent).
//!
//! `cargo run --release -p voxcast-volume --example sampler_throughput`

use std::hint::black_box;
use std::time::Instant;
use voxcast_format::{BrickIndexer, Layout};
use voxcast_volume::sampler::sample_brick;
use voxcast_volume::simd::{sample_brick_lanes_with, SimdLevel};

fn main() {
    let edge = 64usize;
    let n = edge * edge * edge;
    let data: Vec<u16> = (0..n as u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 16) as u16)
        .collect();
    let m = (edge - 1) as f32;
    // 16 parallel rays crossing the brick diagonally, 0.5 voxel apart along the ray.
    let steps = 100usize;
    let mut xs = vec![[0f32; 16]; steps];
    let mut ys = vec![[0f32; 16]; steps];
    let mut zs = vec![[0f32; 16]; steps];
    for s in 0..steps {
        for l in 0..16 {
            let t = s as f32 * 0.5 / 1.7;
            xs[s][l] = (1.0 + t + l as f32 * 0.9).min(m);
            ys[s][l] = (2.0 + t * 0.8).min(m);
            zs[s][l] = (3.0 + t * 0.6 + l as f32 * 0.1).min(m);
        }
    }
    for layout in [Layout::Morton, Layout::Linear] {
        let ix = BrickIndexer::new(edge as u32, layout);
        let reps = 4000;
        let samples = (reps * steps * 16) as f64;
        let mut results = Vec::new();
        for trial in 0..5 {
            let t0 = Instant::now();
            let mut acc = 0f32;
            for _ in 0..reps {
                for s in 0..steps {
                    for l in 0..16 {
                        acc += sample_brick(&data, &ix, edge, [xs[s][l], ys[s][l], zs[s][l]]);
                    }
                }
            }
            black_box(acc);
            let scalar = samples / t0.elapsed().as_secs_f64() / 1e6;
            let mut row = vec![("scalar", scalar)];
            for level in [SimdLevel::Avx2, SimdLevel::Avx512] {
                if level > SimdLevel::detect() {
                    continue;
                }
                let t0 = Instant::now();
                let mut out = [0f32; 16];
                let mut acc = 0f32;
                for _ in 0..reps {
                    for s in 0..steps {
                        sample_brick_lanes_with(level, &data, &ix, edge, &xs[s], &ys[s], &zs[s], &mut out);
                        acc += out[0] + out[15];
                    }
                }
                black_box(acc);
                row.push((level.name(), samples / t0.elapsed().as_secs_f64() / 1e6));
            }
            let _ = trial;
            results.push(row);
        }
        // Median over trials per kernel.
        for k in 0..results[0].len() {
            let mut v: Vec<f64> = results.iter().map(|r| r[k].1).collect();
            v.sort_by(|a, b| a.partial_cmp(b).unwrap());
            println!(
                "{layout:?} {:>7}: {:7.1} M samples/s (median of 5)",
                results[0][k].0, v[2]
            );
        }
    }
}
