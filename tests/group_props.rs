//! Property tests of `group`: grouping depends on the set of frames, not their arrival order;
//! targets never mix; duplicates count once; gaps split exactly where `max_gap_s` says; and
//! `sanitize_target` turns any string into one safe path component.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Component, Path};

use proptest::prelude::*;
use satd::group::{
    into_passes, pass_target, sanitize_target, GroupConfig, GroupInput, PassId, RejectReason, MAX_TARGET_LEN,
};
use satd::time::UtcTime;

/// 2026-01-01T00:00:00Z.
const T0_US: i64 = 1_767_225_600_000_000;

/// Targets that collide after sanitising ("ISS (ZARYA)" and "ISS_ZARYA"), blank and hostile ones.
const TARGETS: &[&str] = &[
    "ISS (ZARYA)",
    "ISS_ZARYA",
    "25544",
    "../../etc",
    "",
    "  ",
    "Ünï/cødé",
    "a.b",
    // Nothing survives sanitising: each gets its own `unknown-<hash>` target.
    "Спутник",
    "Молния",
];

fn frame_strategy() -> impl Strategy<Value = (u8, Option<usize>, Option<i64>)> {
    (
        // Few content keys so duplicates are common.
        0u8..40,
        prop::option::weighted(0.95, 0..TARGETS.len()),
        // Times within ~3 h at 10 s resolution: gaps around max_gap = 300 s happen often, and
        // exact ties too.
        prop::option::weighted(0.95, (0i64..1000).prop_map(|k| k * 10_000_000)),
    )
}

/// Distinct frame ids, random content keys, targets and times.
fn frames_strategy() -> impl Strategy<Value = Vec<GroupInput>> {
    prop::collection::vec(frame_strategy(), 0..60).prop_map(|raw| {
        raw.into_iter()
            .enumerate()
            .map(|(i, (key, target, dt))| GroupInput {
                // Sparse, non-sequential ids, so "lowest id wins" is not "first in the vector".
                frame_id: (i as i64 * 7919) % 1000 + i as i64 * 1000,
                sha256: format!("sha{key}"),
                target: target.map(|t| TARGETS[t].to_string()),
                time: dt.map(|d| UtcTime::from_unix_us(T0_US + d)),
            })
            .collect()
    })
}

