//! `voxcast render`: a dataset (tree integrator) or a raw file (raw integrator) to a PNG.

use crate::paths::{self, Input};
use crate::progress::{human_bytes, parse_dims, parse_dtype, parse_spacing};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use voxcast_render::{
    channels::{default_tf, push_overlays},
    render, render_channels, render_raw, Budget, Camera, Clip, LabelTable, Layer, LodRule, Projection, RenderSettings,
    RenderStats, RendererKind, TransferFunction, World, MAX_CLIP_PLANES,
};
use voxcast_volume::format::DType;
use voxcast_volume::{Access, RawVolume, TreeVolume};

/// Which integrator walks the rays.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntegratorArg {
    /// Octree traversal of a dataset (skipping, homogeneous regions, LOD).
    Tree,
    /// Straight through a row-major raw file at full resolution (the baseline).
    Raw,
}

/// How LOD frames pick levels.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum LodRuleArg {
    /// Pixel footprint and opacity together, with each brick's stored error deciding.
    Both,
    /// The thesis's equation 4.3 alone.
    Opacity,
    /// The pixel footprint alone.
    Footprint,
}

/// Ray grouping.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum RendererArg {
    /// One ray at a time.
    Scalar,
    /// A vector of horizontally adjacent rays (16 with AVX-512, 8 with AVX2).
    Simd,
    /// 8x8 tiles of rays traversing together.
    Packlet,
}

/// What each ray computes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeArg {
    /// Direct volume rendering (emission-absorption).
    Dvr,
    /// Maximum intensity projection.
    Mip,
    /// Minimum intensity projection.
    Minip,
    /// Isosurface of --iso VALUE, shaded.
    Iso,
}

/// `n` comma-separated finite numbers.
fn parse_numbers<const N: usize>(s: &str, what: &str) -> Result<[f64; N], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("'{s}' is not {what}"))?;
    match <[f64; N]>::try_from(v) {
        Ok(a) if a.iter().all(|x| x.is_finite()) => Ok(a),
        _ => Err(format!("'{s}' is not {what} ({N} finite comma-separated numbers)")),
    }
}

/// `--quality`: a finite number above 0.
fn parse_quality(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(q) if q.is_finite() && q > 0.0 => Ok(q),
        _ => Err(format!(
            "'{s}' is not a quality: give a number above 0 (1 is the default, larger is finer)"
        )),
    }
}

fn parse_crop(s: &str) -> Result<[f64; 6], String> {
    parse_numbers::<6>(s, "x0,y0,z0,x1,y1,z1")
}

fn parse_plane(s: &str) -> Result<[f64; 4], String> {
    parse_numbers::<4>(s, "nx,ny,nz,d")
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("'{s}' is not lo,hi"))?;
    match v[..] {
        [lo, hi] if lo.is_finite() && hi.is_finite() && lo < hi => Ok([lo, hi]),
        _ => Err(format!("'{s}' is not lo,hi with finite lo < hi")),
    }
}

fn parse_triple(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("'{s}' is not three comma-separated numbers"))?;
    match v[..] {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([a, b, c]),
        _ => Err(format!("'{s}' is not three finite comma-separated numbers")),
    }
}

fn parse_image_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X', ','])
        .ok_or_else(|| format!("'{s}' is not WxH"))?;
    let p = |v: &str| v.trim().parse::<u32>().ok().filter(|&n| (1..=32768).contains(&n));
    match (p(w), p(h)) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(format!("'{s}' is not WxH with 1..32768 pixels per side")),
    }
}

