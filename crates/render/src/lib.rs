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
pub mod clip;
pub mod fidelity;
pub mod image;
mod kernel;
pub mod lanes;
pub mod modes;
mod raw;
pub mod shade;
mod sparse;
mod trace;
pub mod transfer;

pub use budget::Budget;
pub use camera::{Camera, Projection, Ray};
pub use clip::{Clip, MAX_CLIP_PLANES};
pub use image::{psnr, ssim, Image};
pub use lanes::Isa;
pub use modes::Mode;
pub use shade::Shading;
pub use transfer::{TfTables, TransferFunction, PRESETS};

use budget::BudgetState;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use thiserror::Error;
use trace::{Counters, Frame, NodeSet, Packet};
use voxcast_format::{DType, Voxel};
use voxcast_volume::{RawVolume, TreeVolume, VolumeError};

/// Errors of the rendering layer.
#[derive(Debug, Error)]
pub enum RenderError {
    /// A transfer function file or preset could not be used.
    #[error("transfer function: {0}")]
    TransferFunction(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// PNG encoding or decoding failed.
    #[error("png: {0}")]
    Png(String),
    /// A setting is out of range.
    #[error("{0}")]
    Invalid(String),
    /// The volume layer failed.
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// The frame was cancelled through [`RenderSettings::cancel`].
    #[error("render cancelled")]
    Cancelled,
}

/// How each ray picks its level.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Lod {
    /// Equation 4.3, `L = min(-log2(1 - alpha) * q, L_max)`, with `q = 1 / Q`: a larger `Q`
    /// keeps rays at fine levels longer, so the image gets better as `Q` grows.
    Quality(f32),
    /// Level 0 everywhere.
    Lossless,
    /// One uniform level everywhere (the trivial-downsampling baseline).
    Level(usize),
}

/// Which rule picks the level of an LOD frame ([`Lod::Quality`]); see docs/rendering.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum LodRule {
    /// Footprint and opacity together (the default): a ray integrates a coarse brick when the
    /// opacity rule or the pixel footprint allows its level (the coarser of the two), or when
    /// the brick's stored error seen through the TF is below an allowance tied to the quality.
    #[default]
    Both,
    /// The thesis's equation 4.3 alone.
    Opacity,
    /// The pixel footprint alone: the coarsest level whose voxel fits in the pixel's cone.
    Footprint,
}

impl std::str::FromStr for LodRule {
    type Err = RenderError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "both" => Ok(LodRule::Both),
            "opacity" => Ok(LodRule::Opacity),
            "footprint" => Ok(LodRule::Footprint),
            _ => Err(RenderError::Invalid(format!(
                "unknown LOD rule '{s}' (both, opacity or footprint)"
            ))),
        }
    }
}

/// The error allowance of [`LodRule::Both`] at quality 1: a ray may integrate a brick whose
/// estimated pixel error (see [`fidelity`]) is at most this much, divided by the quality, at
/// any level.
pub const LOD_ERROR_ALLOWANCE: f32 = 0.002;

/// Supersampling factors [`RenderSettings::supersample`] accepts (they divide the 32-pixel tile).
pub const SUPERSAMPLE_FACTORS: [u32; 4] = [1, 2, 4, 8];

/// Which renderer groups rays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RendererKind {
    /// One ray at a time.
    Scalar,
    /// A vector of horizontally adjacent rays (16 with AVX-512, 8 otherwise).
    Simd,
    /// An 8x8 tile of rays traversing together, integrated one vector at a time.
    Packlet,
}

impl std::str::FromStr for RendererKind {
    type Err = RenderError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "scalar" => Ok(RendererKind::Scalar),
            "simd" => Ok(RendererKind::Simd),
            "packlet" => Ok(RendererKind::Packlet),
            _ => Err(RenderError::Invalid(format!(
                "unknown renderer '{s}' (scalar, simd or packlet)"
            ))),
        }
    }
}

