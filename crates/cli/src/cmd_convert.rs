//! `voxcast convert`: a raw file (or any importable volume) to a dataset, streaming.

use crate::import_args::ImportArgs;
use crate::paths::Input;
use crate::progress::{human_bytes, parse_dims, parse_dtype, parse_size, parse_spacing, Bar};
use anyhow::{bail, Context};
use std::path::{Path, PathBuf};
use voxcast_volume::convert::{cancel_on_interrupt, convert_channels, ConvertOptions};
use voxcast_volume::format::{DType, Layout};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::{Endian, RawSource, VolumeSource};

/// Byte order of a raw input.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EndianArg {
    #[default]
    Little,
    Big,
}

/// Voxel order inside a brick.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LayoutArg {
    /// Morton (Z-order) curve.
    #[default]
    Morton,
    /// Row-major (x fastest).
    Linear,
}

#[derive(clap::Args)]
pub struct Args {
    /// The input: a raw file (give --dims and --dtype) or a volume the importers recognise.
    #[arg(required_unless_present = "generate")]
    pub input: Option<PathBuf>,
    /// Convert a synthetic volume made on the fly (ct, em, ml, sparse; give --dims and --dtype)
    /// instead of an input file: no raw file on disk, so volumes larger than the free disk space
    /// twice over work. The empty space of ct and sparse is skipped, not generated.
    #[arg(long, value_name = "KIND", conflicts_with = "input",
          value_parser = |s: &str| s.parse::<Kind>().map_err(|e| e.to_string()))]
    pub generate: Option<Kind>,
    /// Seed of --generate (ct, em, sparse).
    #[arg(long, default_value_t = 0, requires = "generate")]
    pub seed: u64,
    /// Output dataset directory.
    #[arg(short = 'o', long = "output", value_name = "OUT")]
    pub output: PathBuf,
    /// Raw input: voxels per axis, W,H,D (x fastest in the file).
    #[arg(long, value_name = "W,H,D", value_parser = parse_dims)]
    pub dims: Option<[u64; 3]>,
    /// Raw input: voxel type (u8, i8, u16, i16, u32, f32).
    #[arg(long, value_parser = parse_dtype)]
    pub dtype: Option<DType>,
    /// Raw input: byte order.
    #[arg(long, value_enum, default_value_t = EndianArg::Little)]
    pub endian: EndianArg,
    /// Raw input: physical voxel size x,y,z (default 1,1,1).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_spacing)]
    pub spacing: Option<[f64; 3]>,
    /// Raw input: bytes to skip at the start of the file.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub header_bytes: u64,
    /// Brick edge in voxels: 16, 32, 64, 128 or 256.
    #[arg(long, default_value_t = 64)]
    pub brick: u64,
    /// Voxel order inside a brick.
    #[arg(long, value_enum, default_value_t = LayoutArg::Morton)]
    pub layout: LayoutArg,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Memory budget for tiles and scratch (K/M/G/T suffixes, powers of 1024).
    #[arg(long, value_name = "BYTES", default_value = "1G", value_parser = parse_size)]
    pub memory: u64,
    /// Replace an existing dataset at OUT.
    #[arg(long)]
    pub force: bool,
    /// Start even when the worst case (every brick stored, or for a source that knows its empty
    /// regions every brick outside them) exceeds the free disk space. A full disk then stops the
    /// conversion and removes its output.
    #[arg(long)]
    pub no_space_check: bool,
    /// The input is a label volume (a segmentation, integer ids): coarse levels take the most
    /// frequent id instead of filtering, and renders sample the nearest voxel. Automatic for a
    /// NIfTI file whose intent is label (1002) and an OME-Zarr image-label.
    #[arg(long)]
    pub labels: bool,
    /// Convert in parallel over MPI (run under mpirun or srun): each rank builds its share of
    /// every level, rank 0 writes the metadata and publishes; the dataset is byte for byte the
    /// one a single process makes. Every rank reads the input and writes OUT on a shared file
    /// system. Needs a build with --features mpi; see docs/mpi.md.
    #[arg(long)]
    pub mpi: bool,
    /// With --mpi: the longest a rank waits for another at one step (a whole level of the
    /// slowest rank included), in seconds; past it the job fails.
    #[arg(long, value_name = "SECONDS", default_value_t = 600.0, requires = "mpi")]
    pub mpi_timeout: f64,
    #[command(flatten)]
    pub import: ImportArgs,
}