/// Camera, transfer function and integration options shared by `render` and `demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct ViewArgs {
    /// Image size in pixels.
    #[arg(long, value_name = "WxH", value_parser = parse_image_size, default_value = "512x512")]
    pub size: (u32, u32),
    /// Orbit azimuth in degrees (from +x towards +y).
    #[arg(long, default_value_t = voxcast_render::camera::DEFAULT_AZIMUTH, allow_negative_numbers = true)]
    pub azimuth: f64,
    /// Orbit elevation in degrees (towards +z).
    #[arg(long, default_value_t = voxcast_render::camera::DEFAULT_ELEVATION, allow_negative_numbers = true)]
    pub elevation: f64,
    /// Eye distance from the target (world units; the volume's longest edge is 1).
    #[arg(long, default_value_t = voxcast_render::camera::DEFAULT_DISTANCE, allow_negative_numbers = true)]
    pub distance: f64,
    /// Vertical field of view in degrees (between 0 and 180).
    #[arg(long, default_value_t = voxcast_render::camera::DEFAULT_FOV, allow_negative_numbers = true)]
    pub fov: f64,
    /// Point looked at, in world coordinates.
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_triple, allow_hyphen_values = true)]
    pub target: Option<[f64; 3]>,
    /// Orthographic projection (parallel rays) instead of perspective.
    #[arg(long)]
    pub orthographic: bool,
    /// Transfer function: a preset (gray, bone, hot, cool-warm, em), a thesis-format text file,
    /// or a ParaView colour-map JSON file (default bone). With several channels, one per
    /// channel, comma-separated (default: a green, magenta, cyan, yellow, ... ramp each).
    #[arg(long, value_name = "FILE|PRESET")]
    pub tf: Option<String>,
    /// Channels of a multichannel dataset to composite in one pass, e.g. 0,2 (default: all of
    /// them). One channel renders exactly as a single-channel dataset.
    #[arg(long, value_name = "C,C,...", value_delimiter = ',')]
    pub channels: Option<Vec<u32>>,
    /// Another dataset on the same grid (same dims and brick size) drawn in the same pass, after
    /// the channels, e.g. a segmentation over its image. A label dataset draws with
    /// --label-colors and --labels-visible; an intensity one with --overlay-tf. Repeatable.
    #[arg(long, value_name = "DATASET")]
    pub overlay: Vec<PathBuf>,
    /// Transfer functions of the intensity overlays, one per --overlay that is not a label
    /// dataset, comma-separated (default: the channel ramps after the main dataset's).
    #[arg(long, value_name = "FILE|PRESET,...")]
    pub overlay_tf: Option<String>,
    /// Values mapped to TF keys 0 and 1 (default: the type's range; data min..max for floats).
    #[arg(long, value_name = "LO,HI", value_parser = parse_pair, allow_hyphen_values = true)]
    pub range: Option<[f64; 2]>,
    /// Step in units of the finest voxel's smallest edge (above 0.0001).
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub step: f32,
    /// Early ray termination: stop when transmittance drops below this (0 = never; below 1).
    #[arg(long, default_value_t = 0.01, allow_negative_numbers = true)]
    pub termination: f32,
    /// Level of detail quality Q (equation 4.3 with q = 1/Q), a number above 0: larger is finer
    /// and slower. [default: 1, unless --lossless or --level]
    #[arg(long, value_name = "Q", value_parser = parse_quality, allow_negative_numbers = true,
          conflicts_with_all = ["lossless", "level"])]
    pub quality: Option<f32>,
    /// How LOD frames pick levels: both (pixel footprint and opacity, with each brick's stored
    /// error deciding), opacity (the thesis's equation 4.3 alone) or footprint (alone).
    #[arg(long, value_enum, default_value_t = LodRuleArg::Both)]
    pub lod_rule: LodRuleArg,
    /// Shift the footprint level by B levels (negative is sharper).
    #[arg(long, value_name = "B", default_value_t = 0.0, allow_negative_numbers = true)]
    pub lod_bias: f32,
    /// K x K rays per pixel, box-filtered (1, 2, 4 or 8): with --lossless, the reference of
    /// what a pixel should show.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub supersample: u32,
    /// Level 0 everywhere.
    #[arg(long, conflicts_with = "level")]
    pub lossless: bool,
    /// One uniform level everywhere (0 = finest).
    #[arg(long, allow_negative_numbers = true)]
    pub level: Option<usize>,
    /// Ray grouping.
    #[arg(long, value_enum, default_value_t = RendererArg::Simd)]
    pub renderer: RendererArg,
    /// What each ray computes: dvr (emission-absorption), mip / minip (maximum / minimum
    /// intensity projection), iso (the isosurface of --iso, shaded). MIP, MinIP and iso sample
    /// level 0 unless --level is given.
    #[arg(long, value_enum, default_value_t = ModeArg::Dvr)]
    pub mode: ModeArg,
    /// The isosurface value, in the data's own units (with --mode iso).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    pub iso: Option<f32>,
    /// Gradient (Blinn-Phong headlight) shading of DVR samples, slower than unshaded DVR (about
    /// 2-3x the CPU time, docs/rendering.md): each visible sample also reads the 24 voxels around
    /// its cell for a central-difference gradient.
    #[arg(long)]
    pub shading: bool,
    /// With --shading: scale each sample's extinction by its gradient magnitude.
    #[arg(long)]
    pub gradient_opacity: bool,
    /// Keep only this box, in level-0 voxel coordinates (voxel x,y,z at the integer point).
    #[arg(long, value_name = "X0,Y0,Z0,X1,Y1,Z1", value_parser = parse_crop, allow_hyphen_values = true)]
    pub crop: Option<[f64; 6]>,
    /// Keep the half-space nx*x + ny*y + nz*z + d >= 0, in world coordinates (the volume
    /// centred at the origin, longest edge 1, so d = 0 cuts through the centre). Repeat for up
    /// to 6 planes.
    #[arg(long = "clip-plane", value_name = "NX,NY,NZ,D", value_parser = parse_plane, allow_hyphen_values = true)]
    pub clip_planes: Vec<[f64; 4]>,
    /// Background colour r,g,b, each between 0 and 1.
    #[arg(long, value_name = "R,G,B", value_parser = parse_triple, default_value = "0,0,0")]
    pub background: [f64; 3],
    /// Worker threads (default: all cores).
    #[arg(long, allow_negative_numbers = true)]
    pub threads: Option<usize>,
    /// Point-sample the TF instead of using the pre-integration table.
    #[arg(long)]
    pub no_preintegration: bool,
    /// Do not skip nodes that are empty for the TF (for comparisons).
    #[arg(long)]
    pub no_skip: bool,
    /// Step through homogeneous regions instead of one analytic step (for comparisons).
    #[arg(long)]
    pub no_homogeneous: bool,
    /// Keep the level-0 step in coarse bricks (by default a level-l brick steps 2^l further).
    #[arg(long)]
    pub fixed_step: bool,
    /// Do not prefetch the frame's bricks before rendering.
    #[arg(long)]
    pub no_prefetch: bool,
    /// Cap on the bytes of bricks the frame may read: auto (half the available memory), none,
    /// or a size like 256M (K/M/G/T, powers of 1024). Once spent, rays use coarser bricks.
    #[arg(long, value_name = "BYTES", default_value = "auto",
          value_parser = |s: &str| s.parse::<Budget>())]
    pub budget: Budget,
    /// Read bricks with plain reads (checksummed on first read) instead of a memory map: for
    /// network filesystems and untrusted files.
    #[arg(long)]
    pub no_mmap: bool,
    /// Print frame statistics (time, rays, samples, levels, bricks and bytes touched).
    #[arg(long)]
    pub stats: bool,
    /// Print the statistics as JSON instead of text (implies --stats).
    #[arg(long)]
    pub stats_json: bool,
    /// The camera's world: index (the voxel grid scaled by the spacing, axis-aligned, the
    /// default) or physical (through the dataset's affine: a rotated or sheared volume is drawn
    /// rotated or sheared). Both are centred with longest edge 1.
    #[arg(long, value_name = "WORLD", default_value = "index",
          value_parser = |s: &str| s.parse::<World>())]
    pub world: World,
    /// Label datasets: a colour table file, one `id r g b a` per line (colour 0..1, a the
    /// extinction); ids it does not name get a stable colour from their id, id 0 stays clear.
    #[arg(long, value_name = "FILE")]
    pub label_colors: Option<PathBuf>,
    /// Label datasets: draw only these ids, e.g. 1,4,7.
    #[arg(long, value_name = "ID,ID,...",
          value_parser = |s: &str| LabelTable::parse_visible(s).map_err(|e| e.to_string()))]
    pub labels_visible: Option<std::collections::BTreeSet<i64>>,
}

