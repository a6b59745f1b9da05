//! Scenario splits: named lists of `(type, seed)` pairs, stored as small TOML (or JSON) files
//! under `sim/splits/` and loaded by name or path.
//!
//! - `random20`: 20 seeds per type drawn from [`RANDOM20_BASE_SEED`].
//! - `hard20_candidates`: 100 seeds per type drawn from [`HARD20_CANDIDATES_BASE_SEED`]; the
//!   `hard20` split keeps the 20 lowest-scoring candidates per type under PDM-Closed
//!   ([`select_hardest`]), following the paper's recipe (100 random scenarios per type, the 20
//!   on which PDM scores lowest).

use super::mix64;
use crate::command::ScenarioCommand;
use crate::scenario::ScenarioType;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Base seed of the `random20` split ([`random20`]).
pub const RANDOM20_BASE_SEED: u64 = 0x0A5D_2020;
/// Base seed of the `hard20_candidates` split ([`hard20_candidates`]).
pub const HARD20_CANDIDATES_BASE_SEED: u64 = 0x0A5D_0100;
/// Base seed of the `longtail_candidates` split ([`longtail_candidates`]).
pub const LONGTAIL_CANDIDATES_BASE_SEED: u64 = 0x0A5D_7A11;
/// Base seed of the `longtail` split ([`longtail`]).
pub const LONGTAIL_BASE_SEED: u64 = 0x0A5D_7A20;
/// Base seed of the `hard20_v2_candidates` split ([`hard20_v2_candidates`]), before the
/// harder-variant bit is set on each seed.
pub const HARD20_V2_CANDIDATES_BASE_SEED: u64 = 0x0A5D_0200;
/// Directory holding the stored split files.
pub const SPLITS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/splits");

/// One scenario of a split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitEntry {
    /// Scenario type (key `type` in the file).
    #[serde(rename = "type")]
    pub scenario_type: ScenarioType,
    /// User seed passed to [`super::generate`]; with [`super::HARD_VARIANT_SEED_BIT`] set it
    /// draws the type's harder variant.
    pub seed: u64,
    /// Operator commands: the entry is the instructed version of `(type, seed)`
    /// ([`super::instructed::instruct`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub commands: Vec<ScenarioCommand>,
    /// Changes to the base world that the instructed version makes first
    /// ([`super::instructed::WorldEdit`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub edits: Vec<super::instructed::WorldEdit>,
}

/// A named list of scenarios to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    /// Name of the split, as reports show it.
    pub name: String,
    /// How the split was made (free text; empty when the file has none).
    #[serde(default)]
    pub description: String,
    /// Base seed the entries were drawn from, when they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_seed: Option<u64>,
    /// How the reactive agents behave on this split unless a run says otherwise; `None` is
    /// nuPlan's ([`crate::agents::AgentBehaviour::Nuplan`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agents: Option<crate::agents::AgentBehaviour>,
    /// The scenarios (`[[scenarios]]` tables of the TOML file).
    pub scenarios: Vec<SplitEntry>,
}

/// Why a split could not be loaded, written or selected.
#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The split file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid split in TOML.
    #[error("{path}: not a split TOML file: {source}")]
    TomlRead {
        /// The split file.
        path: PathBuf,
        /// The TOML error.
        source: toml::de::Error,
    },
    /// The split cannot be serialised as TOML.
    #[error("split {name}: cannot be written as TOML: {source}")]
    TomlWrite {
        /// Name of the split.
        name: String,
        /// The serialiser's error.
        source: toml::ser::Error,
    },
    /// The file is not a valid split in JSON, or the split cannot be serialised as JSON.
    #[error("{path}: not a split JSON file: {source}")]
    Json {
        /// The split file.
        path: PathBuf,
        /// The JSON error.
        source: serde_json::Error,
    },
    /// The path ends in neither `.toml` nor `.json`.
    #[error("{path}: unknown extension (expected .toml or .json)")]
    Extension {
        /// The split file.
        path: PathBuf,
    },
    /// No file, stored split or built-in split has this name or path.
    #[error("no split named {0:?} (looked for a file, in {SPLITS_DIR}, and among the built-in splits)")]
    NotFound(String),
    /// [`select_hardest`] got a different number of scores than of candidates.
    #[error("{scores} scores for {candidates} candidates")]
    ScoreCount {
        /// Scores given.
        scores: usize,
        /// Candidate scenarios in the split.
        candidates: usize,
    },
    /// A candidate's score is NaN or infinite.
    #[error("score of {ty} seed {seed} is not a number")]
    NonFiniteScore {
        /// Type of the candidate.
        ty: ScenarioType,
        /// Seed of the candidate.
        seed: u64,
    },
}

