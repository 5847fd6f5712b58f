//! One viewer session: a render worker thread fed by a latest-request-wins mailbox, producing
//! progressively refined frames into a single-slot channel.
//!
//! Memory per session is bounded by construction: the mailbox holds at most one pending request
//! (a newer one replaces it) and the frame channel at most one encoded frame (a newer frame
//! replaces an unsent one, so a slow client skips frames instead of queueing them).
//!
//! Refinement: an interactive request (the user is dragging) is answered by one frame at a
//! reduced resolution chosen so the frame takes about [`INTERACTIVE_BUDGET`]; a still request by
//! a preview at that resolution when a full frame would be slow, then the full-resolution frame
//! as PNG. Before each pass the worker checks for a newer request and drops the rest of the plan.

use crate::protocol::Job;
use crate::schedule::Scheduler;
use crate::FrameSource;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, RwLock};
use std::time::{Duration, Instant};
use tokio::sync::watch;
use voxcast_render::{render, render_channels, Budget, Cancel, Layer, Lod, RenderError, RenderSettings, RenderStats};
use voxcast_volume::TreeVolume;

/// Target time of one interactive frame (render and encode), for at least 10 frames a second
/// with room for transfer and display.
pub const INTERACTIVE_BUDGET: Duration = Duration::from_millis(40);
/// Latency a moving frame should keep when sessions contend for the moving slot: each session's
/// interactive budget shrinks to this divided by the sessions dragging at once, so a round of
/// all of them fits (at a lower resolution) instead of each waiting for the others' full budget.
pub const MOVING_LATENCY: Duration = Duration::from_millis(140);
/// Smallest resolution scale used while moving.
pub const MIN_SCALE: f64 = 0.08;
/// A still view gets a preview first when the full frame is estimated to take longer than this.
pub const PREVIEW_ABOVE: Duration = Duration::from_millis(250);
/// JPEG quality of moving frames.
pub const JPEG_QUALITY: u8 = 80;

/// The pending request of a session; a newer request replaces an older one.
pub struct Mailbox {
    slot: Mutex<Option<Job>>,
    ready: Condvar,
    generation: AtomicU64,
    closed: AtomicBool,
    /// The cancel flag of the render in flight, raised by a newer request or by closing.
    in_flight: Mutex<Option<Cancel>>,
}

impl Default for Mailbox {
    fn default() -> Self {
        Mailbox {
            slot: Mutex::new(None),
            ready: Condvar::new(),
            generation: AtomicU64::new(0),
            closed: AtomicBool::new(false),
            in_flight: Mutex::new(None),
        }
    }
}

impl Mailbox {
    /// Post a request, replacing any that has not started.
    pub fn post(&self, job: Job) {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        *slot = Some(job);
        self.generation.fetch_add(1, Ordering::SeqCst);
        self.cancel_in_flight();
        self.ready.notify_one();
    }

    /// Cancel the render in flight, if any: a newer request makes it worthless.
    fn cancel_in_flight(&self) {
        if let Some(c) = self.in_flight.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            c.cancel();
        }
    }

    /// A fresh cancel flag for the next render, registered as the one in flight.
    pub fn start_render(&self) -> Cancel {
        let c = Cancel::new();
        *self.in_flight.lock().unwrap_or_else(|e| e.into_inner()) = Some(c.clone());
        c
    }

    /// Stop the worker: it finishes the pass it is in and exits.
    pub fn close(&self) {
        self.closed.store(true, Ordering::SeqCst);
        self.cancel_in_flight();
        let _slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        self.ready.notify_all();
    }

    /// True once [`close`](Self::close) was called.
    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::SeqCst)
    }

    /// Requests posted so far.
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::SeqCst)
    }

    /// Wait for the next request and the generation it was posted at; `None` when closed.
    pub fn take(&self) -> Option<(Job, u64)> {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if self.is_closed() {
                return None;
            }
            if let Some(job) = slot.take() {
                return Some((job, self.generation()));
            }
            slot = self.ready.wait(slot).unwrap_or_else(|e| e.into_inner());
        }
    }
}

