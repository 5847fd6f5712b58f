//! `voxcast render --mpi`: one frame rendered by every rank of an MPI job, and `voxcast convert
//! --mpi`: one dataset converted by every rank (see docs/mpi.md). Only rank 0 prints: the
//! stats or the report, or the one error line of the whole job.

use crate::cmd_render::Args;
use anyhow::Result;

#[cfg(not(feature = "mpi"))]
const NO_MPI: &str = "this voxcast was built without MPI: build it with `cargo build --release --features mpi` (needs an MPI library such as Debian's libopenmpi-dev, and libclang-dev)";

#[cfg(not(feature = "mpi"))]
pub fn render(_a: Args) -> Result<()> {
    anyhow::bail!(NO_MPI)
}

#[cfg(not(feature = "mpi"))]
pub fn convert(_a: crate::cmd_convert::Args) -> Result<()> {
    anyhow::bail!(NO_MPI)
}

#[cfg(not(feature = "mpi"))]
pub fn view(_a: crate::cmd_view::Args) -> Result<()> {
    anyhow::bail!(NO_MPI)
}

/// An error's cause chain in one line, as main prints it.
#[cfg(feature = "mpi")]
fn one_line(e: &anyhow::Error) -> String {
    let mut msg = String::new();
    for cause in e.chain().map(|c| c.to_string()) {
        if msg.is_empty() {
            msg = cause;
        } else if !msg.ends_with(&cause) {
            msg = format!("{msg}: {cause}");
        }
    }
    msg
}

/// `--mpi-timeout`, checked: a positive, finite number of seconds.
#[cfg(feature = "mpi")]
fn timeout(seconds: f64) -> Result<std::time::Duration> {
    if !(seconds.is_finite() && seconds > 0.0) {
        anyhow::bail!("--mpi-timeout {seconds} must be a positive number of seconds");
    }
    Ok(std::time::Duration::from_secs_f64(seconds))
}

#[cfg(feature = "mpi")]
pub fn convert(a: crate::cmd_convert::Args) -> Result<()> {
    use crate::cmd_convert::{checked_source, input_name, options, print_report};
    use anyhow::bail;
    use voxcast_mpi::mpi_transport::MpiTransport;
    use voxcast_mpi::Transport;
    use voxcast_volume::NoProgress;

    let Some(t) = MpiTransport::init(timeout(a.mpi_timeout)?) else {
        bail!("MPI is already initialized in this process");
    };
    t.converting();
    let rank = t.rank();
    // Every rank opens the input; rank 0 also checks the output. A failure goes to every rank
    // at the first step, and rank 0 prints it.
    let source = checked_source(&a, rank == 0).map_err(|e| one_line(&e));
    let name = input_name(&a);
    let result = voxcast_mpi::convert(
        &t,
        source.as_deref().map_err(|e| e.clone()),
        &a.output,
        &options(&a),
        &NoProgress,
    );
    match (result, &source) {
        (Ok(r), Ok(src)) => {
            if rank == 0 {
                print_report(&a, &name, src.as_ref(), &r);
                println!("ranks {}", t.size());
            }
            Ok(())
        }
        (Err(e), _) => {
            let line = match e {
                // This rank's own input: the line says so without the rank number.
                voxcast_volume::VolumeError::Invalid(m) if source.as_ref().is_err_and(|s| *s == m) => m,
                e => format!("converting {name}: {e}"),
            };
            t.end_job_with(Some(&line))
        }
        (Ok(_), Err(_)) => unreachable!("a rank without its input cannot succeed"),
    }
}