impl ViewArgs {
    /// The one transfer function asked for (`--tf`, default bone).
    pub fn tf_spec(&self) -> &str {
        self.tf.as_deref().unwrap_or("bone")
    }

    /// The camera these options describe.
    pub fn camera(&self) -> Camera {
        let mut c = Camera::orbit(
            self.azimuth,
            self.elevation,
            self.distance,
            self.target.unwrap_or([0.0; 3]),
            self.fov,
        );
        if self.orthographic {
            c.projection = Projection::Orthographic;
        }
        c
    }

    /// The frame settings these options describe, for a dataset of `levels` levels (the shared
    /// choices and checks are `voxcast_render::SettingsBuilder`'s, as in the viewer and Python).
    pub fn settings(&self, levels: usize) -> Result<RenderSettings> {
        if !(self.fov > 0.0 && self.fov < 180.0) {
            bail!("--fov {} must be between 0 and 180 degrees", self.fov);
        }
        if !(self.distance.is_finite() && self.distance > 0.0) {
            bail!("--distance {} must be a positive number", self.distance);
        }
        if self.clip_planes.len() > MAX_CLIP_PLANES {
            bail!(
                "{} --clip-plane options given, at most {MAX_CLIP_PLANES} are allowed",
                self.clip_planes.len()
            );
        }
        let clip = Clip {
            crop: self.crop.map(|c| [[c[0], c[1], c[2]], [c[3], c[4], c[5]]]),
            planes: self.clip_planes.clone(),
        };
        let mode = match self.mode {
            ModeArg::Dvr => "dvr",
            ModeArg::Mip => "mip",
            ModeArg::Minip => "minip",
            ModeArg::Iso => "iso",
        };
        let base = RenderSettings {
            width: self.size.0,
            height: self.size.1,
            step: self.step,
            termination: self.termination,
            lod_rule: match self.lod_rule {
                LodRuleArg::Both => LodRule::Both,
                LodRuleArg::Opacity => LodRule::Opacity,
                LodRuleArg::Footprint => LodRule::Footprint,
            },
            lod_bias: self.lod_bias,
            supersample: self.supersample,
            renderer: match self.renderer {
                RendererArg::Scalar => RendererKind::Scalar,
                RendererArg::Simd => RendererKind::Simd,
                RendererArg::Packlet => RendererKind::Packlet,
            },
            preintegration: !self.no_preintegration,
            background: self.background.map(|v| v as f32),
            threads: self.threads,
            range: self.range,
            skip_empty: !self.no_skip,
            homogeneous: !self.no_homogeneous,
            level_step: !self.fixed_step,
            prefetch: !self.no_prefetch,
            isa: None,
            budget: self.budget,
            clip,
            cancel: None,
            labels: self.label_table()?,
            world: self.world,
            ..RenderSettings::default()
        };
        Ok(base
            .builder()
            .lod(self.quality, self.lossless, self.level)
            .mode(mode, self.iso)
            .shading(self.shading, self.gradient_opacity)
            .build(levels)?)
    }

