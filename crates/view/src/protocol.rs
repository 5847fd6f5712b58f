//! The WebSocket protocol and the transfer-function exchange format.
//!
//! Client to server (text frames, JSON, at most [`MAX_MESSAGE_BYTES`]):
//! `{"type":"render", "seq":N, "interactive":bool, "width":W, "height":H, "view":{...},
//! "settings":{...}, "tf":{"colors":[[k,r,g,b],...], "sigma":[[k,s],...]}}`.
//!
//! Server to client: for every frame a text message `{"type":"frame", ...}` with the frame's
//! sequence number, size, whether it is final, its encoding and the renderer's stats, followed
//! immediately by one binary message holding the JPEG (while moving) or PNG (final) bytes. Errors
//! come as `{"type":"error","message":...}`.

use serde::{Deserialize, Serialize};
use voxcast_render::{Camera, Clip, RendererKind, TransferFunction};

use crate::ViewError;

/// Largest client message accepted (bytes).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024;
/// Largest image side a client may ask for.
pub const MAX_SIDE: u32 = 4096;
/// Most points per transfer-function curve.
pub const MAX_TF_POINTS: usize = 256;
/// Most threads a client may ask for.
pub const MAX_THREADS: usize = 256;

/// The orbit camera as the page drives it (DESIGN.md section 2, angles in degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct View {
    /// Azimuth from +x towards +y.
    pub azimuth: f64,
    /// Elevation towards +z.
    pub elevation: f64,
    /// Eye distance from the target (world units; the longest edge is 1).
    pub distance: f64,
    /// Point looked at.
    pub target: [f64; 3],
    /// Vertical field of view.
    pub fov: f64,
}

impl Default for View {
    fn default() -> Self {
        use voxcast_render::camera::*;
        View {
            azimuth: DEFAULT_AZIMUTH,
            elevation: DEFAULT_ELEVATION,
            distance: DEFAULT_DISTANCE,
            target: [0.0; 3],
            fov: DEFAULT_FOV,
        }
    }
}

impl View {
    /// The render crate's camera for this view.
    pub fn camera(&self) -> Camera {
        Camera::orbit(self.azimuth, self.elevation, self.distance, self.target, self.fov)
    }

    fn validate(&self) -> Result<(), ViewError> {
        let finite = [self.azimuth, self.elevation, self.distance, self.fov]
            .iter()
            .chain(self.target.iter())
            .all(|v| v.is_finite());
        if !finite {
            return Err(ViewError::Protocol("view values must be finite".into()));
        }
        if !(0.01..=100.0).contains(&self.distance) || !(1.0..=170.0).contains(&self.fov) {
            return Err(ViewError::Protocol(
                "distance must be in 0.01..100 and fov in 1..170 degrees".into(),
            ));
        }
        if self.target.iter().any(|t| t.abs() > 10.0) {
            return Err(ViewError::Protocol(
                "target must lie within 10 units of the origin".into(),
            ));
        }
        Ok(())
    }
}

/// Level of detail as the page selects it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "lowercase")]
pub enum LodChoice {
    /// Per-ray LOD with quality Q (larger is better).
    Quality {
        /// Q.
        quality: f32,
    },
    /// Level 0 everywhere.
    Lossless,
    /// One level everywhere.
    Level {
        /// The level.
        level: usize,
    },
}

