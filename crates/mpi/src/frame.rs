//! One parallel frame ([`render`]): the status check, each rank's part, compositing, and the
//! gather of the image and the stats at rank 0.

use crate::composite::{self, composite, decode, encode, final_region};
use crate::decompose::{brick_weights, Decomposition};
use crate::error::MpiError;
use crate::transport::{tag, Transport};
use std::time::Instant;
use voxcast_render::{
    fidelity, render_premultiplied, Camera, Image, LevelStats, Premultiplied, RenderSettings, RenderStats,
    TransferFunction,
};
use voxcast_volume::TreeVolume;

/// What the parallel part of a frame did (rank 0's view of it).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MpiStats {
    /// Ranks in the job.
    pub ranks: usize,
    /// The compositing scheme (see [`composite::scheme`]).
    pub scheme: String,
    /// Per rank: the wall time of its part.
    pub render_s: Vec<f64>,
    /// Per rank: the samples its part took (the balance, without the timing noise).
    pub samples: Vec<u64>,
    /// Per rank: the work weight of its box (the samples the view takes in its stored bricks,
    /// estimated: see [`brick_weights`]).
    pub weights: Vec<f64>,
    /// Rank 0's wall time from its part being done to the whole image: the compositing rounds,
    /// the gather and the 8-bit conversion (waiting for slower ranks included).
    pub composite_s: f64,
    /// Bytes all ranks sent while compositing and gathering.
    pub bytes_exchanged: u64,
}

/// One rank's numbers for rank 0: the summable counters of its stats and its times.
fn stats_message(s: &RenderStats, levels: usize, render_s: f64, bytes_sent: u64) -> Vec<f64> {
    let mut v = vec![
        render_s,
        bytes_sent as f64,
        s.samples as f64,
        s.nodes_skipped as f64,
        s.nodes_homogeneous as f64,
        s.prefetched_bricks as f64,
        s.prefetched_bytes as f64,
        s.plan_bricks as f64,
        s.plan_bytes as f64,
        s.node_state_bytes as f64,
        // The squared-error sum behind the fidelity proxy (inverted from it; 0 when exact).
        s.error_proxy_db.map_or(0.0, |p| s.rays as f64 * 10f64.powf(-p / 10.0)),
    ];
    for l in 0..levels {
        let ls = s.levels.iter().find(|x| x.level == l);
        v.push(ls.map_or(0.0, |x| x.bricks as f64));
        v.push(ls.map_or(0.0, |x| x.bytes as f64));
        v.push(ls.map_or(0.0, |x| x.samples as f64));
        v.push(s.opacity_by_level.get(l).copied().unwrap_or(0.0));
    }
    v
}

const STATS_FIXED: usize = 11;

/// Sum the ranks' messages into rank 0's stats.
fn sum_stats(mine: &RenderStats, all: &[Vec<f64>], levels: usize, time_s: f64) -> RenderStats {
    let sum = |i: usize| all.iter().map(|v| v[i]).sum::<f64>();
    let per_level: Vec<LevelStats> = (0..levels)
        .map(|l| LevelStats {
            level: l,
            bricks: sum(STATS_FIXED + 4 * l) as u64,
            bytes: sum(STATS_FIXED + 4 * l + 1) as u64,
            samples: sum(STATS_FIXED + 4 * l + 2) as u64,
        })
        .collect();
    let samples = sum(2) as u64;
    let weighted: f64 = per_level.iter().map(|l| l.level as f64 * l.samples as f64).sum();
    RenderStats {
        time_s,
        samples,
        samples_per_s: samples as f64 / time_s.max(1e-12),
        us_per_ray: time_s * 1e6 / mine.rays.max(1) as f64,
        max_level: per_level
            .iter()
            .filter(|l| l.samples > 0)
            .map(|l| l.level)
            .max()
            .unwrap_or(0),
        mean_level: if samples > 0 { weighted / samples as f64 } else { 0.0 },
        nodes_skipped: sum(3) as u64,
        nodes_homogeneous: sum(4) as u64,
        bricks_touched: per_level.iter().map(|l| l.bricks).sum(),
        bytes_touched: per_level.iter().map(|l| l.bytes).sum(),
        prefetched_bricks: sum(5) as u64,
        prefetched_bytes: sum(6) as u64,
        plan_bricks: sum(7) as u64,
        plan_bytes: sum(8) as u64,
        node_state_bytes: sum(9) as u64,
        opacity_by_level: (0..levels).map(|l| sum(STATS_FIXED + 4 * l + 3)).collect(),
        // Each part's error as if nothing lay in front of it: an estimate on the safe side.
        estimated_psnr_db: fidelity::estimate_psnr(sum(10), mine.rays),
        error_proxy_db: fidelity::error_proxy_db(sum(10), mine.rays),
        levels: per_level
            .into_iter()
            .filter(|l| l.samples > 0 || l.bricks > 0)
            .collect(),
        ..mine.clone()
    }
}