    /// The label table of --label-colors and --labels-visible (`None` when neither is given).
    fn label_table(&self) -> Result<Option<LabelTable>> {
        if self.label_colors.is_none() && self.labels_visible.is_none() {
            return Ok(None);
        }
        let mut t = match &self.label_colors {
            Some(p) => LabelTable::load(p)?,
            None => LabelTable::default(),
        };
        t.visible = self.labels_visible.clone();
        Ok(Some(t))
    }

    /// Print the stats as the options ask.
    pub fn report(&self, stats: &RenderStats) {
        if self.stats_json {
            println!("{}", stats.to_json());
        } else if self.stats {
            print_stats(stats);
        }
    }
}

/// The human-readable `--stats` block.
pub fn print_stats(s: &RenderStats) {
    println!("time            {:.3} s (prefetch {:.3} s)", s.time_s, s.prefetch_s);
    println!("rays            {}", s.rays);
    println!(
        "samples         {} ({:.1} per ray)",
        s.samples,
        s.samples as f64 / s.rays.max(1) as f64
    );
    println!("samples/s       {:.1} M", s.samples_per_s / 1e6);
    println!("us per ray      {:.3}", s.us_per_ray);
    println!(
        "renderer        {:?} ({}, {} threads)",
        s.renderer,
        s.isa.name(),
        s.threads
    );
    println!(
        "TF range        {} .. {} (values at TF keys 0 and 1)",
        s.range[0], s.range[1]
    );
    println!("levels used     max {}, mean {:.2}", s.max_level, s.mean_level);
    for l in &s.levels {
        println!(
            "  level {:<2}      {} bricks, {} touched, {} samples",
            l.level,
            l.bricks,
            human_bytes(l.bytes),
            l.samples
        );
    }
    println!(
        "touched         {} bricks, {}",
        s.bricks_touched,
        human_bytes(s.bytes_touched)
    );
    for c in &s.channels {
        let what = if c.dataset == 0 {
            format!("channel {:<3}", c.channel)
        } else {
            format!("overlay {:<3}", c.dataset)
        };
        println!("  {what}   {} bricks, {}", c.bricks, human_bytes(c.bytes));
    }
    match s.budget_bytes {
        None => println!("budget          none"),
        Some(b) if s.budget_limited => println!(
            "budget          {} bound: {} reserved, {} refinements refused (plan {:.3} s)",
            human_bytes(b),
            human_bytes(s.budget_spent_bytes),
            s.refinements_refused,
            s.plan_s
        ),
        Some(b) => println!("budget          {} (not reached)", human_bytes(b)),
    }
    let opacity: Vec<String> = s
        .opacity_by_level
        .iter()
        .enumerate()
        .filter(|(_, o)| **o > 0.0)
        .map(|(l, o)| format!("L{l} {o:.3}"))
        .collect();
    println!("opacity/level   {}", opacity.join(", "));
    match s.estimated_psnr_db {
        Some(p) => println!("estimated PSNR  {p:.1} dB against lossless"),
        None => println!("estimated PSNR  exact (level 0 and homogeneous data only)"),
    }
    println!("nodes skipped   {} (empty for the TF)", s.nodes_skipped);
    println!("homogeneous     {} (one analytic step)", s.nodes_homogeneous);
    println!(
        "prefetched      {} bricks, {}",
        s.prefetched_bricks,
        human_bytes(s.prefetched_bytes)
    );
}

