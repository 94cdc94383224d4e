//! Helpers shared by the end-to-end tests that run the tdmpc-bench binary.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

/// A fresh, empty directory for one test of one test binary.
pub fn tempdir(binary: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tdmpc-bench-{binary}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// stdout then stderr, for assertion messages.
pub fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// Every file under `dir` with its bytes.
#[allow(dead_code)] // not every test binary compares snapshots
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                files.insert(path.clone(), std::fs::read(&path).unwrap());
            }
        }
    }
    files
}
