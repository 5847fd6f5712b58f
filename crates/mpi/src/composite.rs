//! Sort-last compositing of premultiplied parts: radix-k over the prime factors of the rank
//! count, smallest first, so a power of two is binary swap and any other count still finishes in
//! one round per factor (3 ranks: one round of direct send among three; 6: a round of 2, then 3).
//!
//! Ranks are placed at their position in the visibility order (the "virtual rank"). In round `r`
//! with radix `k`, the ranks whose virtual ranks differ only in digit `r` (mixed radix, the
//! first round's digit lowest) form a group; each holds the composite of a block of
//! consecutive virtual ranks for the same image region, and the blocks are consecutive in the
//! digit's order, so the group's parts composite front to back by digit. The region is cut into
//! `k` pieces; the rank of digit `j` keeps piece `j`, sends the others away and composites the
//! `k` versions of its piece. After the last round every rank holds one `1/n` of the image.

use crate::error::MpiError;
use crate::transport::{tag, Transport};
use voxcast_render::partial::over;

/// The radix of each round: the prime factors of `n`, smallest first (none for one rank).
pub fn rounds(n: usize) -> Vec<usize> {
    let mut f = Vec::new();
    let mut m = n.max(1);
    let mut p = 2;
    while m > 1 {
        while m.is_multiple_of(p) {
            f.push(p);
            m /= p;
        }
        p += 1;
    }
    f
}

/// The name of the scheme for `n` ranks.
pub fn scheme(n: usize) -> String {
    let r = rounds(n);
    if r.is_empty() {
        "none (one rank)".into()
    } else if r.iter().all(|&k| k == 2) {
        format!("binary swap, {} rounds", r.len())
    } else {
        let ks: Vec<String> = r.iter().map(|k| k.to_string()).collect();
        format!("radix-k, k = {}", ks.join(" x "))
    }
}

/// Piece `j` of `k` of the range `[a, b)`.
fn piece((a, b): (usize, usize), k: usize, j: usize) -> (usize, usize) {
    (a + (b - a) * j / k, a + (b - a) * (j + 1) / k)
}

/// The range of `[0, len)` that virtual rank `v` of `n` holds after compositing.
pub fn final_region(n: usize, len: usize, v: usize) -> (usize, usize) {
    let mut region = (0, len);
    let mut stride = 1;
    for k in rounds(n) {
        region = piece(region, k, (v / stride) % k);
        stride *= k;
    }
    region
}

/// Rays as little-endian bytes.
pub fn encode(rays: &[[f32; 4]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rays.len() * 16);
    for r in rays {
        for v in r {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Rays back from [`encode`]'s bytes; `None` unless there are exactly `count`.
pub fn decode(bytes: &[u8], count: usize) -> Option<Vec<[f32; 4]>> {
    if bytes.len() != count.checked_mul(16)? {
        return None;
    }
    Some(
        bytes
            .chunks_exact(16)
            .map(|c| std::array::from_fn(|i| f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]])))
            .collect(),
    )
}

/// This rank's share of the composited frame.
#[derive(Debug, Clone)]
pub struct Composited {
    /// The range of rays (row-major index into the whole frame) it holds.
    pub region: (usize, usize),
    /// Those rays, composited over every rank.
    pub rgbt: Vec<[f32; 4]>,
    /// Bytes this rank sent.
    pub bytes_sent: u64,
}

