//! The principal type in this crate is a [`Viewer`]: a small web server that shows one dataset in
//! the browser, configured by a [`ViewerConfig`]. It is what `voxcast view` runs, on the machine
//! that holds the data, opened locally or through an SSH tunnel.
//!
//! * [`security`]: the token, the Host check against DNS rebinding, the WebSocket Origin check.
//! * [`protocol`]: the WebSocket messages and the transfer-function exchange format.
//! * [`session`]: one render worker per session, latest request wins, progressive refinement.
//! * [`server`]: the routes (axum) and the session loop.
//! * [`histogram`]: the data's histogram for the transfer-function editor.
//!
//! The page (HTML, JavaScript, CSS in `web/`) is compiled into the binary; there is no build step
//! and nothing is fetched from elsewhere. See `docs/viewer.md`.
//!
//! ```no_run
//! # async fn run() -> Result<(), voxcast_view::ViewError> {
//! use voxcast_view::{Viewer, ViewerConfig};
//! let viewer = Viewer::start("/data/ct.vx", ViewerConfig::default()).await?;
//! println!("open {}", viewer.url());
//! viewer.serve(std::future::pending()).await
//! # }
//! ```

pub mod histogram;
pub mod protocol;
pub mod schedule;
pub mod security;
pub mod server;
pub mod session;

use security::{HostPolicy, Token};
use std::future::Future;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use voxcast_volume::{Access, TreeVolume, VolumeError};

/// Errors of the viewer.
#[derive(Debug, Error)]
pub enum ViewError {
    /// The dataset could not be opened.
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// The listening socket could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
    /// Serving failed.
    #[error("server: {0}")]
    Serve(std::io::Error),
    /// The operating system's random source failed.
    #[error("no random source for the token: {0}")]
    Random(String),
    /// A configuration value is unusable.
    #[error("{0}")]
    Config(String),
    /// A client message is malformed or out of range.
    #[error("{0}")]
    Protocol(String),
}

/// One frame rendered somewhere other than this process's render pool: given the job and the
/// pass's settings (size, step, LOD and budget already set), the image and its stats, or the
/// line to show. `voxcast view --mpi` renders every frame on all the ranks of an MPI job.
pub type RenderFrame = dyn Fn(
        &protocol::Job,
        session::Pass,
        &voxcast_render::RenderSettings,
    ) -> Result<(voxcast_render::Image, voxcast_render::RenderStats), String>
    + Send
    + Sync;

/// Where the viewer's frames are rendered (see [`RenderFrame`]).
#[derive(Clone)]
pub struct FrameSource {
    /// The renderer.
    pub render: Arc<RenderFrame>,
    /// What the viewer says about it at start (one line, e.g. "frames: 4 MPI ranks").
    pub note: String,
}

impl std::fmt::Debug for FrameSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSource")
            .field("note", &self.note)
            .finish_non_exhaustive()
    }
}

/// How the viewer listens.
#[derive(Debug, Clone)]
pub struct ViewerConfig {
    /// Listening address; port 0 picks a free port (default `127.0.0.1:0`).
    pub bind: SocketAddr,
    /// Which Host headers are accepted (`None`: loopback names only when `bind` is a loopback
    /// address, any otherwise).
    pub host_policy: Option<HostPolicy>,
    /// Most WebSocket sessions open at once (default 4).
    pub max_sessions: usize,
    /// The token (`None`: a fresh random one).
    pub token: Option<Token>,
    /// How bricks are read: memory map (default) or plain reads (`--no-mmap`).
    pub access: Access,
    /// Time a client has to send a request's headers (default 10 s).
    pub header_timeout: Duration,
    /// Most HTTP connections at once (`None`: from the open-file limit, see
    /// [`server::max_connections`]).
    pub max_connections: Option<usize>,
    /// Datasets on the same grid shown as extra layers after the channels (`--overlay`),
    /// typically a segmentation over its scan; each single-channel.
    pub overlays: Vec<PathBuf>,
    /// Render frames elsewhere (`None`: on this process's pools). A frame so rendered is not
    /// cancelled by a newer request; it is dropped when it ends.
    pub frames: Option<FrameSource>,
}

