//! The cluster fan-outs in `deploy/cluster/` cover their split exactly once: the Slurm array's
//! task ids and the Indexed Job's completion indices are the shards `0..n` of the `--shard i/n`
//! they pass, and with `eval`'s own shard rule every scenario of the split lands in exactly
//! one of them.

use asyncdriver_sim::eval::{self, in_shard};
use std::path::Path;

const CLUSTER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/cluster");

/// The fan-out one file describes.
#[derive(Debug)]
struct FanOut {
    split: String,
    /// The shard index each task passes.
    tasks: Vec<usize>,
    /// The `n` of `--shard i/n`.
    shards: usize,
}

fn read(name: &str) -> String {
    std::fs::read_to_string(Path::new(CLUSTER).join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The value after `key` on the first line that has it, up to whitespace or a quote.
fn value_after<'t>(text: &'t str, key: &str) -> Option<&'t str> {
    let at = text.find(key)? + key.len();
    let rest = &text[at..];
    let end = rest.find(|c: char| c.is_whitespace() || c == '"').unwrap_or(rest.len());
    Some(&rest[..end])
}

fn slurm() -> FanOut {
    let text = read("slurm-eval.sbatch");
    let range = value_after(&text, "#SBATCH --array=").expect("an --array line");
    let (lo, hi) = range.split_once('-').expect("--array=A-B");
    let tasks: Vec<usize> = (lo.parse().unwrap()..=hi.parse().unwrap()).collect();
    let shards = value_after(&text, "\nSHARDS=").expect("SHARDS=").parse().unwrap();
    assert!(text.contains(r#"--shard "${task}/${SHARDS}""#), "each task passes its id as the shard");
    assert!(text.contains(r#"task="${SLURM_ARRAY_TASK_ID:"#), "the task id is the array index");
    let split = value_after(&text, "${SPLIT:-").expect("a default split").trim_end_matches('}').to_string();
    FanOut { split, tasks, shards }
}

fn kubernetes() -> FanOut {
    let text = read("eval-indexed-job.yaml");
    assert!(text.contains("completionMode: Indexed"), "an Indexed Job");
    let completions: usize = value_after(&text, "completions: ").expect("completions").parse().unwrap();
    let shard = value_after(&text, r#"--shard ""#).expect("a --shard argument");
    let (index, n) = shard.split_once('/').expect("--shard i/n");
    assert_eq!(index, "${JOB_COMPLETION_INDEX}", "each pod passes its completion index as the shard");
    let split = value_after(&text, "--split ").expect("a --split argument").to_string();
    FanOut { split, tasks: (0..completions).collect(), shards: n.parse().unwrap() }
}

fn assert_covers_once(f: &FanOut) {
    for &t in &f.tasks {
        eval::parse_shard(&format!("{t}/{}", f.shards)).unwrap_or_else(|e| panic!("{f:?}: {e}"));
    }
    let set = eval::resolve_set(&f.split).unwrap();
    let len = eval::set_len(&set).unwrap();
    assert!(len > 0, "{f:?}: empty split");
    for k in 0..len {
        let owners = f.tasks.iter().filter(|&&t| in_shard(k, (t, f.shards))).count();
        assert_eq!(owners, 1, "{f:?}: scenario {k} of {len} is evaluated {owners} times");
    }
}

#[test]
fn the_slurm_array_covers_its_split_once() {
    let f = slurm();
    assert_eq!(f.tasks.len(), f.shards, "{f:?}");
    assert_covers_once(&f);
}

#[test]
fn the_kubernetes_indexed_job_covers_its_split_once() {
    let f = kubernetes();
    assert_eq!(f.tasks.len(), f.shards, "{f:?}");
    assert_covers_once(&f);
}

#[test]
fn a_fan_out_that_misses_a_shard_is_caught() {
    let f = FanOut { tasks: (0..7).collect(), ..slurm() };
    let caught = std::panic::catch_unwind(|| assert_covers_once(&f));
    assert!(caught.is_err(), "seven tasks of eight shards must leave scenarios out");
}