/// Composite this rank's `part` (every ray of the frame) with the other ranks'; `order` lists
/// the ranks front to back.
pub fn composite<T: Transport>(t: &T, order: &[usize], part: Vec<[f32; 4]>) -> Result<Composited, MpiError> {
    let n = t.size();
    let v = order
        .iter()
        .position(|&r| r == t.rank())
        .ok_or_else(|| MpiError::Local(format!("rank {} is not in the visibility order", t.rank())))?;
    let mut region = (0, part.len());
    let mut data = part;
    let mut stride = 1;
    let mut bytes_sent = 0u64;
    for (round, k) in rounds(n).into_iter().enumerate() {
        let digit = (v / stride) % k;
        let base = v - digit * stride;
        let members: Vec<usize> = (0..k).map(|j| order[base + j * stride]).collect();
        let local = |(a, b): (usize, usize)| (a - region.0, b - region.0);
        let mut sends = Vec::with_capacity(k - 1);
        for (j, &m) in members.iter().enumerate() {
            if j != digit {
                let (a, b) = local(piece(region, k, j));
                let bytes = encode(&data[a..b]);
                bytes_sent += bytes.len() as u64;
                sends.push((m, bytes));
            }
        }
        let from: Vec<usize> = members
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != digit)
            .map(|(_, &m)| m)
            .collect();
        let got = t.exchange(tag::ROUND + round as i32, sends, &from)?;
        let mine = piece(region, k, digit);
        let (a, b) = local(mine);
        let count = b - a;
        let mut received = from.iter().zip(got).map(|(&rank, bytes)| {
            decode(&bytes, count).ok_or_else(|| MpiError::Protocol {
                rank,
                what: format!("round {round}: {} bytes for {count} rays", bytes.len()),
            })
        });
        // Front to back by digit: the front piece, then each one behind it.
        let mut acc: Option<Vec<[f32; 4]>> = None;
        for j in 0..k {
            let p = if j == digit {
                data[a..b].to_vec()
            } else {
                received.next().expect("one message per other member")?
            };
            match &mut acc {
                None => acc = Some(p),
                Some(front) => over(front, &p),
            }
        }
        data = acc.unwrap_or_default();
        region = mine;
        stride *= k;
    }
    Ok(Composited {
        region,
        rgbt: data,
        bytes_sent,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::LocalGroup;
    use std::time::Duration;

    #[test]
    fn rounds_are_prime_factors() {
        assert_eq!(rounds(1), Vec::<usize>::new());
        assert_eq!(rounds(8), vec![2, 2, 2]);
        assert_eq!(rounds(12), vec![2, 2, 3]);
        assert_eq!(rounds(7), vec![7]);
        assert!(scheme(4).starts_with("binary swap"));
        assert!(scheme(6).starts_with("radix-k"));
    }

    #[test]
    fn final_regions_cover_the_frame_once() {
        for n in 1..=12 {
            let mut regions: Vec<(usize, usize)> = (0..n).map(|v| final_region(n, 1000, v)).collect();
            regions.sort();
            let mut at = 0;
            for (a, b) in regions {
                assert_eq!(a, at, "{n} ranks");
                at = b;
            }
            assert_eq!(at, 1000);
        }
    }

    /// Every count and order composites to the sequential front-to-back result.
    #[test]
    fn any_count_matches_sequential_over() {
        for n in 1..=7 {
            let len = 37;
            // Rank r's part: a distinct colour and transmittance per ray.
            let part = |r: usize| -> Vec<[f32; 4]> {
                (0..len)
                    .map(|i| {
                        let t = ((r * 7 + i) % 5) as f32 / 5.0;
                        [
                            0.1 * (1.0 - t),
                            0.05 * r as f32 * (1.0 - t),
                            0.01 * i as f32 * (1.0 - t),
                            t,
                        ]
                    })
                    .collect()
            };
            // A scrambled visibility order (a permutation when 3 and n are coprime).
            let scrambled: Vec<usize> = (0..n).map(|v| (v * 3 + 1) % n).collect();
            let order = if n % 3 != 0 { scrambled } else { (0..n).rev().collect() };
            let mut want = part(order[0]);
            for &r in &order[1..] {
                over(&mut want, &part(r));
            }
            let group = LocalGroup::new(n, Duration::from_secs(10));
            let results: Vec<Composited> = std::thread::scope(|s| {
                let handles: Vec<_> = group
                    .iter()
                    .map(|t| {
                        let order = &order;
                        s.spawn(move || composite(t, order, part(t.rank())).unwrap())
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().unwrap()).collect()
            });
            let mut got = vec![[0f32; 4]; len];
            for c in &results {
                got[c.region.0..c.region.1].copy_from_slice(&c.rgbt);
            }
            for (g, w) in got.iter().zip(&want) {
                for a in 0..4 {
                    assert!((g[a] - w[a]).abs() < 1e-6, "{n} ranks: {g:?} vs {w:?}");
                }
            }
        }
    }

    #[test]
    fn a_missing_peer_times_out() {
        let group = LocalGroup::new(2, Duration::from_millis(200));
        let start = std::time::Instant::now();
        let e = composite(&group[0], &[0, 1], vec![[0.0; 4]; 8]).unwrap_err();
        assert!(matches!(e, MpiError::Timeout { peer: 1, .. }), "{e}");
        assert!(start.elapsed() < Duration::from_secs(5));
    }
}
