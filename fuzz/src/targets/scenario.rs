//! Scenario files (`Scenario::read`): the JSON and bincode forms the simulator writes and the
//! splits and the stack read back.

use super::seed_scenario;
use crate::run::{Scratch, SeedSource, Target, Verdict};
use asyncdriver_sim::scenario::Scenario;

/// `Scenario::read` of `.json` (first byte even) and `.bin` (odd) files.
pub const SCENARIO_FILES: Target = Target {
    name: "scenario",
    about: "scenario files as JSON (first byte even) or bincode (odd), read and validated",
    seeds,
    run,
};

fn seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let sc = seed_scenario()?;
    let dir = Scratch::new("scenario-seed").map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for (tag, ext) in [(0u8, "json"), (1, "bin")] {
        let path = dir.dir().join(format!("seed.{ext}"));
        sc.write(&path).map_err(|e| e.to_string())?;
        let mut seed = vec![tag];
        seed.extend(std::fs::read(&path).map_err(|e| e.to_string())?);
        out.push(seed);
    }
    Ok(out)
}

fn run(scratch: &Scratch, data: &[u8]) -> Verdict {
    let Some((&tag, body)) = data.split_first() else {
        return Verdict::Rejected("empty".into());
    };
    let name = if tag % 2 == 0 { "scenario.json" } else { "scenario.bin" };
    match scratch.write(name, body) {
        Ok(path) => Verdict::of(Scenario::read(&path)),
        Err(e) => Verdict::Rejected(format!("scratch: {e}")),
    }
}
