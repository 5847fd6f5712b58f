//! The principal function in this crate is [`render`]: it draws a [`TreeVolume`] seen by a
//! [`Camera`] through a [`TransferFunction`] under [`RenderSettings`], and returns an RGB8
//! [`Image`] and the frame's [`RenderStats`]. [`render_raw`] does the same for a plain raw file
//! (the thesis's baseline integrator).
//!
//! Everything follows the conventions of DESIGN.md section 2 (camera, rays, step, value mapping,
//! optical model, output), and `docs/rendering.md` documents every choice made beyond them.
//!
//! ```
//! use voxcast_render::{Camera, Image, RenderSettings, TransferFunction};
//! let tf = TransferFunction::preset("bone").unwrap();
//! let cam = Camera::default();
//! let settings = RenderSettings { width: 64, height: 48, ..Default::default() };
//! let ray = cam.ray(32, 24, 64, 48);
//! assert!((ray.dir[0].powi(2) + ray.dir[1].powi(2) + ray.dir[2].powi(2) - 1.0).abs() < 1e-12);
//! assert_eq!(Image::new(settings.width, settings.height).pixels.len(), 64 * 48 * 3);
//! # let _ = tf;
//! ```

// Lane loops index several arrays by the same lane on purpose: that is the shape the
// vectoriser turns into SIMD code.
#![allow(clippy::needless_range_loop)]

pub mod budget;
pub mod camera;
pub mod channels;
pub mod clip;
mod cone;
mod error;
pub mod fidelity;
mod frame;
mod gradient;
pub mod image;
mod kernel;
pub mod labels;
pub mod lanes;
pub mod modes;
mod packet;
pub mod partial;
mod raw;
pub mod settings;
pub mod shade;
mod space;
mod sparse;
mod stats;
mod tiles;
mod trace;
pub mod transfer;

pub use budget::Budget;
pub use camera::{Camera, Projection, Ray};
pub use channels::{render_channels, Layer};
pub use clip::{Clip, MAX_CLIP_PLANES};
pub use error::RenderError;
pub use image::{psnr, ssim, Image};
pub use labels::LabelTable;
pub use lanes::Isa;
pub use modes::Mode;
pub use partial::Premultiplied;
pub use settings::{
    value_range, Cancel, Lod, LodRule, RenderSettings, RendererKind, SettingsBuilder, World, SUPERSAMPLE_FACTORS,
};
pub use shade::Shading;
pub use stats::{ChannelStats, LevelStats, RenderStats};
pub use transfer::{TfTables, TransferFunction, PRESETS};

use budget::BudgetState;
use frame::Frame;
use packet::{Counters, NodeSet, Packet};
use partial::FrameOutput;
use settings::cancelled;
use stats::finish_stats;
use std::time::Instant;
use tiles::{run_tiles, with_pool};
use voxcast_format::{DType, Voxel};
use voxcast_volume::{RawVolume, TreeVolume};

/// The error allowance of [`LodRule::Both`] at quality 1: a ray may integrate a brick whose
/// estimated pixel error (see [`fidelity`]) is at most this much, divided by the quality, at
/// any level.
pub const LOD_ERROR_ALLOWANCE: f32 = 0.002;

/// The budget plan traces one probe ray per `PROBE_STRIDE^2` pixels.
const PROBE_STRIDE: u32 = 4;

/// The edge in rays of the tiles the collect pass tests nodes against (see `cone`): larger
/// tiles test fewer times, and keep more bricks beside their rays at the tile's edges.
const COLLECT_TILE: u32 = 32;

/// A frame's worker threads: the settings' choice, else all cores; but a volume whose rays wait
/// on the network while they fill bricks (a remote store) gets at least as many threads as it
/// fills bricks at once, so the core of a thread waiting on a request goes to another thread.
/// Images do not depend on the thread count.
fn frame_threads(threads: Option<usize>, vol: &TreeVolume) -> Option<usize> {
    let fills = vol.parallel_fills();
    match threads {
        None if fills > rayon::current_num_threads() => Some(fills),
        t => t,
    }
}

/// Set lane `k` of a packet from an index-space ray, then clip it.
#[inline]
fn set_lane<const N: usize>(
    pk: &mut Packet<N>,
    clip: &clip::IndexClip,
    k: usize,
    o: [f32; 3],
    d: [f32; 3],
    hi: [f32; 3],
) {
    pk.set(k, o, d, hi);
    if !clip.is_none() {
        clip.apply(pk, k);
    }
}

