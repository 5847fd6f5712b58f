//! `render --mpi` in a build without the `mpi` feature: one line saying how to rebuild (issue 18).
#![cfg(not(feature = "mpi"))]

mod common;

use common::voxcast;

#[test]
fn mpi_without_the_feature_is_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = voxcast(&["render", "x.vxc", "--mpi", "-o", "x.png"], dir.path());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("built without MPI") && err.contains("--features mpi"),
        "{err}"
    );
}