#[derive(clap::Args)]
pub struct Args {
    /// A dataset directory, a raw file (give --dims and --dtype), or an OME-Zarr image read in
    /// place: a folder, an http(s):// URL or an s3://bucket/path.
    pub input: PathBuf,
    /// For an s3:// store: the S3-compatible endpoint (http(s)://host:port); default
    /// AWS_ENDPOINT_URL_S3, then AWS_ENDPOINT_URL, then AWS's own (docs/in-place.md).
    #[arg(long, value_name = "URL")]
    pub s3_endpoint: Option<String>,

    /// Output image (PNG: the name must end in .png). Its folder is checked before rendering.
    #[arg(short = 'o', long = "output", value_name = "OUT.png")]
    pub output: PathBuf,
    /// Which integrator: tree for datasets, raw for raw files (default: from the input).
    #[arg(long, value_enum)]
    pub integrator: Option<IntegratorArg>,
    /// Raw input: voxels per axis, W,H,D.
    #[arg(long, value_name = "W,H,D", value_parser = parse_dims)]
    pub dims: Option<[u64; 3]>,
    /// Raw input: voxel type (u8, i8, u16, i16, u32, f32).
    #[arg(long, value_parser = parse_dtype)]
    pub dtype: Option<DType>,
    /// Raw input: physical voxel size x,y,z (default 1,1,1).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_spacing)]
    pub spacing: Option<[f64; 3]>,
    /// Raw input: bytes to skip at the start of the file.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub header_bytes: u64,
    /// Render in parallel over MPI (run under mpirun or srun): each rank renders its box of the
    /// dataset, rank 0 composites and writes the image. Needs a build with --features mpi; see
    /// docs/mpi.md.
    #[arg(long)]
    pub mpi: bool,
    /// With --mpi: the longest a rank waits for another at one step (the slowest rank's part
    /// included), in seconds; past it the job fails.
    #[arg(long, value_name = "SECONDS", default_value_t = 600.0, requires = "mpi")]
    pub mpi_timeout: f64,
    #[command(flatten)]
    pub view: ViewArgs,
}

