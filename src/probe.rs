//! Probes: how much of each true-state entry a latent holds, as the held-out
//! R² of a ridge regression from the latent to that entry (what is linear in
//! the latent) and of a k-nearest-neighbour regression (what is there in any
//! shape). An entry both read at R² ≈ 0 is one the latent shows the planner
//! badly or not at all.

/// Rows of `cols` values each, row-major.
pub struct Rows<'a> {
    pub values: &'a [f64],
    pub cols: usize,
}

impl<'a> Rows<'a> {
    pub fn new(values: &'a [f64], cols: usize) -> Self {
        Self { values, cols }
    }

    fn len(&self) -> usize {
        self.values.len() / self.cols.max(1)
    }

    fn row(&self, r: usize) -> &[f64] {
        &self.values[r * self.cols..(r + 1) * self.cols]
    }

    fn column_means(&self) -> Vec<f64> {
        let mut m = vec![0.0; self.cols];
        for r in 0..self.len() {
            for (acc, v) in m.iter_mut().zip(self.row(r)) {
                *acc += v;
            }
        }
        let n = self.len().max(1) as f64;
        m.iter_mut().for_each(|v| *v /= n);
        m
    }
}

/// A fitted map y ≈ (x − x̄)·W + ȳ.
pub struct Ridge {
    x_mean: Vec<f64>,
    y_mean: Vec<f64>,
    /// `x.cols` × `y.cols`, row-major.
    weights: Vec<f64>,
    outputs: usize,
}

/// Fits every output column at once: W = (XᵀX + λ·n·I)⁻¹ XᵀY on centred
/// columns (so the intercept is not shrunk and λ does not depend on n).
pub fn fit(x: &Rows, y: &Rows, lambda: f64) -> Ridge {
    assert_eq!(x.len(), y.len(), "one target row per input row");
    let (p, q, n) = (x.cols, y.cols, x.len());
    let (x_mean, y_mean) = (x.column_means(), y.column_means());
    let mut gram = vec![0.0; p * p];
    let mut cross = vec![0.0; p * q];
    let mut xc = vec![0.0; p];
    for r in 0..n {
        for (c, (v, m)) in x.row(r).iter().zip(&x_mean).enumerate() {
            xc[c] = v - m;
        }
        for i in 0..p {
            for j in 0..p {
                gram[i * p + j] += xc[i] * xc[j];
            }
            for (k, (v, m)) in y.row(r).iter().zip(&y_mean).enumerate() {
                cross[i * q + k] += xc[i] * (v - m);
            }
        }
    }
    for i in 0..p {
        gram[i * p + i] += lambda * n.max(1) as f64;
    }
    let weights = solve_spd(&mut gram, p, cross, q);
    Ridge {
        x_mean,
        y_mean,
        weights,
        outputs: q,
    }
}

impl Ridge {
    /// Per output column, the R² of this map's predictions on these rows
    /// ([`r2`]).
    pub fn r2(&self, x: &Rows, y: &Rows) -> Vec<Option<f64>> {
        r2(y, &self.predict(x))
    }

    /// This map's outputs for every row of `x`, row-major.
    pub fn predict(&self, x: &Rows) -> Vec<f64> {
        let q = self.outputs;
        let mut predictions = Vec::with_capacity(x.len() * q);
        for r in 0..x.len() {
            let xr = x.row(r);
            for k in 0..q {
                let mut pred = self.y_mean[k];
                for (i, (v, m)) in xr.iter().zip(&self.x_mean).enumerate() {
                    pred += (v - m) * self.weights[i * q + k];
                }
                predictions.push(pred);
            }
        }
        predictions
    }
}

/// The nonlinear counterpart of [`fit`]: each row of `x` predicted as the
/// mean target of its `k` nearest rows of `fit_x` (Euclidean), scored by
/// [`r2`] against `y`. It reads what a latent holds in any shape, where the
/// ridge reads only what is linear in it.
pub fn knn_r2(fit_x: &Rows, fit_y: &Rows, x: &Rows, y: &Rows, k: usize) -> Vec<Option<f64>> {
    r2(y, &knn_predict(fit_x, fit_y, x, k))
}

/// [`knn_r2`]'s predictions: for every row of `x`, the mean target of its
/// `k` nearest rows of `fit_x`, row-major.
pub fn knn_predict(fit_x: &Rows, fit_y: &Rows, x: &Rows, k: usize) -> Vec<f64> {
    assert_eq!(fit_x.len(), fit_y.len(), "one target row per input row");
    let k = k.clamp(1, fit_x.len().max(1));
    let q = fit_y.cols;
    let mut predictions = Vec::with_capacity(x.len() * q);
    let mut distances: Vec<(f64, usize)> = Vec::with_capacity(fit_x.len());
    for r in 0..x.len() {
        let xr = x.row(r);
        distances.clear();
        distances.extend((0..fit_x.len()).map(|f| {
            let d = fit_x
                .row(f)
                .iter()
                .zip(xr)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>();
            (d, f)
        }));
        if k < distances.len() {
            distances.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
        }
        let start = predictions.len();
        predictions.resize(start + q, 0.0);
        for &(_, f) in &distances[..k.min(distances.len())] {
            for (p, v) in predictions[start..].iter_mut().zip(fit_y.row(f)) {
                *p += v / k as f64;
            }
        }
    }
    predictions
}