#[cfg(feature = "mpi")]
pub fn render(a: Args) -> Result<()> {
    use crate::cmd_render::{print_stats, IntegratorArg};
    use crate::paths::{self, Input};
    use anyhow::{bail, Context};
    use voxcast_mpi::mpi_transport::MpiTransport;
    use voxcast_mpi::{MpiError, Transport};
    use voxcast_render::{Mode, TransferFunction};
    use voxcast_volume::{Access, TreeVolume};

    let Some(t) = MpiTransport::init(timeout(a.mpi_timeout)?) else {
        bail!("MPI is already initialized in this process");
    };
    let rank = t.rank();
    let frame = || -> Result<Option<(voxcast_render::Image, voxcast_render::RenderStats, voxcast_mpi::MpiStats)>> {
        if rank == 0 {
            paths::check_output_png(&a.output, "output image")?;
        }
        let what = paths::classify(&a.input);
        if a.integrator == Some(IntegratorArg::Raw) || !matches!(what, Input::Dataset) {
            bail!(
                "--mpi renders datasets with the tree integrator: {}",
                paths::not_a_dataset(&a.input, &what, true)
            );
        }
        let tf = TransferFunction::load(a.view.tf_spec())?;
        let access = if a.view.no_mmap { Access::Read } else { Access::Mmap };
        let opened = TreeVolume::open_with(&a.input, access)
            .map_err(|e| format!("cannot open dataset {}: {e}", a.input.display()));
        if !a.view.overlay.is_empty() {
            bail!("--mpi renders one dataset; render --overlay without --mpi");
        }
        if a.view.channels.is_some() || opened.as_ref().is_ok_and(|v| v.channel_count() > 1) {
            bail!("--mpi renders single-channel datasets; render several channels (--channels) without --mpi");
        }
        let levels = opened.as_ref().map_or(1, |v| v.geometry().level_count());
        let settings = a.view.settings(levels)?;
        if matches!(settings.mode, Mode::Mip | Mode::MinIp) {
            bail!("--mpi composites DVR and isosurfaces; MIP and MinIP need a maximum across ranks, which it does not do yet: render them without --mpi");
        }
        Ok(voxcast_mpi::render(&t, || opened, &a.view.camera(), &tf, &settings)?)
    };
    match frame() {
        Ok(Some((img, stats, mpi))) => {
            paths::write_png(&img, &a.output).with_context(|| "rank 0 cannot write the image".to_string())?;
            if a.view.stats_json {
                let mut v = serde_json::to_value(&stats)?;
                v["mpi"] = serde_json::to_value(&mpi)?;
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                if a.view.stats {
                    print_stats(&stats);
                    println!("ranks           {} ({})", mpi.ranks, mpi.scheme);
                    let parts: Vec<String> = mpi.render_s.iter().map(|s| format!("{s:.3}")).collect();
                    println!("part time       {} s by rank", parts.join(", "));
                    let n: Vec<String> = mpi.samples.iter().map(|n| n.to_string()).collect();
                    println!("part samples    {} by rank", n.join(", "));
                    let w: Vec<String> = mpi.weights.iter().map(|w| format!("{w:.0}")).collect();
                    println!(
                        "part weight     {} by rank (estimated samples, in bricks)",
                        w.join(", ")
                    );
                    println!(
                        "compositing     {:.4} s, {} bytes exchanged",
                        mpi.composite_s, mpi.bytes_exchanged
                    );
                }
                println!("wrote {}", a.output.display());
            }
            Ok(())
        }
        Ok(None) => Ok(()),
        Err(e) => {
            if let Some(MpiError::CalledOff) = e.downcast_ref::<MpiError>() {
                t.end_job_with(None);
            }
            t.end_job_with(Some(&one_line(&e)))
        }
    }
}

/// One viewer frame as rank 0 orders it: the page's request, as received, and the pass.
#[cfg(feature = "mpi")]
#[derive(serde::Serialize, serde::Deserialize)]
struct ViewOrder {
    request: String,
    scale: f64,
    is_final: bool,
    /// The pass's budget (a refinement frame's grows).
    budget: voxcast_render::Budget,
}

/// Render `order` on every rank: each parses the request as the viewer did and takes the same
/// pass, so every rank holds the same settings without sending them.
#[cfg(feature = "mpi")]
fn view_frame<T: voxcast_mpi::Transport>(
    t: &T,
    vol: &voxcast_volume::TreeVolume,
    order: &ViewOrder,
) -> Result<Option<(voxcast_render::Image, voxcast_render::RenderStats)>> {
    use voxcast_view::session::{pass_settings, Pass};
    let levels = vol.geometry().level_count();
    let job = voxcast_view::protocol::parse_message(&order.request, levels, 1)?;
    let pass = Pass {
        scale: order.scale,
        is_final: order.is_final,
    };
    // The page's thread count stays in the settings: like `--threads` of `render --mpi`, it is
    // per rank. The budget is the pass's (a refinement frame's grows).
    let mut settings = pass_settings(&job.settings, pass);
    settings.budget = order.budget;
    let frame = voxcast_mpi::render_opened(t, Ok(vol), &job.camera, &job.tf, &settings)?;
    Ok(frame.map(|(img, stats, _)| (img, stats)))
}

/// Why rank 0 will not send a request to the other ranks (the page shows the line), if it will not.
#[cfg(feature = "mpi")]
fn refused(job: &voxcast_view::protocol::Job) -> Option<String> {
    use voxcast_render::Mode;
    if matches!(job.settings.mode, Mode::Mip | Mode::MinIp) {
        return Some(
            "view --mpi composites DVR and isosurfaces; MIP and MinIP need a maximum across ranks, which it does not do yet: view them without --mpi"
                .into(),
        );
    }
    (!job.layers.is_empty()).then(|| "view --mpi shows one channel".to_string())
}

#[cfg(feature = "mpi")]
const ORDER_FRAME: u8 = b'f';
#[cfg(feature = "mpi")]
const ORDER_ALIVE: u8 = b'a';
#[cfg(feature = "mpi")]
const ORDER_STOP: u8 = b's';

