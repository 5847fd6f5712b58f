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

#[cfg(feature = "mpi")]
pub fn convert(a: crate::cmd_convert::Args) -> Result<()> {
    use crate::cmd_convert::{checked_source, input_name, options, print_report};
    use anyhow::bail;
    use std::time::Duration;
    use voxcast_mpi::mpi_transport::MpiTransport;
    use voxcast_mpi::Transport;
    use voxcast_volume::NoProgress;

    if !(a.mpi_timeout.is_finite() && a.mpi_timeout > 0.0) {
        bail!("--mpi-timeout {} must be a positive number of seconds", a.mpi_timeout);
    }
    let Some(t) = MpiTransport::init(Duration::from_secs_f64(a.mpi_timeout)) else {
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
    use std::time::Duration;
    use voxcast_mpi::mpi_transport::MpiTransport;
    use voxcast_mpi::{MpiError, Transport};
    use voxcast_render::{Mode, TransferFunction};
    use voxcast_volume::{Access, TreeVolume};

    if !(a.mpi_timeout.is_finite() && a.mpi_timeout > 0.0) {
        bail!("--mpi-timeout {} must be a positive number of seconds", a.mpi_timeout);
    }
    let Some(t) = MpiTransport::init(Duration::from_secs_f64(a.mpi_timeout)) else {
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
