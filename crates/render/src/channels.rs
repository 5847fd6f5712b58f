//! Several channels of one dataset composited in one pass (docs/rendering.md, "Several
//! channels"; DESIGN.md section 2).
//!
//! Each ray traverses the octree once for all visible channels (the channels share the
//! geometry, so node `i` is the same region in each). At every node a channel whose transfer
//! function is zero on its value range there is dropped for that subtree; the node is skipped when
//! no channel is left (empty in every visible channel). One level is chosen per node for all the
//! channels left, by the same rules as one channel (the opacity and footprint rules on the ray's
//! transmittance, and for [`LodRule::Both`](crate::LodRule::Both) the largest of the channels'
//! error estimates). Inside a node each step samples every channel left on the same grid point
//! and combines their optics:
//!
//! * DVR: `sigma = sum sigma_c`, colour `= (sum sigma_c c_c) / sigma`, then one step of the optical
//!   model; a step where only one channel absorbs takes that channel's entry unchanged, so
//!   a channel whose transfer function is zero changes no bit of the picture.
//! * MIP: each channel keeps its own maximum; the pixel adds each channel's TF colour at its
//!   maximum (as one slab of world length 1, like one channel's MIP), clamped to 1, with
//!   transmittance the product of the channels'.
//!
//! A layer may also come from another dataset of the same grid (dims and brick size; voxel type,
//! layout and the label flag may differ): an **overlay**, typically a label volume (a
//! segmentation) over an intensity image. A label layer samples the nearest voxel, looks its id
//! up in its label table (docs/rendering.md, "Label volumes") and composites like any channel.
//! Pre-integration applies to the layers that have it: in a step where some do and a label layer
//! absorbs too, the label's entry is taken at the step's far end over the step's length.
//!
//! This path runs one ray at a time (scalar), over tiles in parallel; one channel renders through
//! [`crate::render`] and its vector kernels as before. Not here (refused with a message):
//! shading, MinIP and isosurfaces, label layers in MIP, and a byte budget (`Budget::Bytes`); the
//! prefetch pass does not steer it (the page cache still holds what it reads).

use crate::frame::{frame_space, Frame};
use crate::kernel::Sampler;
use crate::labels::LabelTable;
use crate::lanes::Isa;
use crate::packet::{composite, grid, Counters, NodeSet, Packet};
use crate::settings::{cancelled, value_range, Lod, Mode, RenderSettings, RendererKind, World};
use crate::stats::{count_touched, finish_stats, level_stats, ChannelStats};
use crate::tiles::with_pool;
use crate::trace::{node_error, node_error_rate, relative_error, stays};
use crate::transfer::{TfTables, TransferFunction};
use crate::{clip, partial::FrameOutput, Camera, Image, RenderError, RenderStats};
use std::time::Instant;
use voxcast_format::{DType, Header};
use voxcast_volume::TreeVolume;

/// Most channels one frame composites.
pub const MAX_VISIBLE_CHANNELS: usize = 16;

/// One visible layer of a frame: its volume (a channel of the dataset, or of an overlay dataset
/// on the same grid), transfer function and, optionally, the value range its TF keys map to
/// (default as for one channel: `RenderSettings::range`, then the TF's own, the type's range,
/// the channel's data range).
///
/// A label volume's layer ignores `tf`: its colours come from `labels` (default
/// `RenderSettings::labels`, then stable colours by id), and `range` picks the ids it colours
/// (default its own ids; `RenderSettings::range` is the intensity layers' and is not used).
#[derive(Clone, Copy)]
pub struct Layer<'a> {
    pub vol: &'a TreeVolume,
    pub tf: &'a TransferFunction,
    pub range: Option<[f64; 2]>,
    pub labels: Option<&'a LabelTable>,
    /// Which dataset of the frame it comes from (0 the main one, 1.. overlays), for the stats.
    pub dataset: u32,
}