/// The input's source; `channel` overrides `--channel`. `forward`: this process converts the
/// whole volume in order, so a gzip stream may be read as it decompresses (no temporary copy)
/// where the converter's whole slabs fit `--memory`.
fn open_source(a: &Args, channel: Option<u64>, forward: bool) -> anyhow::Result<Box<dyn VolumeSource>> {
    if let Some(kind) = a.generate {
        let (Some(dims), Some(dtype)) = (a.dims, a.dtype) else {
            bail!("--generate needs --dims W,H,D and --dtype");
        };
        return Ok(Box::new(Generator::new(kind, dims, dtype, a.seed)?));
    }
    let input = a.input.as_deref().unwrap_or(Path::new(""));
    if let (Some(dims), Some(dtype)) = (a.dims, a.dtype) {
        let endian = match a.endian {
            EndianArg::Little => Endian::Little,
            EndianArg::Big => Endian::Big,
        };
        let src = RawSource::open(input, dims, dtype, endian, a.header_bytes)?;
        return Ok(Box::new(src.with_spacing(a.spacing.unwrap_or([1.0; 3]))));
    }
    if !input.exists() {
        bail!("{}: no such file or directory", input.display());
    }
    let mut opts = a.import.options();
    opts.channel = channel.or(opts.channel);
    opts.forward = forward.then_some(voxcast_io::SlabBudget {
        brick: a.brick,
        budget: a.memory,
    });
    match voxcast_io::open(input, &opts)? {
        Some(src) => {
            if a.spacing.is_some() || a.header_bytes != 0 || a.dims.is_some() || a.dtype.is_some() {
                bail!(
                    "{} is a structured volume; --dims, --dtype, --spacing and --header-bytes apply only to raw files",
                    input.display()
                );
            }
            Ok(src)
        }
        None => {
            let missing = match (a.dims.is_some(), a.dtype.is_some()) {
                (false, false) => "--dims W,H,D and --dtype",
                (false, true) => "--dims W,H,D",
                _ => "--dtype",
            };
            bail!(
                "{} is not a recognised volume format; to read it as a raw file give {missing}",
                input.display()
            )
        }
    }
}

/// The input's sources: one, or one per channel when a structured input has a channel axis and
/// `--channel` chooses none (every channel is kept, each its own pyramid).
fn open_sources(a: &Args) -> anyhow::Result<Vec<Box<dyn VolumeSource>>> {
    let structured = a.generate.is_none() && !(a.dims.is_some() && a.dtype.is_some());
    if let Some(input) = a.input.as_deref().filter(|p| structured && p.exists()) {
        let opts = a.import.options();
        let count = voxcast_io::channel_count(input, &opts)?;
        if count > 1 {
            let mut all = Vec::with_capacity(count as usize);
            for c in 0..count {
                all.push(open_source(a, Some(c), true)?);
            }
            return Ok(all);
        }
    }
    Ok(vec![open_source(a, None, true)?])
}

/// Before any reading: `out` can become a dataset (its folder exists; nothing there, an empty
/// folder, or a dataset with --force). The converter checks again when it starts.
fn check_output(out: &Path, force: bool) -> anyhow::Result<()> {
    let p = out.display();
    match crate::paths::classify(out) {
        Input::Missing => crate::paths::check_parent(out, "output dataset"),
        Input::Dataset if force => Ok(()),
        Input::Dataset => bail!("{p} already exists (use --force to replace it)"),
        _ if out.is_dir() && out.read_dir().is_ok_and(|mut d| d.next().is_none()) => Ok(()),
        _ => bail!("{p} exists and is not a Voxcast dataset; not replacing it"),
    }
}

