//! Key/value cache of all blocks.

use candle_core::Tensor;

use super::error::{LlmError, Result};

/// Keys and values of one block: each (b, kv_heads, len, head_dim), before the GQA repeat.
pub type LayerKv = Option<(Tensor, Tensor)>;

/// Per-block keys/values of the positions seen so far.
///
/// Cloning is cheap (tensors are reference counted) and safe: appending creates new tensors, so a
/// clone taken after a prefix is an independent snapshot that can be reused for many suffixes.
#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<LayerKv>,
    len: usize,
}

impl KvCache {
    /// An empty cache for a model with `num_layers` blocks.
    pub fn new(num_layers: usize) -> Self {
        Self { layers: vec![None; num_layers], len: 0 }
    }

    /// Number of cached positions.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True before the first forward.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of blocks this cache was made for.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Drops every cached position.
    pub fn clear(&mut self) {
        self.layers.iter_mut().for_each(|l| *l = None);
        self.len = 0;
    }

    /// Keeps the first `len` positions (no-op when `len >= self.len()`).
    pub fn truncate(&mut self, len: usize) -> Result<()> {
        if len >= self.len {
            return Ok(());
        }
        if len == 0 {
            self.clear();
            return Ok(());
        }
        for (k, v) in self.layers.iter_mut().flatten() {
            *k = k.narrow(2, 0, len)?;
            *v = v.narrow(2, 0, len)?;
        }
        self.len = len;
        Ok(())
    }

    /// Appends `t` new positions to block `layer` and returns the full keys/values.
    ///
    /// `k`, `v`: (b, kv_heads, t, head_dim) → (b, kv_heads, len + t, head_dim).
    pub(crate) fn append(&mut self, layer: usize, k: Tensor, v: Tensor) -> Result<(Tensor, Tensor)> {
        let found = self.layers.len();
        let slot = self.layers.get_mut(layer).ok_or(LlmError::CacheLayers { found, expected: layer + 1 })?;
        let (k, v) = match slot.take() {
            None => (k, v),
            Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
        };
        *slot = Some((k.clone(), v.clone()));
        Ok((k, v))
    }

    /// Records that a forward of `t` positions went through every block.
    pub(crate) fn advance(&mut self, t: usize) {
        self.len += t;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn append_truncate_and_clone_are_independent() {
        let dev = Device::Cpu;
        let mut cache = KvCache::new(1);
        let kv = |t| Tensor::ones((1, 2, t, 4), DType::F32, &dev).unwrap();
        cache.append(0, kv(3), kv(3)).unwrap();
        cache.advance(3);
        let snapshot = cache.clone();
        let (k, _) = cache.append(0, kv(2), kv(2)).unwrap();
        cache.advance(2);
        assert_eq!(k.dims(), &[1, 2, 5, 4]);
        assert_eq!(cache.len(), 5);
        assert_eq!(snapshot.len(), 3);
        cache.truncate(3).unwrap();
        assert_eq!(cache.len(), 3);
        let (k, _) = cache.append(0, kv(1), kv(1)).unwrap();
        assert_eq!(k.dims(), &[1, 2, 4, 4]);
        assert!(cache.append(1, kv(1), kv(1)).is_err());
    }
}
