//! What every bench table prints about the machine.

/// The CPU's model name (`/proc/cpuinfo`, "unknown" elsewhere) and the logical core count.
pub fn cpu_and_cores() -> (String, usize) {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    (cpu, std::thread::available_parallelism().map_or(0, |n| n.get()))
}
