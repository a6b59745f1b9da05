//! Child processes of the stack: spawned with their output in log files, stopped with
//! SIGTERM (the daemons' clean-shutdown path) and SIGKILL only after a grace period.

use anyhow::{Context, Result, bail};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How often a wait loop looks at its children.
const POLL: Duration = Duration::from_millis(50);

/// One running member of the stack. Dropping it kills the process, so that an error in the
/// runner never leaves daemons behind.
pub struct Member {
    pub name: &'static str,
    child: Option<Child>,
    pub log: PathBuf,
}

impl Member {
    /// Starts `program args…` with stdout and stderr appended to `log_dir/<name>.log`.
    pub fn spawn(name: &'static str, program: &Path, args: &[String], log_dir: &Path) -> Result<Member> {
        let log = log_dir.join(format!("{name}.log"));
        let out = File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let err = out.try_clone().with_context(|| format!("duplicating {}", log.display()))?;
        tracing::info!(member = name, program = %program.display(), ?args, "starting");
        let child = Command::new(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::from(out))
            .stderr(Stdio::from(err))
            .spawn()
            .with_context(|| format!("starting {name} ({})", program.display()))?;
        tracing::info!(member = name, pid = child.id(), log = %log.display(), "started");
        Ok(Member { name, child: Some(child), log })
    }

    /// `Some(status)` once the process has exited.
    pub fn try_status(&mut self) -> Result<Option<ExitStatus>> {
        match self.child.as_mut() {
            Some(c) => c.try_wait().with_context(|| format!("waiting for {}", self.name)),
            None => bail!("{} was already reaped", self.name),
        }
    }

    /// SIGTERM, then up to `grace` for a clean exit, then SIGKILL. Returns the exit status.
    pub fn stop(&mut self, grace: Duration) -> Result<ExitStatus> {
        let Some(mut child) = self.child.take() else { bail!("{} was already stopped", self.name) };
        if let Some(status) = child.try_wait()? {
            return Ok(status);
        }
        let pid = Pid::from_raw(i32::try_from(child.id()).context("pid out of range")?);
        if let Err(e) = kill(pid, Signal::SIGTERM) {
            tracing::warn!(member = self.name, error = %e, "SIGTERM failed");
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Some(status) = child.try_wait()? {
                return Ok(status);
            }
            std::thread::sleep(POLL);
        }
        tracing::warn!(member = self.name, grace_s = grace.as_secs_f64(), "no exit after SIGTERM; killing");
        child.kill().ok();
        Ok(child.wait()?)
    }

    /// Waits for the process to exit by itself, checking `others` for early deaths meanwhile.
    pub fn wait_with(&mut self, others: &mut [&mut Member], timeout: Duration) -> Result<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.try_status()? {
                self.child = None;
                return Ok(status);
            }
            for other in others.iter_mut() {
                if let Some(status) = other.try_status()? {
                    bail!("{} exited early with {status} (log: {})", other.name, other.log.display());
                }
            }
            if Instant::now() >= deadline {
                bail!(
                    "{} did not finish within {:.0} s (log: {})",
                    self.name,
                    timeout.as_secs_f64(),
                    self.log.display()
                );
            }
            std::thread::sleep(POLL);
        }
    }
}

impl Drop for Member {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            child.kill().ok();
            child.wait().ok();
        }
    }
}

/// The directory holding the stack's binaries: `--bin-dir`, or the runner's own directory
/// (cargo puts every binary of the workspace in the same `target/<profile>`).
pub fn binary(dir: &Path, name: &str) -> Result<PathBuf> {
    let path = dir.join(name);
    if !path.is_file() {
        bail!("{} not found; build the stack first (`cargo build --release --bins`) or pass --bin-dir", path.display());
    }
    Ok(path)
}
