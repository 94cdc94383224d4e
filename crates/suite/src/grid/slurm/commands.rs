//! Slurm's client commands (sbatch, squeue, scontrol, sacct), run as programs, with their
//! failures said as what to install or fix.

use std::path::Path;
use std::process::Command;

use crate::{Result, SuiteError};

/// Run a Slurm command; its stdout if it succeeded.
pub fn run(program: &'static str, args: &[&str]) -> Result<String> {
    let out = Command::new(program).args(args).output().map_err(|error| match error.kind() {
        std::io::ErrorKind::NotFound => SuiteError::SlurmMissing { program },
        _ => SuiteError::Io { op: "running", path: program.into(), error },
    })?;
    if out.status.success() {
        return Ok(String::from_utf8_lossy(&out.stdout).into_owned());
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let said: Vec<&str> = stderr.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    Err(SuiteError::SlurmRefused {
        command: format!("{program} {}", args.join(" ")),
        message: if said.is_empty() { out.status.to_string() } else { said.join("; ") },
        hint: hint(&stderr),
    })
}

/// What to do about a failure, from the words Slurm 22.05 uses for it.
fn hint(stderr: &str) -> &'static str {
    if stderr.contains("Unable to contact slurm controller") {
        "slurmctld is not reachable from this machine: check that it runs (`scontrol ping`) and that \
         this machine's slurm.conf names the cluster's controller"
    } else if stderr.contains("Munge") || stderr.contains("munge") {
        "Slurm authenticates with munge: start munged on this machine (it needs the cluster's munge.key)"
    } else if stderr.contains("invalid partition") || stderr.contains("Invalid partition") {
        "no such partition: `sinfo -s` lists this cluster's partitions; pass one with --partition"
    } else if stderr.contains("Invalid account") {
        "no such account for you: `sacctmgr show assoc user=$USER` lists yours; pass one with --account"
    } else if stderr.contains("Requested node configuration is not available") {
        "no node has what the array asks for (CPUs, memory, GPUs): lower --cpus-per-task, --mem or --gpus-per-task"
    } else {
        ""
    }
}

/// Submit `script` with sbatch; the job id.
pub fn sbatch(script: &Path) -> Result<String> {
    let path = script.to_string_lossy();
    let out = run("sbatch", &["--parsable", &path])?;
    // --parsable prints "<job id>" or "<job id>;<cluster>".
    let id = out.trim().split(';').next().unwrap_or_default().to_string();
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return Err(SuiteError::SlurmRefused {
            command: format!("sbatch --parsable {path}"),
            message: format!("printed {:?} instead of a job id", out.trim()),
            hint: "",
        });
    }
    Ok(id)
}