/// `voxcast view --mpi`: rank 0 serves the page on other threads and, on its main thread (the
/// only one that calls MPI), sends each frame to every rank and renders its own part; the other
/// ranks wait for orders. Between frames rank 0 sends a keep-alive every quarter of the timeout,
/// so a rank that hears nothing for a whole timeout knows rank 0 is gone and ends the job. A
/// frame that fails on any rank ends the job with one line from rank 0.
#[cfg(feature = "mpi")]
pub fn view(a: crate::cmd_view::Args) -> Result<()> {
    use crate::paths::{self, Input};
    use anyhow::{bail, Context};
    use std::sync::mpsc;
    use std::sync::{Arc, Mutex};
    use voxcast_mpi::mpi_transport::MpiTransport;
    use voxcast_mpi::transport::tag;
    use voxcast_mpi::Transport;
    use voxcast_volume::{Access, TreeVolume};

    let Some(t) = MpiTransport::init_viewer(timeout(a.mpi_timeout)?) else {
        bail!("cannot start MPI for the viewer: it is already initialized in this process, or the MPI library has no thread support");
    };
    let rank = t.rank();
    // The same checks on every rank (same arguments); a failure ends the job with one line.
    let opened = (|| -> Result<TreeVolume> {
        let what = paths::classify(&a.dataset);
        if !matches!(what, Input::Dataset) {
            bail!(
                "--mpi views datasets: {}",
                paths::not_a_dataset(&a.dataset, &what, false)
            );
        }
        if !a.overlay.is_empty() {
            bail!("--mpi shows one dataset; view --overlay without --mpi");
        }
        let access = if a.no_mmap { Access::Read } else { Access::Mmap };
        let vol = TreeVolume::open_with(&a.dataset, access)
            .with_context(|| format!("cannot open dataset {}", a.dataset.display()))?;
        if vol.channel_count() > 1 {
            bail!("--mpi shows single-channel datasets; view several channels without --mpi");
        }
        Ok(vol)
    })();
    let vol = match opened {
        Ok(v) => v,
        Err(e) => t.end_job_with(Some(&one_line(&e))),
    };
    let alive_every = t.timeout() / 4;
    if rank != 0 {
        loop {
            let order = match t.exchange(tag::VIEW, Vec::new(), &[0]) {
                Ok(mut m) => m.remove(0),
                Err(e) => t.end_job_with(Some(&format!("rank {rank} heard nothing from rank 0: {e}"))),
            };
            match order.split_first() {
                Some((&ORDER_ALIVE, _)) => {}
                Some((&ORDER_STOP, _)) => return Ok(()),
                Some((&ORDER_FRAME, body)) => {
                    let done = serde_json::from_slice::<ViewOrder>(body)
                        .map_err(anyhow::Error::from)
                        .and_then(|o| view_frame(&t, &vol, &o));
                    if let Err(e) = done {
                        t.end_job_with(Some(&one_line(&e)));
                    }
                }
                _ => t.end_job_with(Some(&format!("rank {rank} got an order it does not know"))),
            }
        }
    }
    type Reply = mpsc::Sender<Result<(voxcast_render::Image, voxcast_render::RenderStats), String>>;
    let (orders, inbox) = mpsc::channel::<(ViewOrder, Reply)>();
    let orders = Mutex::new(orders);
    let render = move |job: &voxcast_view::protocol::Job,
                       pass: voxcast_view::session::Pass,
                       s: &voxcast_render::RenderSettings| {
        if let Some(why) = refused(job) {
            return Err(why);
        }
        let order = ViewOrder {
            request: job.request.to_string(),
            scale: pass.scale,
            is_final: pass.is_final,
            budget: s.budget,
        };
        let (reply, answer) = mpsc::channel();
        orders
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .send((order, reply))
            .map_err(|_| "the MPI frame loop has ended".to_string())?;
        answer.recv().map_err(|_| "the MPI frame loop has ended".to_string())?
    };
    let frames = voxcast_view::FrameSource {
        render: Arc::new(render),
        note: format!(
            "frames: rendered by all {} MPI ranks (sort-last, docs/mpi.md); a frame that fails on any rank ends the job",
            t.size()
        ),
    };
    let server = std::thread::Builder::new()
        .name("voxcast-view-mpi".into())
        .spawn(move || crate::cmd_view::serve(a, Some(frames)))
        .context("cannot start the viewer's thread")?;
    let everyone = |what: Vec<u8>| (1..t.size()).map(|r| (r, what.clone())).collect::<Vec<_>>();
    loop {
        match inbox.recv_timeout(alive_every) {
            Ok((order, reply)) => {
                let mut msg = vec![ORDER_FRAME];
                msg.extend(serde_json::to_vec(&order)?);
                if let Err(e) = t.exchange(tag::VIEW, everyone(msg), &[]) {
                    t.end_job(&e);
                }
                match view_frame(&t, &vol, &order) {
                    Ok(frame) => {
                        let _ = reply.send(frame.ok_or_else(|| "rank 0 got no image".to_string()));
                    }
                    Err(e) => t.end_job_with(Some(&one_line(&e))),
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                if let Err(e) = t.exchange(tag::VIEW, everyone(vec![ORDER_ALIVE]), &[]) {
                    t.end_job(&e);
                }
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    // The server has stopped (Ctrl-C without a launcher, or it failed): the others stop too.
    let served = server
        .join()
        .unwrap_or_else(|_| Err(anyhow::anyhow!("the viewer's thread panicked")));
    if let Err(e) = &served {
        t.end_job_with(Some(&one_line(e)));
    }
    if let Err(e) = t.exchange(tag::VIEW, everyone(vec![ORDER_STOP]), &[]) {
        t.end_job(&e);
    }
    served
}
