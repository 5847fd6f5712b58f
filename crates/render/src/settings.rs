//! Everything about a frame except the volume, camera and TF: [`RenderSettings`] and the closed
//! sets it is made of ([`Lod`], [`LodRule`], [`RendererKind`], [`Mode`], [`Shading`]), their
//! checks, and one validated way from a front end's options to them ([`SettingsBuilder`]). The
//! CLI, the viewer's protocol and Python each map their own spelling of the options onto a
//! [`SettingsBuilder`], so the choices they share (level of detail, mode, shading) are resolved
//! in one place and a bad value gives the same error from all of them. [`crate::render`] runs
//! the same checks again ([`RenderSettings::validate_for`]), so settings built by hand cannot
//! skip them. A module of types: the integrators use it, it uses none of them.

use crate::budget::Budget;
use crate::clip::Clip;
use crate::error::RenderError;
use crate::lanes::Isa;
use crate::transfer::TransferFunction;
use serde::Serialize;
use voxcast_format::DType;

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
    /// rays integrate coarser bricks already within it (see [`crate::budget`]). DVR only: the other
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
    /// Colours, extinctions and visible ids of a label dataset (its header's label flag);
    /// `None`: stable colours by id, every id but 0 visible. Ignored for intensity datasets,
    /// whose transfer function is the one given to [`crate::render`].
    pub labels: Option<crate::LabelTable>,
    /// Which world the camera lives in (default [`World::Index`], as before format version 3).
    pub world: World,
}

/// The world space of a frame: where the camera's coordinates are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum World {
    /// The index grid scaled by the spacing, centred, longest edge 1 (DESIGN.md section 2): the
    /// volume is axis-aligned whatever its affine says.
    #[default]
    Index,
    /// Physical coordinates through the dataset's affine (rotation and shear included),
    /// centred on the box bounding the transformed volume and scaled so its longest edge is 1.
    Physical,
}

impl std::str::FromStr for World {
    type Err = String;
    fn from_str(s: &str) -> Result<World, String> {
        match s {
            "index" => Ok(World::Index),
            "physical" => Ok(World::Physical),
            _ => Err(format!("unknown world '{s}' (index or physical)")),
        }
    }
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

pub(crate) fn cancelled(c: &Option<Cancel>) -> bool {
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
            labels: None,
            world: World::Index,
        }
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

/// The checks of [`RenderSettings::validate`] (see `settings.rs`).
pub(crate) fn check(settings: &RenderSettings) -> Result<(), RenderError> {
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

/// What each ray computes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub enum Mode {
    /// Direct volume rendering (emission-absorption; the default).
    #[default]
    Dvr,
    /// Maximum intensity projection.
    Mip,
    /// Minimum intensity projection.
    MinIp,
    /// The first crossing of this value (in the data's own units), shaded.
    Iso(f32),
}

impl Mode {
    /// Check the iso value.
    pub fn check(&self) -> Result<(), RenderError> {
        match *self {
            Mode::Iso(v) if !v.is_finite() => Err(RenderError::Invalid(format!("iso value {v} must be finite"))),
            _ => Ok(()),
        }
    }

    /// The name used by `--mode`.
    pub fn name(&self) -> &'static str {
        match self {
            Mode::Dvr => "dvr",
            Mode::Mip => "mip",
            Mode::MinIp => "minip",
            Mode::Iso(_) => "iso",
        }
    }
}

/// Blinn-Phong with a headlight (the light sits at the eye, so the half vector is the view
/// direction): a sample of TF colour `c` and unit normal `n` seen along `v` has colour
/// `c * (ambient + diffuse * |n.v|) + specular * |n.v|^shininess` (two-sided: the normal is
/// turned towards the viewer).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Shading {
    /// Ambient weight.
    pub ambient: f32,
    /// Diffuse weight.
    pub diffuse: f32,
    /// Specular weight (white light).
    pub specular: f32,
    /// Specular exponent.
    pub shininess: f32,
    /// Scale each DVR sample's extinction by `min(1, |grad| / g_ref)` with `g_ref` =
    /// [`GRADIENT_OPACITY_REF`] of the TF value range per level-0 voxel: flat regions fade out,
    /// boundaries stay.
    pub gradient_opacity: bool,
}

/// The gradient magnitude (as a fraction of the TF value range per level-0 voxel) at which
/// gradient-magnitude opacity modulation keeps a sample's full extinction.
pub const GRADIENT_OPACITY_REF: f32 = 1.0 / 32.0;

