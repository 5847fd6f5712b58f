//! `render --mpi` and `convert --mpi` in a build without the `mpi` feature: one line saying how
//! to rebuild (issue 18).
#![cfg(not(feature = "mpi"))]

mod common;

use common::voxcast;

#[test]
fn mpi_without_the_feature_is_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let convert = [
        "convert",
        "--generate",
        "ct",
        "--dims",
        "8,8,8",
        "--dtype",
        "u8",
        "--mpi",
        "-o",
        "x.vxc",
    ];
    for args in [&["render", "x.vxc", "--mpi", "-o", "x.png"][..], &convert[..]] {
        let out = voxcast(args, dir.path());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.contains("built without MPI") && err.contains("--features mpi"),
            "{err}"
        );
        assert!(!dir.path().join("x.vxc").exists());
    }
}