/// The checks before reading (the output's only where `output` is true: the writer's).
fn check_args(a: &Args, output: bool) -> anyhow::Result<()> {
    if output {
        check_output(&a.output, a.force)?;
    }
    if let Some(input) = &a.input {
        if matches!(crate::paths::classify(input), Input::Dataset) {
            bail!("{} is already a Voxcast dataset; nothing to convert", input.display());
        }
    }
    if a.threads == Some(0) {
        bail!("--threads must be at least 1");
    }
    Ok(())
}

/// The checks before reading and the opened input, one source (an input with a channel axis
/// needs `--channel`): what `convert --mpi` converts.
#[cfg_attr(not(feature = "mpi"), allow(dead_code))]
pub fn checked_source(a: &Args, output: bool) -> anyhow::Result<Box<dyn VolumeSource>> {
    check_args(a, output)?;
    // Each rank reads its own slabs: random access.
    open_source(a, None, false)
}

/// The checks before reading and the opened input: one source per channel of an input with a
/// channel axis unless `--channel` chooses one, else one.
pub fn checked_sources(a: &Args, output: bool) -> anyhow::Result<Vec<Box<dyn VolumeSource>>> {
    check_args(a, output)?;
    open_sources(a)
}

/// How the input is named in the report and errors.
pub fn input_name(a: &Args) -> String {
    match (&a.input, a.generate) {
        (Some(p), _) => p.display().to_string(),
        (None, Some(k)) => format!("generated {k}"),
        (None, None) => String::new(),
    }
}

/// The converter's options from the arguments.
pub fn options(a: &Args) -> ConvertOptions {
    ConvertOptions {
        brick: a.brick,
        layout: match a.layout {
            LayoutArg::Morton => Layout::Morton,
            LayoutArg::Linear => Layout::Linear,
        },
        threads: a.threads,
        memory_budget: a.memory,
        force: a.force,
        space_check: !a.no_space_check,
        labels: a.labels,
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.mpi {
        return crate::cmd_mpi::convert(a);
    }
    let sources = checked_sources(&a, true)?;
    let source = &sources[0];
    let name = input_name(&a);
    let opts = options(&a);
    cancel_on_interrupt();
    let bar = Bar::new("converting");
    let refs: Vec<&dyn VolumeSource> = sources.iter().map(|s| s.as_ref()).collect();
    let result = convert_channels(&refs, &a.output, &opts, &bar);
    bar.finish();
    let r = result.with_context(|| format!("converting {name}"))?;
    print_report(&a, &name, source.as_ref(), &r);
    Ok(())
}

/// The report of a finished conversion, on stdout.
pub fn print_report(a: &Args, name: &str, source: &dyn VolumeSource, r: &voxcast_volume::ConvertReport) {
    let d = source.dims();
    println!(
        "{} -> {}: {}x{}x{} {} in {} levels, {} bricks of {}^3",
        name,
        r.out_dir.display(),
        d[0],
        d[1],
        d[2],
        source.dtype(),
        r.levels.len(),
        r.total_bricks(),
        a.brick
    );
    println!(
        "input {}, output {} ({:.1}% of raw), homogeneous bricks {:.1}%",
        human_bytes(r.input_bytes),
        human_bytes(r.output_bytes()),
        r.percent_of_raw(),
        r.constant_percent()
    );
    let rss = r
        .peak_rss
        .map(|b| format!(", peak memory {}", human_bytes(b)))
        .unwrap_or_default();
    println!(
        "time {:.2} s, {:.1} MB/s, {} threads{rss}",
        r.seconds,
        r.mb_per_s(),
        r.threads
    );
    if r.channels > 1 {
        println!(
            "{} channels, each its own pyramid (one pass over the input per channel)",
            r.channels
        );
    }
    if r.labels {
        println!("label volume: pyramid by the most frequent id, nearest sampling");
    }
    if r.affine_is_oblique() {
        let m = &r.affine;
        println!(
            "orientation: the affine rotates or shears the volume (rows [{}], [{}], [{}]); renders follow it with --world physical",
            fmt_row(&m[0]),
            fmt_row(&m[1]),
            fmt_row(&m[2])
        );
    }
}

fn fmt_row(r: &[f64; 4]) -> String {
    r.iter().map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(", ")
}
