//! What a frame did ([`RenderStats`]), and how the integrators assemble it from their counters.

use crate::fidelity;
use crate::lanes::Isa;
use crate::packet::{Counters, NodeSet};
use crate::settings::RendererKind;
use serde::Serialize;
use std::time::Instant;
use voxcast_volume::TreeVolume;

/// Bricks touched at one level.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LevelStats {
    /// The level (0 = finest).
    pub level: usize,
    /// Distinct stored bricks read.
    pub bricks: u64,
    /// Their bytes.
    pub bytes: u64,
    /// Samples taken at this level.
    pub samples: u64,
}

/// What a frame read of one channel (several-channel frames: [`crate::render_channels`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChannelStats {
    /// The dataset's channel.
    pub channel: u32,
    /// Which dataset of the frame: 0 the main one, 1.. its overlays (in order).
    pub dataset: u32,
    /// Distinct stored bricks of it read.
    pub bricks: u64,
    /// Their bytes.
    pub bytes: u64,
}

/// What a frame did; serialisable so the CLI's `--stats` and Python share one source.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RenderStats {
    /// Wall time of the frame, prefetch included.
    pub time_s: f64,
    /// Time of the prefetch pass.
    pub prefetch_s: f64,
    /// Pixels (one primary ray each).
    pub rays: u64,
    /// Trilinear samples taken.
    pub samples: u64,
    /// `samples / time_s`.
    pub samples_per_s: f64,
    /// `time_s / rays` in microseconds.
    pub us_per_ray: f64,
    /// Per level: bricks, bytes and samples (levels with no samples omitted).
    pub levels: Vec<LevelStats>,
    /// The coarsest level sampled.
    pub max_level: usize,
    /// Mean level over samples.
    pub mean_level: f64,
    /// Nodes skipped as empty for the TF.
    pub nodes_skipped: u64,
    /// Nodes integrated in one analytic step (homogeneous or constant bricks).
    pub nodes_homogeneous: u64,
    /// Distinct stored bricks the frame read, all levels.
    pub bricks_touched: u64,
    /// Their bytes.
    pub bytes_touched: u64,
    /// The frame's brick budget in bytes (`None`: unlimited).
    pub budget_bytes: Option<u64>,
    /// Whether the budget bound: the frame needed more than it and was planned under it.
    pub budget_limited: bool,
    /// Bytes reserved from the budget (an upper bound of `bytes_touched`; 0 when it did not bind).
    pub budget_spent_bytes: u64,
    /// Times rays wanted finer data than the budget allowed.
    pub refinements_refused: u64,
    /// Time of the budget plan (probe rays), part of `prefetch_s`.
    pub plan_s: f64,
    /// Bricks the plan's probe rays read that the frame's own rays did not (not in
    /// `bricks_touched`; like prefetch, they depend on what was resident before the frame).
    pub plan_bricks: u64,
    /// Their bytes.
    pub plan_bytes: u64,
    /// Bytes the frame's per-node bookkeeping held (sets of touched, probed and allowed nodes,
    /// demand): it grows with the nodes the frame visits, not with the octree.
    pub node_state_bytes: u64,
    /// Per level, the mean opacity a ray spent in sampled bricks there (index = level).
    pub opacity_by_level: Vec<f64>,
    /// Estimated PSNR in dB against the lossless image (`None`: only exact data was used);
    /// see [`fidelity`].
    pub estimated_psnr_db: Option<f64>,
    /// The uncalibrated error proxy behind the estimate, in dB (see [`fidelity`]).
    pub error_proxy_db: Option<f64>,
    /// Bricks the frame asked the kernel for: every brick the collect pass found (lossless and
    /// level frames), or (LOD) those of the plan and of the rays that were not in memory yet.
    pub prefetched_bricks: u64,
    /// Their bytes.
    pub prefetched_bytes: u64,
    /// The renderer used.
    pub renderer: RendererKind,
    /// The instruction set of the lane loops.
    pub isa: Isa,
    /// Worker threads.
    pub threads: usize,
    /// The value range mapped to TF keys 0..1.
    pub range: [f64; 2],
    /// Per channel, for a frame of several channels (empty for one): the bricks and bytes
    /// counted in `bricks_touched` and `bytes_touched`, split by channel.
    pub channels: Vec<ChannelStats>,
    /// A volume read in place from a remote store: the frame's requests, retries, failures,
    /// bytes and time waited (`None` otherwise).
    pub requests: Option<voxcast_volume::RequestStats>,
    /// A volume read in place: its cache of decoded chunks after the frame (bytes held, the
    /// cap), and the frame's lookups found there and decoded (`None` for a dataset).
    pub decoded_chunks: Option<voxcast_volume::CacheStats>,
}

