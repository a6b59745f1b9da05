//! Savitzky–Golay smoothing and differentiation with scipy's `savgol_filter(mode="interp")`
//! semantics, as nuPlan's and PDM's comfort metrics use it.
//!
//! For a fixed signal length the filter is linear, so it is precomputed as an `n × n` matrix:
//! interior rows are the convolution window (for an even window the fit is evaluated half a
//! sample after the row, as scipy's convolution does), the first and last `window / 2` rows
//! evaluate the polynomial fitted to the first / last `window` samples.

use nalgebra::{DMatrix, DVector};

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SavgolError {
    #[error("polynomial order {poly} must be below the window length {window}")]
    OrderTooHigh { poly: usize, window: usize },
    #[error("window length {window} exceeds the signal length {len}")]
    WindowTooLong { window: usize, len: usize },
    #[error("window length must be at least 1")]
    EmptyWindow,
}

/// A Savitzky–Golay filter for signals of one length.
#[derive(Debug, Clone, PartialEq)]
pub struct SavgolFilter {
    len: usize,
    /// Row-major `len × len`.
    matrix: Vec<f64>,
}

/// Coefficients that evaluate the `deriv`-th derivative, at window position `at`, of the
/// degree-`poly` least-squares fit over window positions `0..window`; scaled by `1/delta^deriv`.
fn fit_coefficients(window: usize, poly: usize, deriv: usize, delta: f64, at: f64) -> Vec<f64> {
    if deriv > poly {
        return vec![0.0; window];
    }
    let a = DMatrix::from_fn(window, poly + 1, |j, k| (j as f64 - at).powi(k as i32));
    let ata = a.transpose() * &a;
    let mut e = DVector::zeros(poly + 1);
    let factorial: f64 = (1..=deriv).map(|k| k as f64).product();
    e[deriv] = factorial / delta.powi(deriv as i32);
    // h = A (AᵀA)⁻¹ e: the normal matrix is small and positive definite for poly < window.
    let w = ata.lu().solve(&e).unwrap_or_else(|| DVector::zeros(poly + 1));
    (a * w).iter().copied().collect()
}

impl SavgolFilter {
    pub fn new(len: usize, window: usize, poly: usize, deriv: usize, delta: f64) -> Result<Self, SavgolError> {
        if window == 0 {
            return Err(SavgolError::EmptyWindow);
        }
        if poly >= window {
            return Err(SavgolError::OrderTooHigh { poly, window });
        }
        if window > len {
            return Err(SavgolError::WindowTooLong { window, len });
        }
        let half = window / 2;
        let pos = if window.is_multiple_of(2) { half as f64 - 0.5 } else { half as f64 };
        let mut matrix = vec![0.0; len * len];
        let interior = fit_coefficients(window, poly, deriv, delta, pos);
        let lead = pos.floor() as usize;
        for row in half..len - half {
            let start = row - lead;
            matrix[row * len + start..row * len + start + window].copy_from_slice(&interior);
        }
        for row in 0..half {
            let c = fit_coefficients(window, poly, deriv, delta, row as f64);
            matrix[row * len..row * len + window].copy_from_slice(&c);
        }
        let start = len - window;
        for row in len - half..len {
            let c = fit_coefficients(window, poly, deriv, delta, (row - start) as f64);
            matrix[row * len + start..row * len + start + window].copy_from_slice(&c);
        }
        Ok(Self { len, matrix })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Filters `x` (length `len`) into `out`.
    pub fn apply(&self, x: &[f64], out: &mut [f64]) {
        debug_assert!(x.len() == self.len && out.len() == self.len);
        for (row, o) in out.iter_mut().enumerate() {
            let r = &self.matrix[row * self.len..(row + 1) * self.len];
            *o = r.iter().zip(x).map(|(a, b)| a * b).sum();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preserves_polynomials_and_differentiates() {
        let n = 41;
        let dt = 0.1;
        let t: Vec<f64> = (0..n).map(|i| i as f64 * dt).collect();
        let x: Vec<f64> = t.iter().map(|t| 1.0 + 2.0 * t - 0.5 * t * t).collect();
        let mut y = vec![0.0; n];
        for window in [5, 8, 15, 41] {
            SavgolFilter::new(n, window, 2, 0, dt).unwrap().apply(&x, &mut y);
            for i in 0..n {
                // Even windows evaluate half a sample later on the interior rows.
                let shift =
                    if window.is_multiple_of(2) && i >= window / 2 && i < n - window / 2 { 0.5 * dt } else { 0.0 };
                let tt = t[i] + shift;
                assert!((y[i] - (1.0 + 2.0 * tt - 0.5 * tt * tt)).abs() < 1e-9, "w {window} i {i}");
            }
        }
        SavgolFilter::new(n, 15, 2, 1, dt).unwrap().apply(&x, &mut y);
        for i in 0..n {
            assert!((y[i] - (2.0 - t[i])).abs() < 1e-9);
        }
        SavgolFilter::new(n, 5, 3, 2, dt).unwrap().apply(&x, &mut y);
        assert!(y.iter().all(|v| (v + 1.0).abs() < 1e-7));
        assert!(matches!(SavgolFilter::new(4, 5, 2, 0, dt), Err(SavgolError::WindowTooLong { .. })));
    }

    #[test]
    fn matches_scipy_on_a_step() {
        // scipy.signal.savgol_filter([0]*5 + [1]*5, 5, 2) rounded to 6 decimals.
        let x = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let expected = [0.0, 0.0, 0.0, -0.085714, 0.257143, 0.742857, 1.085714, 1.0, 1.0, 1.0];
        let mut y = [0.0; 10];
        SavgolFilter::new(10, 5, 2, 0, 1.0).unwrap().apply(&x, &mut y);
        for (a, b) in y.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }
}