impl Default for ViewerConfig {
    fn default() -> Self {
        ViewerConfig {
            bind: SocketAddr::from((Ipv4Addr::LOCALHOST, 0)),
            host_policy: None,
            max_sessions: 4,
            token: None,
            access: Access::Mmap,
            header_timeout: Duration::from_secs(10),
            max_connections: None,
            overlays: Vec::new(),
            frames: None,
        }
    }
}

/// Open each overlay (a single-channel dataset on the grid of `h0`), or say in one line why not.
fn open_overlays(paths: &[PathBuf], access: Access, h0: &voxcast_format::Header) -> Result<Vec<TreeVolume>, ViewError> {
    paths
        .iter()
        .map(|p| {
            let bad = |why: String| ViewError::Config(format!("overlay {}: {why}", p.display()));
            let vol = TreeVolume::open_with(p, access).map_err(|e| bad(e.to_string()))?;
            if vol.channel_count() > 1 {
                return Err(bad(format!(
                    "has {} channels; an overlay is a single-channel dataset",
                    vol.channel_count()
                )));
            }
            voxcast_render::channels::check_same_grid(h0, vol.header(), false).map_err(|e| bad(e.to_string()))?;
            Ok(vol)
        })
        .collect()
}

/// A bound viewer, ready to [`serve`](Viewer::serve).
pub struct Viewer {
    listener: tokio::net::TcpListener,
    state: Arc<server::AppState>,
    addr: SocketAddr,
}

