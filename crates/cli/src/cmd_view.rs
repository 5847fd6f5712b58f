//! `voxcast view`: serve the interactive viewer for a dataset (see docs/viewer.md).

use anyhow::Context;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use voxcast_view::{Viewer, ViewerConfig};

#[derive(clap::Args)]
pub struct Args {
    /// The dataset directory (made by `voxcast convert`), or an OME-Zarr multiscale image read in
    /// place: a folder, an http(s):// URL or an s3://bucket/path (docs/in-place.md).
    pub dataset: PathBuf,
    /// For an s3:// store: the S3-compatible endpoint (http(s)://host:port); default
    /// AWS_ENDPOINT_URL_S3, then AWS_ENDPOINT_URL, then AWS's own (docs/in-place.md).
    #[arg(long, value_name = "URL")]
    pub s3_endpoint: Option<String>,
    /// Port to listen on (0: any free port).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// Address to listen on. Anything but a loopback address lets other machines reach the
    /// viewer (still behind the token) and accepts any Host name.
    #[arg(long, default_value_t = IpAddr::V4(Ipv4Addr::LOCALHOST))]
    pub bind: IpAddr,
    /// Do not open a browser.
    #[arg(long)]
    pub no_browser: bool,
    /// Most viewer sessions (browser tabs) open at once.
    #[arg(long, default_value_t = 4)]
    pub max_sessions: usize,
    /// Read bricks with plain reads instead of a memory map (network filesystems, untrusted files).
    #[arg(long)]
    pub no_mmap: bool,
    /// Another dataset on the same grid shown as one more layer of the channel list, e.g. a
    /// segmentation (label dataset) over its scan. Repeatable.
    #[arg(long, value_name = "DATASET")]
    pub overlay: Vec<PathBuf>,
    /// Render every frame on all the ranks of an MPI job (run under mpirun or srun): rank 0
    /// serves the page. Single-channel datasets; needs a build with --features mpi; see
    /// docs/mpi.md.
    #[arg(long)]
    pub mpi: bool,
    /// With --mpi: the longest a rank waits for another at one step of a frame, and the longest
    /// the other ranks wait to hear from rank 0 (it sends a keep-alive four times as often).
    #[arg(long, value_name = "SECONDS", default_value_t = 60.0, requires = "mpi")]
    pub mpi_timeout: f64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.mpi {
        return crate::cmd_mpi::view(args);
    }
    serve(args, None)
}

/// Serve the viewer; with `frames`, every frame is rendered through it (`view --mpi`).
pub fn serve(args: Args, frames: Option<voxcast_view::FrameSource>) -> anyhow::Result<()> {
    crate::paths::set_s3_endpoint(args.s3_endpoint.clone());
    let config = ViewerConfig {
        bind: SocketAddr::new(args.bind, args.port),
        max_sessions: args.max_sessions,
        access: if args.no_mmap {
            voxcast_volume::Access::Read
        } else {
            voxcast_volume::Access::Mmap
        },
        overlays: args.overlay.clone(),
        frames,
        ..Default::default()
    };
    // An OME-Zarr image is read in place; anything else must be a dataset (one line if not),
    // before the server starts.
    let store = crate::paths::is_store(&args.dataset, &crate::paths::classify(&args.dataset));
    let in_place = if store {
        Some(crate::paths::open_store(&args.dataset)?.volume)
    } else {
        drop(crate::paths::open_dataset(&args.dataset, voxcast_volume::Access::Mmap)?);
        None
    };
    for o in &args.overlay {
        let what = crate::paths::classify(o);
        if !matches!(what, crate::paths::Input::Dataset) {
            anyhow::bail!("--overlay: {}", crate::paths::not_a_dataset(o, &what, false));
        }
    }
    let dataset = args.dataset.clone();
    let ready = |viewer: &Viewer| {
        let url = viewer.url();
        println!("voxcast view: serving {} at", dataset.display());
        println!("    {url}");
        if !viewer.local_addr().ip().is_loopback() {
            println!(
                "    (listening on {}; from another machine use its name with this port and token)",
                viewer.local_addr()
            );
        }
        for note in viewer.notes() {
            if note.starts_with("warning") {
                eprintln!("{note}");
            } else {
                println!("{note}");
            }
        }
        println!("Ctrl-C stops.");
        if !args.no_browser {
            open_browser(&url);
        }
    };
    match in_place {
        Some(volume) => {
            let name = args
                .dataset
                .file_name()
                .map_or_else(|| "store".into(), |n| n.to_string_lossy().into_owned());
            Viewer::run_blocking_with(vec![volume], name, config, ready)
        }
        None => Viewer::run_blocking(&args.dataset, config, ready),
    }
    .with_context(|| format!("viewing {}", args.dataset.display()))
}

/// Open `url` in the user's browser when there is a display to show one on; silently skip
/// otherwise (a headless server, an SSH session).
fn open_browser(url: &str) {
    let has_display = cfg!(target_os = "macos")
        || std::env::var_os("DISPLAY").is_some()
        || std::env::var_os("WAYLAND_DISPLAY").is_some();
    let opener = std::env::var("BROWSER")
        .ok()
        .filter(|b| !b.is_empty())
        .or_else(|| has_display.then(|| if cfg!(target_os = "macos") { "open" } else { "xdg-open" }.to_string()));
    if let Some(cmd) = opener {
        let _ = std::process::Command::new(cmd)
            .arg(url)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn();
    }
}
