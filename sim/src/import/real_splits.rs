//! Named splits of real recorded scenarios, resolved under the data root ([`super::data_root`]:
//! `$ASYNCDRIVER_DATA`, default `../shared/data`).
//!
//! | source | files (relative to the data root) |
//! |---|---|
//! | `ngsim` | `commonroad/*.xml`, `commonroad-ngsim/*.xml.gz` (CommonRoad scenes of NGSIM traffic) |
//! | `womd` | `womd/*.tfrecord*` (one entry per record), `womd-gpudrive/*.json.gz`, `scenarionet/womd_*.pkl*` |
//! | `nuscenes` | `scenarionet/nuscenes_*.pkl*` |
//! | `av2` | the scenario and log directories under `av2/` |
//! | `all` | all of the above |
//!
//! Every entry belongs to a recording ([`RealEntry::recording`]); a stable hash of the
//! recording's name gives it a [`RealRole`]: 3 in 10 recordings train the planner, 1 in 10
//! validates it, the rest are held out for evaluation. So scenes cut from one recording (the
//! overlapping windows of one NGSIM map, the WOMD scenes of one TFRecord shard) never sit on
//! both sides.
//!
//! | split | entries |
//! |---|---|
//! | `real-ngsim`, `real-womd`, `real-nuscenes`, `real-av2`, `real-all` | the held-out (evaluation) recordings of that source |
//! | `real-ngsim-full`, …, `real-all-full` | every recording of that source |
//! | `real-train`, `real-val` | the training and validation recordings of all sources |
//!
//! A folder that is missing contributes nothing; a split that resolves to no file at all is
//! an error naming the root, so a mistyped `ASYNCDRIVER_DATA` does not pass as an empty result.

use super::{ImportError, Source, data_root, has_extension, import, tfrecord};
use crate::scenario::Scenario;
use std::path::{Path, PathBuf};

/// The split names this module resolves: the held-out evaluation splits per source (the
/// first five), every recording per source (`-full`), and the training parts.
pub const REAL_SPLITS: [&str; 12] = [
    "real-ngsim",
    "real-womd",
    "real-nuscenes",
    "real-av2",
    "real-all",
    "real-ngsim-full",
    "real-womd-full",
    "real-nuscenes-full",
    "real-av2-full",
    "real-all-full",
    "real-train",
    "real-val",
];

/// The held-out evaluation splits, one per source, then their union.
pub const REAL_EVAL_SPLITS: [&str; 5] = ["real-ngsim", "real-womd", "real-nuscenes", "real-av2", "real-all"];

/// What a recording is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RealRole {
    /// Imitation samples for training the planner.
    Train,
    /// Imitation samples for validating it (best-checkpoint choice).
    Val,
    /// Held out: closed-loop evaluation only.
    Eval,
}

impl RealRole {
    /// The role of a recording: a stable hash (FNV-1a, then [`crate::scenarios::mix64`]) of its
    /// name, in tenths: 0–2 train, 3 validation, 4–9 evaluation.
    pub fn of_recording(recording: &str) -> Self {
        match crate::scenarios::mix64(crate::scenarios::fnv1a(recording)) % 10 {
            0..=2 => RealRole::Train,
            3 => RealRole::Val,
            _ => RealRole::Eval,
        }
    }
}

/// One scenario of a real split: a file (or AV2 directory) of a source, and the record within
/// it (TFRecord files hold several).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RealEntry {
    /// Importer that reads the file.
    pub source: Source,
    /// The file, or the AV2 scenario / log directory.
    pub path: PathBuf,
    /// Index of the scenario within the file (the TFRecord record; 0 for other sources).
    pub record: usize,
}

impl RealEntry {
    /// Imports the entry's scenario (a TFRecord decodes only its record).
    pub fn load(&self) -> Result<Scenario, ImportError> {
        if self.source == Source::Waymo {
            return super::waymo::import_waymo_record(&self.path, self.record);
        }
        let mut all = import(self.source, &self.path)?;
        let n = all.len();
        if self.record >= n {
            return Err(ImportError::invalid(&self.path, format!("holds {n} scenarios, not {}", self.record + 1)));
        }
        Ok(all.swap_remove(self.record))
    }