/// What the worker sends towards the page.
#[derive(Debug, Clone)]
pub enum Outgoing {
    /// A frame: its JSON description and the encoded image.
    Frame {
        /// The `{"type":"frame",...}` message.
        meta: String,
        /// JPEG or PNG bytes.
        bytes: Vec<u8>,
        /// For a still frame limited by its budget: the budget of the refinement frame to follow.
        next_budget: Option<u64>,
    },
    /// A request failed; the message for the page.
    Error(String),
}

impl Outgoing {
    /// See [`Outgoing::Frame::next_budget`].
    pub fn next_budget(&self) -> Option<u64> {
        match self {
            Outgoing::Frame { next_budget, .. } => *next_budget,
            Outgoing::Error(_) => None,
        }
    }
}

/// The description of one frame sent before its bytes.
#[derive(Debug, Clone, Serialize)]
pub struct FrameMeta {
    /// Always `"frame"`.
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// The request's sequence number.
    pub seq: u64,
    /// True for the full-quality frame that ends a request's refinement.
    #[serde(rename = "final")]
    pub is_final: bool,
    /// `"jpeg"` or `"png"`.
    pub format: &'static str,
    /// Rendered width.
    pub width: u32,
    /// Rendered height.
    pub height: u32,
    /// The resolution scale against the requested size.
    pub scale: f64,
    /// Render time in milliseconds (from the stats).
    pub render_ms: f64,
    /// Encoding time in milliseconds.
    pub encode_ms: f64,
    /// Encoded size in bytes.
    pub bytes: usize,
    /// The renderer's per-frame stats.
    pub stats: RenderStats,
}

/// One pass of a refinement plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pass {
    /// Resolution scale (1 = the requested size).
    pub scale: f64,
    /// Send as PNG and mark final.
    pub is_final: bool,
}

/// The worker's running estimate of render cost, used to size interactive frames.
#[derive(Debug, Clone, Copy)]
pub struct Pacer {
    /// Thread-seconds per pixel of recent frames (exponentially smoothed): a frame's time times
    /// the threads it ran on, so passes on fewer threads (see [`Scheduler::still_busy`]) are
    /// sized from the same estimate.
    pub thread_seconds_per_pixel: f64,
    /// The scale of the last interactive frame.
    pub scale: f64,
    /// Whether the last request planned was interactive: a still request that ends a drag needs
    /// no preview, the drag's last frame already is one.
    pub after_drag: bool,
}

impl Default for Pacer {
    fn default() -> Self {
        Pacer {
            thread_seconds_per_pixel: 4e-7,
            scale: 0.5,
            after_drag: false,
        }
    }
}

impl Pacer {
    /// Account a frame of `pixels` that took `seconds` on `threads` threads.
    pub fn observe(&mut self, pixels: u64, seconds: f64, threads: usize) {
        let tspp = seconds * threads.max(1) as f64 / pixels.max(1) as f64;
        self.thread_seconds_per_pixel = 0.5 * self.thread_seconds_per_pixel + 0.5 * tspp;
    }

    /// The time a full `w x h` frame should take on `threads` threads.
    fn full_frame_s(&self, w: u32, h: u32, threads: usize) -> f64 {
        self.thread_seconds_per_pixel * w as f64 * h as f64 / threads.max(1) as f64
    }

    /// The scale whose frame should take `budget` on `threads` threads for a `w x h` request.
    pub fn scale_for(&self, w: u32, h: u32, budget: Duration, threads: usize) -> f64 {
        let s = (budget.as_secs_f64() / self.full_frame_s(w, h, threads).max(1e-12)).sqrt();
        s.clamp(MIN_SCALE, 1.0)
    }