/// Seeds are kept below 2³² so that every TOML reader (64-bit signed integers) round-trips them.
pub(crate) fn derived_seed(base: u64, ty: ScenarioType, index: usize) -> u64 {
    mix64(base ^ mix64(((ty.id() as u64) << 20) | index as u64)) & 0xFFFF_FFFF
}

/// `per_type` seeds for every nuPlan type, drawn from `base`.
pub fn seeded_split(name: &str, description: &str, base: u64, per_type: usize) -> Split {
    seeded_split_of(&ScenarioType::ALL, name, description, base, per_type)
}

/// `per_type` seeds for each of `types`, drawn from `base`.
pub fn seeded_split_of(types: &[ScenarioType], name: &str, description: &str, base: u64, per_type: usize) -> Split {
    let scenarios = types
        .iter()
        .copied()
        .flat_map(|ty| {
            (0..per_type).map(move |i| SplitEntry {
                scenario_type: ty,
                seed: derived_seed(base, ty, i),
                commands: vec![],
                edits: vec![],
            })
        })
        .collect();
    Split { name: name.into(), description: description.into(), base_seed: Some(base), agents: None, scenarios }
}

/// The `random20` split: 20 seeds per nuPlan type drawn from [`RANDOM20_BASE_SEED`].
pub fn random20() -> Split {
    seeded_split("random20", "20 random seeds per scenario type", RANDOM20_BASE_SEED, 20)
}

/// The `hard20_candidates` split: 100 seeds per nuPlan type drawn from
/// [`HARD20_CANDIDATES_BASE_SEED`]; `hard20` keeps the 20 lowest-scoring per type under
/// PDM-Closed ([`select_hardest`]).
pub fn hard20_candidates() -> Split {
    seeded_split(
        "hard20_candidates",
        "100 random seeds per scenario type; hard20 keeps the 20 lowest-scoring under PDM-Closed",
        HARD20_CANDIDATES_BASE_SEED,
        100,
    )
}

/// 100 seeds per nuPlan type, each with [`crate::scenarios::HARD_VARIANT_SEED_BIT`] set, so the
/// harder variant of the type is drawn where one exists; evaluated with traffic-like agents.
/// `hard20_v2` keeps the 20 lowest-scoring under PDM-Closed, by the rule of `hard20`.
pub fn hard20_v2_candidates() -> Split {
    let mut split = seeded_split(
        "hard20_v2_candidates",
        "100 seeds per scenario type, harder variants, traffic-like agents; hard20_v2 keeps the 20 lowest-scoring under PDM-Closed",
        HARD20_V2_CANDIDATES_BASE_SEED,
        100,
    );
    for e in &mut split.scenarios {
        e.seed |= crate::scenarios::HARD_VARIANT_SEED_BIT;
    }
    split.agents = Some(crate::agents::AgentBehaviour::Traffic);
    split
}

/// 20 random seeds per long-tail family, evaluated with traffic-like agents: the long-tail
/// benchmark, its difficulty coming from the situations (as interPlan's scenarios are
/// designed, not picked as a planner's worst).
pub fn longtail() -> Split {
    let mut split = seeded_split_of(
        &ScenarioType::LONG_TAIL,
        "longtail",
        "20 random seeds per long-tail family, traffic-like agents",
        LONGTAIL_BASE_SEED,
        20,
    );
    split.agents = Some(crate::agents::AgentBehaviour::Traffic);
    split
}

/// 100 seeds per long-tail family, to be evaluated with traffic-like agents; the
/// `longtail_hard20` split keeps the 20 lowest-scoring under PDM-Closed, as `hard20` does.
pub fn longtail_candidates() -> Split {
    let mut split = seeded_split_of(
        &ScenarioType::LONG_TAIL,
        "longtail_candidates",
        "100 random seeds per long-tail family; longtail_hard20 keeps the 20 lowest-scoring under PDM-Closed",
        LONGTAIL_CANDIDATES_BASE_SEED,
        100,
    );
    split.agents = Some(crate::agents::AgentBehaviour::Traffic);
    split
}