/// Everything about a frame except the volume, camera and transfer function.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RenderSettings {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Step in units of the finest voxel's smallest edge (default 0.5).
    pub step: f32,
    /// Early ray termination: stop once transmittance falls below this (default 0.01; 0 = never).
    pub termination: f32,
    /// Level of detail.
    pub lod: Lod,
    /// How an LOD frame picks levels (default: footprint and opacity together).
    pub lod_rule: LodRule,
    /// Shifts the footprint level by this many levels (negative is sharper; default 0).
    pub lod_bias: f32,
    /// K x K rays per pixel, box-filtered in linear colour before the 8-bit rounding (1, 2, 4
    /// or 8; default 1): the reference of what a pixel should show.
    pub supersample: u32,
    /// Ray grouping.
    pub renderer: RendererKind,
    /// Use the pre-integration table (default) or point-sample the TF.
    pub preintegration: bool,
    /// Background colour added behind the remaining transmittance.
    pub background: [f32; 3],
    /// Worker threads (`None`: all cores).
    pub threads: Option<usize>,
    /// Value range mapped to TF keys 0..1 (`None`: DESIGN.md's default).
    pub range: Option<[f64; 2]>,
    /// Skip nodes whose TF is zero on their value range.
    pub skip_empty: bool,
    /// Integrate homogeneous regions in one analytic step.
    pub homogeneous: bool,
    /// Step 2^l times further in a level-l brick.
    pub level_step: bool,
    /// Prefetch the frame's bricks (madvise WILLNEED) before the rays run.
    pub prefetch: bool,
    /// Force an instruction set (`None`: the best detected).
    pub isa: Option<Isa>,
    /// Cap on the bytes of bricks the frame may read (default [`Budget::Auto`]); once spent,
    /// rays integrate coarser bricks already within it (see [`budget`]). DVR only: the other
    /// modes read level 0 (or `Lod::Level`) unbudgeted.
    pub budget: Budget,
    /// What each ray computes (default DVR).
    pub mode: Mode,
    /// Gradient shading (`None`: unshaded DVR; an isosurface is always shaded, with
    /// [`Shading::default`] when this is `None`).
    pub shading: Option<Shading>,
    /// Crop box and clip planes.
    pub clip: Clip,
    /// Set this flag from another thread to stop the frame early: `render` then returns
    /// [`RenderError::Cancelled`] (tiles not yet started are skipped, so it stops within a tile).
    #[serde(skip)]
    pub cancel: Option<Cancel>,
}

/// A shared flag that cancels a render in flight (see [`RenderSettings::cancel`]).
#[derive(Debug, Clone, Default)]
pub struct Cancel(pub std::sync::Arc<std::sync::atomic::AtomicBool>);

impl Cancel {
    /// A fresh, unset flag.
    pub fn new() -> Cancel {
        Cancel::default()
    }
    /// Ask the render to stop.
    pub fn cancel(&self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
    }
    /// Whether the render was asked to stop.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl PartialEq for Cancel {
    /// Two flags are equal when they are the same flag.
    fn eq(&self, other: &Cancel) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

fn cancelled(c: &Option<Cancel>) -> bool {
    c.as_ref().is_some_and(Cancel::is_cancelled)
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            width: 512,
            height: 512,
            step: 0.5,
            termination: 0.01,
            lod: Lod::Quality(1.0),
            lod_rule: LodRule::Both,
            lod_bias: 0.0,
            supersample: 1,
            renderer: RendererKind::Simd,
            preintegration: true,
            background: [0.0; 3],
            threads: None,
            range: None,
            skip_empty: true,
            homogeneous: true,
            level_step: true,
            prefetch: true,
            isa: None,
            budget: Budget::Auto,
            mode: Mode::Dvr,
            shading: None,
            clip: Clip::default(),
            cancel: None,
        }
    }
}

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
    /// Bricks the prefetch pass asked the kernel for.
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
}

