//! The pass-level crop + center + resize, the paper's "control": every frame's object detected,
//! the frames registered on one another (`crop::registered_centres`), one window side chosen for
//! the whole pass (so the object's apparent size stays the same from frame to frame), each frame
//! cropped about its registered centre and resized. Where the pass's registered stack shows more of
//! the object than any one frame (`stack`), the window is centred on and sized for that. A frame
//! scored against a trained pass replays the pass's window and registration instead.

use rayon::prelude::*;

use super::{calibrate, crop, stack, Decision, ObjectInfo, Outcome, PreprocessConfig, RegistrationOffset, Work};

/// The stack is searched over this many times the frames' reach about their centres: the far
/// wing of a satellite whose frames each showed one wing lies about 3.5 reaches away.
const STACK_SEARCH_REACHES: f64 = 5.0;
/// The stack's footprint replaces the frames' when it reaches this much farther: a median of the
/// frames reaches less far than their union wherever every part shows in single frames, so a
/// larger stack means parts no single frame showed.
const STACK_GAIN: f64 = 1.2;

/// The pass-level crop + center + resize: detect every frame's object, pick one window side for
/// the pass, crop each frame around its own centroid and resize to `size`.
pub(super) fn crop_center_resize(
    works: &mut [Work],
    size: usize,
    window: Option<f64>,
    margin: f64,
    replayed: Option<(&[RegistrationOffset], f64)>,
    cfg: &PreprocessConfig,
    pass_decisions: &mut Vec<Decision>,
) -> (Option<f64>, Vec<RegistrationOffset>, Option<f64>) {
    const NAME: &str = "crop_center_resize";
    let sigma_floor = replayed.map_or(0.0, |(_, s)| s);
    let replayed_registration = replayed.map(|(r, _)| r);
    let unix_s = |w: &Work| w.frame.meta.time.map(|t| t.unix_seconds());
    // A frame scored against a trained pass whose object is too faint to detect is still placed:
    // at the pass's drift track about its time. Scoring it is the point of a dim frame; the
    // held-out camera fit then takes up the track's error as an image-plane offset.
    let track_fallback = |w: &Work| replayed_registration.and_then(|r| track_centre_at(r, unix_s(w)));
    // Per frame: the detection, or for an undetected frame with a track to fall back on, the reason
    // it was not detected and its centre on the track.
    type Undetected = Option<(String, (f64, f64))>;
    let (mut found, undetected): (Vec<Option<(ObjectInfo, crop::Silhouette)>>, Vec<Undetected>) = works
        .par_iter_mut()
        .map(|w| {
            if w.rejected.is_some() {
                return (None, None);
            }
            match crop::detect_silhouette_above(&w.frame, cfg, sigma_floor) {
                Ok(o) => (Some(o), None),
                Err(reason) => match track_fallback(w) {
                    Some(centre) => (None, Some((reason, centre))),
                    None => {
                        w.reject(NAME, reason);
                        (None, None)
                    }
                },
            }
        })
        .unzip();
    // Registration follows the pass in time (input order where frames carry no time).
    let mut order: Vec<usize> = (0..works.len()).filter(|&i| found[i].is_some()).collect();
    order.sort_by(|&a, &b| works[a].frame.meta.time.cmp(&works[b].frame.meta.time).then(a.cmp(&b)));
    // A detection that jumps off the drift track is not the object: the frame is rejected with
    // its distance rather than cropped around a hot pixel (a lone frame is never judged).
    let mut objects: Vec<Option<ObjectInfo>> = found.iter().map(|f| f.as_ref().map(|(o, _)| *o)).collect();
    for (i, d) in crop::off_track_detections(&objects, &order) {
        works[i].reject(NAME, format!("detection {d:.0} px off the track of its neighbours in time: not the object"));
        found[i] = None;
        objects[i] = None;
    }
    order.retain(|&i| found[i].is_some());
    let mut centres: Vec<Option<(f64, f64)>> = match replayed_registration {
        // Frames scored against a trained pass: each at its centroid plus the pass's offset then,
        // or on the pass's track where nothing was detected.
        Some(record) => found
            .iter()
            .zip(works.iter())
            .zip(&undetected)
            .map(|((f, w), undetected)| match f {
                Some((o, _)) => {
                    let (dx, dy) = registration_offset_at(record, unix_s(w));
                    Some((o.cx + dx, o.cy + dy))
                }
                None => undetected.as_ref().map(|(_, centre)| *centre),
            })
            .collect(),
        None => crop::registered_centres(&found, &order),
    };
    let reach_about = |centres: &[Option<(f64, f64)>]| {
        found
            .iter()
            .zip(centres)
            .filter_map(|(f, c)| Some(f.as_ref()?.1.reach(c.as_ref()?.0, c.as_ref()?.1)))
            .fold(0.0f64, f64::max)
    };
    let extents: Vec<f64> = objects.iter().flatten().map(|o| o.extent).collect();
    let (min_e, max_frame_e) = extents.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &e| (a.min(e), b.max(e)));
    let mut reach = reach_about(&centres);
    let mut max_e = max_frame_e;
    // A part too dim for any one frame (a bus at a few e⁻ per pixel between bright wings) shows in
    // the stack of them all; then the window is centred on, and sized for, the stack's footprint
    // rather than the part each frame saw. Only when training: a replay keeps the trained window
    // and registration, and a configured window is the user's.
    if replayed.is_none() && window.is_none() {
        let inputs: Vec<stack::StackInput> = order
            .iter()
            .filter_map(|&i| {
                let (o, _) = found[i].as_ref()?;
                Some(stack::StackInput { frame: &works[i].frame, centre: centres[i]?, sky: o.sky, sigma: o.sky_sigma })
            })
            .collect();
        let footprint = stack::stacked_footprint(&inputs, STACK_SEARCH_REACHES * reach.max(0.5 * max_e), cfg);
        if let Some(fp) = footprint.filter(|fp| fp.reach() > STACK_GAIN * reach) {
            for c in centres.iter_mut().flatten() {
                c.0 += fp.offset.0;
                c.1 += fp.offset.1;
            }
            pass_decisions.push(Decision::new(
                None,
                NAME,
                Outcome::Ran,
                "the stacked frames show more of the object than any one frame: centred on the stack's footprint",
                vec![
                    ("frames_reach", reach),
                    ("stack_extent", fp.extent()),
                    ("stack_offset_x", fp.offset.0),
                    ("stack_offset_y", fp.offset.1),
                    ("stack_frames", fp.n_frames as f64),
                    ("stack_parts", fp.n_parts as f64),
                ],
            ));
            reach = reach_about(&centres).max(fp.reach());
            max_e = max_e.max(fp.extent());
        }
    }
    let registration: Vec<RegistrationOffset> = order
        .iter()
        .filter_map(|&i| {
            let ((o, _), c) = (found[i].as_ref()?, centres[i]?);
            Some(RegistrationOffset {
                unix_s: unix_s(&works[i]),
                dx: c.0 - o.cx,
                dy: c.1 - o.cy,
                centre: Some([c.0, c.1]),
            })
        })
        .collect();
    let mut sigmas: Vec<f64> = objects.iter().flatten().map(|o| o.sky_sigma).collect();
    sigmas.sort_by(f64::total_cmp);
    let detection_sigma = sigmas.get(sigmas.len() / 2).copied();
    if extents.is_empty() && window.is_none() {
        return (None, registration, detection_sigma);
    }
    if !extents.is_empty() && max_frame_e > cfg.size_ratio_warn * min_e {
        pass_decisions.push(Decision::new(
            None,
            NAME,
            Outcome::Warning,
            format!("object extents differ {:.1}× across the pass; window sized for the largest", max_frame_e / min_e),
            vec![("min_extent", min_e), ("max_extent", max_frame_e)],
        ));
    }
    // One window for the pass: what reaches farthest from its centre in any frame (or in the
    // stack), plus a margin of the largest extent on each side, at least 16 px.
    let side = window.unwrap_or_else(|| (2.0 * reach + 2.0 * margin * max_e).ceil().max(16.0));
    pass_decisions.push(Decision::new(
        None,
        NAME,
        Outcome::Ran,
        "window side for the pass",
        vec![("window", side), ("size", size as f64)],
    ));
    let per_frame = objects.par_iter().zip(centres.par_iter()).zip(undetected.par_iter());
    works.par_iter_mut().zip(per_frame).for_each(|(w, ((o, c), undetected))| {
        let Some((cx, cy)) = c else { return };
        let (x0, y0) = (cx - side / 2.0, cy - side / 2.0);
        crop::apply_window(&mut w.frame, x0, y0, side, side, size, size);
        let mut numbers = vec![("cx", *cx), ("cy", *cy)];
        let geometry = [("x0", x0), ("y0", y0), ("scale", side / size as f64)];
        let Some(o) = o else {
            numbers.extend(geometry);
            let why = undetected.as_ref().map_or("no object", |(reason, _)| reason.as_str());
            w.decide(NAME, Outcome::Warning, format!("{why}: cropped on the pass's drift track at this time"), numbers);
            calibrate::fill_masked(&mut w.frame.pixels, &w.frame.valid, size, size);
            return;
        };
        numbers.extend([
            ("centroid_x", o.cx),
            ("centroid_y", o.cy),
            ("n_parts", o.n_parts as f64),
            ("extent", o.extent),
        ]);
        numbers.extend(geometry);
        if o.touches_border {
            w.decide(NAME, Outcome::Warning, "object touches the frame border; outside pixels are masked", numbers);
        } else {
            w.decide(NAME, Outcome::Ran, "cropped around the registered object centre", numbers);
        }
        calibrate::fill_masked(&mut w.frame.pixels, &w.frame.valid, size, size);
    });
    (Some(side), registration, detection_sigma)
}