    /// The recording this scene was cut from, as far as the file names tell:
    /// - CommonRoad: the map (`USA_US101-21` of `USA_US101-21_1_T-1`), whose numbered
    ///   configurations are windows of one NGSIM recording;
    /// - a WOMD scene named after its TFRecord shard (`…tfrecord-00083-of-01000_451`): the
    ///   shard, so the scenes of one shard stay together;
    /// - anything else (a hash-named WOMD or nuScenes scene, an AV2 log): the scene itself,
    ///   prefixed by its folder.
    pub fn recording(&self) -> String {
        let name = self.path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let stem = name.split('.').next().unwrap_or(name);
        let folder = self.path.parent().and_then(|p| p.file_name()).and_then(|n| n.to_str()).unwrap_or_default();
        match self.source {
            Source::CommonRoad => {
                // `COUNTRY_MAP-ID_CONFIG_T-N`: drop the configuration and prediction parts.
                let parts: Vec<&str> = stem.split('_').collect();
                let map = if parts.len() >= 4 { parts[..parts.len() - 2].join("_") } else { stem.to_string() };
                format!("ngsim/{map}")
            }
            Source::Waymo => format!("womd-tfrecord/{stem}#{}", self.record),
            _ => match stem.find("tfrecord-") {
                Some(at) => {
                    let shard = &stem[at..];
                    let shard = shard.rsplit_once('_').map_or(shard, |(s, _)| s);
                    format!("womd/{shard}")
                }
                None => format!("{folder}/{stem}"),
            },
        }
    }

    /// The role of this scene's recording.
    pub fn role(&self) -> RealRole {
        RealRole::of_recording(&self.recording())
    }
}

/// Failure to resolve a real split.
#[derive(Debug, thiserror::Error)]
pub enum RealSplitError {
    /// The name is none of [`REAL_SPLITS`].
    #[error("{0:?} is not a real split (known: {known})", known = REAL_SPLITS.join(", "))]
    Unknown(String),
    /// The split resolved to no entry under the root searched.
    #[error("split {name}: no recorded scenario found under {root} (set ASYNCDRIVER_DATA to the data folder)")]
    Empty {
        /// The split's name.
        name: String,
        /// The root searched (the data root for [`resolve`]).
        root: PathBuf,
    },
    /// Listing the source folders, or reading a TFRecord file to count its records, failed.
    #[error(transparent)]
    Import(#[from] ImportError),
}

/// Sorted files of `dir` accepted by `keep` (none if the folder is missing).
fn files(dir: &Path, keep: impl Fn(&Path) -> bool) -> Result<Vec<PathBuf>, ImportError> {
    if !dir.is_dir() {
        return Ok(vec![]);
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ImportError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| keep(p))
        .collect();
    out.sort();
    Ok(out)
}

fn name_starts(p: &Path, prefix: &str) -> bool {
    p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(prefix))
}

fn entries(source: Source, paths: Vec<PathBuf>) -> Vec<RealEntry> {
    paths.into_iter().map(|path| RealEntry { source, path, record: 0 }).collect()
}

fn ngsim(root: &Path) -> Result<Vec<RealEntry>, ImportError> {
    let mut paths = files(&root.join("commonroad"), |p| p.is_file() && has_extension(p, ".xml"))?;
    paths.extend(files(&root.join("commonroad-ngsim"), |p| p.is_file() && has_extension(p, ".xml"))?);
    Ok(entries(Source::CommonRoad, paths))
}

fn womd(root: &Path) -> Result<Vec<RealEntry>, ImportError> {
    let mut out = vec![];
    for path in files(&root.join("womd"), |p| p.is_file() && p.to_string_lossy().contains(".tfrecord"))? {
        let bytes = super::read_file(&path)?;
        let records = tfrecord::read_records(&bytes)
            .map_err(|source| ImportError::TfRecord { path: path.clone(), source })?
            .len();
        out.extend((0..records).map(|record| RealEntry { source: Source::Waymo, path: path.clone(), record }));
    }
    out.extend(entries(
        Source::GpuDrive,
        files(&root.join("womd-gpudrive"), |p| p.is_file() && has_extension(p, ".json"))?,
    ));
    out.extend(entries(
        Source::ScenarioNet,
        files(&root.join("scenarionet"), |p| p.is_file() && has_extension(p, ".pkl") && name_starts(p, "womd"))?,
    ));
    Ok(out)
}

fn nuscenes(root: &Path) -> Result<Vec<RealEntry>, ImportError> {
    Ok(entries(
        Source::ScenarioNet,
        files(&root.join("scenarionet"), |p| p.is_file() && has_extension(p, ".pkl") && name_starts(p, "nuscenes"))?,
    ))
}

fn av2(root: &Path) -> Result<Vec<RealEntry>, ImportError> {
    Ok(entries(Source::Argoverse2, files(&root.join("av2"), |p| p.is_dir())?))
}

/// Every entry of one source (`ngsim`, `womd`, `nuscenes`, `av2`, `all`), or `None` for an
/// unknown source.
fn source_entries(source: &str, root: &Path) -> Result<Option<Vec<RealEntry>>, ImportError> {
    Ok(Some(match source {
        "ngsim" => ngsim(root)?,
        "womd" => womd(root)?,
        "nuscenes" => nuscenes(root)?,
        "av2" => av2(root)?,
        "all" => {
            let mut all = ngsim(root)?;
            all.extend(womd(root)?);
            all.extend(nuscenes(root)?);
            all.extend(av2(root)?);
            all
        }
        _ => return Ok(None),
    }))
}