impl RenderStats {
    /// The stats as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// The value range of DESIGN.md: `--range` if given, else the TF's own (ParaView files), else
/// the integer type's range, else the data's finite min..max (0..1 when there is none).
pub fn value_range(settings: &RenderSettings, tf: &TransferFunction, dtype: DType, data: (f64, f64)) -> [f64; 2] {
    if let Some(r) = settings.range {
        return r;
    }
    if let Some(r) = tf.native_range {
        return r;
    }
    if let Some((lo, hi)) = dtype.type_range() {
        return [lo, hi];
    }
    if data.0 <= data.1 {
        [data.0, data.1]
    } else {
        [0.0, 1.0]
    }
}

fn check(settings: &RenderSettings) -> Result<(), RenderError> {
    let bad = |s: String| Err(RenderError::Invalid(s));
    if settings.width == 0 || settings.height == 0 || settings.width > 1 << 15 || settings.height > 1 << 15 {
        return bad(format!(
            "image size {}x{} must be 1..32768 per side",
            settings.width, settings.height
        ));
    }
    if !(settings.step.is_finite() && settings.step > 1e-4) {
        return bad(format!("step {} must be a finite number above 0.0001", settings.step));
    }
    if !(0.0..1.0).contains(&settings.termination) {
        return bad(format!("termination {} must be in [0, 1)", settings.termination));
    }
    if let Lod::Quality(q) = settings.lod {
        if !(q.is_finite() && q > 0.0) {
            return bad(format!("quality {q} must be a finite number above 0"));
        }
    }
    if let Some(r) = settings.range {
        if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
            return bad(format!("range {},{} must be finite with lo < hi", r[0], r[1]));
        }
    }
    if !(settings.lod_bias.is_finite() && settings.lod_bias.abs() <= 16.0) {
        return bad(format!("LOD bias {} must be a number in [-16, 16]", settings.lod_bias));
    }
    if !SUPERSAMPLE_FACTORS.contains(&settings.supersample) {
        return bad(format!("supersample {} must be 1, 2, 4 or 8", settings.supersample));
    }
    if settings.width as u64 * settings.supersample as u64 > 1 << 15
        || settings.height as u64 * settings.supersample as u64 > 1 << 15
    {
        return bad(format!(
            "image size {}x{} supersampled {}x needs more than 32768 rays per side",
            settings.width, settings.height, settings.supersample
        ));
    }
    if settings.threads == Some(0) {
        return bad("threads must be at least 1".into());
    }
    settings.mode.check()?;
    if let Some(s) = &settings.shading {
        s.check()?;
    }
    settings.clip.check()
}

/// World <-> index space of a volume (DESIGN.md section 2).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Space {
    pub max_extent: f64,
    pub half: [f64; 3],
    pub spacing: [f64; 3],
    pub hi: [f32; 3],
    /// World length of one step.
    pub dt: f32,
}

impl Space {
    fn new(dims: [u64; 3], spacing: [f64; 3], step: f32) -> Space {
        let e: [f64; 3] = std::array::from_fn(|a| (dims[a] - 1) as f64 * spacing[a]);
        let max_extent = e.iter().cloned().fold(0.0, f64::max);
        let smin = spacing.iter().cloned().fold(f64::INFINITY, f64::min);
        Space {
            max_extent,
            half: e.map(|v| v / 2.0),
            spacing,
            hi: dims.map(|d| (d - 1) as f32),
            dt: if max_extent > 0.0 {
                (step as f64 * smin / max_extent) as f32
            } else {
                1.0
            },
        }
    }
    /// The ray in index space (`t` stays world length).
    fn index_ray(&self, r: &Ray) -> ([f32; 3], [f32; 3]) {
        let o = std::array::from_fn(|a| ((r.origin[a] * self.max_extent + self.half[a]) / self.spacing[a]) as f32);
        let d = std::array::from_fn(|a| (r.dir[a] * self.max_extent / self.spacing[a]) as f32);
        (o, d)
    }
}

/// The rayon pool to run a frame on.
fn with_pool<R: Send>(threads: Option<usize>, f: impl FnOnce() -> R + Send) -> Result<(R, usize), RenderError> {
    match threads {
        None => Ok((f(), rayon::current_num_threads())),
        Some(n) => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| RenderError::Invalid(format!("cannot start {n} threads: {e}")))?;
            Ok((pool.install(f), n))
        }
    }
}

