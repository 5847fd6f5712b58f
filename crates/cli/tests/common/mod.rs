//! Running the `voxcast` binary from the integration tests.

use std::path::Path;
use std::process::{Command, Output};

/// Run `voxcast ARGS` in `cwd`.
pub fn voxcast(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_voxcast"))
        .args(args)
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
