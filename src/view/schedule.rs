//! The progressive scheduler: which resolution the next ray-cast frame uses.
//!
//! While the user drags (a widget or the camera) the view renders at 1/d of the window's
//! resolution per axis, d the smallest divisor in [`DOWNSCALES`] whose predicted time fits
//! the interaction budget; when input stops it renders once at full resolution (d = 1). The
//! prediction scales the last frame's time by the pixel count (ray casting costs about the
//! same per pixel at one step size): t(d) = t_last · (d_last / d)². The decision is a pure
//! function of the last frame's time and divisor and of whether the user is interacting.
//!
//! Refinement to full resolution is spread over window frames: each frame casts a band of
//! blocks of rows (`render::gpu::render_blocks`), taken in `render::gpu::spread_order` so that every
//! band is spread over the image and costs what its blocks did on average so far, as many
//! as fit [`BAND_BUDGET_MS`] at that cost ([`band_blocks`]; the first band's cost comes
//! from the preview). The view shows the refined rows over the preview as they arrive, and
//! an edit cancels what is left (an input waits at most about one budget). The blocks put
//! together are the full-resolution frame, pixel for pixel.

/// Divisors tried while interacting, finest first.
pub const DOWNSCALES: [u32; 7] = [1, 2, 3, 4, 6, 8, 12];

/// Default budget of an interactive frame's ray cast in milliseconds. An input waits for the
/// frame in progress and then for its own, so the input-to-screen latency is about two
/// frames; with the UI pass and present of a frame (~20 ms on lavapipe) a 33 ms cast keeps it
/// near the 100 ms an interaction should not exceed.
pub const DEFAULT_BUDGET_MS: f64 = 33.0;

/// What the previous ray-cast frame cost.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LastFrame {
    /// Its divisor.
    pub downscale: u32,
    /// Its wall time in milliseconds.
    pub ms: f64,
}

/// The divisor of the next frame (module docs). Without a measurement, an interactive frame
/// starts at 2; a non-finite or negative time counts as unknown.
pub fn next_downscale(last: Option<LastFrame>, interacting: bool, budget_ms: f64) -> u32 {
    if !interacting {
        return 1;
    }
    let Some(l) = last.filter(|l| l.ms.is_finite() && l.ms >= 0.0 && l.downscale > 0) else {
        return 2;
    };
    let d_last = f64::from(l.downscale);
    for d in DOWNSCALES {
        let predicted = l.ms * (d_last / f64::from(d)).powi(2);
        if predicted <= budget_ms {
            return d;
        }
    }
    *DOWNSCALES.last().expect("non-empty")
}

/// Whether the displayed frame (rendered at `shown_downscale` for the current document) still
/// needs a full-resolution refinement: yes when it was a preview and the user stopped.
pub fn needs_refine(shown_downscale: u32, interacting: bool) -> bool {
    !interacting && shown_downscale != 1
}

/// What one band of a refinement may take: an input that arrives during refinement waits
/// about this long for the band in progress. Each band also costs one window frame (UI pass,
/// upload, present), so longer bands lose less to those.
pub const BAND_BUDGET_MS: f64 = 150.0;

/// The predicted cost of one full-resolution row of a `height`-row view from a frame at
/// divisor `last.downscale` (the same per-pixel cost: that frame had `height / d` rows of
/// `1 / d` the pixels).
pub fn row_ms(last: LastFrame, height: u32) -> f64 {
    let d = f64::from(last.downscale.max(1));
    last.ms * d * d / f64::from(height.max(1))
}

/// Blocks of the next band at `block_ms` per block: what `budget_ms` allows, at least 1, at
/// most `max` (an unknown or non-finite cost gives 1).
pub fn band_blocks(block_ms: f64, budget_ms: f64, max: u32) -> u32 {
    let max = max.max(1);
    if !(block_ms.is_finite() && block_ms >= 0.0) {
        return 1;
    }
    if block_ms == 0.0 {
        return max;
    }
    (budget_ms / block_ms).floor().clamp(1.0, f64::from(max)) as u32
}

