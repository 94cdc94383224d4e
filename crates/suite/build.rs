fn main() {
    linkage::embed_rpaths();
    // The commit the binary was built from, for manifests (rebuilt when HEAD moves).
    println!("cargo:rerun-if-changed=../../.git/logs/HEAD");
    let describe = std::process::Command::new("git")
        .args(["describe", "--always", "--dirty", "--abbrev=40"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    if let Some(commit) = describe {
        println!("cargo:rustc-env=TDMPC_BENCH_GIT_COMMIT={commit}");
    }
}