/// The collect pass of a fixed-level frame of `w` x `h` rays: into `set`, every stored brick its
/// rays could read if they stayed transparent (see [`trace::collect`]), in tiles of
/// [`COLLECT_TILE`] rays on the caller's rayon pool.
fn collect(f: &Frame, camera: &Camera, space: &space::Space, clip: &clip::IndexClip, [w, h]: [u32; 2], set: &NodeSet) {
    use rayon::prelude::*;
    let (tx, ty) = (w.div_ceil(COLLECT_TILE), h.div_ceil(COLLECT_TILE));
    (0..tx * ty).into_par_iter().for_each(|i| {
        if cancelled(&f.settings.cancel) {
            return;
        }
        let (x, y) = ((i % tx) * COLLECT_TILE, (i / tx) * COLLECT_TILE);
        let tile = [x, y, (x + COLLECT_TILE).min(w), (y + COLLECT_TILE).min(h)];
        let cone = cone::TileCone::new(camera, space, tile, w, h);
        trace::collect(f, &cone, clip, f.top, [0; 3], set);
    });
}

/// Whether a frame is an LOD DVR frame (planned, see [`budget`]).
fn dvr_lod(settings: &RenderSettings) -> bool {
    settings.mode == Mode::Dvr && matches!(settings.lod, Lod::Quality(_))
}