/// The entries of a real split under `root`.
pub fn resolve_in(name: &str, root: &Path) -> Result<Vec<RealEntry>, RealSplitError> {
    let unknown = || RealSplitError::Unknown(name.into());
    let rest = name.strip_prefix("real-").ok_or_else(unknown)?;
    let (source, role) = match rest {
        "train" => ("all", Some(RealRole::Train)),
        "val" => ("all", Some(RealRole::Val)),
        _ => match rest.strip_suffix("-full") {
            Some(source) => (source, None),
            None => (rest, Some(RealRole::Eval)),
        },
    };
    let mut list = source_entries(source, root)?.ok_or_else(unknown)?;
    if let Some(role) = role {
        list.retain(|e| e.role() == role);
    }
    if list.is_empty() {
        return Err(RealSplitError::Empty { name: name.into(), root: root.to_path_buf() });
    }
    Ok(list)
}

/// The entries of a real split under the data root.
pub fn resolve(name: &str) -> Result<Vec<RealEntry>, RealSplitError> {
    resolve_in(name, &data_root())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_and_empty_splits_are_errors() {
        assert!(matches!(resolve_in("real-mars", Path::new("/")), Err(RealSplitError::Unknown(_))));
        let empty = std::env::temp_dir().join(format!("asyncdriver-real-empty-{}", std::process::id()));
        std::fs::create_dir_all(&empty).unwrap();
        let err = resolve_in("real-all", &empty).unwrap_err();
        assert!(err.to_string().contains(&empty.display().to_string()), "{err}");
        let _ = std::fs::remove_dir_all(empty);
    }

    #[test]
    fn all_is_the_union_of_the_others() {
        let root = data_root();
        let Ok(all) = resolve_in("real-all", &root) else {
            eprintln!("skipping: no real data under {}", root.display());
            return;
        };
        let parts: usize =
            REAL_EVAL_SPLITS[..4].iter().map(|s| resolve_in(s, &root).map(|v| v.len()).unwrap_or(0)).sum();
        assert_eq!(all.len(), parts);
        let full = resolve_in("real-all-full", &root).unwrap();
        let train = resolve_in("real-train", &root).map(|v| v.len()).unwrap_or(0);
        let val = resolve_in("real-val", &root).map(|v| v.len()).unwrap_or(0);
        assert_eq!(full.len(), all.len() + train + val);
    }

    fn entry(source: Source, path: &str, record: usize) -> RealEntry {
        RealEntry { source, path: PathBuf::from(path), record }
    }

    #[test]
    fn recordings_group_the_windows_of_one_recording() {
        let cr = |f: &str| entry(Source::CommonRoad, &format!("/d/commonroad-ngsim/{f}"), 0).recording();
        assert_eq!(cr("USA_US101-21_1_T-1.xml.gz"), "ngsim/USA_US101-21");
        assert_eq!(cr("USA_US101-21_2_T-1.xml.gz"), cr("USA_US101-21_1_T-1.xml.gz"));
        assert_ne!(cr("USA_US101-2_1_T-1.xml.gz"), cr("USA_US101-21_1_T-1.xml.gz"));
        assert_eq!(cr("USA_Lanker-2_23_T-1.xml"), "ngsim/USA_Lanker-2");
        let gd = |f: &str| entry(Source::GpuDrive, &format!("/d/womd-gpudrive/{f}"), 0).recording();
        assert_eq!(gd("womd_tfrecord-00083-of-01000_389.json.gz"), "womd/tfrecord-00083-of-01000");
        assert_eq!(gd("womd_tfrecord-00083-of-01000_451.json.gz"), gd("womd_tfrecord-00083-of-01000_389.json.gz"));
        assert_eq!(gd("womd_1c365f15b70ebdbf.json.gz"), "womd-gpudrive/womd_1c365f15b70ebdbf");
        let tf = entry(Source::Waymo, "/d/womd/motion_data_one_scenario.tfrecord", 3).recording();
        assert_eq!(tf, "womd-tfrecord/motion_data_one_scenario#3");
        // The same recording always gets the same role, and all three roles occur.
        let roles: std::collections::HashSet<RealRole> =
            (0..200).map(|i| RealRole::of_recording(&format!("ngsim/USA_US101-{i}"))).collect();
        assert_eq!(roles.len(), 3);
        assert_eq!(RealRole::of_recording("ngsim/USA_US101-21"), RealRole::of_recording("ngsim/USA_US101-21"));
    }

    #[test]
    fn split_names_parse() {
        for bad in ["real-mars-full", "real-", "ngsim", "real-train-full"] {
            assert!(matches!(resolve_in(bad, Path::new("/")), Err(RealSplitError::Unknown(_))), "{bad}");
        }
    }
}