/// Render settings the page controls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Controls {
    /// Step in finest-voxel units.
    pub step: f32,
    /// Ray termination threshold on transmittance.
    pub termination: f32,
    /// Level of detail.
    pub lod: LodChoice,
    /// `scalar`, `simd` or `packlet`.
    pub renderer: String,
    /// Worker threads; 0 means all cores.
    pub threads: usize,
    /// Use the pre-integration table.
    pub preintegration: bool,
    /// Step further in coarse bricks.
    pub level_step: bool,
    /// Background colour.
    pub background: [f32; 3],
    /// Value range mapped to TF keys (`None`: the dataset's default).
    pub range: Option<[f64; 2]>,
    /// Brick budget of a frame in MiB (`None`: auto, half the available memory). Still views
    /// then refine with four times the budget per frame up to the auto budget.
    pub budget_mib: Option<f64>,
    /// `dvr`, `mip`, `minip` or `iso`.
    pub mode: String,
    /// The isosurface value (data units), used by `iso`.
    pub iso: Option<f32>,
    /// Gradient (Blinn-Phong headlight) shading of DVR.
    pub shading: bool,
    /// With `shading`: scale extinction by the gradient magnitude.
    pub gradient_opacity: bool,
    /// Crop box `[[x0, y0, z0], [x1, y1, z1]]` in level-0 index space.
    pub crop: Option<[[f64; 3]; 2]>,
    /// Kept half-spaces `[nx, ny, nz, d]` in world space (at most 6).
    pub clip_planes: Vec<[f64; 4]>,
}

impl Default for Controls {
    fn default() -> Self {
        Controls {
            step: 0.5,
            termination: 0.01,
            lod: LodChoice::Quality { quality: 1.0 },
            renderer: "simd".into(),
            threads: 0,
            preintegration: true,
            level_step: true,
            background: [0.0; 3],
            range: None,
            budget_mib: None,
            mode: "dvr".into(),
            iso: None,
            shading: false,
            gradient_opacity: false,
            crop: None,
            clip_planes: Vec::new(),
        }
    }
}

/// A transfer function as JSON: `colors` are `[key, r, g, b]`, `sigma` are `[key, sigma]`, keys
/// in `[0,1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TfPoints {
    /// Colour points.
    pub colors: Vec<[f64; 4]>,
    /// Extinction points.
    pub sigma: Vec<[f64; 2]>,
    /// The data range the file's keys were given in (ParaView), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<[f64; 2]>,
}

impl TfPoints {
    /// The points of a render-crate transfer function.
    pub fn from_tf(tf: &TransferFunction) -> TfPoints {
        TfPoints {
            colors: tf.colors.iter().map(|(k, c)| [*k, c[0], c[1], c[2]]).collect(),
            sigma: tf.sigma.iter().map(|(k, s)| [*k, *s]).collect(),
            range: tf.native_range,
        }
    }

    /// Validate (counts, keys in `[0,1]`, finite values) and build the transfer function.
    pub fn to_tf(&self) -> Result<TransferFunction, ViewError> {
        if self.colors.len() > MAX_TF_POINTS || self.sigma.len() > MAX_TF_POINTS {
            return Err(ViewError::Protocol(format!("at most {MAX_TF_POINTS} points per curve")));
        }
        let keys = self.colors.iter().map(|c| c[0]).chain(self.sigma.iter().map(|s| s[0]));
        if keys.clone().any(|k| !(0.0..=1.0).contains(&k)) {
            return Err(ViewError::Protocol("transfer-function keys must lie in `[0,1]`".into()));
        }
        if self.sigma.iter().any(|s| s[1] > 1e6) {
            return Err(ViewError::Protocol("opacity (extinction) must be at most 1e6".into()));
        }
        TransferFunction::new(
            self.colors.iter().map(|c| (c[0], [c[1], c[2], c[3]])).collect(),
            self.sigma.iter().map(|s| (s[0], s[1])).collect(),
            None,
        )
        .map_err(|e| ViewError::Protocol(e.to_string()))
    }

    /// The thesis's text format (section 5.2): readable by `TransferFunction::parse_text`.
    pub fn to_text(&self) -> String {
        let mut s = format!("{}\n", self.colors.len());
        for c in &self.colors {
            s += &format!("{} {} {} {}\n", c[0], c[1], c[2], c[3]);
        }
        s += &format!("{}\n", self.sigma.len());
        for p in &self.sigma {
            s += &format!("{} {}\n", p[0], p[1]);
        }
        s
    }

