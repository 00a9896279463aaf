//! The progressive scheduler: which resolution the next ray-cast frame uses.
//!
//! While the user drags (a widget or the camera) the view renders at 1/d of the window's
//! resolution per axis, d the smallest divisor in [`DOWNSCALES`] whose predicted time fits
//! the interaction budget; when input stops it renders once at full resolution (d = 1). The
//! prediction scales the last frame's time by the pixel count (ray casting costs about the
//! same per pixel at one step size): t(d) = t_last · (d_last / d)². The decision is a pure
//! function of the last frame's time and divisor and of whether the user is interacting.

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
    fn refine_follows_previews_only_when_idle() {
        assert!(needs_refine(3, false));
        assert!(!needs_refine(3, true));
        assert!(!needs_refine(1, false));
        assert_eq!(scaled_size([1280, 801], 2), [640, 401]);
        assert_eq!(scaled_size([1, 1], 6), [1, 1]);
        assert_eq!(scaled_size([10, 10], 0), [10, 10]);
    }
}