/// The registration offset at `time`: linear between the recorded frames about it, the nearest
/// one's outside them; the mean where times are unknown (on either side), or zero with no record.
fn registration_offset_at(record: &[RegistrationOffset], time: Option<f64>) -> (f64, f64) {
    let timed: Vec<(f64, f64, f64)> = record.iter().filter_map(|r| Some((r.unix_s?, r.dx, r.dy))).collect();
    if let Some(offset) = time.and_then(|t| interpolate_in_time(timed, t)) {
        return offset;
    }
    if record.is_empty() {
        return (0.0, 0.0);
    }
    let n = record.len() as f64;
    record.iter().fold((0.0, 0.0), |(x, y), r| (x + r.dx / n, y + r.dy / n))
}

/// The pass's registered crop centre at `time`, on its drift track: linear between the recorded
/// frames about it, the nearest one's outside them. None without a time or a timed centre.
fn track_centre_at(record: &[RegistrationOffset], time: Option<f64>) -> Option<(f64, f64)> {
    let timed: Vec<(f64, f64, f64)> =
        record.iter().filter_map(|r| Some((r.unix_s?, r.centre?[0], r.centre?[1]))).collect();
    interpolate_in_time(timed, time?)
}

/// (x, y) at `t` from samples (time, x, y): linear between the samples about it, the nearest
/// one's outside them; None without samples.
fn interpolate_in_time(mut samples: Vec<(f64, f64, f64)>, t: f64) -> Option<(f64, f64)> {
    samples.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (first, last) = (*samples.first()?, *samples.last()?);
    if t <= first.0 {
        return Some((first.1, first.2));
    }
    if t >= last.0 {
        return Some((last.1, last.2));
    }
    let k = samples.partition_point(|r| r.0 <= t);
    let (a, b) = (samples[k - 1], samples[k]);
    let f = if b.0 > a.0 { (t - a.0) / (b.0 - a.0) } else { 0.0 };
    Some((a.1 + f * (b.1 - a.1), a.2 + f * (b.2 - a.2)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(unix_s: Option<f64>, dx: f64, dy: f64) -> RegistrationOffset {
        RegistrationOffset { unix_s, dx, dy, centre: Some([100.0 + dx, 50.0 + dy]) }
    }

    /// Linear between the recorded frames about the time, the nearest end outside them, the mean
    /// where the time is unknown, nothing without a record.
    #[test]
    fn registration_offsets_interpolate_in_time() {
        let rec = [at(Some(20.0), 3.0, -1.0), at(Some(10.0), 1.0, 1.0), at(Some(30.0), -3.0, 0.0)];
        assert_eq!(registration_offset_at(&rec, Some(15.0)), (2.0, 0.0));
        assert_eq!(registration_offset_at(&rec, Some(25.0)), (0.0, -0.5));
        assert_eq!(registration_offset_at(&rec, Some(20.0)), (3.0, -1.0));
        assert_eq!(registration_offset_at(&rec, Some(5.0)), (1.0, 1.0));
        assert_eq!(registration_offset_at(&rec, Some(99.0)), (-3.0, 0.0));
        let (mx, my) = registration_offset_at(&rec, None);
        assert!((mx - 1.0 / 3.0).abs() < 1e-12 && my.abs() < 1e-12);
        assert_eq!(registration_offset_at(&[], Some(3.0)), (0.0, 0.0));
        assert_eq!(registration_offset_at(&[at(None, 2.0, 4.0)], Some(3.0)), (2.0, 4.0));
    }
}