    /// ParaView colour-map JSON (one preset in an array). Keys are written in data units over
    /// `range`; the opacity of a `Points` entry is `1 - exp(-sigma / PARAVIEW_SIGMA_SCALE)`, the
    /// inverse of the render crate's reading, so a saved file loads back to the same curves.
    pub fn to_paraview(&self, name: &str, range: [f64; 2]) -> String {
        use voxcast_render::transfer::PARAVIEW_SIGMA_SCALE;
        let x = |k: f64| range[0] + k * (range[1] - range[0]);
        // ParaView files carry their range in their keys: pin both curves to keys 0 and 1 (the
        // curves are constant beyond their ends, so this changes no value).
        let colors = span_unit(&self.colors);
        let sigma = span_unit(&self.sigma);
        let rgb: Vec<f64> = colors.iter().flat_map(|c| [x(c[0]), c[1], c[2], c[3]]).collect();
        let pts: Vec<f64> = sigma
            .iter()
            .flat_map(|p| [x(p[0]), 1.0 - (-p[1] / PARAVIEW_SIGMA_SCALE).exp(), 0.5, 0.0])
            .collect();
        let v = serde_json::json!([{
            "Name": name,
            "ColorSpace": "RGB",
            "RGBPoints": rgb,
            "Points": pts,
        }]);
        serde_json::to_string_pretty(&v).unwrap_or_default()
    }
}

/// The points with copies of the end points added at keys 0 and 1 where missing.
fn span_unit<const K: usize>(points: &[[f64; K]]) -> Vec<[f64; K]> {
    let mut v = points.to_vec();
    if let Some(&first) = v.first() {
        if first[0] > 0.0 {
            let mut p = first;
            p[0] = 0.0;
            v.insert(0, p);
        }
    }
    if let Some(&last) = v.last() {
        if last[0] < 1.0 {
            let mut p = last;
            p[0] = 1.0;
            v.push(p);
        }
    }
    v
}

/// A render request from the page.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderRequest {
    /// The client's sequence number, echoed in the frames answering it.
    pub seq: u64,
    /// True while the user drags or holds a key: answer fast at reduced resolution.
    #[serde(default)]
    pub interactive: bool,
    /// Full image width.
    pub width: u32,
    /// Full image height.
    pub height: u32,
    /// The camera.
    pub view: View,
    /// Renderer controls.
    #[serde(default)]
    pub settings: Controls,
    /// The transfer function (of the one channel shown when `channels` is empty).
    pub tf: TfPoints,
    /// A multichannel dataset's channels as the page shows them (empty: channel 0 with `tf`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub channels: Vec<ChannelControls>,
}

/// One channel of a multichannel dataset as the page shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelControls {
    /// The channel's index in the dataset.
    pub index: u32,
    /// Whether it is drawn.
    pub visible: bool,
    /// Its transfer function (its colour is the TF's colour curve).
    pub tf: TfPoints,
    /// Values mapped to its TF keys 0..1 (`None`: its own default).
    #[serde(default)]
    pub range: Option<[f64; 2]>,
}

/// Every message the page may send.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum ClientMessage {
    /// Draw this view.
    Render(RenderRequest),
}

/// A validated request, ready for the renderer.
#[derive(Debug, Clone)]
pub struct Job {
    /// The client's sequence number.
    pub seq: u64,
    /// Drag in progress.
    pub interactive: bool,
    /// Camera.
    pub camera: Camera,
    /// Transfer function (of the one channel drawn when `layers` is empty).
    pub tf: TransferFunction,
    /// Full-quality settings (full width and height).
    pub settings: voxcast_render::RenderSettings,
    /// The visible channels of a multichannel dataset, composited in one pass; empty: channel 0
    /// with `tf` and `settings.range`. One visible channel is a single-channel frame
    /// (`tf` and `settings.range` are then its own).
    pub layers: Vec<JobLayer>,
    /// The message this job was parsed from: a [`crate::FrameSource`] that renders elsewhere
    /// sends it on, and the other side parses it again with [`parse_message`].
    pub request: std::sync::Arc<str>,
}