/// Render a tree volume. The voxel type is dispatched once here to monomorphic code.
pub fn render(
    vol: &TreeVolume,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<(Image, RenderStats), RenderError> {
    settings.validate_for(vol.geometry().level_count())?;
    with_store_stats(&[vol], || match vol.header().dtype {
        DType::U8 => render_typed::<u8, Image>(vol, camera, tf, settings),
        DType::I8 => render_typed::<i8, Image>(vol, camera, tf, settings),
        DType::U16 => render_typed::<u16, Image>(vol, camera, tf, settings),
        DType::I16 => render_typed::<i16, Image>(vol, camera, tf, settings),
        DType::U32 => render_typed::<u32, Image>(vol, camera, tf, settings),
        DType::F32 => render_typed::<f32, Image>(vol, camera, tf, settings),
    })
}

/// Run `frame` over `vols` and add to its stats what the volumes read in place asked of their
/// stores meanwhile (requests; decoded chunks), summed over the distinct volumes.
pub(crate) fn with_store_stats<R>(
    vols: &[&TreeVolume],
    frame: impl FnOnce() -> Result<(R, RenderStats), RenderError>,
) -> Result<(R, RenderStats), RenderError> {
    let mut vols = vols.to_vec();
    vols.sort_by_key(|v| *v as *const TreeVolume);
    vols.dedup_by(|a, b| std::ptr::eq(*a, *b));
    let before: Vec<_> = vols.iter().map(|v| (v.request_stats(), v.cache_stats())).collect();
    let (out, mut stats) = frame()?;
    for (v, (req, cache)) in vols.iter().zip(before) {
        if let Some(d) = v.request_stats().zip(req).map(|(now, b)| now.since(&b)) {
            let t = stats.requests.get_or_insert_with(Default::default);
            t.requests += d.requests;
            t.retries += d.retries;
            t.failures += d.failures;
            t.bytes += d.bytes;
            t.waited_s += d.waited_s;
        }
        if let Some((now, b)) = v.cache_stats().zip(cache) {
            let t = stats.decoded_chunks.get_or_insert_with(Default::default);
            t.held_bytes += now.held_bytes;
            t.cap_bytes += now.cap_bytes;
            t.hits += now.hits - b.hits;
            t.misses += now.misses - b.misses;
        }
    }
    Ok((out, stats))
}

/// The tables of a label dataset with header `h` colouring the ids of `range` (`[lo, hi]`,
/// widened to whole ids; default the dataset's own ids; at most [`labels::MAX_LABEL_SPAN`]
/// consecutive ids) with `table`, and the value range they cover.
pub(crate) fn label_tables(
    range: Option<[f64; 2]>,
    h: &voxcast_format::Header,
    table: &LabelTable,
) -> Result<([f64; 2], TfTables), RenderError> {
    let range = match range {
        Some(r) => r,
        None if h.value_min <= h.value_max => [h.value_min, h.value_max],
        None => [0.0, 0.0],
    };
    let (lo, hi) = (range[0].floor(), range[1].ceil());
    if hi - lo >= labels::MAX_LABEL_SPAN as f64 {
        return Err(RenderError::Invalid(format!(
            "label ids span {lo}..={hi}, but one frame colours at most {} consecutive ids: choose them with --range LO,HI",
            labels::MAX_LABEL_SPAN
        )));
    }
    let tables = TfTables::labels(table, lo as i64);
    Ok(([tables.lo, tables.hi], tables))
}

/// The maps between world and level-0 index coordinates that the frames of a volume with header
/// `h` trace under `settings` (`settings.world`: the index grid scaled by its spacing, or the
/// dataset's affine; DESIGN.md section 2). A sort-last renderer orders and weighs its boxes by
/// them.
#[derive(Debug, Clone, Copy)]
pub struct WorldMap(space::Space);

impl WorldMap {
    pub fn new(h: &voxcast_format::Header, settings: &RenderSettings) -> WorldMap {
        WorldMap(frame::frame_space(h, settings))
    }

    /// The level-0 index point at world point `w`.
    pub fn to_index(&self, w: [f64; 3]) -> [f64; 3] {
        self.0.index_point(w)
    }

    /// The world point at level-0 index point `i`.
    pub fn to_world(&self, i: [f64; 3]) -> [f64; 3] {
        self.0.world_point(i)
    }
}

/// Render the part of a tree volume inside the level-0 index box `region` (`[lo, hi]`, voxel
/// units) as a [`Premultiplied`] frame at ray resolution, for sort-last compositing: the rays are
/// clipped to the box like a crop box (intersected with the settings' own), on the same sample
/// grid as the whole frame, and the background is left out. Boxes that partition the volume
/// along axis planes composite with [`partial::over`] in visibility order into the whole
/// frame; see `docs/mpi.md` for what differs (early termination and the opacity part of LOD
/// start afresh in each box).
pub fn render_premultiplied(
    vol: &TreeVolume,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
    region: [[f64; 3]; 2],
) -> Result<(Premultiplied, RenderStats), RenderError> {
    settings.validate_for(vol.geometry().level_count())?;
    let [mut lo, mut hi] = region;
    if let Some([clo, chi]) = settings.clip.crop {
        for a in 0..3 {
            lo[a] = lo[a].max(clo[a]);
            hi[a] = hi[a].min(chi[a]);
        }
    }
    // A box the crop leaves empty (or NaN) traces no ray: a crop outside the volume.
    if (0..3).any(|a| lo[a] >= hi[a] || lo[a].is_nan() || hi[a].is_nan()) {
        (lo, hi) = ([-2.0; 3], [-1.0; 3]);
    }
    let part = RenderSettings {
        background: [0.0; 3],
        clip: Clip {
            crop: Some([lo, hi]),
            ..settings.clip.clone()
        },
        ..settings.clone()
    };
    match vol.header().dtype {
        DType::U8 => render_typed::<u8, Premultiplied>(vol, camera, tf, &part),
        DType::I8 => render_typed::<i8, Premultiplied>(vol, camera, tf, &part),
        DType::U16 => render_typed::<u16, Premultiplied>(vol, camera, tf, &part),
        DType::I16 => render_typed::<i16, Premultiplied>(vol, camera, tf, &part),
        DType::U32 => render_typed::<u32, Premultiplied>(vol, camera, tf, &part),
        DType::F32 => render_typed::<f32, Premultiplied>(vol, camera, tf, &part),
    }
}

fn render_typed<T: Voxel, O: FrameOutput>(
    vol: &TreeVolume,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<(O, RenderStats), RenderError> {
    let start = Instant::now();
    // A volume read in place takes the value ranges learned by the frames before (a no-op for
    // a dataset), so this frame skips what they found empty.
    vol.refresh_ranges();
    // The frame's budget, resolved once (`auto` reads the memory available now). A volume read
    // in place keeps its caches of decoded chunks within a share of it.
    let budget = settings.budget.resolve();
    vol.set_budget(budget);
    // Gradient-magnitude opacity makes flat (homogeneous) regions transparent, so they must be
    // sampled (their gradient is zero) rather than integrated in one step at full extinction.
    let adjusted;
    let settings = if settings.shading.is_some_and(|s| s.gradient_opacity) && settings.homogeneous {
        adjusted = RenderSettings {
            homogeneous: false,
            ..settings.clone()
        };
        &adjusted
    } else {
        settings
    };
    let h = vol.header();
    let (range, tables) = if h.labels {
        // Ids from `--range`'s low end (default the smallest id).
        label_tables(settings.range, h, &settings.labels.clone().unwrap_or_default())?
    } else {
        // A channel's own range (the header's for a single-channel dataset).
        let range = value_range(settings, tf, h.dtype, vol.value_range());
        (range, TfTables::new(tf, range[0], range[1], settings.preintegration))
    };
    let space = frame::frame_space(h, settings);
    let clip = clip::IndexClip::new(&settings.clip, &space);
    let isa = settings.isa.map(Isa::capped).unwrap_or_else(Isa::detect);
    let levels = vol.geometry().level_count();
    let touched = NodeSet::new(vol.node_count());
    let probed = NodeSet::new(if settings.mode == Mode::Dvr {
        vol.node_count()
    } else {
        0
    });
    // The bricks an LOD frame asked for: its plan's, then those its rays met out of memory.
    let asked = NodeSet::new(if settings.prefetch { vol.node_count() } else { 0 });
    let (w, hgt) = (settings.width, settings.height);
    // Rays are traced at the supersampled resolution.
    let ss = settings.supersample;
    let (rw, rh) = (w * ss, hgt * ss);
    let unbudgeted = Frame::new(vol, &tables, range, settings, isa, &space, camera, rh, &touched);
    let cam_frame = camera.frame();
    let empty = space.max_extent <= 0.0;
    // Rays outside the pixels that can see the volume box (within the crop box) stay unset:
    // transparent, as if set and missing (a part of a sort-last frame sees a part of the image).
    let seen = {
        let (mut lo, mut hi): ([f64; 3], [f64; 3]) = ([0.0; 3], space.hi.map(|v| v as f64));
        if let Some([clo, chi]) = settings.clip.crop {
            lo = std::array::from_fn(|a| lo[a].max(clo[a]));
            hi = std::array::from_fn(|a| hi[a].min(chi[a]));
        }
        cone::pixel_rect(camera, &space, [lo, hi], rw, rh)
    };
    // `stride` > 1 traces one probe ray per stride x stride rays (the budget plan).
    let setup = |pk_set: &mut dyn FnMut(usize, [f32; 3], [f32; 3]), pixels: &[(u32, u32)], stride: u32| {
        let (pw, ph) = (rw.div_ceil(stride), rh.div_ceil(stride));
        for (k, &(x, y)) in pixels.iter().enumerate() {
            if x < pw && y < ph && !empty {
                let (px, py) = (
                    (x * stride + stride / 2).min(rw - 1),
                    (y * stride + stride / 2).min(rh - 1),
                );
                if px < seen[0] || px >= seen[2] || py < seen[1] || py >= seen[3] {
                    continue;
                }
                let (o, d) = space.index_ray(&camera.ray_with(&cam_frame, px, py, rw, rh));
                pk_set(k, o, d);
            }
        }
    };
    // The budget steers DVR's traversal; the other modes read their level unbudgeted.
    let dvr = settings.mode == Mode::Dvr;
    let limit = if dvr { budget } else { None };
    // An LOD frame is always planned (see `budget`): under the budget, so it never reads more
    // than that, and so it prefetches what its rays will use at the levels they use.
    let lod = dvr_lod(settings) && !empty;
    // A fixed-level frame can bind only when the dataset holds more than the budget.
    let binds_possible = !lod && limit.is_some_and(|lim| h.data_bytes > lim);
    // Collect pass of a fixed-level frame: every brick it could read, rays assumed transparent.
    // It bounds the frame's need, so a budget at least that large cannot bind.
    let run_collect = !empty && !lod && (settings.prefetch || binds_possible);
    let bg = settings.background;
    macro_rules! shade_with {
        ($frame:expr, $n:literal, $w:literal, $stride:expr) => {
            |pixels: &[(u32, u32)], colors: &mut [[f32; 4]], cn: &mut Counters| {
                let frame = $frame;
                let mut pk = Packet::<$n>::new();
                setup(
                    &mut |k, o, d| set_lane(&mut pk, &clip, k, o, d, space.hi),
                    pixels,
                    $stride,
                );
                if settings.mode == Mode::Dvr {
                    trace::trace::<T, $n, $w>(frame, &mut pk, cn);
                } else {
                    modes::trace::<T, $n>(frame, &mut pk, cn);
                }
                for k in 0..$n {
                    // Colour over the background, then the transmittance (premultiplied output).
                    colors[k] = std::array::from_fn(|a| {
                        if a < 3 {
                            pk.c[a][k] + pk.trans[k] * bg[a]
                        } else {
                            pk.trans[k]
                        }
                    });
                    cn.err2 += (pk.err[k] as f64).powi(2);
                }
            }
        };
    }
    // One pool for the whole frame: collect, plan, prefetch and the rays.
    let (frame_result, threads) = with_pool(frame_threads(settings.threads, vol), || {
        let prefetch_start = Instant::now();
        let candidates = NodeSet::new(if run_collect { vol.node_count() } else { 0 });
        if run_collect {
            collect(&unbudgeted, camera, &space, &clip, [rw, rh], &candidates);
        }
        let need: u64 = candidates.iter().map(|i| vol.stored_bytes(i)).sum();
        // An LOD frame's need is not known before it runs (coarse bricks may come on top of fine
        // ones), so its budget binds whenever the dataset holds more than the budget.
        let (binds, budget_state) = if lod {
            let binds = limit.is_some_and(|lim| h.data_bytes > lim);
            (
                binds,
                Some(BudgetState::new(vol, limit.filter(|_| binds).unwrap_or(u64::MAX))),
            )
        } else {
            let binds = binds_possible && limit.is_some_and(|lim| need > lim);
            (binds, binds.then(|| BudgetState::new(vol, limit.unwrap_or(u64::MAX))))
        };
        let frame = Frame {
            budget: budget_state.as_ref(),
            ask: (budget_state.is_some() && settings.prefetch).then_some(&asked),
            ..unbudgeted
        };
        // Probe rays count their bricks apart: the stats report what the frame's own rays read
        // (the same cold or warm), and what only the plan read.
        let probe_frame = Frame {
            touched: &probed,
            ..frame
        };
        // The budget plan: probe rays refine the most visible nodes first, round after round.
        let plan_start = Instant::now();
        if let Some(bs) = &budget_state {
            let (pw, ph) = (rw.div_ceil(PROBE_STRIDE), rh.div_ceil(PROBE_STRIDE));
            for _ in 0..levels {
                if cancelled(&settings.cancel) {
                    break;
                }
                let _ = if isa.width() == 16 {
                    run_tiles(
                        pw,
                        ph,
                        1,
                        16,
                        1,
                        levels,
                        &settings.cancel,
                        shade_with!(&probe_frame, 16, 16, PROBE_STRIDE),
                    )
                } else {
                    run_tiles(
                        pw,
                        ph,
                        1,
                        8,
                        1,
                        levels,
                        &settings.cancel,
                        shade_with!(&probe_frame, 8, 8, PROBE_STRIDE),
                    )
                };
                let new = bs.refine_by_demand(vol, &tables);
                // A plan made only to prefetch stops where the data is already in memory (a
                // warm frame pays one probe round); the rays ask for the rest as they meet it.
                if new.is_empty() || (!binds && new.iter().all(|&i| vol.is_resident(i))) {
                    break;
                }
                if settings.prefetch {
                    let cold: Vec<usize> = new.into_iter().filter(|&i| !vol.is_resident(i)).collect();
                    vol.prefetch_nodes(&cold);
                    for &i in &cold {
                        asked.insert(i);
                    }
                }
            }
            bs.set_on_demand(true);
        }
        let plan_s = if budget_state.is_some() {
            plan_start.elapsed().as_secs_f64()
        } else {
            0.0
        };
        // Prefetch what the frame will read: every candidate, or (LOD) the plan's bricks not yet
        // in memory, asked for round by round above, and then the rest as the rays meet them.
        let prefetched = match (&budget_state, settings.prefetch) {
            (None, true) => {
                let all: Vec<usize> = candidates.iter().collect();
                vol.prefetch_nodes(&all);
                Some(all)
            }
            _ => None,
        };
        let prefetch_s = prefetch_start.elapsed().as_secs_f64();
        let c = &settings.cancel;
        let (img, cn) = match (settings.renderer, isa.width()) {
            (RendererKind::Scalar, _) => O::run(w, hgt, ss, 1, 1, levels, c, shade_with!(&frame, 1, 1, 1)),
            (RendererKind::Simd, 16) => O::run(w, hgt, ss, 16, 1, levels, c, shade_with!(&frame, 16, 16, 1)),
            (RendererKind::Simd, _) => O::run(w, hgt, ss, 8, 1, levels, c, shade_with!(&frame, 8, 8, 1)),
            (RendererKind::Packlet, 16) => O::run(w, hgt, ss, 8, 8, levels, c, shade_with!(&frame, 64, 16, 1)),
            (RendererKind::Packlet, _) => O::run(w, hgt, ss, 8, 8, levels, c, shade_with!(&frame, 64, 8, 1)),
        };
        let refused = budget_state
            .as_ref()
            .map_or(0, |bs| bs.refused.load(std::sync::atomic::Ordering::Relaxed));
        let spent = budget_state.as_ref().filter(|_| binds).map(|bs| (bs.spent(), refused));
        let state_bytes = candidates.allocated_bytes() + budget_state.as_ref().map_or(0, |bs| bs.allocated_bytes());
        (img, cn, prefetched, plan_s, prefetch_s, spent, state_bytes)
    })?;
    let (img, cn, prefetched, plan_s, prefetch_s, spent, state_bytes) = frame_result;
    if cancelled(&settings.cancel) {
        return Err(RenderError::Cancelled);
    }
    // Per-level brick and byte counts from the set of touched nodes.
    let mut per_level = stats::level_stats(&cn, levels);
    stats::count_touched(&mut per_level, vol, &touched);
    let prefetched = prefetched.unwrap_or_else(|| asked.iter().collect());
    let prefetched_bricks = prefetched.len() as u64;
    let plan_only: Vec<usize> = probed.iter().filter(|&i| !touched.contains(i)).collect();
    let mut stats = finish_stats(
        start,
        prefetch_s,
        (rw, rh),
        &cn,
        per_level,
        (prefetched_bricks, prefetched.iter().map(|&i| vol.stored_bytes(i)).sum()),
        (settings.renderer, isa, threads, range),
    );
    stats.budget_bytes = limit;
    stats.plan_s = plan_s;
    stats.plan_bricks = plan_only.len() as u64;
    stats.plan_bytes = plan_only.iter().map(|&i| vol.stored_bytes(i)).sum();
    stats.node_state_bytes = state_bytes + touched.allocated_bytes() + probed.allocated_bytes();
    if let Some((bytes, refused)) = spent {
        stats.budget_limited = true;
        stats.budget_spent_bytes = bytes;
        stats.refinements_refused = refused;
    }
    Ok((img, stats))
}

/// Render a raw file directly (the thesis's baseline): every ray samples the row-major volume
/// at level 0, no skipping, one ray at a time. `spacing` is the voxel size.
pub fn render_raw(
    vol: &RawVolume,
    spacing: [f64; 3],
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<(Image, RenderStats), RenderError> {
    // A raw volume has one level.
    settings.validate_for(1)?;
    if settings.mode != Mode::Dvr || settings.shading.is_some() || !settings.clip.is_none() || settings.supersample != 1
    {
        return Err(RenderError::Invalid(
            "the raw renderer draws unshaded, unclipped, one-ray-per-pixel DVR only: convert the volume for modes, shading, clipping or supersampling"
                .into(),
        ));
    }
    if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(RenderError::Invalid(format!(
            "spacing {spacing:?} must be finite and positive"
        )));
    }
    match vol.dtype() {
        DType::U8 => raw::render::<u8>(vol, spacing, camera, tf, settings),
        DType::I8 => raw::render::<i8>(vol, spacing, camera, tf, settings),
        DType::U16 => raw::render::<u16>(vol, spacing, camera, tf, settings),
        DType::I16 => raw::render::<i16>(vol, spacing, camera, tf, settings),
        DType::U32 => raw::render::<u32>(vol, spacing, camera, tf, settings),
        DType::F32 => raw::render::<f32>(vol, spacing, camera, tf, settings),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
    use voxcast_volume::generate::{Generator, Kind};

    /// The collect pass keeps every stored level-0 brick that a ray of the frame meets inside
    /// its visible part (brute force: every ray against every brick's box), for perspective and
    /// orthographic views, an eye inside the volume, a crop box with a clip plane, and image
    /// sizes that leave part tiles; and it keeps few bricks beside them.
    #[test]
    fn collect_keeps_every_brick_a_ray_meets() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ct");
        let g = Generator::new(Kind::Ct, [96, 80, 72], DType::U16, 5).unwrap();
        let opts = ConvertOptions {
            brick: 16,
            threads: Some(1),
            ..Default::default()
        };
        convert(&g, &out, &opts, &NoProgress).unwrap();
        let vol = TreeVolume::open(&out).unwrap();
        let tf = TransferFunction::preset("bone").unwrap();
        let cameras = [
            Camera::orbit(30.0, 20.0, 2.2, [0.0; 3], 35.0),
            Camera::orbit(200.0, -50.0, 1.3, [0.1, 0.0, 0.0], 60.0),
            Camera {
                projection: Projection::Orthographic,
                ..Camera::orbit(110.0, 35.0, 2.0, [0.0; 3], 35.0)
            },
            Camera {
                eye: [0.1, -0.15, 0.05],
                target: [0.4, 0.3, -0.2],
                ..Camera::default()
            },
        ];
        let clips = [
            Clip::default(),
            Clip {
                crop: Some([[10.0, 20.5, 0.0], [70.0, 75.0, 60.0]]),
                planes: vec![[0.3, -1.0, 0.2, 0.05]],
            },
        ];
        let geometry = vol.geometry();
        let nb = geometry.level(0).bricks;
        for (c, cam) in cameras.iter().enumerate() {
            for clip_settings in &clips {
                for (w, h) in [(64, 64), (77, 45)] {
                    let settings = RenderSettings {
                        width: w,
                        height: h,
                        lod: Lod::Lossless,
                        clip: clip_settings.clone(),
                        ..Default::default()
                    };
                    let hd = vol.header();
                    let range = value_range(&settings, &tf, hd.dtype, vol.value_range());
                    let tables = TfTables::new(&tf, range[0], range[1], settings.preintegration);
                    let space = frame::frame_space(hd, &settings);
                    let clip = clip::IndexClip::new(&settings.clip, &space);
                    let touched = NodeSet::new(vol.node_count());
                    let f = Frame::new(&vol, &tables, range, &settings, Isa::detect(), &space, cam, h, &touched);
                    let set = NodeSet::new(vol.node_count());
                    collect(&f, cam, &space, &clip, [w, h], &set);
                    let cf = cam.frame();
                    let mut met = std::collections::BTreeSet::new();
                    for py in 0..h {
                        for px in 0..w {
                            let (o, d) = space.index_ray(&cam.ray_with(&cf, px, py, w, h));
                            let mut pk = Packet::<1>::new();
                            set_lane(&mut pk, &clip, 0, o, d, space.hi);
                            for z in 0..nb[2] {
                                for y in 0..nb[1] {
                                    for x in 0..nb[0] {
                                        let i = geometry.node_index(0, [x, y, z]) as usize;
                                        let node = vol.node(i);
                                        let (lo, hi) = geometry.brick_box(0, [x, y, z]);
                                        let (a, b) = pk.interval(0, lo.map(|v| v as f32), hi.map(|v| v as f32));
                                        if a < b
                                            && !node.is_constant()
                                            && !node.is_homogeneous()
                                            && tables.max_sigma(node.range_min, node.range_max) > 0.0
                                        {
                                            met.insert(i);
                                        }
                                    }
                                }
                            }
                        }
                    }
                    let what = format!("camera {c}, {clip_settings:?}, {w}x{h}");
                    assert!(met.len() > 4, "{what}: the view must meet bricks");
                    for i in &met {
                        assert!(set.contains(*i), "{what}: brick node {i} was met but not collected");
                    }
                    let kept = set.iter().count();
                    assert!(
                        kept <= met.len() * 5 / 4 + 4,
                        "{what}: {kept} collected for {} met",
                        met.len()
                    );
                }
            }
        }
    }
}