/// The size of a frame at divisor `d` for a view of `size` pixels (at least 1×1).
pub fn scaled_size(size: [u32; 2], d: u32) -> [u32; 2] {
    let d = d.max(1);
    [size[0].div_ceil(d).max(1), size[1].div_ceil(d).max(1)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_always_renders_full_resolution() {
        for ms in [0.0, 10.0, 1e6] {
            let last = Some(LastFrame { downscale: 4, ms });
            assert_eq!(next_downscale(last, false, DEFAULT_BUDGET_MS), 1);
        }
        assert_eq!(next_downscale(None, false, DEFAULT_BUDGET_MS), 1);
    }

    #[test]
    fn interaction_picks_the_finest_divisor_within_budget() {
        let at = |d, ms| next_downscale(Some(LastFrame { downscale: d, ms }), true, 66.0);
        // A fast full frame stays full.
        assert_eq!(at(1, 30.0), 1);
        // 200 ms at full: d=2 predicts 50 ms.
        assert_eq!(at(1, 200.0), 2);
        // 40 ms at d=2 predicts 160 ms at d=1: stay at 2.
        assert_eq!(at(2, 40.0), 2);
        // 10 ms at d=4 predicts 160 at 1, 40 at 2.
        assert_eq!(at(4, 10.0), 2);
        // Hopelessly slow: the coarsest.
        assert_eq!(at(1, 1e6), 12);
        assert_eq!(next_downscale(None, true, 66.0), 2);
        assert_eq!(
            next_downscale(
                Some(LastFrame {
                    downscale: 1,
                    ms: f64::NAN
                }),
                true,
                66.0
            ),
            2
        );
    }

    #[test]
    fn slower_frames_never_give_a_finer_divisor() {
        let mut prev = 1;
        for k in 0..200 {
            let ms = 1.5f64.powi(k) * 0.01;
            let d = next_downscale(Some(LastFrame { downscale: 2, ms }), true, 66.0);
            assert!(d >= prev, "{ms} ms: {d} after {prev}");
            prev = d;
        }
    }

    #[test]
    fn spread_order_is_a_permutation_whose_prefixes_cover_the_image() {
        use crate::render::gpu::spread_order;
        for n in [0u32, 1, 2, 3, 7, 8, 92, 100, 513] {
            let o = spread_order(n);
            let mut sorted = o.clone();
            sorted.sort_unstable();
            assert_eq!(sorted, (0..n).collect::<Vec<_>>(), "n = {n}");
            // Every prefix of k blocks leaves no gap much wider than n / k.
            for k in 1..=n as usize {
                let mut p: Vec<u32> = o[..k].to_vec();
                p.sort_unstable();
                p.push(n);
                let gap = p
                    .windows(2)
                    .map(|w| w[1] - w[0])
                    .max()
                    .unwrap_or(0)
                    .max(p[0]);
                assert!(
                    f64::from(gap) <= 4.0 * f64::from(n) / k as f64 + 1.0,
                    "n = {n}, first {k}: gap {gap}"
                );
            }
        }
        assert_eq!(spread_order(8), vec![0, 4, 2, 6, 1, 5, 3, 7]);
    }

    #[test]
    fn bands_fill_the_budget() {
        // A 1/8 preview of 733 rows took 30 ms: 30·64/733 ms per full row.
        let r = row_ms(
            LastFrame {
                downscale: 8,
                ms: 30.0,
            },
            733,
        );
        assert!((r - 30.0 * 64.0 / 733.0).abs() < 1e-12);
        assert_eq!(band_blocks(8.0 * r, 100.0, 92), 4);
        assert_eq!(band_blocks(0.5, 100.0, 92), 92, "a cheap frame is one band");
        assert_eq!(band_blocks(0.0, 100.0, 92), 92);
        assert_eq!(band_blocks(30.0, 100.0, 2), 2, "capped");
        assert_eq!(band_blocks(1e6, 100.0, 92), 1, "at least one block");
        assert_eq!(band_blocks(f64::NAN, 100.0, 92), 1);
        assert_eq!(band_blocks(f64::INFINITY, 100.0, 92), 1);
        assert_eq!(band_blocks(-1.0, 100.0, 92), 1);
        assert_eq!(band_blocks(3.0, 100.0, 0), 1);
    }

    #[test]
    fn refine_follows_previews_only_when_idle() {
        assert!(needs_refine(3, false));
        assert!(!needs_refine(3, true));
        assert!(!needs_refine(1, false));
        assert_eq!(scaled_size([1280, 801], 2), [640, 401]);
        assert_eq!(scaled_size([1, 1], 6), [1, 1]);
        assert_eq!(scaled_size([10, 10], 0), [10, 10]);
    }
}
