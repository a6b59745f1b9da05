//! Savitzky–Golay smoothing and differentiation, reproducing `scipy.signal.savgol_filter` in its
//! default `mode='interp'` as nuPlan's state extractors call it.
//!
//! Semantics reproduced (they change the numbers, so they matter for conformance):
//! - The interior samples `[w/2, n − w/2)` are a convolution with the least-squares filter
//!   coefficients. For an **even** window the fitted polynomial is evaluated half a sample after
//!   the output index (scipy centres even windows at `w/2 − 0.5` and the convolution's origin
//!   shifts by one), so even-window interior outputs lag their index by half a sample.
//! - The first and last `w/2` samples are replaced by a polynomial fitted to the first/last `w`
//!   samples, evaluated (or differentiated) at the exact sample positions.
//! - The derivative is divided by `delta^deriv`.

use nalgebra::{DMatrix, DVector};

/// Why a filter could not be applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SavgolError {
    /// The fit needs more samples than the polynomial has coefficients.
    #[error("polynomial order {poly_order} must be less than the window length {window}")]
    PolyOrderTooHigh {
        /// Requested polynomial order.
        poly_order: usize,
        /// Window length (samples), after any clipping to the signal length.
        window: usize,
    },
    /// The signal is shorter than the window (scipy's `interp` mode needs `window ≤ len`).
    #[error("window length {window} exceeds the signal length {len}")]
    WindowTooLong {
        /// Window length (samples).
        window: usize,
        /// Signal length (samples).
        len: usize,
    },
    /// [`approximate_derivatives`] got repeated or decreasing sample times.
    #[error("sample times are not strictly increasing")]
    NonIncreasingTimes,
    /// The SVD least-squares solve for the coefficients or an edge fit failed.
    #[error("least-squares solve failed")]
    Solve,
}

/// Filter parameters, as scipy names them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SavgolParams {
    /// Window length (samples); must exceed `poly_order`. Even windows are allowed (see the
    /// module docs for how scipy centres them).
    pub window: usize,
    /// Order of the least-squares polynomial fitted in each window.
    pub poly_order: usize,
    /// Order of the derivative to compute; 0 smooths.
    pub deriv: usize,
    /// Sample spacing (s) the derivative is scaled by.
    pub delta: f64,
}

impl SavgolParams {
    /// Parameters for plain smoothing: `deriv` 0, `delta` 1.
    pub fn smoothing(window: usize, poly_order: usize) -> Self {
        Self { window, poly_order, deriv: 0, delta: 1.0 }
    }
}

fn factorial(k: usize) -> f64 {
    (1..=k).map(|i| i as f64).product()
}

/// Convolution coefficients (scipy `savgol_coeffs(..., use='conv')`): `coeffs[k]` multiplies the
/// sample `w/2 − k` positions after the output index.
pub fn savgol_coeffs(p: SavgolParams) -> Result<Vec<f64>, SavgolError> {
    let w = p.window;
    if p.poly_order >= w {
        return Err(SavgolError::PolyOrderTooHigh { poly_order: p.poly_order, window: w });
    }
    if p.deriv > p.poly_order {
        return Ok(vec![0.0; w]);
    }
    let half = (w / 2) as f64;
    let pos = if w.is_multiple_of(2) { half - 0.5 } else { half };
    // Positions relative to the evaluation point, in convolution (reversed) order.
    let xs: Vec<f64> = (0..w).map(|k| (w - 1 - k) as f64 - pos).collect();
    let rows = p.poly_order + 1;
    let a = DMatrix::from_fn(rows, w, |i, k| xs[k].powi(i as i32));
    let mut y = DVector::zeros(rows);
    y[p.deriv] = factorial(p.deriv) / p.delta.powi(p.deriv as i32);
    // The system is under-determined (rows ≤ w); scipy's lstsq returns the minimum-norm solution,
    // which is what the pseudo-inverse gives.
    let c = a.svd(true, true).solve(&y, 1e-12).map_err(|_| SavgolError::Solve)?;
    Ok(c.iter().copied().collect())
}

/// Least-squares polynomial fit of `values` at positions `0, 1, …` (numpy `polyfit`), returned in
/// ascending powers.
fn polyfit(values: &[f64], poly_order: usize) -> Result<Vec<f64>, SavgolError> {
    let v = DMatrix::from_fn(values.len(), poly_order + 1, |i, j| (i as f64).powi(j as i32));
    let b = DVector::from_column_slice(values);
    let beta = v.svd(true, true).solve(&b, 1e-12).map_err(|_| SavgolError::Solve)?;
    Ok(beta.iter().copied().collect())
}

