//! `voxcast`: the command-line front end. Thin: parses arguments, calls the library crates, and
//! prints one line a person can act on when something is wrong.

mod cmd_bench;
mod cmd_compare;
mod cmd_convert;
mod cmd_demo;
mod cmd_generate;
mod cmd_info;
mod cmd_mpi;
mod cmd_render;
mod cmd_verify;
mod cmd_view;
mod import_args;
mod paths;
mod progress;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "voxcast", version, about = "Render volumes larger than memory, on the CPU")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert a raw file (or any importable volume) into a Voxcast dataset.
    Convert(cmd_convert::Args),
    /// Describe a dataset: dimensions, levels, bricks, value range, size.
    Info(cmd_info::Args),
    /// Check every checksum of a dataset.
    Verify(cmd_verify::Args),
    /// Write a deterministic synthetic raw volume.
    Generate(cmd_generate::Args),
    /// Render a dataset (or a raw file) to a PNG.
    Render(cmd_render::Args),
    /// PSNR between two images (thesis equation 6.1).
    Compare(cmd_compare::Args),
    /// Generate, convert and render the embedded default volume to demo.png.
    Demo(cmd_demo::Args),
    /// Serve an interactive viewer for a dataset in the browser.
    View(cmd_view::Args),
    /// Benchmarks: machine limits, sampler throughput (see docs/benchmarks.md).
    #[command(subcommand)]
    Bench(cmd_bench::Bench),
}

fn main() {
    // Behave like other Unix tools when the reader of stdout goes away (`voxcast info | head`):
    // end quietly instead of panicking on a broken pipe.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Convert(a) => cmd_convert::run(a),
        Command::Info(a) => cmd_info::run(a),
        Command::Verify(a) => cmd_verify::run(a),
        Command::Generate(a) => cmd_generate::run(a),
        Command::Render(a) => cmd_render::run(a),
        Command::Compare(a) => cmd_compare::run(a),
        Command::Demo(a) => cmd_demo::run(a),
        Command::View(a) => cmd_view::run(a),
        Command::Bench(b) => cmd_bench::run(b),
    };
    if let Err(e) = result {
        // One line: the whole cause chain, outermost first. Errors that print their source in
        // their own message ("{path}: {source}") would show it twice: a cause the line already
        // ends with is left out.
        let mut msg = String::new();
        for cause in e.chain().map(|c| c.to_string()) {
            if msg.is_empty() {
                msg = cause;
            } else if !msg.ends_with(&cause) {
                msg = format!("{msg}: {cause}");
            }
        }
        // One write: `eprintln!` writes its pieces one by one, and under mpirun the launcher's
        // own report came in between them (CI, session 18: "voxcast: error: -----...").
        let line = format!("voxcast: error: {msg}\n");
        let _ = std::io::Write::write_all(&mut std::io::stderr().lock(), line.as_bytes());
        std::process::exit(1);
    }
}
