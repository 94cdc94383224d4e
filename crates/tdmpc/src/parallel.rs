//! Data parallelism over rows on libtorch's own OpenMP threads.
//!
//! libtorch parallelises inside each operation, which pays for large tensors only: planning
//! runs hundreds of small products and element-wise passes, and profiled at 2 threads the
//! second thread spent most of the call spinning in libgomp. Splitting the rows instead
//! (the planner's trajectories are independent) gives each thread long runs of work. Inside
//! an OpenMP parallel region libtorch and oneDNN run every operation single-threaded, so
//! the team below (the threads `tch::set_num_threads` sized) is the only parallelism and
//! nothing is oversubscribed.

use std::ffi::c_void;
use std::panic::{self, AssertUnwindSafe};
use std::sync::Mutex;

use tch::{Device, Tensor};

// libgomp, which libtorch links (torch-sys links it into every binary that uses tch). This
// must be the OpenMP runtime libtorch itself runs on, or libtorch would not see our region
// and would open a team of its own in every member (threads^2 of them): it is with the pip
// wheel's libtorch, whose libgomp.so.1 is the one torch-sys's -lgomp resolves to (one
// libgomp.so.1 is loaded). A libtorch built with another runtime (libiomp5, or the official
// zips' renamed libgomp-<hash>.so.1) would need its own symbols here.
unsafe extern "C" {
    fn GOMP_parallel(work: unsafe extern "C" fn(*mut c_void), data: *mut c_void, num_threads: u32, flags: u32);
    fn omp_get_thread_num() -> i32;
    fn omp_get_num_threads() -> i32;
}

/// Fewer rows than this per thread are not worth a parallel region.
const MIN_ROWS_PER_THREAD: i64 = 64;

/// One share of `total` rows: rows start..start + len.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rows {
    pub start: i64,
    pub len: i64,
    pub total: i64,
}

impl Rows {
    /// These rows of `t`, whose row dimension is `dim` (a view).
    pub fn of(&self, t: &Tensor, dim: i64) -> Tensor {
        t.narrow(dim, self.start, self.len)
    }
}

/// The job one parallel region shares: chunk c covers rows `bounds[c]..bounds[c + 1]`.
struct Job<'a, T> {
    work: &'a dyn Fn(Rows) -> T,
    bounds: Vec<i64>,
    results: Mutex<Vec<Option<std::thread::Result<T>>>>,
}

/// Each team member computes the chunks c = its number, + team size, ...; a panic is caught
/// (it must not unwind into C) and raised again on the calling thread.
unsafe extern "C" fn run_chunks<T>(data: *mut c_void) {
    // SAFETY: `data` is the &Job that `split_rows` passed to GOMP_parallel, alive until
    // GOMP_parallel returns, which is after every team member has returned from here.
    let job = unsafe { &*data.cast::<Job<'_, T>>() };
    // SAFETY: plain queries of the OpenMP runtime from inside its parallel region.
    let (member, team) = unsafe { (omp_get_thread_num() as usize, omp_get_num_threads() as usize) };
    for c in (member..job.bounds.len() - 1).step_by(team.max(1)) {
        let (start, end, total) = (job.bounds[c], job.bounds[c + 1], job.bounds[job.bounds.len() - 1]);
        let result = panic::catch_unwind(AssertUnwindSafe(|| (job.work)(Rows { start, len: end - start, total })));
        job.results.lock().unwrap_or_else(|poisoned| poisoned.into_inner())[c] = Some(result);
    }
}

/// `work(share)` for contiguous shares of rows 0..rows, one per libtorch thread
/// (fewer where a chunk would have under 64 rows), computed on those threads at once; the
/// results in row order. One thread, too few rows to share, or work on another device than
/// the CPU (whose operations are queued for that device anyway) is one call on this thread
/// with all the rows.
///
/// # Safety
/// `work` runs on several threads at the same time. It may read tensors it shares with the
/// caller (libtorch reads are thread-safe: reference counts are atomic) and create new ones,
/// but must not write to anything shared or rely on thread-local state such as grad mode
/// (every team member but this thread has libtorch's defaults).
pub unsafe fn split_rows<T: Send>(device: Device, rows: i64, work: impl Fn(Rows) -> T) -> Vec<T> {
    let threads = i64::from(tch::get_num_threads()).min(rows / MIN_ROWS_PER_THREAD);
    if threads <= 1 || device != Device::Cpu {
        return vec![work(Rows { start: 0, len: rows, total: rows })];
    }
    let bounds: Vec<i64> = (0..=threads).map(|c| c * rows / threads).collect();
    let job = Job { work: &work, results: Mutex::new((0..threads).map(|_| None).collect()), bounds };
    // SAFETY: run_chunks::<T> reads `job` as the Job<T> it is; GOMP_parallel returns only
    // when the whole team is done with it.
    unsafe { GOMP_parallel(run_chunks::<T>, (&raw const job).cast_mut().cast(), threads as u32, 0) };
    let results = job.results.into_inner().unwrap_or_else(|poisoned| poisoned.into_inner());
    assert!(results.iter().all(Option::is_some), "every chunk is computed by some team member");
    results.into_iter().flatten().map(|r| r.unwrap_or_else(|payload| panic::resume_unwind(payload))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn chunks_cover_the_rows_in_order_and_match_one_call() {
        tch::set_num_threads(2);
        let x = Tensor::randn([1000, 64], (Kind::Float, Device::Cpu));
        let w = Tensor::randn([64, 32], (Kind::Float, Device::Cpu));
        // SAFETY: the work reads x and w and makes new tensors.
        let parts = unsafe { split_rows(Device::Cpu, 1000, |rows| rows.of(&x, 0).matmul(&w).tanh()) };
        assert_eq!(parts.len(), 2, "one chunk per thread");
        let whole = x.matmul(&w).tanh();
        assert!(Tensor::cat(&parts, 0).allclose(&whole, 1e-5, 1e-6, false));
        // SAFETY: as above.
        let few = unsafe { split_rows(Device::Cpu, 100, |rows| rows) };
        assert_eq!(few, vec![Rows { start: 0, len: 100, total: 100 }], "too few rows to share");
    }

    #[test]
    fn a_panic_in_a_chunk_reaches_the_caller() {
        tch::set_num_threads(2);
        // SAFETY: the work touches nothing shared.
        let caught = panic::catch_unwind(|| unsafe {
            split_rows(Device::Cpu, 512, |rows| assert!(rows.start == 0, "chunk at {}", rows.start))
        });
        assert!(caught.is_err());
    }
}