fn cfg() -> GroupConfig {
    GroupConfig { max_gap_s: 300.0, min_frames: 3 }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn arrival_order_does_not_change_the_result(
        (frames, shuffled) in frames_strategy().prop_flat_map(|f| (Just(f.clone()), Just(f).prop_shuffle()))
    ) {
        prop_assert_eq!(into_passes(&frames, &cfg()), into_passes(&shuffled, &cfg()));
    }

    #[test]
    fn every_frame_lands_exactly_once_and_passes_obey_the_gap(frames in frames_strategy()) {
        let g = into_passes(&frames, &cfg());
        let by_id: HashMap<i64, &GroupInput> = frames.iter().map(|f| (f.frame_id, f)).collect();
        let mut seen = HashSet::new();
        for p in &g.passes {
            for id in &p.frame_ids {
                prop_assert!(seen.insert(*id), "frame {} twice", id);
            }
            let times: Vec<(i64, i64)> =
                p.frame_ids.iter().map(|id| (by_id[id].time.unwrap().unix_us(), *id)).collect();
            let mut sorted = times.clone();
            sorted.sort();
            prop_assert_eq!(&times, &sorted, "pass frames in (time, id) order");
            prop_assert_eq!(p.start.unix_us(), times[0].0);
            prop_assert_eq!(p.end.unix_us(), times[times.len() - 1].0);
            for w in times.windows(2) {
                prop_assert!(w[1].0 - w[0].0 <= 300_000_000, "gap inside a pass");
            }
            prop_assert_eq!(p.too_few_frames, p.frame_ids.len() < 3);
            prop_assert_eq!(p.id.as_str(), format!("{}-{}", p.target, p.start.to_compact()));
        }
        for r in &g.rejected {
            prop_assert!(seen.insert(r.frame_id), "frame {} both in a pass and rejected", r.frame_id);
        }
        prop_assert_eq!(seen.len(), frames.len());

        // Consecutive passes of one target are separated by more than max_gap.
        let mut per_target: BTreeMap<&str, Vec<(i64, i64)>> = BTreeMap::new();
        for p in &g.passes {
            per_target.entry(&p.target).or_default().push((p.start.unix_us(), p.end.unix_us()));
        }
        for spans in per_target.values_mut() {
            spans.sort();
            for w in spans.windows(2) {
                prop_assert!(w[1].0 - w[0].1 > 300_000_000, "passes of one target closer than max_gap");
            }
        }
        let ids: HashSet<&str> = g.passes.iter().map(|p| p.id.as_str()).collect();
        prop_assert_eq!(ids.len(), g.passes.len(), "pass ids unique");
    }

    #[test]
    fn interleaved_targets_are_grouped_as_if_alone(frames in frames_strategy()) {
        let all = into_passes(&frames, &cfg());
        let target_of = |f: &GroupInput| f.target.as_deref().and_then(pass_target);
        // Every frame of a pass has that pass's target.
        for p in &all.passes {
            for id in &p.frame_ids {
                let f = frames.iter().find(|f| f.frame_id == *id).unwrap();
                prop_assert_eq!(target_of(f), Some(p.target.clone()));
            }
        }
        // The frames of each target that survived deduplication, grouped on their own, give
        // exactly that target's passes: other targets interleaved in time change nothing.
        let kept: HashSet<i64> = all.passes.iter().flat_map(|p| p.frame_ids.iter().copied()).collect();
        let mut targets: Vec<String> = frames.iter().filter_map(target_of).collect();
        targets.sort();
        targets.dedup();
        for t in targets {
            let alone: Vec<GroupInput> = frames
                .iter()
                .filter(|f| kept.contains(&f.frame_id) && target_of(f).as_deref() == Some(t.as_str()))
                .cloned()
                .collect();
            let mine: Vec<_> = all.passes.iter().filter(|p| p.target == t).cloned().collect();
            prop_assert_eq!(into_passes(&alone, &cfg()).passes, mine);
        }
    }

    #[test]
    fn duplicates_count_once(frames in frames_strategy(), copies in prop::collection::vec(any::<prop::sample::Index>(), 1..10)) {
        let g = into_passes(&frames, &cfg());
        // Each content key survives at most once, as its lowest frame id.
        let mut lowest: HashMap<&str, i64> = HashMap::new();
        for f in &frames {
            let e = lowest.entry(&f.sha256).or_insert(f.frame_id);
            *e = (*e).min(f.frame_id);
        }
        for r in &g.rejected {
            if let RejectReason::Duplicate { of } = r.reason {
                let f = frames.iter().find(|f| f.frame_id == r.frame_id).unwrap();
                prop_assert_eq!(lowest[f.sha256.as_str()], of);
                prop_assert!(of < r.frame_id);
            }
        }
        let in_passes: Vec<&str> = g
            .passes
            .iter()
            .flat_map(|p| p.frame_ids.iter())
            .map(|id| frames.iter().find(|f| f.frame_id == *id).unwrap().sha256.as_str())
            .collect();
        let unique: HashSet<&str> = in_passes.iter().copied().collect();
        prop_assert_eq!(unique.len(), in_passes.len());

        // Adding copies of existing frames under new, higher ids changes no pass.
        if !frames.is_empty() {
            let mut more = frames.clone();
            for (k, idx) in copies.iter().enumerate() {
                let mut c = idx.get(&frames).clone();
                c.frame_id = 1_000_000 + k as i64;
                more.push(c);
            }
            let g2 = into_passes(&more, &cfg());
            prop_assert_eq!(&g2.passes, &g.passes);
            prop_assert_eq!(g2.rejected.len(), g.rejected.len() + copies.len());
        }
    }

    #[test]
    fn sanitized_targets_are_one_safe_path_component(raw in prop_oneof![
        any::<String>(),
        "[./\\\\ a-z\\x00-]{0,20}",
        prop::collection::vec(prop_oneof![Just(".."), Just("."), Just("/"), Just("\\"), Just("etc"), Just("-"), Just("_"), Just("\u{0}")], 0..12)
            .prop_map(|parts| parts.concat()),
        "[A-Za-z0-9_-]{60,200}",
    ]) {
        let s = sanitize_target(&raw);
        prop_assert!(!s.is_empty() && s.len() <= MAX_TARGET_LEN, "{:?} -> {:?}", raw, s);
        prop_assert!(s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-'), "{:?}", s);
        prop_assert!(s != "." && s != "..");
        prop_assert!(!s.starts_with(['_', '-']) && !s.ends_with(['_', '-']));
        let comps: Vec<Component> = Path::new(&s).components().collect();
        prop_assert_eq!(comps.len(), 1);
        prop_assert!(matches!(comps[0], Component::Normal(_)));
        let joined = Path::new("/out").join(&s);
        prop_assert_eq!(joined.parent(), Some(Path::new("/out")));
        prop_assert_eq!(sanitize_target(&s), s.clone(), "idempotent");
        // Every sanitised target makes a pass id that the command line accepts back.
        let id = PassId::new(&s, UtcTime::from_unix_us(T0_US));
        prop_assert_eq!(PassId::parse(id.as_str()), Ok(id.clone()));
        prop_assert_eq!(id.target(), s.as_str());
    }

    #[test]
    fn pass_ids_round_trip_for_any_second(secs in -30_000_000_000i64..250_000_000_000) {
        // Years 1019–9892: every four-digit-year second.
        let id = PassId::new("T", UtcTime::from_unix_us(secs * 1_000_000));
        prop_assert_eq!(PassId::parse(id.as_str()), Ok(id.clone()));
    }

    #[test]
    fn pass_id_parse_never_accepts_an_unsafe_string(raw in any::<String>()) {
        if let Ok(id) = PassId::parse(&raw) {
            prop_assert_eq!(id.as_str(), raw.as_str());
            let comps: Vec<Component> = Path::new(&raw).components().collect();
            prop_assert!(comps.len() == 1 && matches!(comps[0], Component::Normal(_)));
        }
    }
}

fn at(s: &str) -> Option<UtcTime> {
    Some(UtcTime::parse_iso(s).unwrap())
}

fn input(id: i64, time: &str) -> GroupInput {
    GroupInput { frame_id: id, sha256: format!("h{id}"), target: Some("SAT".into()), time: at(time) }
}

#[test]
fn gap_of_exactly_max_gap_joins_at_any_configured_value() {
    for (gap, a, b_join, b_split) in [
        (300.0, "2026-03-01T23:58:00", "2026-03-02T00:03:00", "2026-03-02T00:03:00.000001"),
        (1.0, "2026-03-01T00:00:00.5", "2026-03-01T00:00:01.5", "2026-03-01T00:00:01.500001"),
        (0.25, "2026-03-01T00:00:00", "2026-03-01T00:00:01", "2026-03-01T00:00:01.000001"), // clamped to 1 s
        (3600.5, "2026-03-01T00:00:00", "2026-03-01T01:00:00.5", "2026-03-01T01:00:00.500001"),
    ] {
        let cfg = GroupConfig { max_gap_s: gap, min_frames: 1 };
        let joined = into_passes(&[input(1, a), input(2, b_join)], &cfg);
        assert_eq!(joined.passes.len(), 1, "gap {gap}: exactly max_gap joins");
        let split = into_passes(&[input(1, a), input(2, b_split)], &cfg);
        assert_eq!(split.passes.len(), 2, "gap {gap}: 1 µs more splits");
        assert_eq!(split.passes[0].frame_ids, vec![1]);
        assert_eq!(split.passes[1].frame_ids, vec![2]);
    }
}

#[test]
fn gaps_split_a_long_sequence_into_the_expected_passes() {
    // Frames at 0, 60, 360 (gap 300: joins), 661 (gap 301: splits), 700, 5000 (splits).
    let secs = [0, 60, 360, 661, 700, 5000];
    let frames: Vec<GroupInput> = secs
        .iter()
        .enumerate()
        .map(|(i, s)| GroupInput {
            frame_id: i as i64 + 1,
            sha256: format!("h{i}"),
            target: Some("NORAD 25544".into()),
            time: Some(UtcTime::from_unix_us(T0_US + s * 1_000_000)),
        })
        .collect();
    let g = into_passes(&frames, &GroupConfig { max_gap_s: 300.0, min_frames: 2 });
    let got: Vec<(&str, Vec<i64>, bool)> =
        g.passes.iter().map(|p| (p.id.as_str(), p.frame_ids.clone(), p.too_few_frames)).collect();
    assert_eq!(
        got,
        vec![
            ("NORAD_25544-20260101T000000Z", vec![1, 2, 3], false),
            ("NORAD_25544-20260101T001101Z", vec![4, 5], false),
            ("NORAD_25544-20260101T012320Z", vec![6], true),
        ]
    );
    assert!(g.rejected.is_empty());
}

#[test]
fn equal_times_order_by_frame_id() {
    let frames = [input(9, "2026-01-01T00:00:00"), input(3, "2026-01-01T00:00:00"), input(5, "2026-01-01T00:00:00")];
    let g = into_passes(&frames, &GroupConfig::default());
    assert_eq!(g.passes[0].frame_ids, vec![3, 5, 9]);
}

/// One batch of intake: (file index, content key, target, time) per frame; a file index seen
/// before is that file rewritten in place.
type Batch = Vec<(u8, u8, Option<usize>, Option<i64>)>;

fn batches_strategy() -> impl Strategy<Value = Vec<Batch>> {
    let frame = (
        0u8..30,
        0u8..25,
        prop::option::weighted(0.9, 0..TARGETS.len()),
        prop::option::weighted(0.95, (0i64..400).prop_map(|k| k * 10_000_000)),
    );
    prop::collection::vec(prop::collection::vec(frame, 1..12), 1..6)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// The daemon regroups only around each intake batch; after every batch the catalog holds the
    /// passes and rejections a regroup of the whole catalog gives, whatever the batches hold
    /// (files rewritten under other targets or times, shared content, colliding targets).
    #[test]
    fn regrouping_around_each_batch_equals_regrouping_everything(batches in batches_strategy()) {
        use satd::catalog::{Catalog, FileStamp, FrameRow};
        let dirs = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let mut around = Catalog::open(dirs.0.path()).unwrap();
        let mut whole = Catalog::open(dirs.1.path()).unwrap();
        for (b, batch) in batches.iter().enumerate() {
            let rows: Vec<FrameRow> = batch
                .iter()
                .map(|&(file, key, target, dt)| FrameRow {
                    path: format!("/drop/f{file:02}.fits").into(),
                    frame_in_file: 0,
                    stamp: FileStamp { size: 1, mtime_ns: key as i64 },
                    sha256: format!("{key:064x}"),
                    format: None,
                    width: 8,
                    height: 8,
                    time: dt.map(|d| UtcTime::from_unix_us(T0_US + d)),
                    target: target.map(|t| TARGETS[t].to_string()),
                    meta_json: "{}".to_string(),
                })
                .collect();
            let changed = around.write(|w| rows.iter().map(|r| w.record_frame(r).map(|rec| rec.id)).collect::<Result<Vec<_>, _>>()).unwrap();
            whole.write(|w| rows.iter().try_for_each(|r| w.record_frame(r).map(drop))).unwrap();
            let now = UtcTime::from_unix_us(T0_US + 86_400_000_000 + b as i64);
            around.regroup_around(&cfg(), &changed, now).unwrap();
            whole.regroup(&cfg(), now).unwrap();
            prop_assert_eq!(around.passes().unwrap(), whole.passes().unwrap(), "passes after batch {}", b);
            // Rejections without their ingest time, which is the wall clock's.
            let rejected = |c: &Catalog| {
                c.rejected().unwrap().into_iter().map(|r| (r.path, r.reason, r.frame_in_file)).collect::<Vec<_>>()
            };
            prop_assert_eq!(rejected(&around), rejected(&whole), "rejections after batch {}", b);
        }
    }
}