impl Viewer {
    /// Open the dataset in `dir`, compute its histogram and bind the listener.
    pub async fn start(dir: impl AsRef<Path>, config: ViewerConfig) -> Result<Viewer, ViewError> {
        let dir = dir.as_ref().to_path_buf();
        let access = config.access;
        // Opening reads and checks the whole octree: not on a runtime thread.
        let volume = {
            let dir = dir.clone();
            tokio::task::spawn_blocking(move || TreeVolume::open_channels(&dir, access))
                .await
                .map_err(|e| ViewError::Config(format!("opening the dataset failed: {e}")))??
        };
        let name = dir
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "dataset".into());
        Viewer::with_channels(volume, name, config).await
    }

    /// Serve an already opened volume under a display name.
    pub async fn with_volume(volume: TreeVolume, name: String, config: ViewerConfig) -> Result<Viewer, ViewError> {
        Viewer::with_channels(vec![volume], name, config).await
    }

    /// Serve the channels of one dataset, in order ([`TreeVolume::open_channels`]), under a
    /// display name, with the config's overlays after them.
    pub async fn with_channels(
        mut volumes: Vec<TreeVolume>,
        name: String,
        mut config: ViewerConfig,
    ) -> Result<Viewer, ViewError> {
        if volumes.is_empty() {
            return Err(ViewError::Config("no channel to show".into()));
        }
        if !config.overlays.is_empty() {
            let (paths, access) = (config.overlays.clone(), config.access);
            let h0 = volumes[0].header().clone();
            let overlays = tokio::task::spawn_blocking(move || open_overlays(&paths, access, &h0))
                .await
                .map_err(|e| ViewError::Config(format!("opening the overlays failed: {e}")))??;
            volumes.extend(overlays);
        }
        if config.max_sessions == 0 {
            return Err(ViewError::Config("max_sessions must be at least 1".into()));
        }
        let token = match config.token.clone() {
            Some(t) => t,
            None => Token::generate()?,
        };
        config.host_policy.get_or_insert(server::default_policy(&config.bind));
        let listener = server::bind(config.bind).await?;
        let addr = listener.local_addr().map_err(ViewError::Serve)?;
        // The histogram reads a level of the data: off the runtime's threads too.
        let port = addr.port();
        let state = tokio::task::spawn_blocking(move || server::AppState::new(volumes, name, config, token, port))
            .await
            .map_err(|e| ViewError::Config(format!("preparing the dataset failed: {e}")))?;
        Ok(Viewer {
            listener,
            state: Arc::new(state),
            addr,
        })
    }

    /// The address listened on.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The token.
    pub fn token(&self) -> &Token {
        &self.state.token
    }

    /// The URL to open, token included. For a wildcard bind (`0.0.0.0`) it names 127.0.0.1;
    /// from another machine use this machine's name with the same port and token.
    pub fn url(&self) -> String {
        let ip = self.addr.ip();
        let host = if ip.is_unspecified() {
            "127.0.0.1".to_string()
        } else if ip.is_ipv6() {
            format!("[{ip}]")
        } else {
            ip.to_string()
        };
        format!(
            "http://{host}:{}/?token={}",
            self.addr.port(),
            self.state.token.as_str()
        )
    }

    /// What a person starting the viewer should be told besides the URL: how to reach it
    /// through SSH for this bind address, and a warning when other machines can reach it.
    pub fn notes(&self) -> Vec<String> {
        let (ip, port) = (self.addr.ip(), self.addr.port());
        let mut notes = Vec::new();
        if !ip.is_loopback() {
            notes.push(format!(
                "warning: listening on {}: anyone who can reach this address and learns the token can \
                 view the dataset, and the connection is not encrypted (plain HTTP). The token is the \
                 only protection; prefer the default loopback address and an SSH tunnel.",
                self.addr
            ));
        }
        // The tunnel ends where the server listens: loopback for a wildcard or loopback bind.
        let target = if ip.is_unspecified() || ip.is_loopback() {
            "127.0.0.1".to_string()
        } else if ip.is_ipv6() {
            format!("[{ip}]")
        } else {
            ip.to_string()
        };
        notes.push(format!(
            "Through SSH: ssh -L {port}:{target}:{port} THIS-HOST, then open http://127.0.0.1:{port}/?token={}",
            self.state.token.as_str()
        ));
        if let Some(f) = &self.state.config.frames {
            notes.push(f.note.clone());
        }
        notes
    }

    /// Serve until `shutdown` completes.
    pub async fn serve(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<(), ViewError> {
        let app = server::router(self.state.clone());
        let cap = self
            .state
            .config
            .max_connections
            .unwrap_or_else(server::max_connections);
        server::serve_connections(self.listener, app, cap, self.state.config.header_timeout, shutdown).await
    }

    /// Run the viewer on its own tokio runtime until Ctrl-C: `ready` is called once the
    /// listener is bound (to print the URL and open a browser). For the CLI, which has no runtime.
    pub fn run_blocking(
        dir: impl AsRef<Path>,
        config: ViewerConfig,
        ready: impl FnOnce(&Viewer),
    ) -> Result<(), ViewError> {
        block_on_viewer(Viewer::start(dir, config), ready)
    }

    /// [`run_blocking`](Self::run_blocking) for volumes already opened (the channels of one
    /// dataset, or an OME-Zarr image read in place), served under `name`.
    pub fn run_blocking_with(
        volumes: Vec<TreeVolume>,
        name: String,
        config: ViewerConfig,
        ready: impl FnOnce(&Viewer),
    ) -> Result<(), ViewError> {
        block_on_viewer(Viewer::with_channels(volumes, name, config), ready)
    }
}

/// Bind the viewer `start` makes on a new runtime, call `ready`, and serve until Ctrl-C.
fn block_on_viewer(
    start: impl Future<Output = Result<Viewer, ViewError>>,
    ready: impl FnOnce(&Viewer),
) -> Result<(), ViewError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(ViewError::Serve)?;
    rt.block_on(async {
        let viewer = start.await?;
        ready(&viewer);
        viewer
            .serve(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await
    })
}
