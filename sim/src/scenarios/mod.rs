//! Procedural generator of the 14 nuPlan challenge scenario types, their classifiers, and
//! scenario splits.
//!
//! [`generate`] turns `(type, seed)` into a [`Scenario`] deterministically: a ChaCha8 stream
//! seeded from the seed (and, on retries, from derived sub-seeds) draws a road
//! ([`roads`]), background traffic and pedestrians ([`traffic`]), and the expert driven by a
//! human-like driver model ([`driver`]) in the situation that defines the type ([`types`]).
//! A candidate is returned only if it is a valid scenario, the expert is comfortable,
//! collision-free, on its route and under the speed limit, the background does not collide,
//! and the type's classifier ([`classify`]) accepts it.
//!
//! Log layout: [`T0_INDEX`] history steps (the 22-state history buffer holds log steps
//! 0..=21, step 21 being iteration 0), [`NUM_ITERATIONS`] iterations, and [`FUTURE_STEPS`]
//! more so that the expert's 8 s future exists at every iteration: [`LOG_LEN`] = 251 steps
//! at [`DT`] = 0.1 s.

pub mod classify;
pub mod driver;
pub mod instructed;
pub mod longtail;
pub mod longtail_config;
pub mod roads;
pub mod splits;
pub mod traffic;
pub mod types;

use crate::scenario::{Scenario, ScenarioType};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Log sample period (s).
pub const DT: f64 = 0.1;
/// Log step of iteration 0.
pub const T0_INDEX: usize = 21;
/// Simulation iterations of a nuPlan challenge scenario (15 s).
pub const NUM_ITERATIONS: usize = 150;
/// Log steps after the last iteration: the expert's 8 s future.
pub const FUTURE_STEPS: usize = 80;
/// Log steps of a generated scenario: [`T0_INDEX`] + [`NUM_ITERATIONS`] + [`FUTURE_STEPS`]
/// (251).
pub const LOG_LEN: usize = T0_INDEX + NUM_ITERATIONS + FUTURE_STEPS;
/// Iterations between iteration 0 and nuPlan's tagged instant (its −3 s extraction offset).
pub const TAG_OFFSET_ITERATIONS: usize = 30;
/// Candidates tried per `(type, seed)` before giving up.
pub const MAX_ATTEMPTS: u32 = 48;

/// A scenario could not be generated.
#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    /// The long-tail settings failed [`longtail_config::LongTailConfig::validate`].
    #[error("long-tail configuration: {0}")]
    Config(#[from] longtail_config::ConfigError),
    /// Every candidate was rejected.
    #[error("no {ty} scenario for seed {seed} passed its checks in {attempts} attempts; last failure: {last}")]
    Exhausted {
        /// Requested scenario type.
        ty: ScenarioType,
        /// Requested user seed.
        seed: u64,
        /// Candidates tried ([`MAX_ATTEMPTS`]).
        attempts: u32,
        /// Rejection reason of the last candidate.
        last: String,
    },
}

/// A generated scenario's seed with this bit set draws the harder variant of its nuPlan type,
/// where the type has one ([`types::Ctx::hard`]); the seed's other bits work as usual, so a
/// split entry names its variant by its seed alone and the scenario name tells it apart.
pub const HARD_VARIANT_SEED_BIT: u64 = 1 << 63;

/// FNV-1a of a string: a stable hash (unlike `std`'s) for names that pick roles and seeds.
pub fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xCBF2_9CE4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3))
}

/// SplitMix64 finaliser: decorrelates nearby seeds.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The random-stream seed of one attempt for `(type, seed)`.
pub fn attempt_seed(ty: ScenarioType, seed: u64, attempt: u32) -> u64 {
    mix64(seed ^ mix64(((ty.id() as u64) << 32) | attempt as u64))
}

/// The name of the generated scenario of `ty` with user seed `seed` (unique within a split).
pub fn scenario_name(ty: ScenarioType, seed: u64) -> String {
    format!("{}-{seed:016x}", ty.name())
}

/// Builds and checks one candidate: attempt `attempt` of `(ty, seed)` with the default
/// long-tail settings. `Err` carries the reason the candidate failed generation or a check.
pub fn generate_attempt(ty: ScenarioType, seed: u64, attempt: u32) -> Result<Scenario, String> {
    generate_attempt_with(ty, seed, attempt, &longtail_config::LongTailConfig::default())
}

/// [`generate_attempt`] with the long-tail generators' settings `cfg` (validated by the caller).
pub fn generate_attempt_with(
    ty: ScenarioType,
    seed: u64,
    attempt: u32,
    cfg: &longtail_config::LongTailConfig,
) -> Result<Scenario, String> {
    let _span = tracing::debug_span!("generate_attempt", %ty, seed, attempt).entered();
    let mut ctx = types::Ctx::new(ChaCha8Rng::seed_from_u64(attempt_seed(ty, seed, attempt)));
    ctx.long_tail = cfg.clone();
    ctx.hard = seed & HARD_VARIANT_SEED_BIT != 0 && !ty.is_long_tail();
    let hard_variant = types::hard_variant(ty).filter(|_| ctx.hard);
    let draft = types::build(ty, &mut ctx)?;
    let mut sc = types::assemble(ty, seed, draft)?;
    sc.notes.push(format!("generator attempt {attempt}"));
    sc.validate()?;
    classify::check_expert(&sc).map_err(|e| format!("expert: {e}"))?;
    classify::check_background(&sc).map_err(|e| format!("background: {e}"))?;
    classify::matches_type(&sc, ty)?;
    if hard_variant == Some(types::HardVariant::HiddenPedestrian) {
        // The event of the harder variant is the jaywalker family's situation.
        longtail::matches_family(&classify::View::new(&sc), ScenarioType::JaywalkerBehindParkedVehicle)
            .map_err(|e| format!("harder variant: {e}"))?;
    }
    Ok(sc)
}

/// Generates a scenario of type `ty` from `seed`: the first of up to [`MAX_ATTEMPTS`]
/// candidates (each from its own derived sub-seed) that passes every check. Deterministic.
pub fn generate(ty: ScenarioType, seed: u64) -> Result<Scenario, GenerateError> {
    generate_with(ty, seed, &longtail_config::LongTailConfig::default())
}

/// [`generate`] with the long-tail generators' settings `cfg`; an invalid `cfg` is an error
/// naming the parameter.
pub fn generate_with(
    ty: ScenarioType,
    seed: u64,
    cfg: &longtail_config::LongTailConfig,
) -> Result<Scenario, GenerateError> {
    cfg.validate()?;
    let _span = tracing::info_span!("generate", %ty, seed).entered();
    let mut last = String::new();
    for attempt in 0..MAX_ATTEMPTS {
        match generate_attempt_with(ty, seed, attempt, cfg) {
            Ok(sc) => return Ok(sc),
            Err(e) => {
                tracing::debug!(attempt, reason = %e, "candidate rejected");
                last = e;
            }
        }
    }
    Err(GenerateError::Exhausted { ty, seed, attempts: MAX_ATTEMPTS, last })
}

#[cfg(test)]
mod tests;
