//! Sequential registration (`registration = "sequential"`): which training frames train at each
//! step, growing outward in time from the middle of the pass, and how a joining frame's camera
//! starts from its registered neighbours. A pure function of the step, so a resumed run registers
//! the same frames at the same steps.

use super::camera::{extrapolate_rotation, so3_exp, so3_log};
use super::model::Model;

/// Sequential registration (`registration = "sequential"`): the step at which each training frame
/// joins, as a function of its place in time only, so a resumed run registers the same frames at
/// the same steps. The registered frames are always one contiguous run of the time order around
/// its middle, so a joining frame has two registered neighbours on its inner side to extrapolate
/// from.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct RegistrationSchedule {
    /// Per position in `Setup::time_order`: the step at which that frame joins (0 for the seeds).
    pub(super) join_step: Vec<u64>,
    /// The positions of the seed frames.
    pub(super) seeds: std::ops::Range<usize>,
}

impl RegistrationSchedule {
    /// `n` frames in time order, `seeds` of them (the middle ones) from step 0, the rest in pairs
    /// (one per side; the longer side alone at the end when the split is uneven) at evenly spaced
    /// steps, the last at `end_step`.
    pub(super) fn new(n: usize, seeds: usize, end_step: u64) -> RegistrationSchedule {
        let seeds = seeds.clamp(1, n.max(1)).min(n);
        let lo = (n - seeds) / 2;
        let hi = lo + seeds;
        let events = lo.max(n - hi);
        let mut join_step = vec![0; n];
        for k in 1..=events {
            let at = (end_step as f64 * k as f64 / events as f64).round() as u64;
            if k <= lo {
                join_step[lo - k] = at;
            }
            if hi + k - 1 < n {
                join_step[hi + k - 1] = at;
            }
        }
        RegistrationSchedule { join_step, seeds: lo..hi }
    }

    /// The positions in time order registered at `step`, as a range (contiguous by construction).
    pub(super) fn active(&self, step: u64) -> std::ops::Range<usize> {
        let first = self.join_step.iter().position(|&s| s <= step).unwrap_or(0);
        let last = self.join_step.iter().rposition(|&s| s <= step).map_or(first, |p| p + 1);
        first..last
    }
}

/// Start the frame at `pos` of `order` (which joins now) from its two registered neighbours on the
/// inner side. Its departure from the shared path (sweep or flyby; none from an identity start) is
/// extrapolated at the neighbours' constant rate, and its offset, scale residual (pinhole:
/// translation) and appearance are the nearer one's. Extrapolating the departure rather than the
/// whole rotation keeps a flyby path's changing rate: measured on the wide pass from a searched
/// flyby start, chaining whole-rotation extrapolations during the camera warm-up carried the
/// middle's rate to the ends (2.3° rotation error; this way 1.0–1.25°, as joint training's
/// 1.04–1.08°). With no shared path the two are the same.
pub(super) fn register_frame(model: &mut Model, order: &[usize], times: &[f64], pos: usize, inner_is_later: bool) {
    let (near, far) =
        if inner_is_later { (pos + 1, Some(pos + 2)) } else { (pos.saturating_sub(1), pos.checked_sub(2)) };
    let (f, a) = (order[pos], order[near]);
    let b = far.and_then(|k| order.get(k)).copied().unwrap_or(a);
    let departure = |i: usize| {
        let p = model.cameras.per_frame[i];
        so3_exp([p[0], p[1], p[2]])
    };
    let rot = so3_log(&extrapolate_rotation(&departure(b), times[b], &departure(a), times[a], times[f]));
    let mut params = model.cameras.per_frame[a];
    params[..3].copy_from_slice(&rot);
    model.cameras.per_frame[f] = params;
    model.appearance[f] = model.appearance[a];
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 14 frames, 4 seeds, last join at step 120: the seeds are the middle four, the others join
    /// in pairs outward at 24, 48, …, 120, the registered run stays contiguous and grows by one
    /// per side at each join, and everything is registered from `end_step` on.
    #[test]
    fn sequential_schedule_grows_outward_from_the_middle() {
        let s = RegistrationSchedule::new(14, 4, 120);
        assert_eq!(s.seeds, 5..9);
        assert_eq!(s.join_step, vec![120, 96, 72, 48, 24, 0, 0, 0, 0, 24, 48, 72, 96, 120]);
        assert_eq!(s.active(0), 5..9);
        assert_eq!(s.active(23), 5..9);
        assert_eq!(s.active(24), 4..10);
        assert_eq!(s.active(60), 3..11);
        assert_eq!(s.active(120), 0..14);
        assert_eq!(s.active(10_000), 0..14);
        // An uneven split: the longer (later) side takes the last join alone.
        let s = RegistrationSchedule::new(7, 2, 90);
        assert_eq!(s.seeds, 2..4);
        assert_eq!(s.join_step, vec![60, 30, 0, 0, 30, 60, 90]);
        assert_eq!((s.active(59), s.active(60)), (1..5, 0..6));
        // More seeds than frames: everything from the start.
        assert_eq!(RegistrationSchedule::new(3, 8, 50).active(0), 0..3);
    }
}