impl<'a> Layer<'a> {
    /// A layer of the frame's main dataset with its transfer function and default range.
    pub fn new(vol: &'a TreeVolume, tf: &'a TransferFunction) -> Layer<'a> {
        Layer {
            vol,
            tf,
            range: None,
            labels: None,
            dataset: 0,
        }
    }
}

/// Append `overlays` (datasets on the frame's grid) to `layers` as datasets 1, 2, ...: an
/// intensity overlay takes the next of `tfs` (one per intensity overlay, which the caller
/// counted), a label overlay its label table (its `tf`, never read, is the first layer's).
pub fn push_overlays<'a>(
    layers: &mut Vec<Layer<'a>>,
    overlays: impl IntoIterator<Item = &'a TreeVolume>,
    tfs: &'a [TransferFunction],
) -> Result<(), RenderError> {
    let mut next_tf = tfs.iter();
    for (k, o) in overlays.into_iter().enumerate() {
        let tf = if o.header().labels {
            layers
                .first()
                .map(|l| l.tf)
                .ok_or_else(|| RenderError::Invalid("an overlay needs a layer to lie over".into()))?
        } else {
            next_tf
                .next()
                .ok_or_else(|| RenderError::Invalid("an intensity overlay has no transfer function".into()))?
        };
        layers.push(Layer {
            dataset: k as u32 + 1,
            ..Layer::new(o, tf)
        });
    }
    Ok(())
}

/// The default colour of channel `c` when no transfer function is given: green, magenta, cyan,
/// yellow, red, blue, then again (the fluorescence palette of napari and Fiji).
pub fn default_color(c: usize) -> [f64; 3] {
    const COLORS: [[f64; 3]; 6] = [
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 1.0],
        [0.0, 1.0, 1.0],
        [1.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
    ];
    COLORS[c % COLORS.len()]
}

/// The default transfer function of channel `c`: its colour ([`default_color`]) at every
/// value, extinction zero up to key 0.1, then a ramp to 40 at key 1 (the `gray` preset's).
pub fn default_tf(c: usize) -> TransferFunction {
    let col = default_color(c);
    TransferFunction::new(
        vec![(0.0, col), (1.0, col)],
        vec![(0.0, 0.0), (0.1, 0.0), (1.0, 40.0)],
        None,
    )
    .expect("constant points are valid")
}