    /// The passes for a request, while `contenders` sessions (this one included) want moving
    /// frames, for a pool of `threads`.
    pub fn plan(&mut self, job: &Job, contenders: usize, threads: usize) -> Vec<Pass> {
        let (w, h) = (job.settings.width, job.settings.height);
        let s = self.scale_for(w, h, interactive_budget(contenders), threads);
        let after_drag = std::mem::replace(&mut self.after_drag, job.interactive);
        if job.interactive {
            self.scale = s;
            return vec![Pass {
                scale: s,
                is_final: false,
            }];
        }
        let full = self.full_frame_s(w, h, threads);
        let mut passes = Vec::new();
        if full > PREVIEW_ABOVE.as_secs_f64() && s < 1.0 && !after_drag {
            passes.push(Pass {
                scale: s,
                is_final: false,
            });
        }
        passes.push(Pass {
            scale: 1.0,
            is_final: true,
        });
        passes
    }
}

/// The time one moving frame may take while `contenders` sessions want one.
pub fn interactive_budget(contenders: usize) -> Duration {
    INTERACTIVE_BUDGET.min(MOVING_LATENCY / contenders.max(1) as u32)
}

/// The settings of one pass: the requested ones at `scale` of the size (at least 1 pixel). A
/// reduced pass also takes twice the step and lets rays coarsen sooner: lossless becomes
/// quality 1, and quality Q at most 1.
pub fn pass_settings(base: &RenderSettings, pass: Pass) -> RenderSettings {
    let mut s = base.clone();
    if pass.scale < 1.0 {
        s.width = ((base.width as f64 * pass.scale).round() as u32).max(1);
        s.height = ((base.height as f64 * pass.scale).round() as u32).max(1);
        s.step = (base.step * 2.0).min(64.0);
        s.lod = match base.lod {
            Lod::Lossless => Lod::Quality(1.0),
            Lod::Quality(q) => Lod::Quality(q.min(1.0)),
            l => l,
        };
    }
    s
}