/// Tile edge in pixels (a multiple of every packet's width and height).
const TILE: u32 = 32;

/// The budget plan traces one probe ray per `PROBE_STRIDE^2` pixels.
const PROBE_STRIDE: u32 = 4;

/// Run `shade` on every packet of `pw x ph` rays of every tile, in parallel over tiles, and
/// assemble the `w x h` image. Rays are traced at `ss` times the image's resolution per axis
/// (`ss` divides [`TILE`]); each pixel is the mean of its `ss x ss` rays in linear colour, rounded
/// to 8 bits once. A tile keeps only its 8-bit pixels until its band (one row of tiles) is
/// copied into the image. `shade` fills lane colours
/// (row-major within the packet) for ray-image coordinates.
#[allow(clippy::too_many_arguments)]
fn run_tiles<F>(
    w: u32,
    h: u32,
    ss: u32,
    pw: u32,
    ph: u32,
    levels: usize,
    cancel: &Option<Cancel>,
    shade: F,
) -> (Image, Counters)
where
    F: Fn(&[(u32, u32)], &mut [[f32; 3]], &mut Counters) + Sync,
{
    use rayon::prelude::*;
    let (rw, rh) = (w * ss, h * ss);
    let tiles_x = rw.div_ceil(TILE);
    // Output pixels per tile edge.
    let ob = TILE / ss;
    let tile = |tx: u32, ty: u32| -> (Vec<u8>, Counters) {
        let mut cn = Counters::new(levels);
        let mut out = vec![[0f32; 3]; (TILE * TILE) as usize];
        // A cancelled frame skips the tiles it has not started.
        if cancelled(cancel) {
            return (Vec::new(), cn);
        }
        let mut pixels = Vec::with_capacity((pw * ph) as usize);
        let mut colors = vec![[0f32; 3]; (pw * ph) as usize];
        for py in (0..TILE).step_by(ph as usize) {
            for px in (0..TILE).step_by(pw as usize) {
                pixels.clear();
                for j in 0..ph {
                    for i in 0..pw {
                        pixels.push((tx * TILE + px + i, ty * TILE + py + j));
                    }
                }
                if pixels[0].0 >= rw || pixels[0].1 >= rh {
                    continue;
                }
                shade(&pixels, &mut colors, &mut cn);
                for (k, &(x, y)) in pixels.iter().enumerate() {
                    if x < rw && y < rh {
                        out[((y - ty * TILE) * TILE + (x - tx * TILE)) as usize] = colors[k];
                    }
                }
            }
        }
        // Box-filter each pixel's rays, then round once.
        let inv = 1.0 / (ss * ss) as f32;
        let mut px8 = vec![0u8; (ob * ob * 3) as usize];
        for j in 0..ob {
            for i in 0..ob {
                let mut c = [0f32; 3];
                for sj in 0..ss {
                    for si in 0..ss {
                        let o = out[((j * ss + sj) * TILE + i * ss + si) as usize];
                        for a in 0..3 {
                            c[a] += o[a];
                        }
                    }
                }
                for a in 0..3 {
                    let v = if ss == 1 { c[a] } else { c[a] * inv };
                    px8[((j * ob + i) * 3) as usize + a] = image::to_u8(v);
                }
            }
        }
        (px8, cn)
    };
    // The image is written band by band (one row of tiles): only the bands being traced hold
    // their tiles' pixels, not the whole frame twice.
    let mut img = Image::new(w, h);
    let band_bytes = (w * ob * 3) as usize;
    let bands: Vec<Counters> = img
        .pixels
        .par_chunks_mut(band_bytes.max(1))
        .enumerate()
        .map(|(ty, band)| {
            let ty = ty as u32;
            let tiles: Vec<(Vec<u8>, Counters)> = (0..tiles_x).into_par_iter().map(|tx| tile(tx, ty)).collect();
            let mut total = Counters::new(levels);
            for (tx, (px8, cn)) in (0..tiles_x).zip(tiles) {
                total.merge(&cn);
                if px8.is_empty() {
                    continue;
                }
                for j in 0..ob {
                    for i in 0..ob {
                        let (x, y) = (tx * ob + i, ty * ob + j);
                        if x < w && y < h {
                            let p = ((j * w + x) * 3) as usize;
                            let q = ((j * ob + i) * 3) as usize;
                            band[p..p + 3].copy_from_slice(&px8[q..q + 3]);
                        }
                    }
                }
            }
            total
        })
        .collect();
    let mut total = Counters::new(levels);
    for cn in &bands {
        total.merge(cn);
    }
    (img, total)
}