/// Keeps, per type, the `per_type` candidates with the lowest score (`scores[i]` belongs to
/// `candidates.scenarios[i]`); ties are broken by seed. Output keeps the type order of
/// [`ScenarioType::every`], lowest score first within a type; the agent behaviour of the
/// candidates carries over.
pub fn select_hardest(candidates: &Split, scores: &[f64], per_type: usize) -> Result<Split, SplitError> {
    if scores.len() != candidates.scenarios.len() {
        return Err(SplitError::ScoreCount { scores: scores.len(), candidates: candidates.scenarios.len() });
    }
    for (e, s) in candidates.scenarios.iter().zip(scores) {
        if !s.is_finite() {
            return Err(SplitError::NonFiniteScore { ty: e.scenario_type, seed: e.seed });
        }
    }
    let mut scenarios = vec![];
    for ty in ScenarioType::every() {
        let mut of_type: Vec<(f64, SplitEntry)> = candidates
            .scenarios
            .iter()
            .zip(scores)
            .filter(|(e, _)| e.scenario_type == ty)
            .map(|(e, s)| (*s, e.clone()))
            .collect();
        of_type.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.seed.cmp(&b.1.seed)));
        scenarios.extend(of_type.into_iter().take(per_type).map(|x| x.1));
    }
    Ok(Split {
        name: "hard20".into(),
        description: format!("the {per_type} lowest-scoring of {} per type under PDM-Closed", candidates.name),
        base_seed: candidates.base_seed,
        agents: candidates.agents,
        scenarios,
    })
}

/// Writes a split as `.toml` or `.json` by extension.
pub fn write_split(path: &Path, split: &Split) -> Result<(), SplitError> {
    let p = || path.to_path_buf();
    let text = match path.extension().and_then(|e| e.to_str()) {
        Some("toml") => {
            toml::to_string(split).map_err(|source| SplitError::TomlWrite { name: split.name.clone(), source })?
        }
        Some("json") => {
            serde_json::to_string_pretty(split).map_err(|source| SplitError::Json { path: p(), source })? + "\n"
        }
        _ => return Err(SplitError::Extension { path: p() }),
    };
    std::fs::write(path, text).map_err(|source| SplitError::Io { path: p(), source })
}

fn read_split(path: &Path) -> Result<Split, SplitError> {
    let p = || path.to_path_buf();
    let text = std::fs::read_to_string(path).map_err(|source| SplitError::Io { path: p(), source })?;
    match path.extension().and_then(|e| e.to_str()) {
        Some("toml") => toml::from_str(&text).map_err(|source| SplitError::TomlRead { path: p(), source }),
        Some("json") => serde_json::from_str(&text).map_err(|source| SplitError::Json { path: p(), source }),
        _ => Err(SplitError::Extension { path: p() }),
    }
}