/// Per column of `y`, 1 − SS_res / SS_tot of row-major `predictions` (SS_tot
/// about the column's own mean here); `None` for a column that does not
/// vary here.
pub fn r2(y: &Rows, predictions: &[f64]) -> Vec<Option<f64>> {
    let q = y.cols;
    let y_here = y.column_means();
    let (mut res, mut tot) = (vec![0.0; q], vec![0.0; q]);
    for r in 0..y.len() {
        for (k, &truth) in y.row(r).iter().enumerate() {
            res[k] += (truth - predictions[r * q + k]).powi(2);
            tot[k] += (truth - y_here[k]).powi(2);
        }
    }
    let n = y.len().max(1) as f64;
    res.iter()
        .zip(&tot)
        // A column whose spread is at the level of f64 rounding (a latch
        // never set, a quaternion entry of an upright block) has no R².
        .map(|(&res, &tot)| (tot / n > 1e-18).then(|| 1.0 - res / tot))
        .collect()
}

/// Solves A·X = B for a symmetric positive definite `p`×`p` A (destroyed) and
/// `p`×`q` B by Cholesky; returns X, row-major.
fn solve_spd(a: &mut [f64], p: usize, mut b: Vec<f64>, q: usize) -> Vec<f64> {
    // A = L·Lᵀ, L stored in A's lower triangle.
    for j in 0..p {
        let mut d = a[j * p + j];
        for k in 0..j {
            d -= a[j * p + k] * a[j * p + k];
        }
        let d = d.max(f64::MIN_POSITIVE).sqrt();
        a[j * p + j] = d;
        for i in j + 1..p {
            let mut s = a[i * p + j];
            for k in 0..j {
                s -= a[i * p + k] * a[j * p + k];
            }
            a[i * p + j] = s / d;
        }
    }
    for c in 0..q {
        // L·u = b, then Lᵀ·x = u.
        for i in 0..p {
            let mut s = b[i * q + c];
            for k in 0..i {
                s -= a[i * p + k] * b[k * q + c];
            }
            b[i * q + c] = s / a[i * p + i];
        }
        for i in (0..p).rev() {
            let mut s = b[i * q + c];
            for k in i + 1..p {
                s -= a[k * p + i] * b[k * q + c];
            }
            b[i * q + c] = s / a[i * p + i];
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_envs::rng::Rng;

    fn random_rows(rng: &mut Rng, n: usize, cols: usize) -> Vec<f64> {
        (0..n * cols).map(|_| rng.normal()).collect()
    }

    #[test]
    fn a_linear_map_is_read_back_exactly_and_noise_is_not() {
        let mut rng = Rng::new(7);
        let (n, p) = (400, 5);
        let x = random_rows(&mut rng, n, p);
        // y0 = 2·x0 − x3 + 4 (exact); y1 = pure noise; y2 = constant;
        // y3 = x1 plus noise of equal variance (R² ≈ 1/2).
        let mut y = Vec::with_capacity(n * 4);
        for r in 0..n {
            let xr = &x[r * p..(r + 1) * p];
            y.extend([
                2.0 * xr[0] - xr[3] + 4.0,
                rng.normal(),
                3.0,
                xr[1] + rng.normal(),
            ]);
        }
        let half = n / 2 * p;
        let (fit_x, test_x) = x.split_at(half);
        let (fit_y, test_y) = y.split_at(n / 2 * 4);
        let rows = |v| Rows { values: v, cols: p };
        let targets = |v| Rows { values: v, cols: 4 };
        let ridge = fit(&rows(fit_x), &targets(fit_y), 1e-6);
        let r2 = ridge.r2(&rows(test_x), &targets(test_y));
        assert!(r2[0].unwrap() > 0.999_999, "{r2:?}");
        assert!(r2[1].unwrap() < 0.1, "{r2:?}");
        assert_eq!(r2[2], None);
        assert!((0.35..0.65).contains(&r2[3].unwrap()), "{r2:?}");
    }

    #[test]
    fn nearest_neighbours_read_a_nonlinear_entry_the_ridge_cannot() {
        let mut rng = Rng::new(9);
        let n = 2000;
        let x = random_rows(&mut rng, n, 2);
        // y = x0² + x1²: no linear part at all.
        let y: Vec<f64> = x.chunks(2).map(|r| r[0] * r[0] + r[1] * r[1]).collect();
        let (fit_x, test_x) = x.split_at(n);
        let (fit_y, test_y) = y.split_at(n / 2);
        let rows = |v| Rows::new(v, 2);
        let targets = |v| Rows::new(v, 1);
        let ridge = fit(&rows(fit_x), &targets(fit_y), 1e-6).r2(&rows(test_x), &targets(test_y));
        let knn = knn_r2(
            &rows(fit_x),
            &targets(fit_y),
            &rows(test_x),
            &targets(test_y),
            10,
        );
        assert!(ridge[0].unwrap() < 0.05, "{ridge:?}");
        assert!(knn[0].unwrap() > 0.9, "{knn:?}");
        // k = 1 on the fitted rows themselves is exact.
        let own = knn_r2(
            &rows(fit_x),
            &targets(fit_y),
            &rows(fit_x),
            &targets(fit_y),
            1,
        );
        assert!((own[0].unwrap() - 1.0).abs() < 1e-12, "{own:?}");
    }

    #[test]
    fn a_strong_penalty_shrinks_towards_the_mean() {
        let mut rng = Rng::new(8);
        let x = random_rows(&mut rng, 200, 2);
        let y: Vec<f64> = x.chunks(2).map(|r| r[0]).collect();
        let rows = Rows {
            values: &x,
            cols: 2,
        };
        let targets = Rows {
            values: &y,
            cols: 1,
        };
        let loose = fit(&rows, &targets, 1e-9).r2(&rows, &targets)[0].unwrap();
        let tight = fit(&rows, &targets, 1e6).r2(&rows, &targets)[0].unwrap();
        assert!(loose > 0.999_999, "{loose}");
        assert!(tight.abs() < 1e-3, "{tight}");
    }
}
