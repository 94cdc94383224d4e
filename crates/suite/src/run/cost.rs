//! What a run cost besides its wall time: the CPU time of the processes that ran it
//! (getrusage: user and system time of the process and of its waited-for children, not
//! threads x wall) and their peak resident memory, with the machine they ran on. Kept in each
//! checkpoint's progress, as the wall time is, so that a resumed run's totals cover every
//! process that ran it (the work of one killed after its last checkpoint is not counted,
//! since it is done again); written into the manifest's `cost` when the run finishes.

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// CPU seconds and peak memory so far. Checkpoints written before it existed resume with
/// zeros: their manifests' cost then covers only the processes after them (said in `cost`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CostSoFar {
    pub cpu_s: f64,
    /// The largest resident set of any process that ran the run, in MiB.
    pub peak_rss_mib: f64,
}

impl CostSoFar {
    /// `before` (the processes that ran the run before this one) and this process so far.
    pub fn now(before: CostSoFar) -> CostSoFar {
        let (cpu_s, rss_mib) = this_process();
        CostSoFar { cpu_s: before.cpu_s + cpu_s, peak_rss_mib: before.peak_rss_mib.max(rss_mib) }
    }
}

/// (CPU seconds, peak RSS in MiB) of this process and its waited-for children.
fn this_process() -> (f64, f64) {
    let usage = |who| {
        // SAFETY: getrusage writes one rusage into the zeroed struct it is given.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        let ok = unsafe { libc::getrusage(who, &mut usage) } == 0;
        let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
        // ru_maxrss is in KiB on Linux.
        ok.then(|| (seconds(usage.ru_utime) + seconds(usage.ru_stime), usage.ru_maxrss as f64 / 1024.0))
    };
    let (own, children) = (usage(libc::RUSAGE_SELF), usage(libc::RUSAGE_CHILDREN));
    let [own, children] = [own, children].map(|u| u.unwrap_or((0.0, 0.0)));
    (own.0 + children.0, own.1.max(children.1))
}

/// The manifest's `cost`: the run's wall and CPU time, its peak memory, and the machine.
pub fn to_json(cost: CostSoFar, wall_s: f64, threads: usize, device: &str) -> Value {
    json!({
        "wall_s": wall_s,
        "cpu_s": cost.cpu_s,
        "cpu_core_hours": cost.cpu_s / 3600.0,
        "peak_rss_mib": cost.peak_rss_mib,
        "threads": threads,
        "device": device,
        "machine": machine(),
        "counted": "getrusage of every process that ran the run (user + system, with waited-for children), \
                    each up to its last checkpoint; peak RSS is the largest process's",
    })
}

/// The CPU model and core count of this machine, and whether it has fast bf16 products.
fn machine() -> Value {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info.lines().find_map(|l| l.strip_prefix("model name")).and_then(|l| l.split_once(':'));
    json!({
        "cpu_model": model.map(|(_, m)| m.trim().to_string()),
        "cores": std::thread::available_parallelism().map_or(1, |n| n.get()),
        "fast_bf16": tdmpc::Precision::fast_bf16(tch::Device::Cpu),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_is_this_processs_and_adds_to_what_came_before() {
        let start = CostSoFar::now(CostSoFar::default());
        let mut x = 0u64;
        let begun = std::time::Instant::now();
        while begun.elapsed().as_secs_f64() < 0.2 {
            x = x.wrapping_add(std::hint::black_box(1));
        }
        let later = CostSoFar::now(CostSoFar { cpu_s: 100.0, peak_rss_mib: 1e6 });
        assert!(later.cpu_s - 100.0 - start.cpu_s > 0.1, "a busy 0.2 s counted: {start:?} {later:?} {x}");
        assert_eq!(later.peak_rss_mib, 1e6, "the peak is the largest process's");
        assert!(start.peak_rss_mib > 1.0, "{start:?}");
    }
}