/// Render a dataset directory to `out`, returning the stats. `out` has been checked
/// ([`paths::check_output_png`]) and `dir` classified as a dataset (or an OME-Zarr image read in
/// place) by the caller.
pub fn render_dataset(dir: &Path, view: &ViewArgs, out: &Path) -> Result<RenderStats> {
    let access = if view.no_mmap { Access::Read } else { Access::Mmap };
    let open = |c: u32| paths::open_volume(dir, access, c);
    let first = open(0)?;
    let count = first.channel_count();
    let chosen: Vec<u32> = match &view.channels {
        Some(list) => list.clone(),
        None => (0..count).collect(),
    };
    if chosen.is_empty() {
        bail!("--channels lists no channel");
    }
    for (k, &c) in chosen.iter().enumerate() {
        if c >= count {
            bail!(
                "channel {c} does not exist: {} has {count} channel{} (0 to {})",
                dir.display(),
                if count == 1 { "" } else { "s" },
                count - 1
            );
        }
        if chosen[..k].contains(&c) {
            bail!("channel {c} is listed twice in --channels");
        }
    }
    let settings = view.settings(first.geometry().level_count())?;
    let overlays = open_overlays(&view.overlay, access)?;
    if view.overlay_tf.is_some() && overlays.iter().all(|o| o.header().labels) {
        bail!("--overlay-tf is for intensity overlays, and no --overlay names one");
    }
    if chosen.len() == 1 && overlays.is_empty() {
        if view.tf.as_deref().is_some_and(|t| t.contains(',')) && view.channels.is_some() {
            bail!("--tf gives several transfer functions but --channels one channel");
        }
        let vol = if chosen[0] == 0 { first } else { open(chosen[0])? };
        let tf = TransferFunction::load(view.tf_spec())?;
        let (img, stats) = render(&vol, &view.camera(), &tf, &settings)?;
        if let Some(e) = vol.read_error() {
            bail!("{e}; no image written");
        }
        if vol.is_in_place() && (view.stats || view.stats_json) {
            eprintln!(
                "store read in place: {} bytes of voxels read, {} bytes of bricks filled",
                vol.source_read_bytes(),
                vol.resident_bytes()
            );
            if let Some(r) = &stats.requests {
                eprintln!(
                    "remote store: {} requests ({} retried, {} failed), {} bytes, {:.3} s waited (summed over threads)",
                    r.requests, r.retries, r.failures, r.bytes, r.waited_s
                );
            }
            if let Some(c) = &stats.decoded_chunks {
                eprintln!(
                    "decoded chunks: {} held (cap {}); this frame found {} there and decoded {}",
                    human_bytes(c.held_bytes),
                    human_bytes(c.cap_bytes),
                    c.hits,
                    c.misses
                );
            }
            vol.refresh_ranges();
            if let Some((c, nodes)) = vol.range_counts() {
                eprintln!(
                    "chunk ranges: {} known at open, {} learned, {} chunk requests; {nodes} of {} nodes with a measured range",
                    c.known_at_open,
                    c.learned,
                    c.requests,
                    vol.node_count()
                );
            }
        }
        paths::write_png(&img, out)?;
        return Ok(stats);
    }
    let tfs: Vec<TransferFunction> = match &view.tf {
        Some(list) => {
            let specs: Vec<&str> = list.split(',').map(str::trim).collect();
            if specs.len() != chosen.len() {
                bail!(
                    "--tf gives {} transfer function{} for {} channels: give one per channel, comma-separated",
                    specs.len(),
                    if specs.len() == 1 { "" } else { "s" },
                    chosen.len()
                );
            }
            specs
                .iter()
                .map(|s| TransferFunction::load(s))
                .collect::<Result<_, _>>()?
        }
        // One channel under overlays keeps its single-channel default (bone).
        None if chosen.len() == 1 => vec![TransferFunction::load(view.tf_spec())?],
        None => (0..chosen.len()).map(default_tf).collect(),
    };
    let opened: Vec<Option<TreeVolume>> = chosen
        .iter()
        .map(|&c| if c == 0 { Ok(None) } else { open(c).map(Some) })
        .collect::<Result<_>>()?;
    let vols: Vec<&TreeVolume> = opened.iter().map(|v| v.as_ref().unwrap_or(&first)).collect();
    // Intensity overlays take --overlay-tf's entries in order, else the ramps after the channels'.
    let intensity = overlays.iter().filter(|o| !o.header().labels).count();
    let overlay_tfs: Vec<TransferFunction> = match &view.overlay_tf {
        Some(list) => {
            let specs: Vec<&str> = list.split(',').map(str::trim).collect();
            if specs.len() != intensity {
                bail!(
                    "--overlay-tf gives {} transfer function{} for {intensity} intensity overlay{}",
                    specs.len(),
                    if specs.len() == 1 { "" } else { "s" },
                    if intensity == 1 { "" } else { "s" }
                );
            }
            specs
                .iter()
                .map(|s| TransferFunction::load(s))
                .collect::<Result<_, _>>()?
        }
        None => (0..intensity).map(|k| default_tf(chosen.len() + k)).collect(),
    };
    let mut layers: Vec<Layer<'_>> = vols.iter().zip(&tfs).map(|(vol, tf)| Layer::new(vol, tf)).collect();
    push_overlays(&mut layers, &overlays, &overlay_tfs)?;
    let (img, stats) = render_channels(&layers, &view.camera(), &settings)?;
    if let Some(e) = vols.iter().copied().chain(&overlays).find_map(|v| v.read_error()) {
        bail!("{e}; no image written");
    }
    paths::write_png(&img, out)?;
    Ok(stats)
}

