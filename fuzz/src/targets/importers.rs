//! The real-data importers, each on the smallest recorded scenes under the data root,
//! inflated (the gzip layer has its own checks; the format's parser is what is fuzzed).

use std::path::{Path, PathBuf};

use asyncdriver_sim::import::{self, Source, tfrecord};

use crate::run::{Scratch, SeedSource, Target, Verdict};

/// CommonRoad XML (NGSIM and the CommonRoad samples).
pub const COMMONROAD: Target = Target {
    name: "commonroad",
    about: "CommonRoad XML scenes (the two smallest NGSIM scenes and the smallest CommonRoad sample)",
    seeds: |s| seeds(s, &[("commonroad-ngsim", ".xml.gz", 2), ("commonroad", ".xml", 1)], Source::CommonRoad, "xml"),
    run: |scratch, data| run(scratch, data, Source::CommonRoad, "xml"),
};

/// GPUDrive / Nocturne JSON.
pub const GPUDRIVE: Target = Target {
    name: "gpudrive",
    about: "GPUDrive / Nocturne JSON scenes (the smallest WOMD scene, its arrays of objects cut to 8 when it still imports)",
    seeds: |s| seeds(s, &[("womd-gpudrive", ".json.gz", 1)], Source::GpuDrive, "json"),
    run: |scratch, data| run(scratch, data, Source::GpuDrive, "json"),
};

/// ScenarioNet pickles.
pub const SCENARIONET: Target = Target {
    name: "scenarionet",
    about: "ScenarioNet / MetaDrive pickles (the smallest nuScenes and WOMD scenes), through the protocol-4 reader",
    seeds: |s| seeds(s, &[("scenarionet", ".pkl.gz", 2)], Source::ScenarioNet, "pkl"),
    run: |scratch, data| run(scratch, data, Source::ScenarioNet, "pkl"),
};

/// Waymo Open Motion TFRecords.
pub const WAYMO: Target = Target {
    name: "waymo",
    about: "Waymo Open Motion Scenario protobufs in freshly framed TFRecords (first byte even), or raw TFRecord files (odd)",
    seeds: waymo_seeds,
    run: waymo_run,
};

