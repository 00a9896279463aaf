//! The block-parallel runner of the grouped kernels: up to `VOXMIX_THREADS` (default: all
//! cores) scoped threads, per-block partial sums reduced in block order so results are
//! bit-identical for any thread count.

use super::kernels::*;

/// Worker threads of the grouped kernels: `VOXMIX_THREADS` if set to a positive integer,
/// else the machine's parallelism; at most 8. Results do not depend on it (see
/// [`par_blocks`]).
pub(super) fn workers() -> usize {
    static N: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *N.get_or_init(|| {
        std::env::var("VOXMIX_THREADS")
            .ok()
            .and_then(|s| s.parse::<usize>().ok())
            .filter(|&n| n > 0)
            .unwrap_or_else(|| {
                std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
            })
            .min(8)
    })
}

/// Per-worker scratch of the threaded grouped kernels.
pub(super) type Pool = Vec<(Scratch, Vec<u64>)>;

/// Calls `f(b, scratch, masks, &mut outs[b])` for every block `b`, the blocks dealt out
/// round-robin to the workers (dense and sparse blocks of the Z-order mix, so the load
/// balances; the caller's thread is worker 0), each with its own scratch. Each block writes
/// only its own output, so a reduction over `outs` in block order gives bit-identical results
/// for any number of workers.
pub(super) fn par_blocks<T: Send>(
    outs: &mut [T],
    pool: &mut Pool,
    f: impl Fn(usize, &mut Scratch, &mut Vec<u64>, &mut T) + Sync,
) {
    par_blocks_with(workers(), outs, pool, f);
}

/// [`par_blocks`] with `workers` workers.
pub(super) fn par_blocks_with<T: Send>(
    workers: usize,
    outs: &mut [T],
    pool: &mut Pool,
    f: impl Fn(usize, &mut Scratch, &mut Vec<u64>, &mut T) + Sync,
) {
    let nt = workers.min(outs.len()).max(1);
    if pool.len() < nt {
        pool.resize_with(nt, Default::default);
    }
    if nt == 1 {
        let (sc, m) = &mut pool[0];
        for (b, o) in outs.iter_mut().enumerate() {
            f(b, sc, m, o);
        }
        return;
    }
    let mut deal: Vec<Vec<(usize, &mut T)>> = (0..nt).map(|_| Vec::new()).collect();
    for (b, o) in outs.iter_mut().enumerate() {
        deal[b % nt].push((b, o));
    }
    let f = &f;
    std::thread::scope(|s| {
        let mut jobs = deal.into_iter().zip(pool.iter_mut());
        let first = jobs.next();
        for (job, (sc, m)) in jobs {
            s.spawn(move || {
                for (b, o) in job {
                    f(b, sc, m, o);
                }
            });
        }
        if let Some((job, (sc, m))) = first {
            for (b, o) in job {
                f(b, sc, m, o);
            }
        }
    });
}
