//! Running the `voxcast` binary from the integration tests.

use std::path::Path;
use std::process::{Command, Output};

/// Run `voxcast ARGS` in `cwd`, the chunk range cache of stores read in place off (never the
/// real home's; the tests of the cache name their own folder with [`voxcast_env`]).
pub fn voxcast(args: &[&str], cwd: &Path) -> Output {
    voxcast_env(args, cwd, &[("VOXCAST_CACHE_DIR", "")])
}

/// Run `voxcast ARGS` in `cwd` with the environment variables `env` set.
#[allow(dead_code)] // not every test file uses it
pub fn voxcast_env(args: &[&str], cwd: &Path, env: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_voxcast"))
        .args(args)
        .envs(env.iter().copied())
        .current_dir(cwd)
        .output()
        .expect("cannot run voxcast")
}

/// Run `voxcast ARGS`, which must succeed; its stdout.
#[allow(dead_code)] // not every test file uses it
pub fn ok(args: &[&str], cwd: &Path) -> String {
    let out = voxcast(args, cwd);
    assert!(
        out.status.success(),
        "voxcast {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}