fn f64s_to_bytes(v: &[f64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + v.len() * 8);
    out.extend_from_slice(&(v.len() as u64).to_le_bytes());
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

/// Split a gather message into its numbers and the rest.
fn bytes_to_f64s(rank: usize, b: &[u8]) -> Result<(Vec<f64>, &[u8]), MpiError> {
    let bad = || MpiError::Protocol {
        rank,
        what: "truncated stats".into(),
    };
    let n = u64::from_le_bytes(b.get(..8).ok_or_else(bad)?.try_into().map_err(|_| bad())?) as usize;
    let end = n.checked_mul(8).and_then(|x| x.checked_add(8)).ok_or_else(bad)?;
    let body = b.get(8..end).ok_or_else(bad)?;
    let v = body
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    Ok((v, &b[end..]))
}

/// The fault tests' hook, between a rank's part and the compositing: with
/// `VOXCAST_MPI_FAULT=die:R` rank R kills itself (SIGKILL, as an out-of-memory kill would), with
/// `hang:R` it stops answering (sleeps for a day). Unset, nothing happens.
pub(crate) fn fault_hook(rank: usize) {
    let Ok(f) = std::env::var("VOXCAST_MPI_FAULT") else {
        return;
    };
    match f.split_once(':') {
        Some(("die", r)) if r.parse() == Ok(rank) => {
            // A kill the process cannot catch, like the OOM killer's.
            let _ = std::process::Command::new("kill")
                .args(["-KILL", &std::process::id().to_string()])
                .status();
            std::thread::sleep(std::time::Duration::from_secs(86_400));
        }
        Some(("hang", r)) if r.parse() == Ok(rank) => std::thread::sleep(std::time::Duration::from_secs(86_400)),
        _ => {}
    }
}

/// Report this rank's failure to rank 0 and return it.
fn fail<T: Transport>(t: &T, message: String) -> MpiError {
    if t.rank() != 0 {
        t.report_failure(&message);
    }
    MpiError::Local(message)
}

/// Render one frame on every rank of `t`: each rank opens the dataset with `open` (a failure is
/// reported by rank 0 as that rank's error), renders its box of the [`Decomposition`], and the
/// parts are composited in visibility order. Rank 0 gets the image, the stats summed over the
/// ranks (wall time: rank 0's, open to image) and the [`MpiStats`]; the other ranks get `None`.
pub fn render<T: Transport>(
    t: &T,
    open: impl FnOnce() -> Result<TreeVolume, String>,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<Option<(Image, RenderStats, MpiStats)>, MpiError> {
    let start = Instant::now();
    let vol = open();
    frame(t, vol.as_ref().map_err(|e| e.as_str()), camera, tf, settings, start)
}

/// [`render`] of a dataset every rank already has open (or failed to open, with the reason):
/// one frame of a series, as `voxcast view --mpi` renders them. The wall time counts from the
/// call.
pub fn render_opened<T: Transport>(
    t: &T,
    vol: Result<&TreeVolume, &str>,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<Option<(Image, RenderStats, MpiStats)>, MpiError> {
    frame(t, vol, camera, tf, settings, Instant::now())
}

fn frame<T: Transport>(
    t: &T,
    vol: Result<&TreeVolume, &str>,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
    start: Instant,
) -> Result<Option<(Image, RenderStats, MpiStats)>, MpiError> {
    let (rank, n) = (t.rank(), t.size());
    let others: Vec<usize> = (1..n).collect();
    // Status check: every rank has the dataset open, and the same one.
    let status = match &vol {
        Ok(v) => {
            let h = v.header();
            format!("ok {:?} {} {} {}", h.dims, h.brick, v.node_count(), h.data_bytes)
        }
        Err(e) => format!("error {e}"),
    };
    if rank == 0 {
        let statuses = t.exchange(tag::STATUS, Vec::new(), &others)?;
        let mut failure = status.strip_prefix("error ").map(|e| MpiError::Local(e.to_string()));
        for (r, s) in others.iter().zip(&statuses) {
            let s = String::from_utf8_lossy(s);
            if failure.is_some() {
                break;
            }
            if let Some(e) = s.strip_prefix("error ") {
                failure = Some(MpiError::Remote {
                    rank: *r,
                    message: e.to_string(),
                });
            } else if s != status {
                failure = Some(MpiError::Remote {
                    rank: *r,
                    message: format!("opened a different dataset ({s}; rank 0: {status})"),
                });
            }
        }
        let verdict = if failure.is_some() {
            b"stop".to_vec()
        } else {
            Vec::new()
        };
        t.exchange(
            tag::VERDICT,
            others.iter().map(|&r| (r, verdict.clone())).collect(),
            &[],
        )?;
        if let Some(f) = failure {
            return Err(f);
        }
    } else {
        t.exchange(tag::STATUS, vec![(0, status.clone().into_bytes())], &[])?;
        let verdict = t.exchange(tag::VERDICT, Vec::new(), &[0])?;
        if let Err(e) = vol {
            return Err(MpiError::Local(e.to_string()));
        }
        if !verdict[0].is_empty() {
            return Err(MpiError::CalledOff);
        }
    }
    let vol = vol.map_err(|e| MpiError::Local(e.to_string()))?;
    // Every rank cuts the same boxes from the same data: no message needed.
    let g = vol.geometry();
    let weights = brick_weights(vol, camera, tf, settings);
    let dec = Decomposition::new(g.dims(), g.brick(), g.level(0).bricks, &weights, n);
    let map = voxcast_render::WorldMap::new(vol.header(), settings);
    let order = dec.visibility_order(camera, |w| map.to_index(w));
    let part_start = Instant::now();
    let ss = settings.supersample.max(1);
    let (part, stats) = match dec.boxes[rank] {
        Some(region) => render_premultiplied(vol, camera, tf, settings, region).map_err(|e| fail(t, e.to_string()))?,
        // No bricks for this rank: an empty box renders like a crop that removes everything.
        None => render_premultiplied(vol, camera, tf, settings, [[-2.0; 3], [-1.0; 3]])
            .map_err(|e| fail(t, e.to_string()))?,
    };
    if let Some(e) = vol.read_error() {
        return Err(fail(t, format!("{e}; no image written")));
    }
    let render_s = part_start.elapsed().as_secs_f64();
    fault_hook(rank);
    let composite_start = Instant::now();
    let (rw, rh) = (part.width, part.height);
    let mine = composite(t, &order, part.rgbt)?;
    let levels = g.level_count();
    let msg = stats_message(&stats, levels, render_s, mine.bytes_sent);
    if rank != 0 {
        let mut bytes = f64s_to_bytes(&msg);
        bytes.extend_from_slice(&encode(&mine.rgbt));
        t.exchange(tag::GATHER, vec![(0, bytes)], &[])?;
        return Ok(None);
    }
    let got = t.exchange(tag::GATHER, Vec::new(), &others)?;
    let mut whole = Premultiplied::transparent(rw, rh);
    let len = whole.rgbt.len();
    whole.rgbt[mine.region.0..mine.region.1].copy_from_slice(&mine.rgbt);
    let mut all = vec![msg];
    for (&r, bytes) in others.iter().zip(&got) {
        let (numbers, rays) = bytes_to_f64s(r, bytes)?;
        if numbers.len() != all[0].len() {
            return Err(MpiError::Protocol {
                rank: r,
                what: format!("{} stats numbers, expected {}", numbers.len(), all[0].len()),
            });
        }
        let v = order.iter().position(|&x| x == r).expect("every rank is in the order");
        let (a, b) = final_region(n, len, v);
        let rays = decode(rays, b - a).ok_or_else(|| MpiError::Protocol {
            rank: r,
            what: format!("{} bytes of rays for {} rays", rays.len(), b - a),
        })?;
        whole.rgbt[a..b].copy_from_slice(&rays);
        all.push(numbers);
    }
    let img = whole.to_image(ss, settings.background);
    let bytes_sent = got.iter().map(|b| b.len() as u64).sum::<u64>() + all.iter().map(|v| v[1] as u64).sum::<u64>();
    let mpi = MpiStats {
        ranks: n,
        scheme: composite::scheme(n),
        render_s: all.iter().map(|v| v[0]).collect(),
        samples: all.iter().map(|v| v[2] as u64).collect(),
        weights: dec.weights.clone(),
        composite_s: composite_start.elapsed().as_secs_f64(),
        bytes_exchanged: bytes_sent,
    };
    let total = sum_stats(&stats, &all, levels, start.elapsed().as_secs_f64());
    Ok(Some((img, total, mpi)))
}