impl Default for Shading {
    fn default() -> Shading {
        Shading {
            ambient: 0.3,
            diffuse: 0.7,
            specular: 0.3,
            shininess: 32.0,
            gradient_opacity: false,
        }
    }
}

impl Shading {
    /// Check the weights: finite and non-negative, shininess at least 1.
    pub fn check(&self) -> Result<(), RenderError> {
        let w = [self.ambient, self.diffuse, self.specular];
        if w.iter().any(|v| !(v.is_finite() && *v >= 0.0)) || !(self.shininess.is_finite() && self.shininess >= 1.0) {
            return Err(RenderError::Invalid(format!(
                "shading weights {w:?} must be finite and >= 0, shininess {} finite and >= 1",
                self.shininess
            )));
        }
        Ok(())
    }

    /// Shade colour `c` for a world-space gradient `g` seen along the unit world direction `v`.
    /// A zero gradient (flat data) has no normal: the colour is left as it is.
    #[inline]
    pub(crate) fn apply(&self, c: [f32; 3], g: [f32; 3], v: [f32; 3]) -> [f32; 3] {
        let len = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        if len.is_nan() || len <= 1e-20 {
            return c;
        }
        let ndv = ((g[0] * v[0] + g[1] * v[1] + g[2] * v[2]) / len).abs().min(1.0);
        let k = self.ambient + self.diffuse * ndv;
        let s = self.specular * self.power(ndv);
        c.map(|x| x * k + s)
    }

    /// The whole exponent the vector kernels raise `|n.v|` to by repeated squaring, when the
    /// shininess is a whole number up to 1024 (the default 32 is); `None`: `powf`.
    #[inline]
    pub(crate) fn whole_shininess(&self) -> Option<u32> {
        (self.shininess.fract() == 0.0 && self.shininess <= 1024.0).then_some(self.shininess as u32)
    }

    /// `x^shininess`: for a whole shininess by squaring, the multiplications in the order the
    /// vector kernels do them (so every renderer gets the same bits), else `powf`.
    #[inline]
    pub(crate) fn power(&self, x: f32) -> f32 {
        let Some(mut n) = self.whole_shininess() else {
            return x.powf(self.shininess);
        };
        let (mut r, mut b) = (1.0f32, x);
        while n > 0 {
            if n & 1 == 1 {
                r *= b;
            }
            b *= b;
            n >>= 1;
        }
        r
    }
}

impl RenderSettings {
    /// Every check that needs only the settings: image size, step, termination, quality, range,
    /// LOD bias, supersampling, threads, background, mode, shading weights and clipping.
    pub fn validate(&self) -> Result<(), RenderError> {
        check(self)?;
        if self.background.iter().any(|v| !(0.0..=1.0).contains(v)) {
            return Err(RenderError::Invalid(format!(
                "background {:?} components must lie in [0, 1]",
                self.background
            )));
        }
        Ok(())
    }

    /// [`RenderSettings::validate`], and that the level asked for exists in a dataset of
    /// `levels` levels (0 = finest): a missing level is an error, never clamped.
    pub fn validate_for(&self, levels: usize) -> Result<(), RenderError> {
        self.validate()?;
        match self.lod {
            Lod::Level(l) if l >= levels => Err(RenderError::Invalid(format!(
                "level {l} does not exist: this dataset has levels 0..={}",
                levels.saturating_sub(1)
            ))),
            _ => Ok(()),
        }
    }

    /// A builder starting from these settings.
    pub fn builder(self) -> SettingsBuilder {
        SettingsBuilder {
            settings: self,
            error: None,
        }
    }
}

/// Builds [`RenderSettings`] from the options front ends share, keeping the first error.
///
/// ```
/// use voxcast_render::{Lod, Mode, RenderSettings};
/// let s = RenderSettings::default()
///     .builder()
///     .lod(None, false, Some(1))
///     .mode("mip", None)
///     .build(3)
///     .unwrap();
/// assert_eq!((s.lod, s.mode), (Lod::Level(1), Mode::Mip));
/// let e = RenderSettings::default().builder().lod(None, false, Some(7)).build(4);
/// assert_eq!(e.unwrap_err().to_string(), "level 7 does not exist: this dataset has levels 0..=3");
/// ```
#[derive(Debug)]
pub struct SettingsBuilder {
    settings: RenderSettings,
    error: Option<RenderError>,
}