/// The datasets of `--overlay`: each a single-channel dataset (its channel 0).
fn open_overlays(paths: &[PathBuf], access: Access) -> Result<Vec<TreeVolume>> {
    paths
        .iter()
        .map(|p| {
            let what = paths::classify(p);
            if !matches!(what, Input::Dataset) {
                bail!("--overlay: {}", paths::not_a_dataset(p, &what, false));
            }
            let vol =
                TreeVolume::open_with(p, access).with_context(|| format!("cannot open overlay {}", p.display()))?;
            if vol.channel_count() > 1 {
                bail!(
                    "--overlay takes single-channel datasets; {} has {} channels",
                    p.display(),
                    vol.channel_count()
                );
            }
            Ok(vol)
        })
        .collect()
}

pub fn run(a: Args) -> Result<()> {
    paths::set_s3_endpoint(a.s3_endpoint.clone());
    if a.mpi {
        return crate::cmd_mpi::render(a);
    }
    // Before any work: where the image goes, and what the input is.
    paths::check_output_png(&a.output, "output image")?;
    let what = paths::classify(&a.input);
    let integrator = match (a.integrator, &what) {
        (Some(i), _) => i,
        (None, Input::Dataset) => IntegratorArg::Tree,
        (None, w) if paths::is_store(&a.input, w) => IntegratorArg::Tree,
        (None, Input::Raw) => IntegratorArg::Raw,
        (None, other) => bail!("{}", paths::not_a_dataset(&a.input, other, true)),
    };
    let stats = match integrator {
        IntegratorArg::Tree => {
            if !matches!(what, Input::Dataset) && !paths::is_store(&a.input, &what) {
                bail!("{}", paths::not_a_dataset(&a.input, &what, true));
            }
            render_dataset(&a.input, &a.view, &a.output)?
        }
        IntegratorArg::Raw => {
            match what {
                Input::Dataset => bail!(
                    "the raw integrator reads raw files; {} is a dataset (use --integrator tree)",
                    a.input.display()
                ),
                // --integrator raw on a file the importers know: the user says it is raw.
                Input::Raw | Input::Importable(_, false) | Input::Unreadable(_) => {}
                other => bail!("{}", paths::not_a_dataset(&a.input, &other, true)),
            }
            let missing = match (a.dims.is_some(), a.dtype.is_some()) {
                (true, true) => None,
                (false, false) => Some("--dims W,H,D and --dtype TYPE"),
                (false, true) => Some("--dims W,H,D"),
                (true, false) => Some("--dtype TYPE"),
            };
            let (Some(dims), Some(dtype)) = (a.dims, a.dtype) else {
                bail!(
                    "{} is not a Voxcast dataset; to render it as a raw file give {} (or convert it into a dataset first with voxcast convert)",
                    a.input.display(),
                    missing.unwrap_or_default()
                );
            };
            let vol = RawVolume::open(&a.input, dims, dtype, a.header_bytes)?;
            let tf = TransferFunction::load(a.view.tf_spec())?;
            let (img, stats) = render_raw(
                &vol,
                a.spacing.unwrap_or([1.0; 3]),
                &a.view.camera(),
                &tf,
                // A raw volume has one level.
                &a.view.settings(1)?,
            )?;
            paths::write_png(&img, &a.output)?;
            stats
        }
    };
    a.view.report(&stats);
    if !a.view.stats_json {
        println!("wrote {}", a.output.display());
    }
    Ok(())
}