/// Loads a split from a file path, else `sim/splits/<name>.toml` / `.json`, else a built-in
/// definition (`random20`, `hard20_candidates`, `hard20_v2_candidates`, `longtail`,
/// `longtail_candidates`).
pub fn load_split(name_or_path: &str) -> Result<Split, SplitError> {
    let direct = Path::new(name_or_path);
    if direct.is_file() {
        return read_split(direct);
    }
    for ext in ["toml", "json"] {
        let p = Path::new(SPLITS_DIR).join(format!("{name_or_path}.{ext}"));
        if p.is_file() {
            return read_split(&p);
        }
    }
    match name_or_path {
        "random20" => Ok(random20()),
        "hard20_candidates" => Ok(hard20_candidates()),
        "hard20_v2_candidates" => Ok(hard20_v2_candidates()),
        "longtail_candidates" => Ok(longtail_candidates()),
        "longtail" => Ok(longtail()),
        _ => Err(SplitError::NotFound(name_or_path.into())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_splits_have_the_right_shape_and_distinct_seeds() {
        let r = random20();
        assert_eq!(r.scenarios.len(), 14 * 20);
        let c = hard20_candidates();
        assert_eq!(c.scenarios.len(), 14 * 100);
        for ty in ScenarioType::ALL {
            let mut seeds: Vec<u64> = c.scenarios.iter().filter(|e| e.scenario_type == ty).map(|e| e.seed).collect();
            seeds.sort_unstable();
            seeds.dedup();
            assert_eq!(seeds.len(), 100, "{ty}");
        }
        assert_ne!(r.scenarios[0].seed, c.scenarios[0].seed);
    }

    #[test]
    fn select_hardest_keeps_lowest_with_seed_tie_break() {
        let cand = Split {
            name: "c".into(),
            description: String::new(),
            base_seed: None,
            agents: None,
            scenarios: vec![
                SplitEntry { scenario_type: ScenarioType::ChangingLane, seed: 5, commands: vec![], edits: vec![] },
                SplitEntry { scenario_type: ScenarioType::ChangingLane, seed: 3, commands: vec![], edits: vec![] },
                SplitEntry { scenario_type: ScenarioType::StartingLeftTurn, seed: 9, commands: vec![], edits: vec![] },
                SplitEntry { scenario_type: ScenarioType::ChangingLane, seed: 1, commands: vec![], edits: vec![] },
                SplitEntry { scenario_type: ScenarioType::StartingLeftTurn, seed: 2, commands: vec![], edits: vec![] },
            ],
        };
        let hard = select_hardest(&cand, &[0.5, 0.5, 0.9, 0.7, 0.1], 2).unwrap();
        let got: Vec<(ScenarioType, u64)> = hard.scenarios.iter().map(|e| (e.scenario_type, e.seed)).collect();
        assert_eq!(
            got,
            vec![
                (ScenarioType::StartingLeftTurn, 2),
                (ScenarioType::StartingLeftTurn, 9),
                (ScenarioType::ChangingLane, 3),
                (ScenarioType::ChangingLane, 5),
            ]
        );
        assert!(matches!(select_hardest(&cand, &[0.1], 2), Err(SplitError::ScoreCount { .. })));
        assert!(matches!(
            select_hardest(&cand, &[0.1, f64::NAN, 0.0, 0.0, 0.0], 2),
            Err(SplitError::NonFiniteScore { .. })
        ));
    }

    #[test]
    fn a_split_naming_an_unknown_type_is_rejected_with_its_name() {
        let dir = std::env::temp_dir().join(format!("asyncdriver-splits-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        std::fs::write(&p, "name = \"bad\"\n[[scenarios]]\ntype = \"lane_closure_at_night\"\nseed = 1\n").unwrap();
        let err = load_split(p.to_str().unwrap()).unwrap_err().to_string();
        assert!(err.contains("lane_closure_at_night"), "{err}");
        std::fs::write(&p, "name = \"ok\"\nagents = \"traffic\"\n[[scenarios]]\ntype = \"lane_closure\"\nseed = 1\n")
            .unwrap();
        let ok = load_split(p.to_str().unwrap()).unwrap();
        assert_eq!(ok.agents, Some(crate::agents::AgentBehaviour::Traffic));
        assert_eq!(ok.scenarios[0].scenario_type, ScenarioType::LaneClosure);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn longtail_candidates_cover_each_family_with_traffic_agents() {
        let c = longtail_candidates();
        assert_eq!(c.scenarios.len(), ScenarioType::LONG_TAIL.len() * 100);
        assert!(c.scenarios.iter().all(|e| e.scenario_type.is_long_tail()));
        assert_eq!(c.agents, Some(crate::agents::AgentBehaviour::Traffic));
        let l = longtail();
        assert_eq!(l.scenarios.len(), ScenarioType::LONG_TAIL.len() * 20);
        assert_eq!(l.agents, Some(crate::agents::AgentBehaviour::Traffic));
        // The benchmark's seeds are not among the candidates the hard selection is made from.
        assert!(l.scenarios.iter().all(|e| !c.scenarios.contains(e)));
    }

    #[test]
    fn splits_round_trip_through_toml_and_json() {
        let dir = std::env::temp_dir().join(format!("asyncdriver-splits-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let r = random20();
        for ext in ["toml", "json"] {
            let p = dir.join(format!("r.{ext}"));
            write_split(&p, &r).unwrap();
            assert_eq!(load_split(p.to_str().unwrap()).unwrap(), r);
        }
        assert!(matches!(write_split(&dir.join("r.txt"), &r), Err(SplitError::Extension { .. })));
        assert!(matches!(load_split("no_such_split"), Err(SplitError::NotFound(_))));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn stored_split_files_match_their_definitions() {
        for split in [random20(), hard20_candidates(), longtail(), longtail_candidates()] {
            let path = Path::new(SPLITS_DIR).join(format!("{}.toml", split.name));
            if std::env::var_os("ASYNCDRIVER_BLESS").is_some() {
                write_split(&path, &split).unwrap();
            }
            let stored = read_split(&path).unwrap_or_else(|e| panic!("{e} (run with ASYNCDRIVER_BLESS=1 to write it)"));
            assert_eq!(stored, split, "{} is stale", path.display());
        }
    }
}