/// Value of the `deriv`-th derivative of the ascending-power polynomial `beta` at `t`.
fn poly_derivative_at(beta: &[f64], deriv: usize, t: f64) -> f64 {
    beta.iter()
        .enumerate()
        .skip(deriv)
        .map(|(j, b)| b * factorial(j) / factorial(j - deriv) * t.powi((j - deriv) as i32))
        .sum()
}

/// `scipy.signal.savgol_filter(x, window, poly_order, deriv, delta, mode='interp')`.
pub fn savgol_filter(x: &[f64], p: SavgolParams) -> Result<Vec<f64>, SavgolError> {
    let n = x.len();
    let w = p.window;
    let coeffs = savgol_coeffs(p)?;
    if w > n {
        return Err(SavgolError::WindowTooLong { window: w, len: n });
    }
    let half = w / 2;
    let mut y = vec![0.0; n];
    for (i, out) in y.iter_mut().enumerate().take(n - half).skip(half) {
        // Interior: every index i + half − k lies inside the signal.
        *out = coeffs.iter().enumerate().map(|(k, c)| c * x[i + half - k]).sum();
    }
    let scale = p.delta.powi(p.deriv as i32);
    let mut fit_edge = |start: usize, from: usize, to: usize| -> Result<(), SavgolError> {
        let beta = polyfit(&x[start..start + w], p.poly_order)?;
        for (i, out) in y.iter_mut().enumerate().take(to).skip(from) {
            *out = poly_derivative_at(&beta, p.deriv, (i - start) as f64) / scale;
        }
        Ok(())
    };
    fit_edge(0, 0, half)?;
    fit_edge(n - w, n - half, n)?;
    Ok(y)
}

/// [`savgol_filter`] for signals of one length, precomputed: the filter is linear in the
/// signal, so it is an `n × n` matrix whose column `j` is the filter of the `j`-th unit signal.
/// PDM's scorer applies it to every proposal of every tick; building it once makes that a
/// matrix-vector product.
#[derive(Debug, Clone, PartialEq)]
pub struct SavgolFilter {
    len: usize,
    /// Row-major `len × len`.
    matrix: Vec<f64>,
}

impl SavgolFilter {
    /// The filter of [`savgol_filter`] with these parameters on signals of length `len`.
    pub fn new(len: usize, p: SavgolParams) -> Result<Self, SavgolError> {
        if p.window > len {
            return Err(SavgolError::WindowTooLong { window: p.window, len });
        }
        let mut matrix = vec![0.0; len * len];
        let mut unit = vec![0.0; len];
        for j in 0..len {
            unit[j] = 1.0;
            for (row, v) in savgol_filter(&unit, p)?.into_iter().enumerate() {
                matrix[row * len + j] = v;
            }
            unit[j] = 0.0;
        }
        Ok(Self { len, matrix })
    }