/// Encode RGB8 pixels as JPEG (`png == false`) or PNG.
pub fn encode(pixels: &[u8], w: u32, h: u32, png: bool) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    if png {
        image::codecs::png::PngEncoder::new_with_quality(
            &mut out,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Adaptive,
        )
        .write_image(pixels, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    } else {
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
            .write_image(pixels, w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// Most refinement frames one still request may take (each at four times the budget of the
/// one before, so this is far more than any budget cap needs).
pub const MAX_REFINEMENTS: usize = 24;
/// The smallest budget a refinement frame grows to (a budget of 0 would otherwise stay 0).
pub const MIN_REFINE_BUDGET: u64 = 64 << 10;

/// A session's render threads: rayon pools built when the session first needs them and kept,
/// never more threads than cores. A session holds at most two: one of the size its requests ask
/// for, and one of a single thread for moving passes while a still pass runs.
#[derive(Default)]
pub struct SessionPool {
    pools: Vec<(usize, rayon::ThreadPool)>,
}

impl SessionPool {
    /// The threads a request of `requested` threads (`None`: all cores) gets: capped at the cores.
    pub fn size_for(requested: Option<usize>) -> usize {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        requested.unwrap_or(cores).clamp(1, cores)
    }

    /// The pool for a request of `requested` threads, see [`size_for`](Self::size_for).
    pub fn get(&mut self, requested: Option<usize>) -> Result<&rayon::ThreadPool, String> {
        let n = Self::size_for(requested);
        if let Some(i) = self.pools.iter().position(|(k, _)| *k == n) {
            return Ok(&self.pools[i].1);
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|i| format!("voxcast-view-render-{i}"))
            .build()
            .map_err(|e| format!("cannot start {n} render threads: {e}"))?;
        // Keep the single-thread pool and the newest other size.
        if n > 1 {
            self.pools.retain(|(k, _)| *k == 1);
        }
        self.pools.push((n, pool));
        Ok(&self.pools.last().expect("just pushed").1)
    }

    /// Threads held by the session's pools now (0 before the first render).
    pub fn threads(&self) -> usize {
        self.pools.iter().map(|(n, _)| n).sum()
    }
}

/// The dataset's channels, shared by the sessions: frames read them under the read lock; the
/// write lock, taken only when no frame runs, drops filled bricks (`TreeVolume::evict_filled`).
pub type Volumes = Arc<RwLock<Vec<TreeVolume>>>;

/// A volume whose bricks fill memory (read in place, or `--no-mmap`) keeps them within the
/// memory-derived cap (the auto budget, shared by the channels): between passes, and only when
/// no session is rendering, the bricks least recently asked for go. A mapped dataset drops
/// nothing (the page cache holds its bricks).
fn evict_between_passes(vols: &Volumes) {
    let Some(cap) = Budget::Auto.resolve() else { return };
    if let Ok(mut w) = vols.try_write() {
        let keep = cap / w.len().max(1) as u64;
        for v in w.iter_mut() {
            v.evict_filled(keep);
        }
    }
}

/// Run one session's worker until its mailbox closes. Each pass waits for its turn from the
/// shared `scheduler` and renders on the session's own pool, or through `source`. `slot` (what counts the session
/// against the server's cap) is dropped when the worker ends, not when the socket closes.
pub fn run_worker<S: Send>(
    vols: Volumes,
    source: Option<FrameSource>,
    mailbox: Arc<Mailbox>,
    frames: watch::Sender<Option<Arc<Outgoing>>>,
    scheduler: Arc<Scheduler>,
    slot: S,
) {
    let mut pacer = Pacer::default();
    let mut pool = SessionPool::default();
    while let Some((mut job, generation)) = mailbox.take() {
        let contenders = scheduler.moving_demand() + 1;
        let full_threads = SessionPool::size_for(job.settings.threads);
        let mut passes: std::collections::VecDeque<Pass> = pacer.plan(&job, contenders, full_threads).into();
        let mut refinements = 0;
        while let Some(mut pass) = passes.pop_front() {
            let stale = || mailbox.generation() != generation || mailbox.is_closed();
            if stale() {
                break;
            }
            // Wait for this session's turn; a newer request or closing gives the place up.
            // A reduced pass (a drag's frame, a still view's preview) is a moving one.
            let Some(_turn) = scheduler.turn(!pass.is_final, stale) else {
                break;
            };
            let cancel = mailbox.start_render();
            if mailbox.generation() != generation {
                break;
            }
            // A moving pass beside a still one takes one thread, at the scale that keeps its time.
            let yielding = !pass.is_final && full_threads > 1 && scheduler.still_busy();
            let requested = if yielding { Some(1) } else { job.settings.threads };
            if yielding {
                let (w, h) = (job.settings.width, job.settings.height);
                pass.scale = pacer.scale_for(w, h, interactive_budget(contenders), 1);
            }
            let threads = match pool.get(requested) {
                Ok(p) => p,
                Err(e) => {
                    frames.send_replace(Some(Arc::new(Outgoing::Error(e))));
                    break;
                }
            };
            // The pool's size is the thread count: the renderer uses the pool it runs in.
            let mut pooled = job.clone();
            pooled.settings.threads = None;
            // A newer request cancels the render in flight: nothing is sent for it.
            evict_between_passes(&vols);
            let read = vols.read().unwrap_or_else(|e| e.into_inner());
            let Some(out) =
                threads.install(|| render_pass(&read, source.as_ref(), &pooled, pass, &mut pacer, Some(cancel)))
            else {
                break;
            };
            drop(read);
            drop(_turn);
            // A still view whose final frame hit its budget refines with more, frame by frame.
            if let Some(budget) = out.next_budget() {
                job.settings.budget = Budget::Bytes(budget);
                passes.push_back(pass);
                refinements += 1;
            }
            frames.send_replace(Some(Arc::new(out)));
            if refinements > MAX_REFINEMENTS {
                break;
            }
        }
    }
    drop(slot);
}

/// The budget of the next refinement frame when the last one was limited by its budget and the
/// auto budget (the memory-derived cap) leaves room for more: four times as much, at least
/// [`MIN_REFINE_BUDGET`], at most that cap. So a budget of 0 reaches the cap in a few frames.
fn next_budget(stats: &RenderStats) -> Option<u64> {
    let cap = Budget::Auto.resolve()?;
    let used = stats.budget_bytes?;
    let next = used.saturating_mul(4).max(MIN_REFINE_BUDGET).min(cap);
    (stats.budget_limited && used < cap && next > used).then_some(next)
}

/// Render one pass of `job` over the dataset's channels `vols`: channel 0 or the one visible
/// channel through [`render`], several visible channels in one pass through [`render_channels`].
fn render_job(
    vols: &[TreeVolume],
    job: &Job,
    settings: &RenderSettings,
) -> Result<(voxcast_render::Image, RenderStats), RenderError> {
    let channel = |c: u32| {
        vols.get(c as usize)
            .ok_or_else(|| RenderError::Invalid(format!("channel {c} does not exist")))
    };
    match job.layers.as_slice() {
        [] => render(channel(0)?, &job.camera, &job.tf, settings),
        [one] => render(channel(one.channel)?, &job.camera, &job.tf, settings),
        many => {
            let layers = many
                .iter()
                .map(|l| {
                    Ok(Layer {
                        range: l.range,
                        ..Layer::new(channel(l.channel)?, &l.tf)
                    })
                })
                .collect::<Result<Vec<_>, RenderError>>()?;
            render_channels(&layers, &job.camera, settings)
        }
    }
}

/// Render and encode one pass, here or through `source`; `None` when `cancel` stopped it (a
/// frame from `source` runs to its end and is then dropped).
pub fn render_pass(
    vols: &[TreeVolume],
    source: Option<&FrameSource>,
    job: &Job,
    pass: Pass,
    pacer: &mut Pacer,
    cancel: Option<Cancel>,
) -> Option<Outgoing> {
    let mut settings = pass_settings(&job.settings, pass);
    let t0 = Instant::now();
    let rendered = match source {
        Some(s) => {
            let r = (s.render)(job, pass, &settings);
            if cancel.as_ref().is_some_and(|c| c.is_cancelled()) {
                return None;
            }
            r
        }
        None => {
            settings.cancel = cancel;
            match render_job(vols, job, &settings) {
                Err(RenderError::Cancelled) => return None,
                r => r.map_err(|e| e.to_string()),
            }
        }
    };
    let (img, stats) = match rendered {
        Ok(r) => r,
        Err(e) => return Some(Outgoing::Error(e)),
    };
    // A brick that failed its checksum (or could not be read) was drawn as zeros: no frame.
    if let Some(e) = vols.iter().find_map(|v| v.read_error()) {
        return Some(Outgoing::Error(format!("{e}; the frame is not shown")));
    }
    let t1 = Instant::now();
    let bytes = match encode(&img.pixels, img.width, img.height, pass.is_final) {
        Ok(b) => b,
        Err(e) => return Some(Outgoing::Error(format!("encoding the frame failed: {e}"))),
    };
    let encode_s = t1.elapsed().as_secs_f64();
    // render_pass runs inside the pass's pool: its size is the thread count the time was taken on.
    let threads = rayon::current_num_threads();
    pacer.observe(
        img.width as u64 * img.height as u64,
        (t1 - t0).as_secs_f64() + encode_s,
        threads,
    );
    let next_budget = if pass.is_final { next_budget(&stats) } else { None };
    let meta = FrameMeta {
        kind: "frame",
        seq: job.seq,
        is_final: pass.is_final && next_budget.is_none(),
        format: if pass.is_final { "png" } else { "jpeg" },
        width: img.width,
        height: img.height,
        scale: pass.scale,
        render_ms: stats.time_s * 1e3,
        encode_ms: encode_s * 1e3,
        bytes: bytes.len(),
        stats,
    };
    Some(Outgoing::Frame {
        meta: serde_json::to_string(&meta).unwrap_or_default(),
        bytes,
        next_budget,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxcast_render::{Camera, TransferFunction};

    fn job(interactive: bool, w: u32, h: u32) -> Job {
        Job {
            seq: 1,
            interactive,
            camera: Camera::default(),
            tf: TransferFunction::preset("gray").unwrap(),
            settings: RenderSettings {
                width: w,
                height: h,
                ..Default::default()
            },
            layers: Vec::new(),
            request: "".into(),
        }
    }

    #[test]
    fn a_newer_request_cancels_the_render_in_flight() {
        let m = Mailbox::default();
        m.post(job(false, 10, 10));
        let _ = m.take().unwrap();
        let flag = m.start_render();
        assert!(!flag.is_cancelled());
        m.post(job(false, 10, 10));
        assert!(flag.is_cancelled());
        let flag = m.start_render();
        m.close();
        assert!(flag.is_cancelled());
    }

    #[test]
    fn a_still_frame_over_its_budget_refines_with_growing_budgets_to_the_unbudgeted_image() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ct");
        let source = voxcast_volume::generate::Generator::new(
            voxcast_volume::generate::Kind::Ct,
            [80, 80, 80],
            voxcast_volume::format::DType::U16,
            3,
        )
        .unwrap();
        let opts = voxcast_volume::ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        voxcast_volume::convert(&source, &out, &opts, &voxcast_volume::NoProgress).unwrap();
        let vol = TreeVolume::open(&out).unwrap();
        let mut j = job(false, 48, 48);
        j.tf = TransferFunction::preset("bone").unwrap();
        j.settings.lod = Lod::Lossless;
        j.settings.budget = Budget::Unlimited;
        let (free, _) = render(&vol, &j.camera, &j.tf, &j.settings).unwrap();
        j.settings.budget = Budget::Bytes(8192 * 4);
        let pass = Pass {
            scale: 1.0,
            is_final: true,
        };
        let mut pacer = Pacer::default();
        let mut budgets = vec![];
        let last = loop {
            let out = render_pass(std::slice::from_ref(&vol), None, &j, pass, &mut pacer, None).unwrap();
            let Outgoing::Frame {
                meta,
                bytes,
                next_budget,
            } = out
            else {
                panic!("an error frame")
            };
            let meta: serde_json::Value = serde_json::from_str(&meta).unwrap();
            assert_eq!(meta["final"], next_budget.is_none(), "only the last frame is final");
            budgets.push(meta["stats"]["budget_bytes"].as_u64().unwrap());
            match next_budget {
                Some(b) => j.settings.budget = Budget::Bytes(b),
                None => break bytes,
            }
        };
        assert!(budgets.len() >= 3, "{budgets:?}");
        assert!(budgets.windows(2).all(|w| w[1] == w[0] * 4), "{budgets:?}");
        let img = image::load_from_memory(&last).unwrap().to_rgb8();
        assert_eq!(
            img.as_raw(),
            &free.pixels,
            "the refinement ends at the unbudgeted image"
        );
    }

    #[test]
    fn the_mailbox_keeps_only_the_latest_request() {
        let m = Mailbox::default();
        let mut a = job(true, 10, 10);
        a.seq = 1;
        let mut b = a.clone();
        b.seq = 2;
        m.post(a);
        m.post(b);
        let (got, generation) = m.take().unwrap();
        assert_eq!(got.seq, 2);
        assert_eq!(generation, 2);
        m.close();
        assert!(m.take().is_none());
    }

    #[test]
    fn close_wakes_a_waiting_worker() {
        let m = Arc::new(Mailbox::default());
        let m2 = m.clone();
        let t = std::thread::spawn(move || m2.take().is_none());
        std::thread::sleep(Duration::from_millis(20));
        m.close();
        assert!(t.join().unwrap());
    }

    #[test]
    fn the_pacer_sizes_frames_to_the_budget() {
        let mut p = Pacer {
            thread_seconds_per_pixel: 1e-6,
            scale: 1.0,
            after_drag: false,
        };
        // 60 ms at 1 us per pixel is 60,000 pixels: sqrt(60000 / 1e6) of a 1000x1000 request.
        let s = p.scale_for(1000, 1000, Duration::from_millis(60), 1);
        assert!((s - 0.06f64.sqrt()).abs() < 1e-9, "{s}");
        // Two threads render twice the pixels in the same time.
        let s2 = p.scale_for(1000, 1000, Duration::from_millis(60), 2);
        assert!((s2 - 0.12f64.sqrt()).abs() < 1e-9, "{s2}");
        // Cheap frames run at full size, very slow ones at the floor.
        assert_eq!(p.scale_for(10, 10, INTERACTIVE_BUDGET, 1), 1.0);
        p.thread_seconds_per_pixel = 1.0;
        assert_eq!(p.scale_for(1000, 1000, INTERACTIVE_BUDGET, 1), MIN_SCALE);
        // Observing converges to the measured cost per thread: 1 ms for 1000 pixels on 4 threads.
        for _ in 0..40 {
            p.observe(1000, 1e-3, 4);
        }
        assert!((p.thread_seconds_per_pixel - 4e-6).abs() < 1e-9);
    }

    #[test]
    fn plans_end_in_one_final_full_frame() {
        let mut p = Pacer {
            thread_seconds_per_pixel: 1e-6,
            scale: 1.0,
            after_drag: false,
        };
        let full = Pass {
            scale: 1.0,
            is_final: true,
        };
        let moving = p.plan(&job(true, 1000, 1000), 1, 1);
        assert_eq!(moving.len(), 1);
        assert!(!moving[0].is_final && moving[0].scale < 1.0);
        // The still request that ends a drag needs no preview: the drag's last frame is one.
        assert_eq!(p.plan(&job(false, 1000, 1000), 1, 1), vec![full]);
        // Otherwise a 1 s full frame gets a preview first.
        let still = p.plan(&job(false, 1000, 1000), 1, 1);
        assert_eq!(still.len(), 2);
        assert_eq!(
            still[1],
            Pass {
                scale: 1.0,
                is_final: true
            }
        );
        // A fast one goes straight to the final frame.
        assert_eq!(
            p.plan(&job(false, 50, 50), 1, 1),
            vec![Pass {
                scale: 1.0,
                is_final: true
            }]
        );
    }

    /// Eight sessions dragging at once each get an eighth of the moving latency, so a round of
    /// all eight fits in it: their frames are smaller, not later.
    #[test]
    fn contending_sessions_get_smaller_moving_frames() {
        assert_eq!(interactive_budget(1), INTERACTIVE_BUDGET);
        assert_eq!(interactive_budget(8), MOVING_LATENCY / 8);
        assert!(interactive_budget(8) * 8 <= MOVING_LATENCY);
        let mut p = Pacer {
            thread_seconds_per_pixel: 1e-6,
            scale: 1.0,
            after_drag: false,
        };
        let alone = p.plan(&job(true, 384, 384), 1, 1)[0].scale;
        let crowded = p.plan(&job(true, 384, 384), 8, 1)[0].scale;
        let expected = (interactive_budget(8).as_secs_f64() / INTERACTIVE_BUDGET.as_secs_f64()).sqrt();
        assert!((crowded / alone - expected).abs() < 1e-9, "{alone} {crowded}");
    }

    #[test]
    fn reduced_passes_shrink_and_coarsen() {
        let mut base = job(true, 801, 601).settings;
        base.lod = Lod::Lossless;
        let s = pass_settings(
            &base,
            Pass {
                scale: 0.5,
                is_final: false,
            },
        );
        assert_eq!((s.width, s.height), (401, 301));
        assert_eq!(s.lod, Lod::Quality(1.0));
        assert_eq!(s.step, 2.0 * base.step);
        let s = pass_settings(
            &base,
            Pass {
                scale: 1.0,
                is_final: true,
            },
        );
        assert_eq!(s, base);
        let tiny = pass_settings(
            &base,
            Pass {
                scale: 1e-6,
                is_final: false,
            },
        );
        assert_eq!((tiny.width, tiny.height), (1, 1));
    }

    #[test]
    fn encodings_decode_back() {
        let (w, h) = (7u32, 5u32);
        let pixels: Vec<u8> = (0..w * h * 3).map(|i| (i * 5 % 256) as u8).collect();
        let png = encode(&pixels, w, h, true).unwrap();
        let back = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(back.as_raw(), &pixels);
        let jpeg = encode(&pixels, w, h, false).unwrap();
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8]);
        let back = image::load_from_memory(&jpeg).unwrap();
        assert_eq!((back.width(), back.height()), (w, h));
    }

    fn small_dataset(dir: &std::path::Path) -> TreeVolume {
        let out = dir.join("ct");
        let source = voxcast_volume::generate::Generator::new(
            voxcast_volume::generate::Kind::Ct,
            [48, 48, 48],
            voxcast_volume::format::DType::U16,
            3,
        )
        .unwrap();
        let opts = voxcast_volume::ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        voxcast_volume::convert(&source, &out, &opts, &voxcast_volume::NoProgress).unwrap();
        TreeVolume::open(&out).unwrap()
    }

    /// Issue 22 item 4: a still request with a budget of 0 ends in a final frame after a few
    /// refinements (it used to refine at 0 bytes forever).
    #[test]
    fn a_budget_of_zero_ends_in_a_final_frame() {
        let dir = tempfile::tempdir().unwrap();
        let vol = Arc::new(RwLock::new(vec![small_dataset(dir.path())]));
        let mailbox = Arc::new(Mailbox::default());
        let (tx, mut rx) = watch::channel::<Option<Arc<Outgoing>>>(None);
        let worker = {
            let (vol, mb) = (vol.clone(), mailbox.clone());
            std::thread::spawn(move || run_worker(vol, None, mb, tx, Arc::new(Scheduler::default()), ()))
        };
        let mut j = job(false, 32, 32);
        j.settings.budget = Budget::Bytes(0);
        mailbox.post(j);
        let start = Instant::now();
        let mut frames = 0;
        let final_seen = loop {
            if start.elapsed() > Duration::from_secs(30) {
                break false;
            }
            if rx.has_changed().unwrap_or(false) {
                let out = rx.borrow_and_update().clone();
                if let Some(Outgoing::Frame { meta, .. }) = out.as_deref() {
                    frames += 1;
                    let meta: serde_json::Value = serde_json::from_str(meta).unwrap();
                    if meta["final"] == true {
                        break true;
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        mailbox.close();
        worker.join().unwrap();
        assert!(final_seen, "no final frame within 30 s ({frames} frames)");
        assert!(frames <= MAX_REFINEMENTS + 2, "{frames} frames");
    }

    /// Issue 22 item 6: the session's slot is released when its worker ends, not before.
    #[test]
    fn a_session_counts_until_its_worker_ends() {
        let dir = tempfile::tempdir().unwrap();
        let vol = Arc::new(RwLock::new(vec![small_dataset(dir.path())]));
        let mailbox = Arc::new(Mailbox::default());
        let (tx, _rx) = watch::channel::<Option<Arc<Outgoing>>>(None);
        let count = Arc::new(AtomicU64::new(1));
        struct Slot(Arc<AtomicU64>);
        impl Drop for Slot {
            fn drop(&mut self) {
                self.0.fetch_sub(1, Ordering::SeqCst);
            }
        }
        // A render in flight holds the worker; closing the mailbox does not free the slot yet.
        let scheduler = Arc::new(Scheduler::default());
        let blocker = scheduler.turn(false, || false).unwrap();
        let worker = {
            let (vol, mb, sc, slot) = (vol.clone(), mailbox.clone(), scheduler.clone(), Slot(count.clone()));
            std::thread::spawn(move || run_worker(vol, None, mb, tx, sc, slot))
        };
        mailbox.post(job(false, 16, 16));
        while scheduler.waiting() == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(count.load(Ordering::SeqCst), 1);
        mailbox.close();
        worker.join().unwrap();
        assert_eq!(count.load(Ordering::SeqCst), 0, "the slot outlived its worker");
        drop(blocker);
    }

    /// A session's pool never has more threads than cores, however many are asked for.
    #[test]
    fn session_pools_are_capped_at_the_cores() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut p = SessionPool::default();
        assert_eq!(p.get(Some(256)).unwrap().current_num_threads(), cores);
        assert_eq!(p.get(None).unwrap().current_num_threads(), cores);
        assert_eq!(p.get(Some(1)).unwrap().current_num_threads(), 1);
        // The single-thread pool of moving passes stays beside the full one.
        let both = if cores == 1 { 1 } else { cores + 1 };
        assert_eq!(p.threads(), both);
        assert_eq!(p.get(None).unwrap().current_num_threads(), cores);
        assert_eq!(p.threads(), both, "no pool was rebuilt");
    }
}