/// One TFRecord holding `payload`, with both checksums right.
fn frame_record(payload: &[u8]) -> Vec<u8> {
    let len = (payload.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(payload.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&tfrecord::masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&tfrecord::masked_crc32c(payload).to_le_bytes());
    out
}

/// A mutant of a whole file almost always fails a checksum, so most inputs are the Scenario
/// protobuf alone, framed after mutation: that is what reaches the protobuf reader.
fn waymo_seeds(from: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let files = seeds(from, &[("womd", ".tfrecord", 1)], Source::Waymo, "tfrecord")?;
    let mut out = Vec::new();
    for file in files {
        for payload in tfrecord::read_records(&file).map_err(|e| e.to_string())? {
            out.push([&[0u8][..], payload].concat());
        }
        out.push([&[1u8][..], &file].concat());
    }
    Ok(out)
}

fn waymo_run(scratch: &Scratch, data: &[u8]) -> Verdict {
    match data.split_first() {
        Some((tag, body)) if tag % 2 == 0 => run(scratch, &frame_record(body), Source::Waymo, "tfrecord"),
        Some((_, body)) => run(scratch, body, Source::Waymo, "tfrecord"),
        None => Verdict::Rejected("empty".into()),
    }
}

/// Argoverse 2 forecasting scenes: a map archive and a track parquet side by side.
pub const AV2: Target = Target {
    name: "av2",
    about: "an Argoverse 2 forecasting scene: its map JSON (first byte even) or its track parquet (odd) mutated, the other file intact",
    seeds: av2_seeds,
    run: av2_run,
};

/// The AV2 scene's two files, as the seeds read them: (map JSON, track parquet).
static AV2_FILES: std::sync::OnceLock<(Vec<u8>, Vec<u8>)> = std::sync::OnceLock::new();
const AV2_SCENE: &str = "0a1e6f0a-1817-4a98-b02e-db8c9327d151";

fn av2_seeds(from: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let dir = from.data_root.join("av2").join(AV2_SCENE);
    let read = |name: String| std::fs::read(dir.join(&name)).map_err(|e| format!("{}: {e}", dir.join(name).display()));
    let map = read(format!("log_map_archive_{AV2_SCENE}.json"))?;
    let tracks = read(format!("scenario_{AV2_SCENE}.parquet"))?;
    let files = AV2_FILES.get_or_init(|| (map, tracks));
    Ok(vec![[&[0u8][..], &files.0].concat(), [&[1u8][..], &files.1].concat()])
}

fn av2_run(scratch: &Scratch, data: &[u8]) -> Verdict {
    let (Some((tag, body)), Some((map, tracks))) = (data.split_first(), AV2_FILES.get()) else {
        return Verdict::Rejected("no input or no seeds".into());
    };
    let (map, tracks) = if tag % 2 == 0 { (body, &tracks[..]) } else { (&map[..], body) };
    let written = scratch
        .write(&format!("log_map_archive_{AV2_SCENE}.json"), map)
        .and_then(|_| scratch.write(&format!("scenario_{AV2_SCENE}.parquet"), tracks));
    match written {
        Ok(_) => Verdict::of(import::import(Source::Argoverse2, scratch.dir())),
        Err(e) => Verdict::Rejected(format!("scratch: {e}")),
    }
}

fn smallest(dir: &Path, suffix: &str, n: usize) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|f| f.to_str()).is_some_and(|f| f.ends_with(suffix)))
        .filter_map(|p| Some((std::fs::metadata(&p).ok()?.len(), p)))
        .collect();
    files.sort();
    files.into_iter().take(n).map(|(_, p)| p).collect()
}

/// JSON arrays of objects cut to their first 8 elements (numeric arrays, the per-step tracks,
/// stay whole): a small document of the same shape.
fn cut_object_arrays(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Array(items) => {
            if items.iter().all(|i| i.is_object()) {
                items.truncate(8);
            }
            items.iter_mut().for_each(cut_object_arrays);
        }
        serde_json::Value::Object(map) => map.values_mut().for_each(cut_object_arrays),
        _ => {}
    }
}

fn seeds(from: &SeedSource, files: &[(&str, &str, usize)], source: Source, ext: &str) -> Result<Vec<Vec<u8>>, String> {
    let scratch = Scratch::new(&format!("seeds-{ext}")).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for (dir, suffix, n) in files {
        // Ascending size; a scene the importer itself refuses is no seed.
        let mut taken = 0;
        for path in smallest(&from.data_root.join(dir), suffix, usize::MAX) {
            if taken == *n {
                break;
            }
            let bytes = import::read_file(&path).map_err(|e| e.to_string())?;
            if run(&scratch, &bytes, source, ext) != Verdict::Accepted {
                continue;
            }
            taken += 1;
            let smaller = (ext == "json")
                .then(|| serde_json::from_slice::<serde_json::Value>(&bytes).ok())
                .flatten()
                .and_then(|mut v| {
                    cut_object_arrays(&mut v);
                    serde_json::to_vec(&v).ok()
                })
                .filter(|small| run(&scratch, small, source, ext) == Verdict::Accepted);
            out.push(smaller.unwrap_or(bytes));
        }
    }
    if out.is_empty() {
        return Err(format!("no {ext} samples under {} (set ASYNCDRIVER_DATA)", from.data_root.display()));
    }
    Ok(out)
}

fn run(scratch: &Scratch, data: &[u8], source: Source, ext: &str) -> Verdict {
    match scratch.write(&format!("scene.{ext}"), data) {
        Ok(path) => Verdict::of(import::import(source, &path)),
        Err(e) => Verdict::Rejected(format!("scratch: {e}")),
    }
}
