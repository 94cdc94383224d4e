//! The torch threads a run gets when the command line does not say: one per core that other
//! processes leave idle. OpenMP's threads wait for each other at every parallel region, so
//! a thread whose core is taken stalls its peers: with two busy processes on the 2 cores, a
//! 2-thread agent step took 1.4x as long as a 1-thread one (results/perf/README.md, "Sharing
//! the machine").

use std::path::Path;
use std::time::Duration;

use crate::Result;
use crate::run::Manifest;

/// How long the cores are watched before a run picks its threads.
const WINDOW: Duration = Duration::from_millis(300);

/// The threads for a run into `out`: a run being resumed keeps its own (a resume must compute
/// as the run did), a new one takes the idle cores, with a note when that is fewer than all.
pub fn for_run(out: &Path) -> Result<usize> {
    if let Some(threads) = Manifest::resumed_threads(out)? {
        return Ok(threads);
    }
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let idle = idle_cores(cores, WINDOW);
    let threads = idle.max(1);
    if idle < cores {
        eprintln!(
            "note: other processes keep {} of the {cores} cores busy: training with {threads} thread(s) \
             (--threads N to choose)",
            cores - idle
        );
    }
    Ok(threads)
}

/// The cores left idle over `window`, from /proc/stat's total CPU times (all `cores` where
/// /proc/stat cannot be read).
fn idle_cores(cores: usize, window: Duration) -> usize {
    let sample = || -> Option<(u64, u64)> {
        let stat = std::fs::read_to_string("/proc/stat").ok()?;
        // cpu  user nice system idle iowait irq softirq steal ...
        let times: Vec<u64> =
            stat.lines().next()?.split_whitespace().skip(1).take(8).map(|t| t.parse().ok()).collect::<Option<_>>()?;
        let idle = times.get(3)? + times.get(4)?;
        Some((idle, times.iter().sum()))
    };
    let Some((idle_before, total_before)) = sample() else { return cores };
    std::thread::sleep(window);
    let Some((idle_after, total_after)) = sample() else { return cores };
    let total = total_after.saturating_sub(total_before);
    if total == 0 {
        return cores;
    }
    let idle_share = idle_after.saturating_sub(idle_before) as f64 / total as f64;
    ((idle_share * cores as f64).round() as usize).min(cores)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn busy_cores_are_not_counted_as_idle() {
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let spinners: Vec<_> = (0..cores)
            .map(|_| {
                let stop = std::sync::Arc::clone(&stop);
                std::thread::spawn(move || {
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        std::hint::spin_loop();
                    }
                })
            })
            .collect();
        let idle = idle_cores(cores, Duration::from_millis(300));
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for spinner in spinners {
            spinner.join().unwrap();
        }
        assert_eq!(idle, 0, "every core spins");
    }
}