/// One visible channel of a [`Job`].
#[derive(Debug, Clone, PartialEq)]
pub struct JobLayer {
    /// The channel's index in the dataset.
    pub channel: u32,
    /// Its transfer function.
    pub tf: TransferFunction,
    /// Its value range (`None`: its default).
    pub range: Option<[f64; 2]>,
}

fn check_range(rg: Option<[f64; 2]>) -> Result<(), ViewError> {
    match rg {
        Some(rg) if !(rg[0].is_finite() && rg[1].is_finite() && rg[0] < rg[1]) => {
            Err(ViewError::Protocol("range must be finite with lo < hi".into()))
        }
        _ => Ok(()),
    }
}

/// The visible channels of a request against a dataset of `channel_count` channels.
fn layers(r: &RenderRequest, channel_count: u32) -> Result<Vec<JobLayer>, ViewError> {
    if r.channels.is_empty() {
        return Ok(Vec::new());
    }
    if r.channels.len() > channel_count as usize {
        return Err(ViewError::Protocol(format!(
            "{} channels sent; the dataset has {channel_count}",
            r.channels.len()
        )));
    }
    let mut seen = vec![false; channel_count as usize];
    let mut out = Vec::new();
    for c in &r.channels {
        let Some(s) = seen.get_mut(c.index as usize) else {
            return Err(ViewError::Protocol(format!(
                "channel {} does not exist (the dataset has {channel_count})",
                c.index
            )));
        };
        if std::mem::replace(s, true) {
            return Err(ViewError::Protocol(format!("channel {} is sent twice", c.index)));
        }
        check_range(c.range)?;
        let tf = c.tf.to_tf()?;
        if c.visible {
            out.push(JobLayer {
                channel: c.index,
                tf,
                range: c.range,
            });
        }
    }
    if out.is_empty() {
        return Err(ViewError::Protocol("no channel is visible".into()));
    }
    if out.len() > voxcast_render::channels::MAX_VISIBLE_CHANNELS {
        return Err(ViewError::Protocol(format!(
            "at most {} channels visible at once",
            voxcast_render::channels::MAX_VISIBLE_CHANNELS
        )));
    }
    Ok(out)
}

