//! The committed corpus of small hostile inputs (`tests/hostile/`, written by
//! `fixtures/make_hostile.py`) and the fuzzers' regression files (`tests/corpus/`): every entry
//! must give a one-line error (containing the substring `expected.json` names) or, where it says
//! "ok", read successfully; each within a timeout, none panicking.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;
use voxcast_io::ImportOptions;

const TIMEOUT: Duration = Duration::from_secs(20);

/// Open `path` and read its first few voxels; the error message, if any.
fn try_read(path: PathBuf) -> Result<(), String> {
    let opts = ImportOptions {
        // A hostile gzip header must not fill the disk: cap temporary copies at 64 MiB.
        max_temp_bytes: 64 << 20,
        ..Default::default()
    };
    let src = match voxcast_io::open(&path, &opts) {
        Ok(Some(s)) => s,
        Ok(None) => return Err("not recognised".into()),
        Err(e) => return Err(e.to_string()),
    };
    let d = src.dims();
    let size = [d[0].min(4), d[1].min(4), d[2].min(4)];
    let mut out = vec![0u8; size.iter().product::<u64>() as usize * src.dtype().size()];
    src.read_box([0; 3], size, &mut out).map_err(|e| e.to_string())
}

/// Run `try_read` on a thread, with a timeout; `Err` for a panic or a timeout.
fn guarded(path: &Path) -> Result<Result<(), String>, String> {
    let (tx, rx) = mpsc::channel();
    let p = path.to_path_buf();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(|| try_read(p));
        let _ = tx.send(r);
    });
    match rx.recv_timeout(TIMEOUT) {
        Ok(Ok(r)) => Ok(r),
        Ok(Err(_)) => Err("panicked".into()),
        Err(_) => Err(format!("did not finish within {TIMEOUT:?}")),
    }
}

fn check_dir(dir: &Path, expected: &serde_json::Map<String, serde_json::Value>) -> Vec<String> {
    let mut failures = vec![];
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n != "expected.json" && !n.starts_with('.') && n != "README.md")
        .collect();
    names.sort();
    for name in &names {
        let want = expected.get(name).and_then(|v| v.as_str());
        match (guarded(&dir.join(name)), want) {
            (Err(why), _) => failures.push(format!("{name}: {why}")),
            (Ok(Ok(())), Some("ok")) | (Ok(Ok(())), None) => {}
            (Ok(Ok(())), Some(w)) => failures.push(format!("{name}: read successfully, expected an error with '{w}'")),
            (Ok(Err(e)), Some("ok")) => failures.push(format!("{name}: expected success, got: {e}")),
            (Ok(Err(e)), w) => {
                if e.contains('\n') {
                    failures.push(format!("{name}: error is not one line: {e:?}"));
                }
                if let Some(w) = w {
                    if !e.contains(w) {
                        failures.push(format!("{name}: error '{e}' does not contain '{w}'"));
                    }
                }
                eprintln!("{name}: {e}");
            }
        }
    }
    for n in expected.keys() {
        if !names.contains(n) {
            failures.push(format!("{n}: listed in expected.json but missing"));
        }
    }
    failures
}

#[test]
fn hostile_corpus_gives_one_line_errors() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/hostile");
    let text = std::fs::read_to_string(dir.join("expected.json")).expect("tests/hostile/expected.json");
    let expected: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&text).unwrap();
    assert!(expected.len() > 40, "the hostile corpus is missing entries");
    let failures = check_dir(&dir, &expected);
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// Inputs the fuzzers found (any outcome but a panic or a hang is fine).
#[test]
fn fuzz_regressions_neither_panic_nor_hang() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus");
    if !dir.is_dir() {
        return;
    }
    for sub in std::fs::read_dir(&dir).unwrap() {
        let sub = sub.unwrap().path();
        if sub.is_dir() {
            let failures: Vec<String> = check_dir(&sub, &serde_json::Map::new())
                .into_iter()
                .filter(|f| f.contains("panicked") || f.contains("did not finish"))
                .collect();
            assert!(failures.is_empty(), "{}:\n{}", sub.display(), failures.join("\n"));
        }
    }
}