    /// Signal length `n` the filter applies to.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the filter is for empty signals.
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

/// nuPlan's `approximate_derivatives`: the window is clipped to the signal length, the spacing is
/// the mean time step, and times must increase strictly.
///
/// `values`, `times_s`: `[n]`.
pub fn approximate_derivatives(
    values: &[f64],
    times_s: &[f64],
    window: usize,
    poly_order: usize,
    deriv: usize,
) -> Result<Vec<f64>, SavgolError> {
    let window = window.min(times_s.len());
    if poly_order >= window {
        return Err(SavgolError::PolyOrderTooHigh { poly_order, window });
    }
    if times_s.windows(2).any(|t| t[1] - t[0] <= 0.0) {
        return Err(SavgolError::NonIncreasingTimes);
    }
    let delta = times_s.windows(2).map(|t| t[1] - t[0]).sum::<f64>() / (times_s.len() - 1) as f64;
    savgol_filter(values, SavgolParams { window, poly_order, deriv, delta })
}

/// The Savitzky–Golay first derivative with window 3 and order 2 as nuPlan computes it: the
/// central difference `(y[i+1] − y[i−1]) / 2δ` inside, and at both ends the plain difference of
/// the two end samples, NOT divided by δ (nuPlan's edge rule; kept for fidelity).
pub fn savgol_derivative_w3(y: &[f64], delta: f64) -> Vec<f64> {
    let n = y.len();
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => {
            let mut d = vec![0.0; n];
            for i in 1..n - 1 {
                d[i] = (y[i + 1] - y[i - 1]) / (2.0 * delta);
            }
            d[0] = y[1] - y[0];
            d[n - 1] = y[n - 1] - y[n - 2];
            d
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_precomputed_filter_equals_the_direct_one() {
        let x: Vec<f64> = (0..41).map(|i| (i as f64 * 0.37).sin() + 0.01 * (i * i) as f64).collect();
        for (window, poly, deriv) in [(5, 2, 0), (8, 2, 1), (15, 2, 0), (41, 2, 1), (5, 3, 2)] {
            let p = SavgolParams { window, poly_order: poly, deriv, delta: 0.1 };
            let direct = savgol_filter(&x, p).unwrap();
            let mut y = vec![0.0; x.len()];
            SavgolFilter::new(x.len(), p).unwrap().apply(&x, &mut y);
            for (a, b) in y.iter().zip(&direct) {
                assert!((a - b).abs() < 1e-9 * (1.0 + b.abs()), "w {window} d {deriv}: {a} vs {b}");
            }
        }
        assert!(matches!(SavgolFilter::new(4, SavgolParams::smoothing(5, 2)), Err(SavgolError::WindowTooLong { .. })));
        assert!(matches!(
            SavgolFilter::new(9, SavgolParams::smoothing(3, 3)),
            Err(SavgolError::PolyOrderTooHigh { .. })
        ));
    }

    #[test]
    fn the_precomputed_filter_matches_scipy_on_a_step() {
        // scipy.signal.savgol_filter([0]*5 + [1]*5, 5, 2) rounded to 6 decimals.
        let x = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let expected = [0.0, 0.0, 0.0, -0.085714, 0.257143, 0.742857, 1.085714, 1.0, 1.0, 1.0];
        let mut y = [0.0; 10];
        SavgolFilter::new(10, SavgolParams::smoothing(5, 2)).unwrap().apply(&x, &mut y);
        for (a, b) in y.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn odd_window_coefficients_match_the_classic_table() {
        // Savitzky–Golay 5-point quadratic smoothing: (−3, 12, 17, 12, −3)/35.
        let c = savgol_coeffs(SavgolParams::smoothing(5, 2)).unwrap();
        let expected = [-3.0, 12.0, 17.0, 12.0, -3.0].map(|v| v / 35.0);
        assert!(c.iter().zip(expected).all(|(a, b)| close(*a, b)), "{c:?}");
    }

    #[test]
    fn polynomials_up_to_the_order_are_reproduced_exactly() {
        // A quadratic is fitted exactly, so smoothing returns it and the derivative is exact,
        // at interior and edge samples alike, for odd and even windows.
        let t: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        let x: Vec<f64> = t.iter().map(|t| 1.0 + 2.0 * t - 3.0 * t * t).collect();
        for w in [5, 8, 15] {
            let y = savgol_filter(&x, SavgolParams::smoothing(w, 2)).unwrap();
            let d = approximate_derivatives(&x, &t, w, 2, 1).unwrap();
            let half = w / 2;
            for i in 0..x.len() {
                // Even windows evaluate interior samples half a step late (scipy's behaviour).
                let interior = i >= half && i < x.len() - half;
                let te = if w.is_multiple_of(2) && interior { t[i] + 0.05 } else { t[i] };
                assert!(close(y[i], 1.0 + 2.0 * te - 3.0 * te * te), "w={w} i={i}");
                assert!(close(d[i], 2.0 - 6.0 * te), "w={w} i={i}");
            }
        }
    }

    #[test]
    fn invalid_parameters_are_errors() {
        assert!(matches!(
            savgol_filter(&[1.0, 2.0], SavgolParams::smoothing(3, 2)),
            Err(SavgolError::WindowTooLong { .. })
        ));
        assert!(matches!(
            approximate_derivatives(&[1.0, 2.0], &[0.0, 1.0], 5, 2, 1),
            Err(SavgolError::PolyOrderTooHigh { .. })
        ));
        assert!(matches!(
            approximate_derivatives(&[1.0, 2.0, 3.0], &[0.0, 1.0, 1.0], 3, 1, 1),
            Err(SavgolError::NonIncreasingTimes)
        ));
    }
}