/// Ask the kernel for these nodes' bricks (`madvise(WILLNEED)`), in parallel.
fn prefetch_nodes(vol: &TreeVolume, nodes: &[usize]) {
    use rayon::prelude::*;
    nodes.par_iter().for_each(|&i| vol.prefetch(i));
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
    check(settings)?;
    match vol.header().dtype {
        DType::U8 => render_typed::<u8>(vol, camera, tf, settings),
        DType::I8 => render_typed::<i8>(vol, camera, tf, settings),
        DType::U16 => render_typed::<u16>(vol, camera, tf, settings),
        DType::I16 => render_typed::<i16>(vol, camera, tf, settings),
        DType::U32 => render_typed::<u32>(vol, camera, tf, settings),
        DType::F32 => render_typed::<f32>(vol, camera, tf, settings),
    }
}

fn render_typed<T: Voxel>(
    vol: &TreeVolume,
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<(Image, RenderStats), RenderError> {
    let start = Instant::now();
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
    let range = value_range(settings, tf, h.dtype, (h.value_min, h.value_max));
    let tables = TfTables::new(tf, range[0], range[1], settings.preintegration);
    let space = Space::new(h.dims, h.spacing, settings.step);
    let clip = clip::IndexClip::new(&settings.clip, &space);
    let isa = settings.isa.map(Isa::capped).unwrap_or_else(Isa::detect);
    let levels = vol.geometry().level_count();
    let touched = NodeSet::new(vol.nodes().len());
    let probed = NodeSet::new(if settings.mode == Mode::Dvr {
        vol.nodes().len()
    } else {
        0
    });
    let (w, hgt) = (settings.width, settings.height);
    // Rays are traced at the supersampled resolution.
    let ss = settings.supersample;
    let (rw, rh) = (w * ss, hgt * ss);
    let unbudgeted = Frame {
        vol,
        tables: &tables,
        settings,
        isa,
        dt: space.dt,
        touched: &touched,
        top: vol.top_level(),
        lod_scale: match settings.lod {
            Lod::Quality(q) => 1.0 / q,
            _ => 0.0,
        },
        footprint: trace::Footprint::new(camera, &space, rh, settings.lod_bias),
        lod_tau: match settings.lod {
            Lod::Quality(q) => LOD_ERROR_ALLOWANCE / q,
            _ => 0.0,
        },
        ix_fits: kernel::indexer_fits(vol.indexer(), vol.geometry().brick() as usize),
        budget: None,
        inv_range: (1.0 / (range[1] - range[0])) as f32,
    };
    let cam_frame = camera.frame();
    let empty = space.max_extent <= 0.0;
    // `stride` > 1 traces one probe ray per stride x stride rays (the budget plan).
    let setup = |pk_set: &mut dyn FnMut(usize, [f32; 3], [f32; 3]), pixels: &[(u32, u32)], stride: u32| {
        let (pw, ph) = (rw.div_ceil(stride), rh.div_ceil(stride));
        for (k, &(x, y)) in pixels.iter().enumerate() {
            if x < pw && y < ph && !empty {
                let (px, py) = (
                    (x * stride + stride / 2).min(rw - 1),
                    (y * stride + stride / 2).min(rh - 1),
                );
                let (o, d) = space.index_ray(&camera.ray_with(&cam_frame, px, py, rw, rh));
                pk_set(k, o, d);
            }
        }
    };
    // The budget steers DVR's traversal; the other modes read their level unbudgeted.
    let dvr = settings.mode == Mode::Dvr;
    let limit = if dvr { settings.budget.resolve() } else { None };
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
            |pixels: &[(u32, u32)], colors: &mut [[f32; 3]], cn: &mut Counters| {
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
                    colors[k] = std::array::from_fn(|a| pk.c[a][k] + pk.trans[k] * bg[a]);
                    cn.err2 += (pk.err[k] as f64).powi(2);
                }
            }
        };
    }
    // One pool for the whole frame: collect, plan, prefetch and the rays.
    let (frame_result, threads) = with_pool(settings.threads, || {
        let prefetch_start = Instant::now();
        let candidates = NodeSet::new(if run_collect { vol.nodes().len() } else { 0 });
        if run_collect {
            // 8x8 tiles of rays: a node is visited once per tile, not once per row of it.
            let _ = run_tiles(rw, rh, 1, 8, 8, levels, &settings.cancel, |pixels, _colors, _cn| {
                let mut pk = Packet::<64>::new();
                setup(&mut |k, o, d| set_lane(&mut pk, &clip, k, o, d, space.hi), pixels, 1);
                let mut left = pk.live_mask();
                while left != 0 {
                    let sign = pk.sign(left.trailing_zeros() as usize);
                    let group = (0..64)
                        .filter(|&i| left >> i & 1 != 0 && pk.sign(i) == sign)
                        .fold(0u64, |m, i| m | 1 << i);
                    trace::collect(&unbudgeted, &pk, unbudgeted.top, [0; 3], group, sign, &candidates);
                    left &= !group;
                }
            });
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
                // A plan made only to prefetch stops where the data is already in memory.
                if new.is_empty() || (!binds && new.iter().all(|&i| vol.is_resident(i))) {
                    break;
                }
                if settings.prefetch {
                    prefetch_nodes(vol, &new);
                }
            }
            bs.set_on_demand(true);
        }
        let plan_s = if budget_state.is_some() {
            plan_start.elapsed().as_secs_f64()
        } else {
            0.0
        };
        // Prefetch what the frame will read: the plan's allowed bricks (asked for round by round
        // above), or every candidate.
        let prefetched: Vec<usize> = match (&budget_state, settings.prefetch) {
            (_, false) => Vec::new(),
            (Some(bs), true) => bs.allowed().iter().collect(),
            (None, true) => {
                let all: Vec<usize> = candidates.iter().collect();
                prefetch_nodes(vol, &all);
                all
            }
        };
        let prefetch_s = prefetch_start.elapsed().as_secs_f64();
        let c = &settings.cancel;
        let (img, cn) = match (settings.renderer, isa.width()) {
            (RendererKind::Scalar, _) => run_tiles(w, hgt, ss, 1, 1, levels, c, shade_with!(&frame, 1, 1, 1)),
            (RendererKind::Simd, 16) => run_tiles(w, hgt, ss, 16, 1, levels, c, shade_with!(&frame, 16, 16, 1)),
            (RendererKind::Simd, _) => run_tiles(w, hgt, ss, 8, 1, levels, c, shade_with!(&frame, 8, 8, 1)),
            (RendererKind::Packlet, 16) => run_tiles(w, hgt, ss, 8, 8, levels, c, shade_with!(&frame, 64, 16, 1)),
            (RendererKind::Packlet, _) => run_tiles(w, hgt, ss, 8, 8, levels, c, shade_with!(&frame, 64, 8, 1)),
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
    let mut per_level: Vec<LevelStats> = (0..levels)
        .map(|level| LevelStats {
            level,
            bricks: 0,
            bytes: 0,
            samples: cn.level_samples[level],
        })
        .collect();
    for i in touched.iter() {
        if let Some((l, _)) = vol.geometry().node_position(i as u64) {
            per_level[l].bricks += 1;
            per_level[l].bytes += vol.stored_bytes(i);
        }
    }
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

fn finish_stats(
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
    }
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
    check(settings)?;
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