/// Render the channels `layers` (of one dataset, or of datasets on the same grid) in one pass
/// (see the module docs).
pub fn render_channels(
    layers: &[Layer<'_>],
    camera: &Camera,
    settings: &RenderSettings,
) -> Result<(Image, RenderStats), RenderError> {
    let Some(first) = layers.first() else {
        return Err(RenderError::Invalid("no channel to render".into()));
    };
    if layers.len() > MAX_VISIBLE_CHANNELS {
        return Err(RenderError::Invalid(format!(
            "{} channels asked for; one frame composites at most {MAX_VISIBLE_CHANNELS}",
            layers.len()
        )));
    }
    let h0 = first.vol.header();
    let budget = settings.budget.resolve();
    for l in layers {
        // Ranges learned by earlier frames of a volume read in place (a no-op for a dataset).
        l.vol.refresh_ranges();
        l.vol.set_budget(budget);
        check_same_grid(h0, l.vol.header(), settings.world == World::Physical)?;
    }
    settings.validate_for(first.vol.geometry().level_count())?;
    if !matches!(settings.mode, Mode::Dvr | Mode::Mip) {
        return Err(RenderError::Invalid(
            "several channels render in DVR or MIP only (not MinIP or isosurfaces)".into(),
        ));
    }
    if settings.shading.is_some() {
        return Err(RenderError::Invalid(
            "shading is not available with several channels yet".into(),
        ));
    }
    if matches!(settings.budget, crate::Budget::Bytes(_)) {
        return Err(RenderError::Invalid(
            "a brick budget does not bind a frame of several layers yet: leave the budget at auto or none".into(),
        ));
    }
    if settings.mode == Mode::Mip && layers.iter().any(|l| l.vol.header().labels) {
        return Err(RenderError::Invalid(
            "a label layer composites in DVR only (a maximum of ids means nothing)".into(),
        ));
    }
    let vols: Vec<&TreeVolume> = layers.iter().map(|l| l.vol).collect();
    crate::with_store_stats(&vols, || run(layers, camera, settings))
}

/// Whether a layer of header `h` can join a frame whose first layer has header `h0`: the same
/// dims and brick size (they share the octree's node numbering) and, since an overlay comes
/// from another file, the same spacing (and with `physical` the same affine) to a relative 1e-4
/// of the writer's rounding. Voxel type, layout and the label flag may differ.
pub fn check_same_grid(h0: &Header, h: &Header, physical: bool) -> Result<(), RenderError> {
    if h.dims != h0.dims || h.brick != h0.brick {
        return Err(RenderError::Invalid(format!(
            "the layers of one frame must share the grid: {}x{}x{} voxels in bricks of {} against {}x{}x{} in bricks of {}",
            h.dims[0], h.dims[1], h.dims[2], h.brick, h0.dims[0], h0.dims[1], h0.dims[2], h0.brick
        )));
    }
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * a.abs().max(b.abs()) || (a - b).abs() < 1e-9;
    if !(0..3).all(|a| close(h.spacing[a], h0.spacing[a])) {
        return Err(RenderError::Invalid(format!(
            "the layers of one frame must share the voxel spacing: {:?} against {:?}",
            h.spacing, h0.spacing
        )));
    }
    if physical && !(0..3).all(|r| (0..4).all(|c| close(h.affine[r][c], h0.affine[r][c]))) {
        return Err(RenderError::Invalid(
            "the layers of one frame must share the orientation (affine) for --world physical".into(),
        ));
    }
    Ok(())
}

/// A brick of any voxel type, ready for scalar sampling: the layers of one frame may differ in
/// type (an 8-bit segmentation over a 16-bit image).
enum AnySampler<'a> {
    U8(Sampler<'a, u8>),
    I8(Sampler<'a, i8>),
    U16(Sampler<'a, u16>),
    I16(Sampler<'a, i16>),
    U32(Sampler<'a, u32>),
    F32(Sampler<'a, f32>),
}

impl<'a> AnySampler<'a> {
    /// Node `ni`'s brick of `f`'s volume (nearest sampling for a label volume).
    fn new(f: &Frame<'a>, ni: usize, edge: usize) -> AnySampler<'a> {
        let (vol, fits, near) = (f.vol, f.ix_fits, f.tables.nearest());
        match vol.header().dtype {
            DType::U8 => AnySampler::U8(Sampler::new(vol.brick(ni), edge, fits, near)),
            DType::I8 => AnySampler::I8(Sampler::new(vol.brick(ni), edge, fits, near)),
            DType::U16 => AnySampler::U16(Sampler::new(vol.brick(ni), edge, fits, near)),
            DType::I16 => AnySampler::I16(Sampler::new(vol.brick(ni), edge, fits, near)),
            DType::U32 => AnySampler::U32(Sampler::new(vol.brick(ni), edge, fits, near)),
            DType::F32 => AnySampler::F32(Sampler::new(vol.brick(ni), edge, fits, near)),
        }
    }

    #[inline(always)]
    fn sample(&self, p: [f32; 3]) -> f32 {
        match self {
            AnySampler::U8(s) => s.sample(p),
            AnySampler::I8(s) => s.sample(p),
            AnySampler::U16(s) => s.sample(p),
            AnySampler::I16(s) => s.sample(p),
            AnySampler::U32(s) => s.sample(p),
            AnySampler::F32(s) => s.sample(p),
        }
    }
}

/// A frame's view of each channel, and what they share.
struct Mc<'a> {
    /// One frame per channel (its volume, tables and touched set; the rest is the same).
    frames: &'a [Frame<'a>],
}

/// The channels of a node: bit `c` set for each channel still visible.
type Visible = u32;

fn run(layers: &[Layer<'_>], camera: &Camera, settings: &RenderSettings) -> Result<(Image, RenderStats), RenderError> {
    let start = Instant::now();
    let vol0 = layers[0].vol;
    let h = vol0.header();
    // Per layer: the value range its keys map to and its tables (a label layer's from its table).
    let mut ranges = Vec::with_capacity(layers.len());
    let mut tables = Vec::with_capacity(layers.len());
    for l in layers {
        let lh = l.vol.header();
        if lh.labels {
            // Its own ids unless the layer names some (`--range` is the intensity layers').
            let table = l.labels.or(settings.labels.as_ref()).cloned().unwrap_or_default();
            let (range, t) = crate::label_tables(l.range, lh, &table)?;
            ranges.push(range);
            tables.push(t);
        } else {
            let range = l
                .range
                .unwrap_or_else(|| value_range(settings, l.tf, lh.dtype, l.vol.value_range()));
            tables.push(TfTables::new(l.tf, range[0], range[1], settings.preintegration));
            ranges.push(range);
        }
    }
    let space = frame_space(h, settings);
    let clip = clip::IndexClip::new(&settings.clip, &space);
    let isa = settings.isa.map(Isa::capped).unwrap_or_else(Isa::detect);
    let levels = vol0.geometry().level_count();
    let touched: Vec<NodeSet> = layers.iter().map(|_| NodeSet::new(vol0.node_count())).collect();
    let (w, hgt) = (settings.width, settings.height);
    let ss = settings.supersample;
    let (rw, rh) = (w * ss, hgt * ss);
    let frames: Vec<Frame<'_>> = (0..layers.len())
        .map(|c| {
            Frame::new(
                layers[c].vol,
                &tables[c],
                ranges[c],
                settings,
                isa,
                &space,
                camera,
                rh,
                &touched[c],
            )
        })
        .collect();
    let mc = Mc { frames: &frames };
    let cam_frame = camera.frame();
    let empty = space.max_extent <= 0.0;
    let bg = settings.background;
    let all: Visible = (1u32 << layers.len()) - 1;
    let shade = |pixels: &[(u32, u32)], colors: &mut [[f32; 4]], cn: &mut Counters| {
        for (k, &(x, y)) in pixels.iter().enumerate() {
            let mut pk = Packet::<1>::new();
            if x < rw && y < rh && !empty {
                let (o, d) = space.index_ray(&camera.ray_with(&cam_frame, x, y, rw, rh));
                pk.set(0, o, d, space.hi);
                if !clip.is_none() {
                    clip.apply(&mut pk, 0);
                }
                if pk.v0[0] < pk.v1[0] {
                    let sign = pk.sign(0);
                    let top = vol0.top_level();
                    if settings.mode == Mode::Dvr {
                        mc.dvr(&mut pk, top, [0; 3], all, sign, cn);
                    } else {
                        let mut max = [None; MAX_VISIBLE_CHANNELS];
                        mc.mip(&pk, top, [0; 3], all, sign, &mut max, cn);
                        mc.finish_mip(&mut pk, &max);
                    }
                }
            }
            colors[k] = std::array::from_fn(|a| {
                if a < 3 {
                    pk.c[a][0] + pk.trans[0] * bg[a]
                } else {
                    pk.trans[0]
                }
            });
        }
    };
    let c = &settings.cancel;
    let ((img, cn), threads) = with_pool(settings.threads, || Image::run(w, hgt, ss, 1, 1, levels, c, shade))?;
    if cancelled(&settings.cancel) {
        return Err(RenderError::Cancelled);
    }
    let mut per_level = level_stats(&cn, levels);
    let mut per_channel = Vec::with_capacity(layers.len());
    for (l, set) in layers.iter().zip(&touched) {
        let (bricks, bytes) = count_touched(&mut per_level, l.vol, set);
        per_channel.push(ChannelStats {
            channel: l.vol.channel(),
            dataset: l.dataset,
            bricks,
            bytes,
        });
    }
    let mut stats = finish_stats(
        start,
        0.0,
        (rw, rh),
        &cn,
        per_level,
        (0, 0),
        // One ray at a time, whatever renderer was asked for (see the module docs).
        (RendererKind::Scalar, isa, threads, ranges[0]),
    );
    stats.channels = per_channel;
    stats.node_state_bytes = touched.iter().map(|t| t.allocated_bytes()).sum();
    Ok((img, stats))
}

impl Mc<'_> {
    /// The channels of `vis` whose TF is not zero on node `ni`'s value range (all of `vis`
    /// when skipping is off).
    #[inline]
    fn visible(&self, ni: usize, vis: Visible) -> Visible {
        if !self.frames[0].settings.skip_empty {
            return vis;
        }
        let mut left = 0;
        for (c, f) in self.frames.iter().enumerate() {
            if vis >> c & 1 != 0 {
                let n = f.vol.node(ni);
                if f.tables.max_sigma(n.range_min, n.range_max) > 0.0 {
                    left |= 1 << c;
                }
            }
        }
        left
    }

    /// DVR through node (level `l`, brick `b`) for the channels `vis`, front to back.
    #[allow(clippy::too_many_arguments)]
    fn dvr(&self, pk: &mut Packet<1>, l: usize, b: [u64; 3], vis: Visible, sign: u8, cn: &mut Counters) {
        let f0 = &self.frames[0];
        let g = f0.vol.geometry();
        let ni = g.node_index(l, b) as usize;
        let (lo, hi) = g.brick_box(l, b);
        let (lo, hi) = (lo.map(|v| v as f32), hi.map(|v| v as f32));
        let (ta, tb) = pk.interval(0, lo, hi);
        if ta >= tb || ta.is_nan() || tb.is_nan() || pk.trans[0] < f0.settings.termination {
            return;
        }
        // Skip: every channel left is empty here for its TF.
        let vis = self.visible(ni, vis);
        if vis == 0 {
            cn.skipped += 1;
            return;
        }
        let homogeneous = f0.settings.homogeneous;
        let every = |p: &dyn Fn(&voxcast_format::Node) -> bool| self.each(vis).all(|c| p(self.frames[c].vol.node(ni)));
        // Homogeneous in every channel left: one analytic step.
        if homogeneous && every(&|n| n.is_homogeneous()) {
            cn.homogeneous += 1;
            self.constant_step(pk, ni, vis, ta, tb);
            return;
        }
        // Integrate here or descend: one level for all channels, from the ray's transmittance
        // and the largest of the channels' error estimates.
        let trans = pk.trans[0];
        let here = l == 0 || {
            let err = self
                .each(vis)
                .map(|c| {
                    let f = &self.frames[c];
                    let n = f.vol.node(ni);
                    let sigma = f.tables.max_sigma(n.range_min, n.range_max);
                    node_error(
                        relative_error(node_error_rate(f, n, n.err_max), sigma),
                        sigma,
                        trans,
                        tb - ta,
                    )
                })
                .fold(0f32, f32::max);
            stays(f0, l, trans, ta, err)
        };
        if !here {
            for c in 0..8u8 {
                if let Some(child) = g.child(l, b, c ^ sign) {
                    self.dvr(pk, l - 1, child, vis, sign, cn);
                }
            }
            return;
        }
        let before = pk.trans[0];
        if homogeneous && every(&|n| n.is_constant()) {
            cn.homogeneous += 1;
            self.constant_step(pk, ni, vis, ta, tb);
        } else {
            let n = self.march(pk, ni, l, lo, vis, ta, tb);
            cn.samples += n;
            cn.level_samples[l] += n;
        }
        cn.level_opacity[l] += (before - pk.trans[0]) as f64;
    }

    /// Whether a step over the channels of `vis` integrates segments (some of them have
    /// pre-integration tables) or takes point samples (none has).
    fn preintegrated(&self, vis: Visible) -> bool {
        self.each(vis).any(|c| self.frames[c].tables.preintegrated())
    }

    /// The channels of `vis`, in order.
    fn each(&self, vis: Visible) -> impl Iterator<Item = usize> {
        (0..self.frames.len()).filter(move |&c| vis >> c & 1 != 0)
    }

    /// One step over `[ta, tb]` of a region where every channel of `vis` is constant.
    fn constant_step(&self, pk: &mut Packet<1>, ni: usize, vis: Visible, ta: f32, tb: f32) {
        let f0 = &self.frames[0];
        let mut mix = Mix::default();
        for c in self.each(vis) {
            let f = &self.frames[c];
            let v = f.vol.node(ni).brick_min as f32;
            mix.add(f.tables.step(v, v));
        }
        let len = if self.preintegrated(vis) {
            tb - ta
        } else {
            grid(pk.t0[0], f0.dt, ta, tb).1 * f0.dt
        };
        let mut c = [pk.c[0][0], pk.c[1][0], pk.c[2][0]];
        composite(&mut c, &mut pk.trans[0], mix.entry(), len);
        for a in 0..3 {
            pk.c[a][0] = c[a];
        }
    }

    /// Step the ray through node `ni`'s bricks (one per channel of `vis`) on the sample grid,
    /// as the scalar kernel does for one channel. Returns the samples taken (over channels).
    #[allow(clippy::too_many_arguments)]
    fn march(&self, pk: &mut Packet<1>, ni: usize, l: usize, origin: [f32; 3], vis: Visible, ta: f32, tb: f32) -> u64 {
        // The same arithmetic compiled for the host's instruction set, as the scalar kernel is
        // (`kernel::rays_avx2`): floor and round become single instructions. No FMA contraction
        // happens (Rust never fuses on its own), so the bits are the portable build's.
        #[cfg(target_arch = "x86_64")]
        match self.frames[0].isa {
            // SAFETY: a frame's `isa` is `Isa::detect()` or capped at it, so the CPU supports
            // every feature the function enables.
            Isa::Avx512 => return unsafe { self.march_avx512(pk, ni, l, origin, vis, ta, tb) },
            // SAFETY: as above.
            Isa::Avx2 => return unsafe { self.march_avx2(pk, ni, l, origin, vis, ta, tb) },
            Isa::Portable => {}
        }
        self.march_body(pk, ni, l, origin, vis, ta, tb)
    }

    /// [`Self::march_body`] for AVX-512 hosts.
    ///
    /// # Safety
    /// The CPU must support the enabled features.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn march_avx512(
        &self,
        pk: &mut Packet<1>,
        ni: usize,
        l: usize,
        origin: [f32; 3],
        vis: Visible,
        ta: f32,
        tb: f32,
    ) -> u64 {
        self.march_body(pk, ni, l, origin, vis, ta, tb)
    }

    /// [`Self::march_body`] for AVX2 hosts.
    ///
    /// # Safety
    /// The CPU must support the enabled features.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,bmi1,bmi2")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn march_avx2(
        &self,
        pk: &mut Packet<1>,
        ni: usize,
        l: usize,
        origin: [f32; 3],
        vis: Visible,
        ta: f32,
        tb: f32,
    ) -> u64 {
        self.march_body(pk, ni, l, origin, vis, ta, tb)
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn march_body(
        &self,
        pk: &mut Packet<1>,
        ni: usize,
        l: usize,
        origin: [f32; 3],
        vis: Visible,
        ta: f32,
        tb: f32,
    ) -> u64 {
        let f0 = &self.frames[0];
        let edge = f0.vol.geometry().brick() as usize;
        let chans: Vec<usize> = self.each(vis).collect();
        let samplers: Vec<AnySampler<'_>> = chans
            .iter()
            .map(|&c| {
                let f = &self.frames[c];
                if !f.vol.node(ni).is_constant() {
                    f.touch(ni);
                }
                AnySampler::new(f, ni, edge)
            })
            .collect();
        let h = if f0.settings.level_step {
            f0.dt * (1u64 << l) as f32
        } else {
            f0.dt
        };
        let thr = f0.settings.termination;
        let inv_scale = 1.0 / (1u64 << l) as f32;
        let bo: [f32; 3] = std::array::from_fn(|a| (pk.o[a][0] - origin[a]) * inv_scale);
        let bd: [f32; 3] = std::array::from_fn(|a| pk.d[a][0] * inv_scale);
        let local = |t: f32| [bo[0] + t * bd[0], bo[1] + t * bd[1], bo[2] + t * bd[2]];
        let (mut next, _) = grid(pk.t0[0], h, ta, tb);
        let mut c = [pk.c[0][0], pk.c[1][0], pk.c[2][0]];
        let mut trans = pk.trans[0];
        let k = chans.len() as u64;
        let mut samples = 0u64;
        if self.preintegrated(vis) {
            // The segment starts at the brick entry; the last one ends at the exit. A layer
            // without pre-integration (a label layer) takes its entry at the segment's end.
            let mut prev = ta;
            let q = local(ta);
            let mut sf = [0f32; MAX_VISIBLE_CHANNELS];
            for (j, s) in samplers.iter().enumerate() {
                sf[j] = s.sample(q);
            }
            samples += k;
            loop {
                let exit = next >= tb;
                let pos = if exit { tb } else { next };
                let q = local(pos);
                let mut mix = Mix::default();
                for (j, s) in samplers.iter().enumerate() {
                    let v = s.sample(q);
                    let t = &self.frames[chans[j]].tables;
                    mix.add(if t.preintegrated() {
                        t.preint(sf[j], v)
                    } else {
                        t.point(v)
                    });
                    sf[j] = v;
                }
                samples += k;
                composite(&mut c, &mut trans, mix.entry(), pos - prev);
                if exit || trans < thr {
                    break;
                }
                prev = pos;
                next += h;
            }
        } else {
            while next < tb {
                let q = local(next);
                let mut mix = Mix::default();
                for (j, s) in samplers.iter().enumerate() {
                    mix.add(self.frames[chans[j]].tables.point(s.sample(q)));
                }
                samples += k;
                composite(&mut c, &mut trans, mix.entry(), h);
                if trans < thr {
                    break;
                }
                next += h;
            }
        }
        for a in 0..3 {
            pk.c[a][0] = c[a];
        }
        pk.trans[0] = trans;
        samples
    }

    /// MIP through node (level `l`, brick `b`): each channel of `vis` raises its own maximum.
    #[allow(clippy::too_many_arguments)]
    fn mip(
        &self,
        pk: &Packet<1>,
        l: usize,
        b: [u64; 3],
        vis: Visible,
        sign: u8,
        max: &mut [Option<f32>; MAX_VISIBLE_CHANNELS],
        cn: &mut Counters,
    ) {
        let f0 = &self.frames[0];
        let g = f0.vol.geometry();
        let ni = g.node_index(l, b) as usize;
        let (lo, hi) = g.brick_box(l, b);
        let (lo, hi) = (lo.map(|v| v as f32), hi.map(|v| v as f32));
        let (ta, tb) = pk.interval(0, lo, hi);
        if ta >= tb || ta.is_nan() || tb.is_nan() {
            return;
        }
        let level = match f0.settings.lod {
            Lod::Level(l) => l.min(f0.top),
            _ => 0,
        };
        // A channel stays when this node can raise its maximum and that maximum can be visible
        // (as one channel's MIP skips).
        let vis = if f0.settings.skip_empty {
            self.each(vis)
                .filter(|&c| {
                    let f = &self.frames[c];
                    let n = f.vol.node(ni);
                    !(max[c].is_some_and(|m| n.range_max <= m as f64)
                        || f.tables.max_sigma(f64::MIN, n.range_max) == 0.0)
                })
                .fold(0, |m, c| m | 1 << c)
        } else {
            vis
        };
        if vis == 0 {
            cn.skipped += 1;
            return;
        }
        if l > level {
            for c in 0..8u8 {
                if let Some(child) = g.child(l, b, c ^ sign) {
                    self.mip(pk, l - 1, child, vis, sign, max, cn);
                }
            }
            return;
        }
        let edge = g.brick() as usize;
        let inv_scale = 1.0 / (1u64 << l) as f32;
        let bo: [f32; 3] = std::array::from_fn(|a| (pk.o[a][0] - lo[a]) * inv_scale);
        let bd: [f32; 3] = std::array::from_fn(|a| pk.d[a][0] * inv_scale);
        let local = |t: f32| [bo[0] + t * bd[0], bo[1] + t * bd[1], bo[2] + t * bd[2]];
        let h = if f0.settings.level_step {
            f0.dt * (1u64 << l) as f32
        } else {
            f0.dt
        };
        let (first, count) = grid(pk.t0[0], h, ta, tb);
        for c in self.each(vis) {
            let f = &self.frames[c];
            if !f.vol.node(ni).is_constant() {
                f.touch(ni);
            }
            let s = AnySampler::new(f, ni, edge);
            // The grid points inside (as one channel's MIP); NaN samples never win.
            for k in 0..count as u64 {
                let v = s.sample(local(first + k as f32 * h));
                if !v.is_nan() {
                    max[c] = Some(max[c].map_or(v, |m| m.max(v)));
                }
            }
            cn.samples += count as u64;
            cn.level_samples[l] += count as u64;
        }
    }

    /// The MIP pixel: each channel's TF at its maximum as a slab of world length 1, colours
    /// added (clamped to 1), transmittances multiplied.
    fn finish_mip(&self, pk: &mut Packet<1>, max: &[Option<f32>; MAX_VISIBLE_CHANNELS]) {
        let (mut col, mut trans) = ([0f32; 3], 1f32);
        for (c, f) in self.frames.iter().enumerate() {
            if let Some(v) = max[c] {
                let e = f.tables.point(v);
                let a = 1.0 - (-e[0]).exp();
                for k in 0..3 {
                    col[k] += a * e[k + 1];
                }
                trans *= 1.0 - a;
            }
        }
        for a in 0..3 {
            pk.c[a][0] = col[a].min(1.0);
        }
        pk.trans[0] = trans;
    }
}

/// The optics of one step over several channels: extinctions add, the colour is their
/// extinction-weighted mean. With one absorbing channel its entry is kept bit for bit.
#[derive(Default)]
struct Mix {
    sigma: f32,
    weighted: [f32; 3],
    absorbing: u32,
    only: [f32; 4],
}

impl Mix {
    #[inline(always)]
    fn add(&mut self, e: [f32; 4]) {
        if e[0] > 0.0 {
            self.absorbing += 1;
            self.only = e;
            self.sigma += e[0];
            for k in 0..3 {
                self.weighted[k] += e[0] * e[k + 1];
            }
        }
    }

    #[inline(always)]
    fn entry(&self) -> [f32; 4] {
        match self.absorbing {
            0 => [0.0; 4],
            1 => self.only,
            _ => [
                self.sigma,
                self.weighted[0] / self.sigma,
                self.weighted[1] / self.sigma,
                self.weighted[2] / self.sigma,
            ],
        }
    }
}
