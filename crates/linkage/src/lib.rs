//! Called from the build.rs of every crate that links libtorch or libpython, so that its
//! binaries, tests and benches run with no LD_LIBRARY_PATH.
//!
//! tch's own rpath does not reach downstream binaries. torch-sys publishes its library
//! directory as `DEP_TCH_LIBTORCH_LIB` to crates that depend on it directly, so each such
//! crate lists torch-sys as a dependency and calls this. libpython's directory comes from the
//! interpreter that pyo3 builds against (`PYO3_PYTHON`).

use std::process::Command;

/// Emit rpath link arguments for libtorch and libpython.
pub fn embed_rpaths() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    let python = std::env::var("PYO3_PYTHON").unwrap_or_else(|_| "python3".to_string());
    let libdir = Command::new(&python)
        .args(["-c", "import sysconfig; print(sysconfig.get_config_var('LIBDIR'))"])
        .output()
        .ok()
        .filter(|out| out.status.success())
        .map(|out| String::from_utf8_lossy(&out.stdout).trim().to_string());
    match libdir {
        Some(dir) if !dir.is_empty() => println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}"),
        _ => println!("cargo:warning=could not ask {python} for its LIBDIR; binaries may need LD_LIBRARY_PATH"),
    }
}