impl RenderStats {
    /// The stats as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// Per-level stats of a frame with `levels` levels: the samples its counters took at each, no
/// bricks yet (see [`count_touched`]).
pub(crate) fn level_stats(cn: &Counters, levels: usize) -> Vec<LevelStats> {
    (0..levels)
        .map(|level| LevelStats {
            level,
            bricks: 0,
            bytes: 0,
            samples: cn.level_samples[level],
        })
        .collect()
}

/// Add the stored bricks of `vol` in `touched` to `per_level`; returns their count and bytes.
pub(crate) fn count_touched(per_level: &mut [LevelStats], vol: &TreeVolume, touched: &NodeSet) -> (u64, u64) {
    let (mut bricks, mut bytes) = (0u64, 0u64);
    for i in touched.iter() {
        if let Some((l, _)) = vol.geometry().node_position(i as u64) {
            let b = vol.stored_bytes(i);
            per_level[l].bricks += 1;
            per_level[l].bytes += b;
            bricks += 1;
            bytes += b;
        }
    }
    (bricks, bytes)
}

/// The stats of a frame that started at `start`.
pub(crate) fn finish_stats(
    start: Instant,
    prefetch_s: f64,
    (w, h): (u32, u32),
    cn: &Counters,
    per_level: Vec<LevelStats>,
    prefetched: (u64, u64),
    (renderer, isa, threads, range): (RendererKind, Isa, usize, [f64; 2]),
) -> RenderStats {
    let time_s = start.elapsed().as_secs_f64();
    let rays = w as u64 * h as u64;
    let (bricks_touched, bytes_touched) = per_level.iter().fold((0, 0), |a, l| (a.0 + l.bricks, a.1 + l.bytes));
    let weighted: f64 = per_level.iter().map(|l| l.level as f64 * l.samples as f64).sum();
    let max_level = per_level
        .iter()
        .filter(|l| l.samples > 0)
        .map(|l| l.level)
        .max()
        .unwrap_or(0);
    RenderStats {
        time_s,
        prefetch_s,
        rays,
        samples: cn.samples,
        samples_per_s: cn.samples as f64 / time_s.max(1e-12),
        us_per_ray: time_s * 1e6 / rays.max(1) as f64,
        levels: per_level
            .into_iter()
            .filter(|l| l.samples > 0 || l.bricks > 0)
            .collect(),
        max_level,
        mean_level: if cn.samples > 0 {
            weighted / cn.samples as f64
        } else {
            0.0
        },
        nodes_skipped: cn.skipped,
        nodes_homogeneous: cn.homogeneous,
        bricks_touched,
        bytes_touched,
        budget_bytes: None,
        budget_limited: false,
        budget_spent_bytes: 0,
        refinements_refused: 0,
        plan_s: 0.0,
        plan_bricks: 0,
        plan_bytes: 0,
        node_state_bytes: 0,
        opacity_by_level: cn.level_opacity.iter().map(|o| o / rays.max(1) as f64).collect(),
        estimated_psnr_db: fidelity::estimate_psnr(cn.err2, rays),
        error_proxy_db: fidelity::error_proxy_db(cn.err2, rays),
        prefetched_bricks: prefetched.0,
        prefetched_bytes: prefetched.1,
        renderer,
        isa,
        threads,
        range,
        channels: Vec::new(),
        requests: None,
        decoded_chunks: None,
    }
}