/// Parse and validate one client text message against a dataset with `levels` levels and
/// `channel_count` channels.
pub fn parse_message(text: &str, levels: usize, channel_count: u32) -> Result<Job, ViewError> {
    if text.len() > MAX_MESSAGE_BYTES {
        return Err(ViewError::Protocol(format!("message over {MAX_MESSAGE_BYTES} bytes")));
    }
    let msg: ClientMessage = serde_json::from_str(text).map_err(|e| ViewError::Protocol(e.to_string()))?;
    let ClientMessage::Render(r) = msg;
    if r.width == 0 || r.height == 0 || r.width > MAX_SIDE || r.height > MAX_SIDE {
        return Err(ViewError::Protocol(format!(
            "image size must be 1..{MAX_SIDE} per side"
        )));
    }
    r.view.validate()?;
    let c = &r.settings;
    if !(c.step.is_finite() && (0.05..=64.0).contains(&c.step)) {
        return Err(ViewError::Protocol("step must be in 0.05..64".into()));
    }
    if !(0.0..1.0).contains(&c.termination) {
        return Err(ViewError::Protocol("termination must be in [0, 1)".into()));
    }
    if c.threads > MAX_THREADS {
        return Err(ViewError::Protocol(format!("at most {MAX_THREADS} threads")));
    }
    if c.background.iter().any(|v| !(0.0..=1.0).contains(v)) {
        return Err(ViewError::Protocol("background components must lie in `[0,1]`".into()));
    }
    // The viewer's own caps on quality; whether a level exists is the shared builder's check.
    let (quality, lossless, level) = match c.lod {
        LodChoice::Quality { quality } if quality.is_finite() && (0.01..=100.0).contains(&quality) => {
            (Some(quality), false, None)
        }
        LodChoice::Quality { .. } => return Err(ViewError::Protocol("quality must be in 0.01..100".into())),
        LodChoice::Lossless => (None, true, None),
        LodChoice::Level { level } => (None, false, Some(level)),
    };
    let renderer: RendererKind = c
        .renderer
        .parse()
        .map_err(|e: voxcast_render::RenderError| ViewError::Protocol(e.to_string()))?;
    check_range(c.range)?;
    let mut layers = layers(&r, channel_count)?;
    let budget = match c.budget_mib {
        None => voxcast_render::Budget::Auto,
        Some(m) if m.is_finite() && (0.0..=1e9).contains(&m) => voxcast_render::Budget::Bytes((m * 1048576.0) as u64),
        Some(_) => return Err(ViewError::Protocol("budget_mib must be in 0..1e9".into())),
    };
    if c.clip_planes.len() > voxcast_render::MAX_CLIP_PLANES {
        return Err(ViewError::Protocol(format!(
            "at most {} clip planes",
            voxcast_render::MAX_CLIP_PLANES
        )));
    }
    let clip = Clip {
        crop: c.crop,
        planes: c.clip_planes.clone(),
    };
    clip.check().map_err(|e| ViewError::Protocol(e.to_string()))?;
    let mut tf = r.tf.to_tf()?;
    let mut range = c.range;
    // One visible channel renders as a single-channel frame, on the vector kernels.
    if layers.len() == 1 {
        let one = layers.remove(0);
        (tf, range) = (one.tf.clone(), one.range);
        layers.push(one);
    }
    let settings = voxcast_render::RenderSettings {
        width: r.width,
        height: r.height,
        step: c.step,
        termination: c.termination,
        renderer,
        preintegration: c.preintegration,
        background: c.background,
        threads: (c.threads > 0).then_some(c.threads),
        range,
        level_step: c.level_step,
        budget,
        clip,
        ..Default::default()
    }
    // The shared choices and checks, as the CLI and Python make them.
    .builder()
    .lod(quality, lossless, level)
    .mode(&c.mode, if c.mode == "iso" { c.iso } else { None })
    .shading(c.shading, c.gradient_opacity)
    .build(levels)
    .map_err(|e| ViewError::Protocol(e.to_string()))?;
    Ok(Job {
        seq: r.seq,
        interactive: r.interactive,
        camera: r.view.camera(),
        tf,
        settings,
        layers,
        request: text.into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxcast_render::{Lod, Mode};

    fn request() -> RenderRequest {
        RenderRequest {
            seq: 7,
            interactive: true,
            width: 320,
            height: 240,
            view: View::default(),
            settings: Controls::default(),
            tf: TfPoints::from_tf(&TransferFunction::preset("bone").unwrap()),
            channels: Vec::new(),
        }
    }

    fn text(r: &RenderRequest) -> String {
        serde_json::to_string(&ClientMessage::Render(r.clone())).unwrap()
    }

    #[test]
    fn a_valid_request_maps_onto_render_settings() {
        let mut r = request();
        r.settings.lod = LodChoice::Level { level: 2 };
        r.settings.renderer = "packlet".into();
        r.settings.threads = 2;
        let job = parse_message(&text(&r), 4, 1).unwrap();
        assert_eq!(job.seq, 7);
        assert!(job.interactive);
        assert_eq!((job.settings.width, job.settings.height), (320, 240));
        assert_eq!(job.settings.lod, Lod::Level(2));
        assert_eq!(job.settings.renderer, RendererKind::Packlet);
        assert_eq!(job.settings.threads, Some(2));
        assert_eq!(job.camera, Camera::default());
        assert_eq!(job.tf, TransferFunction::preset("bone").unwrap());
        assert_eq!(job.settings.mode, Mode::Dvr);
        assert_eq!(job.settings.shading, None);
        assert!(job.settings.clip.is_none());
    }

    #[test]
    fn modes_shading_and_clipping_reach_the_renderer() {
        let mut r = request();
        r.settings.mode = "iso".into();
        r.settings.iso = Some(1200.0);
        r.settings.shading = true;
        r.settings.gradient_opacity = true;
        r.settings.crop = Some([[1.0, 2.0, 3.0], [20.0, 21.0, 22.0]]);
        r.settings.clip_planes = vec![[0.0, 0.0, 1.0, -0.1]];
        let job = parse_message(&text(&r), 4, 1).unwrap();
        assert_eq!(job.settings.mode, Mode::Iso(1200.0));
        assert!(job.settings.shading.is_some_and(|s| s.gradient_opacity));
        assert_eq!(job.settings.clip.crop, r.settings.crop);
        assert_eq!(job.settings.clip.planes, r.settings.clip_planes);
        // A request from an older page (no such fields) still parses, as plain DVR.
        let mut old = serde_json::to_value(ClientMessage::Render(request())).unwrap();
        let settings = old.pointer_mut("/settings").and_then(|v| v.as_object_mut()).unwrap();
        for key in ["mode", "iso", "shading", "gradient_opacity", "crop", "clip_planes"] {
            assert!(settings.remove(key).is_some(), "{key}");
        }
        assert_eq!(parse_message(&old.to_string(), 4, 1).unwrap().settings.mode, Mode::Dvr);
    }

    #[test]
    fn bad_requests_are_refused() {
        type Edit = Box<dyn Fn(&mut RenderRequest)>;
        let cases: Vec<Edit> = vec![
            Box::new(|r| r.width = 0),
            Box::new(|r| r.height = MAX_SIDE + 1),
            Box::new(|r| r.view.distance = f64::NAN),
            Box::new(|r| r.view.fov = 0.0),
            Box::new(|r| r.view.target = [100.0, 0.0, 0.0]),
            Box::new(|r| r.settings.step = 0.0),
            Box::new(|r| r.settings.termination = 1.0),
            Box::new(|r| r.settings.threads = MAX_THREADS + 1),
            Box::new(|r| r.settings.lod = LodChoice::Level { level: 4 }),
            Box::new(|r| r.settings.lod = LodChoice::Quality { quality: -1.0 }),
            Box::new(|r| r.settings.renderer = "gpu".into()),
            Box::new(|r| r.settings.range = Some([5.0, 1.0])),
            Box::new(|r| r.settings.background = [2.0, 0.0, 0.0]),
            Box::new(|r| r.tf.colors.clear()),
            Box::new(|r| r.tf.sigma[0][0] = 1.5),
            Box::new(|r| r.tf.sigma[0][1] = -1.0),
            Box::new(|r| r.tf.colors[0][1] = 3.0),
            Box::new(|r| r.tf.sigma = vec![[0.5, 1.0]; MAX_TF_POINTS + 1]),
            Box::new(|r| r.settings.mode = "xray".into()),
            Box::new(|r| r.settings.mode = "iso".into()),
            Box::new(|r| r.settings.crop = Some([[4.0, 0.0, 0.0], [2.0, 9.0, 9.0]])),
            Box::new(|r| r.settings.clip_planes = vec![[0.0, 0.0, 0.0, 1.0]]),
            Box::new(|r| r.settings.clip_planes = vec![[1.0, 0.0, 0.0, 0.0]; 7]),
        ];
        for (i, edit) in cases.iter().enumerate() {
            let mut r = request();
            edit(&mut r);
            assert!(parse_message(&text(&r), 4, 1).is_err(), "case {i} was accepted");
        }
        assert!(parse_message("not json", 4, 1).is_err());
        assert!(parse_message(r#"{"type":"delete","path":"/etc/passwd"}"#, 4, 1).is_err());
        assert!(parse_message(&" ".repeat(MAX_MESSAGE_BYTES + 1), 4, 1).is_err());
    }

    fn channel(index: u32, visible: bool, preset: &str) -> ChannelControls {
        ChannelControls {
            index,
            visible,
            tf: TfPoints::from_tf(&TransferFunction::preset(preset).unwrap()),
            range: Some([10.0, 900.0 + index as f64]),
        }
    }

    #[test]
    fn visible_channels_become_layers_and_one_visible_channel_is_a_plain_frame() {
        let mut r = request();
        r.channels = vec![
            channel(0, true, "hot"),
            channel(1, false, "gray"),
            channel(2, true, "em"),
        ];
        let job = parse_message(&text(&r), 4, 3).unwrap();
        let shown: Vec<u32> = job.layers.iter().map(|l| l.channel).collect();
        assert_eq!(shown, [0, 2]);
        assert_eq!(job.layers[1].tf, TransferFunction::preset("em").unwrap());
        assert_eq!(job.layers[1].range, Some([10.0, 902.0]));
        // One visible channel: its TF and range drive the single-channel renderer.
        r.channels = vec![channel(0, false, "hot"), channel(1, true, "gray")];
        let job = parse_message(&text(&r), 4, 3).unwrap();
        assert_eq!(job.layers.len(), 1);
        assert_eq!(job.layers[0].channel, 1);
        assert_eq!(job.tf, TransferFunction::preset("gray").unwrap());
        assert_eq!(job.settings.range, Some([10.0, 901.0]));
        // A page that sends no channels renders channel 0 with its one TF, as before.
        assert!(parse_message(&text(&request()), 4, 3).unwrap().layers.is_empty());
    }

    #[test]
    fn bad_channel_lists_are_refused() {
        let cases: Vec<Vec<ChannelControls>> = vec![
            vec![channel(3, true, "hot")],
            vec![channel(0, true, "hot"), channel(0, true, "gray")],
            vec![channel(0, false, "hot"), channel(1, false, "gray")],
            vec![ChannelControls {
                range: Some([5.0, 1.0]),
                ..channel(0, true, "hot")
            }],
            vec![channel(0, true, "hot"); 4],
        ];
        for (i, list) in cases.into_iter().enumerate() {
            let mut r = request();
            r.channels = list;
            assert!(parse_message(&text(&r), 4, 3).is_err(), "case {i} was accepted");
        }
        let mut r = request();
        r.channels = vec![channel(0, true, "hot")];
        r.channels[0].tf.colors.clear();
        assert!(parse_message(&text(&r), 4, 3).is_err());
    }

    #[test]
    fn text_export_reads_back_identically() {
        for name in voxcast_render::PRESETS {
            let tf = TransferFunction::preset(name).unwrap();
            let back = TransferFunction::parse_text(&TfPoints::from_tf(&tf).to_text()).unwrap();
            assert_eq!(back, tf, "{name}");
        }
    }

    #[test]
    fn paraview_export_reads_back_to_the_same_curves() {
        let tf = TransferFunction::preset("bone").unwrap();
        let pts = TfPoints::from_tf(&tf);
        let back = TransferFunction::parse_paraview(&pts.to_paraview("bone", [100.0, 1100.0])).unwrap();
        assert_eq!(back.native_range, Some([100.0, 1100.0]));
        assert_eq!(back.colors.len(), tf.colors.len());
        for (a, b) in back.colors.iter().zip(&tf.colors) {
            assert!((a.0 - b.0).abs() < 1e-12 && a.1 == b.1);
        }
        for (a, b) in back.sigma.iter().zip(&tf.sigma) {
            assert!((a.0 - b.0).abs() < 1e-12, "key {} vs {}", a.0, b.0);
            assert!((a.1 - b.1).abs() < 1e-6 * b.1.max(1.0), "sigma {} vs {}", a.1, b.1);
        }
    }
}
