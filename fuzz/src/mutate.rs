//! Structure-blind mutations of a seed input, in the manner of AFL's havoc stage: bit flips,
//! boundary values written over bytes and words, deletions, duplications, insertions,
//! truncations, splices with a second seed, and number tokens swapped into text.
//!
//! Every target's seeds are valid inputs, so most mutants sit one or a few edits away from
//! something the reader accepts: that is where checks are missing or off by one.

/// xorshift64*: small, fast, and reproducible from one `u64`.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from `seed` (0 is remapped: xorshift has no zero state).
    pub fn new(seed: u64) -> Self {
        Self(seed.max(1).wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in `0..n` (`n` > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// Bytes that sit on a boundary of some check: zero, one, sign bits, all ones, and the ASCII
/// characters that start numbers and strings.
const BYTES: [u8; 10] = [0, 1, 0x7f, 0x80, 0xff, 0xfe, b'0', b'-', b'.', b'"'];
/// 32-bit words: zero, one, all ones, the signed extremes, f32 NaN, +∞, 1e9 and -1.0.
const WORDS: [u32; 9] = [0, 1, u32::MAX, 0x7fff_ffff, 0x8000_0000, 0x7fc0_0000, 0x7f80_0000, 0x4e6e_6b28, 0xbf80_0000];
/// 64-bit words: zero, all ones, the signed maximum, f64 NaN and +∞, 2^40.
const QUADS: [u64; 6] = [0, u64::MAX, i64::MAX as u64, 0x7ff8_0000_0000_0000, 0x7ff0_0000_0000_0000, 1 << 40];
/// Text tokens for the JSON, XML and command-line readers.
const TOKENS: [&[u8]; 14] = [
    b"NaN",
    b"-1",
    b"0",
    b"1e309",
    b"-0.0",
    b"99999999999999999999",
    b"null",
    b"[]",
    b"{}",
    b"\"\"",
    b"inf",
    b"\xff\xfe",
    b"<",
    b"--",
];

/// Mutates seeds into inputs of at most `max_len` bytes.
#[derive(Debug, Clone)]
pub struct Mutator {
    rng: Rng,
    max_len: usize,
}

impl Mutator {
    /// A mutator seeded with `seed`, producing inputs of at most `max_len` bytes.
    pub fn new(seed: u64, max_len: usize) -> Self {
        Self { rng: Rng::new(seed), max_len: max_len.max(1) }
    }

    /// The mutator's generator (for picking seeds with the same stream).
    pub fn rng(&mut self) -> &mut Rng {
        &mut self.rng
    }

    /// Writes into `out` a copy of `seed` with 1 to 8 stacked mutations; `other` is the splice
    /// partner.
    pub fn mutate(&mut self, seed: &[u8], other: &[u8], out: &mut Vec<u8>) {
        out.clear();
        out.extend_from_slice(seed);
        let rounds = 1 << self.rng.below(4);
        for _ in 0..rounds {
            self.one(out, other);
        }
        out.truncate(self.max_len);
    }

    fn one(&mut self, d: &mut Vec<u8>, other: &[u8]) {
        let len = d.len();
        match self.rng.below(11) {
            0 if len > 0 => {
                let i = self.rng.below(len);
                d[i] ^= 1 << self.rng.below(8);
            }
            1 if len > 0 => {
                let i = self.rng.below(len);
                d[i] = BYTES[self.rng.below(BYTES.len())];
            }
            2 if len >= 4 => {
                let i = self.rng.below(len - 3);
                let w = WORDS[self.rng.below(WORDS.len())];
                let bytes = if self.rng.below(2) == 0 { w.to_le_bytes() } else { w.to_be_bytes() };
                d[i..i + 4].copy_from_slice(&bytes);
            }
            3 if len >= 8 => {
                let i = self.rng.below(len - 7);
                d[i..i + 8].copy_from_slice(&QUADS[self.rng.below(QUADS.len())].to_le_bytes());
            }
            4 if len > 0 => {
                // Small arithmetic on one byte: lengths and counts off by a few.
                let i = self.rng.below(len);
                let delta = 1 + self.rng.below(16) as u8;
                d[i] = if self.rng.below(2) == 0 { d[i].wrapping_add(delta) } else { d[i].wrapping_sub(delta) };
            }
            5 if len > 1 => {
                let start = self.rng.below(len);
                let n = 1 + self.rng.below((len - start).min(256));
                d.drain(start..start + n);
            }
            6 if len > 0 => {
                let start = self.rng.below(len);
                let n = 1 + self.rng.below((len - start).min(256));
                let chunk = d[start..start + n].to_vec();
                let at = self.rng.below(len + 1);
                d.splice(at..at, chunk);
            }
            7 => {
                let n = 1 + self.rng.below(16);
                let at = self.rng.below(len + 1);
                let bytes: Vec<u8> = (0..n).map(|_| self.rng.next_u64() as u8).collect();
                d.splice(at..at, bytes);
            }
            8 if len > 0 => d.truncate(self.rng.below(len)),
            9 if !other.is_empty() => {
                let cut = self.rng.below(len + 1);
                let from = self.rng.below(other.len());
                d.truncate(cut);
                d.extend_from_slice(&other[from..]);
            }
            10 => self.swap_number(d),
            _ => {
                if len > 0 {
                    let i = self.rng.below(len);
                    d[i] = self.rng.next_u64() as u8;
                }
            }
        }
    }

    /// Replaces a run of ASCII digits (or, without one, the bytes at a random place) with a
    /// text token.
    fn swap_number(&mut self, d: &mut Vec<u8>) {
        let token = TOKENS[self.rng.below(TOKENS.len())];
        if d.is_empty() {
            d.extend_from_slice(token);
            return;
        }
        let probe = self.rng.below(d.len());
        let found = (probe..d.len()).chain(0..probe).take(4096).find(|&i| d[i].is_ascii_digit());
        let (start, end) = match found {
            Some(i) => {
                let mut e = i;
                while e < d.len() && (d[e].is_ascii_digit() || d[e] == b'.') {
                    e += 1;
                }
                (i, e)
            }
            None => (probe, probe),
        };
        d.splice(start..end, token.iter().copied());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutants_differ_from_the_seed_are_bounded_and_reproduce() {
        let seed = b"{\"speed\": 12.5, \"lanes\": [1, 2, 3]}".to_vec();
        let mut a = Mutator::new(7, 64);
        let mut b = Mutator::new(7, 64);
        let (mut x, mut y) = (Vec::new(), Vec::new());
        let mut changed = 0;
        for _ in 0..1000 {
            a.mutate(&seed, b"other", &mut x);
            b.mutate(&seed, b"other", &mut y);
            assert_eq!(x, y, "the same seed gives the same stream");
            assert!(x.len() <= 64);
            changed += usize::from(x != seed);
        }
        assert!(changed > 900, "only {changed} of 1000 mutants differ from the seed");
    }

    #[test]
    fn an_empty_seed_still_grows() {
        let mut m = Mutator::new(1, 32);
        let mut out = Vec::new();
        let grown = (0..200).filter(|_| {
            m.mutate(&[], &[], &mut out);
            !out.is_empty()
        });
        assert!(grown.count() > 0);
    }
}
