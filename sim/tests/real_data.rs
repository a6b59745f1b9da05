//! Every recorded scenario in the shared data imports, validates and resolves into its split;
//! files that cannot be used fail with the reason this test names.
//!
//! The data root is `$ASYNCDRIVER_DATA` (default `../shared/data`); without it the test says
//! so and passes, as the importers' own tests do.

use asyncdriver_sim::import::real_splits::{self, REAL_EVAL_SPLITS, RealEntry};
use asyncdriver_sim::import::{self, Source, data_root};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// Files known not to give a scenario, with the text their error must contain. Each of these
/// WOMD egos stands still (under 3 m travelled in 9 s) 2-3 m beside the nearest lane centre,
/// parked at the kerb, so there is no route to drive.
const EXPECTED_FAILURES: &[(&str, &str)] = &[
    ("womd_efc5cbe01b4a526f.json.gz", "m travelled) lies on no lane"),
    ("womd_tfrecord-00004-of-01000_157.json.gz", "m travelled) lies on no lane"),
    ("womd_tfrecord-00068-of-01000_277.json.gz", "m travelled) lies on no lane"),
];

/// Every file the shared data holds, by folder, with the source that reads it.
fn every_file(root: &Path) -> Vec<RealEntry> {
    let all = real_splits::resolve_in("real-all-full", root).expect("the data root holds recorded scenarios");
    // Everything in the data folders is listed by some split: compare against a plain walk.
    let mut walked = 0;
    for (folder, keep) in [
        ("commonroad", ".xml"),
        ("commonroad-ngsim", ".xml.gz"),
        ("womd-gpudrive", ".json.gz"),
        ("scenarionet", ".pkl.gz"),
        ("womd", ".tfrecord"),
    ] {
        let dir = root.join(folder);
        if let Ok(rd) = std::fs::read_dir(&dir) {
            walked += rd.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().ends_with(keep)).count();
        }
    }
    walked += std::fs::read_dir(root.join("av2")).map(|rd| rd.filter_map(|e| e.ok()).count()).unwrap_or(0);
    let distinct_files = {
        let mut p: Vec<_> = all.iter().map(|e| e.path.clone()).collect();
        p.dedup();
        p.len()
    };
    assert_eq!(distinct_files, walked, "the real splits list {distinct_files} files, the folders hold {walked}");
    all
}

#[test]
fn every_shared_recording_imports_and_validates() {
    let root = data_root();
    if !root.join("README.md").exists() {
        eprintln!("skipping: no shared data at {} (set ASYNCDRIVER_DATA)", root.display());
        return;
    }
    let entries = every_file(&root);
    let results: Vec<(RealEntry, Result<String, String>)> = entries
        .par_iter()
        .map(|e| {
            let r = e.load().map_err(|err| err.to_string()).and_then(|mut sc| {
                sc.validate()?;
                let on_lane = import::ego_on_lane_fraction(&sc);
                if on_lane < 0.5 {
                    return Err(format!(
                        "{}: the expert is on a lane in only {:.0}% of its poses",
                        sc.name,
                        100.0 * on_lane
                    ));
                }
                if sc.route_roadblocks.is_empty() || sc.num_iterations == 0 {
                    return Err(format!("{}: no route or no iteration", sc.name));
                }
                Ok(sc.name)
            });
            (e.clone(), r)
        })
        .collect();
    let mut by_source: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let mut unexpected = vec![];
    for (e, r) in &results {
        let file = e.path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        let expected = EXPECTED_FAILURES.iter().find(|(f, _)| *f == file);
        let slot = by_source.entry(format!("{:?}", e.source)).or_default();
        match (r, expected) {
            (Ok(_), None) => slot.0 += 1,
            (Err(msg), Some((_, why))) if msg.contains(why) => slot.1 += 1,
            (Ok(_), Some(_)) => unexpected.push(format!("{file}: imports, but is listed as an expected failure")),
            (Err(msg), _) => unexpected.push(format!("{file}: {msg}")),
        }
    }
    for (source, (ok, failed)) in &by_source {
        println!("{source}: {ok} imported, {failed} expected failures");
    }
    assert!(unexpected.is_empty(), "{} unexpected results:\n{}", unexpected.len(), unexpected.join("\n"));
    // Every source of the shared data is represented.
    for s in [Source::CommonRoad, Source::Waymo, Source::GpuDrive, Source::ScenarioNet, Source::Argoverse2] {
        assert!(by_source.contains_key(&format!("{s:?}")), "no {s:?} file found");
    }
}

#[test]
fn real_splits_resolve_to_disjoint_parts() {
    let root = data_root();
    if !root.join("README.md").exists() {
        eprintln!("skipping: no shared data at {}", root.display());
        return;
    }
    let mut seen = std::collections::HashSet::new();
    let mut held_out = 0;
    for name in &REAL_EVAL_SPLITS[..4] {
        let entries = real_splits::resolve_in(name, &root).unwrap();
        let full = real_splits::resolve_in(&format!("{name}-full"), &root).unwrap();
        println!("{name}: {} held out of {}", entries.len(), full.len());
        for e in &entries {
            assert!(seen.insert((e.path.clone(), e.record)), "{} is in two splits", e.path.display());
        }
        held_out += entries.len();
    }
    assert_eq!(real_splits::resolve_in("real-all", &root).unwrap().len(), held_out);
    // Training and validation scenes: none held out, and no recording on two sides.
    let mut role_of_recording = std::collections::HashMap::new();
    for (name, role) in [("real-train", "train"), ("real-val", "val"), ("real-all", "eval")] {
        let entries = real_splits::resolve_in(name, &root).unwrap();
        println!("{name}: {} scenes", entries.len());
        for e in &entries {
            if role != "eval" {
                assert!(seen.insert((e.path.clone(), e.record)), "{} is in two splits", e.path.display());
            }
            let previous = role_of_recording.insert(e.recording(), role);
            assert!(previous.is_none_or(|p| p == role), "recording {} is in {role} and {previous:?}", e.recording());
        }
    }
    assert_eq!(seen.len(), real_splits::resolve_in("real-all-full", &root).unwrap().len());
}
