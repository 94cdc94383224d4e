//! Helpers shared by the end-to-end tests that run the tdmpc-bench binary.

use std::path::PathBuf;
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
