//! Import throughput per recorded format, beside the cost of only reading (and inflating) the
//! same files, in one run: `cargo bench -p asyncdriver-sim --bench import`.
//!
//! Knobs: `ASYNCDRIVER_DATA` (data root), `IMPORT_BENCH_FILES` (files per format, default 12),
//! `IMPORT_BENCH_REPEATS` (passes over them, default 2; the best pass counts).

use asyncdriver_sim::import::real_splits::{self, RealEntry};
use asyncdriver_sim::import::{self, Source, data_root};
use std::time::Instant;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Bytes of a file or directory tree (compressed size on disk).
fn size_on_disk(path: &std::path::Path) -> u64 {
    if path.is_dir() {
        std::fs::read_dir(path).map(|rd| rd.filter_map(|e| e.ok()).map(|e| size_on_disk(&e.path())).sum()).unwrap_or(0)
    } else {
        std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
    }
}

/// Reads (and inflates) every file of an entry with the importers' reader: the floor under any
/// importer.
fn read_only(e: &RealEntry) -> usize {
    let mut total = 0;
    let mut stack = vec![e.path.clone()];
    while let Some(p) = stack.pop() {
        if p.is_dir() {
            if let Ok(rd) = std::fs::read_dir(&p) {
                stack.extend(rd.filter_map(|x| x.ok()).map(|x| x.path()));
            }
        } else {
            total += import::read_file(&p).map_or(0, |b| b.len());
        }
    }
    total
}

fn main() {
    let per_format = env_usize("IMPORT_BENCH_FILES", 12);
    let repeats = env_usize("IMPORT_BENCH_REPEATS", 2).max(1);
    let root = data_root();
    let Ok(all) = real_splits::resolve_in("real-all-full", &root) else {
        eprintln!("no recorded data under {} (set ASYNCDRIVER_DATA)", root.display());
        return;
    };
    println!("import throughput: {}", asyncdriver_hostinfo::Host::detect().describe());
    println!("data root {}, up to {per_format} files per format, best of {repeats} passes, one thread", root.display());
    println!(
        "{:<12} {:>5} {:>9} {:>10} {:>12} {:>12} {:>12} {:>10}",
        "format", "files", "disk MB", "read MB", "read ms/f", "import ms/f", "scen/s", "MB/s (disk)"
    );
    for source in [Source::CommonRoad, Source::Waymo, Source::GpuDrive, Source::ScenarioNet, Source::Argoverse2] {
        let entries: Vec<&RealEntry> = all.iter().filter(|e| e.source == source).take(per_format).collect();
        if entries.is_empty() {
            continue;
        }
        let disk: u64 = entries.iter().map(|e| size_on_disk(&e.path)).sum();
        let (mut best_read, mut best_import, mut inflated, mut failures) = (f64::MAX, f64::MAX, 0usize, 0usize);
        for _ in 0..repeats {
            let t = Instant::now();
            inflated = entries.iter().map(|e| read_only(e)).sum();
            best_read = best_read.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            failures = entries.iter().filter(|e| import::import(e.source, &e.path).is_err()).count();
            best_import = best_import.min(t.elapsed().as_secs_f64());
        }
        let n = entries.len() as f64;
        println!(
            "{:<12} {:>5} {:>9.1} {:>10.1} {:>12.1} {:>12.1} {:>12.2} {:>10.2}{}",
            format!("{source:?}"),
            entries.len(),
            disk as f64 / 1e6,
            inflated as f64 / 1e6,
            1e3 * best_read / n,
            1e3 * best_import / n,
            n / best_import,
            disk as f64 / 1e6 / best_import,
            if failures > 0 { format!("  ({failures} failed)") } else { String::new() }
        );
    }
}
