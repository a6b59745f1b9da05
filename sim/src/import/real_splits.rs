//! Named splits of real recorded scenarios, resolved under the data root ([`super::data_root`]:
//! `$ASYNCDRIVER_DATA`, default `../shared/data`).
//!
//! | split | files (relative to the data root) |
//! |---|---|
//! | `real-ngsim` | `commonroad/*.xml`, `commonroad-ngsim/*.xml.gz` (CommonRoad scenes of NGSIM traffic) |
//! | `real-womd` | `womd/*.tfrecord*` (one entry per record), `womd-gpudrive/*.json.gz`, `scenarionet/womd_*.pkl*` |
//! | `real-nuscenes` | `scenarionet/nuscenes_*.pkl*` |
//! | `real-av2` | the scenario and log directories under `av2/` |
//! | `real-all` | all of the above |
//!
//! A folder that is missing contributes nothing; a split that resolves to no file at all is
//! an error naming the root, so a mistyped `ASYNCDRIVER_DATA` does not pass as an empty result.

use super::{ImportError, Source, data_root, has_extension, import, tfrecord};
use crate::scenario::Scenario;
use std::path::{Path, PathBuf};

/// The split names this module resolves.
pub const REAL_SPLITS: [&str; 5] = ["real-ngsim", "real-womd", "real-nuscenes", "real-av2", "real-all"];

/// One scenario of a real split: a file (or AV2 directory) of a source, and the record within
/// it (TFRecord files hold several).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RealEntry {
    pub source: Source,
    pub path: PathBuf,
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
}

/// Failure to resolve a real split.
#[derive(Debug, thiserror::Error)]
pub enum RealSplitError {
    #[error("{0:?} is not a real split (known: {known})", known = REAL_SPLITS.join(", "))]
    Unknown(String),
    #[error("split {name}: no recorded scenario found under {root} (set ASYNCDRIVER_DATA to the data folder)")]
    Empty { name: String, root: PathBuf },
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

/// The entries of a real split under `root`.
pub fn resolve_in(name: &str, root: &Path) -> Result<Vec<RealEntry>, RealSplitError> {
    let list = match name {
        "real-ngsim" => ngsim(root)?,
        "real-womd" => womd(root)?,
        "real-nuscenes" => nuscenes(root)?,
        "real-av2" => av2(root)?,
        "real-all" => {
            let mut all = ngsim(root)?;
            all.extend(womd(root)?);
            all.extend(nuscenes(root)?);
            all.extend(av2(root)?);
            all
        }
        other => return Err(RealSplitError::Unknown(other.into())),
    };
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
        let parts: usize = REAL_SPLITS[..4].iter().map(|s| resolve_in(s, &root).map(|v| v.len()).unwrap_or(0)).sum();
        assert_eq!(all.len(), parts);
    }
}