impl SettingsBuilder {
    fn fail(&mut self, e: RenderError) {
        if self.error.is_none() {
            self.error = Some(e);
        }
    }

    /// Level of detail from at most one of a quality, lossless and a level (none: quality 1).
    pub fn lod(mut self, quality: Option<f32>, lossless: bool, level: Option<usize>) -> Self {
        match (quality, lossless, level) {
            (None, false, None) => self.settings.lod = Lod::Quality(1.0),
            (Some(q), false, None) => self.settings.lod = Lod::Quality(q),
            (None, true, None) => self.settings.lod = Lod::Lossless,
            (None, false, Some(l)) => self.settings.lod = Lod::Level(l),
            _ => self.fail(RenderError::Invalid(
                "give at most one of quality, lossless and level".into(),
            )),
        }
        self
    }

    /// The mode by name (`dvr`, `mip`, `minip` or `iso`); `iso` is the iso value, used only by
    /// (and needed by) `iso`.
    pub fn mode(mut self, name: &str, iso: Option<f32>) -> Self {
        let mode = match (name, iso) {
            ("iso", Some(v)) => Ok(Mode::Iso(v)),
            ("iso", None) => Err("mode iso needs an iso value".to_string()),
            ("dvr" | "mip" | "minip", Some(_)) => Err("an iso value is only used with mode iso".to_string()),
            ("dvr", None) => Ok(Mode::Dvr),
            ("mip", None) => Ok(Mode::Mip),
            ("minip", None) => Ok(Mode::MinIp),
            (m, _) => Err(format!("unknown mode '{m}' (dvr, mip, minip or iso)")),
        };
        match mode {
            Ok(m) => self.settings.mode = m,
            Err(e) => self.fail(RenderError::Invalid(e)),
        }
        self
    }

    /// Gradient shading on or off, with gradient-magnitude opacity (which needs shading).
    pub fn shading(mut self, shading: bool, gradient_opacity: bool) -> Self {
        if gradient_opacity && !shading {
            self.fail(RenderError::Invalid("gradient opacity needs shading".into()));
        }
        self.settings.shading = shading.then(|| Shading {
            gradient_opacity,
            ..Shading::default()
        });
        self
    }

    /// The settings for a dataset of `levels` levels: the first error met, or
    /// [`RenderSettings::validate_for`]'s.
    pub fn build(self, levels: usize) -> Result<RenderSettings, RenderError> {
        if let Some(e) = self.error {
            return Err(e);
        }
        self.settings.validate_for(levels)?;
        Ok(self.settings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(b: SettingsBuilder, levels: usize) -> String {
        b.build(levels).unwrap_err().to_string()
    }

    /// Issue 19: a level that does not exist is an error (the CLI once clamped it).
    #[test]
    fn a_missing_level_is_an_error() {
        let b = || RenderSettings::default().builder();
        assert_eq!(
            err(b().lod(None, false, Some(4)), 4),
            "level 4 does not exist: this dataset has levels 0..=3"
        );
        assert_eq!(b().lod(None, false, Some(3)).build(4).unwrap().lod, Lod::Level(3));
        assert!(err(b().lod(Some(2.0), true, None), 4).contains("at most one"));
        assert!(err(b().lod(Some(-1.0), false, None), 4).contains("quality"));
    }

    #[test]
    fn modes_and_shading_are_checked_once() {
        let b = || RenderSettings::default().builder();
        assert_eq!(b().mode("iso", Some(3.0)).build(1).unwrap().mode, Mode::Iso(3.0));
        assert!(err(b().mode("iso", None), 1).contains("needs an iso value"));
        assert!(err(b().mode("mip", Some(1.0)), 1).contains("only used with mode iso"));
        assert!(err(b().mode("xray", None), 1).contains("unknown mode"));
        assert!(err(b().mode("iso", Some(f32::NAN)), 1).contains("finite"));
        assert!(err(b().shading(false, true), 1).contains("needs shading"));
        assert!(
            b().shading(true, true)
                .build(1)
                .unwrap()
                .shading
                .unwrap()
                .gradient_opacity
        );
        // The first error wins.
        assert!(err(b().mode("xray", None).shading(false, true), 1).contains("unknown mode"));
        let s = RenderSettings {
            background: [0.0, 2.0, 0.0],
            ..RenderSettings::default()
        };
        assert!(s.validate().unwrap_err().to_string().contains("background"));
    }
}
