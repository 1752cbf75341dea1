//! The frozen-feature baseline, after the paper's VGG-View (Sec. 5.2, Tables 3 and 4): a
//! linear regressor from the backbone features of an *untrained* V ([`ssv_core::ViewpointNet::features`], the
//! `final_channels` vector before the heads) to the labeled angles, fitted on the same images
//! the calibration uses ([`LabeledFolder::choose`] with the same `n` and seed) and scored on the
//! rest with the metrics of `ssv-train eval`.
//!
//! The regressor is ridge regression on standardised features (each feature centred and scaled
//! to unit variance over the fitting images; a constant feature is only centred), with an
//! unpenalised intercept, predicting (azimuth, elevation, tilt) in degrees. Its ridge strength is
//! chosen by exact leave-one-out cross-validation over a log grid ([`lambda_grid`]), using the
//! closed form `e_i / (1 - H_ii)` of the hat matrix `H = 11^T / n + K (K + lambda I)^{-1}`,
//! `K = X X^T`, from one eigendecomposition of `K`. Solving in this dual (n x n) form costs the
//! same whether there are more features than images (the paper preset: 512 features, 100
//! images) or fewer. Leave-one-out keeps the standardisation of all n images: the centring is
//! exactly the intercept's, the scaling is a fixed reparametrisation.

use candle_core::{DType, Device};
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use ssv_core::{Checkpoint, ModelConfig, Viewpoint, ViewpointNet};
use ssv_infer::preprocess::to_tensor;

use crate::calibrate::BATCH_SIZE;
use crate::error::{Result, TrainError};
use crate::labeled::{prepared_batches, LabeledFolder, Skipped};
use crate::metrics::{self, EvalReport};

/// The grid's steps per decade and its span: `lambda = c * 10^(k / 2)` for `k` in
/// `-6..=8`, `c` the mean diagonal of `K` (the number of non-constant features, once
/// standardised): from almost no shrinkage to predicting little more than the mean.
pub fn lambda_grid(mean_diagonal: f64) -> Vec<f64> {
    let c = if mean_diagonal > 0.0 {
        mean_diagonal
    } else {
        1.0
    };
    (-6..=8).map(|k| c * 10f64.powf(k as f64 / 2.0)).collect()
}

/// Ridge weights `w = (X^T X + lambda I)^{-1} X^T y` for already centred `x` (n x d) and `y`
/// (n x k), computed as `X^T (X X^T + lambda I)^{-1} y`; no intercept, no standardisation.
pub fn ridge_weights(x: &DMatrix<f64>, y: &DMatrix<f64>, lambda: f64) -> DMatrix<f64> {
    let eigen = Dual::new(x);
    eigen.weights(x, y, lambda)
}

/// The eigendecomposition `X X^T = U diag(s) U^T` that every lambda shares.
struct Dual {
    u: DMatrix<f64>,
    s: DVector<f64>,
}

impl Dual {
    fn new(x: &DMatrix<f64>) -> Self {
        let k = x * x.transpose();
        let eigen = SymmetricEigen::new(k);
        Self {
            u: eigen.eigenvectors,
            s: eigen.eigenvalues.map(|v| v.max(0.0)),
        }
    }

    /// `U diag(f(s)) U^T`.
    fn spectral(&self, f: impl Fn(f64) -> f64) -> DMatrix<f64> {
        let mut scaled = self.u.clone();
        for (j, mut column) in scaled.column_iter_mut().enumerate() {
            column *= f(self.s[j]);
        }
        scaled * self.u.transpose()
    }

    /// `X^T U diag(1 / (s + lambda)) U^T y` over the directions with `s > 0` only: `X^T`
    /// annihilates the null space of `X X^T` (there are `n - d` such directions when `d < n`),
    /// and there a `1 / lambda` factor would only amplify rounding.
    fn weights(&self, x: &DMatrix<f64>, y: &DMatrix<f64>, lambda: f64) -> DMatrix<f64> {
        let tol = self.s.max() * self.s.len() as f64 * f64::EPSILON * 16.0;
        let mut alpha = DMatrix::zeros(self.u.nrows(), y.ncols());
        for (j, u) in self.u.column_iter().enumerate() {
            if self.s[j] > tol {
                alpha += u * (u.transpose() * y) / (self.s[j] + lambda);
            }
        }
        x.transpose() * alpha
    }

    /// Mean squared leave-one-out error over every entry of `y` (centred), for an intercept
    /// model (`H = 11^T / n + K (K + lambda I)^{-1}`); infinite when some `1 - H_ii` vanishes.
    fn loo_mse(&self, y: &DMatrix<f64>, lambda: f64) -> f64 {
        let n = y.nrows();
        let smoother = self.spectral(|s| s / (s + lambda));
        let residual = y - &smoother * y;
        let mut sum = 0.0;
        for i in 0..n {
            let leverage = 1.0 / n as f64 + smoother[(i, i)];
            let denominator = 1.0 - leverage;
            if denominator <= 1e-10 {
                return f64::INFINITY;
            }
            sum += residual.row(i).map(|e| (e / denominator).powi(2)).sum();
        }
        sum / (n * y.ncols()) as f64
    }
}

/// A fitted ridge regressor.
#[derive(Debug, Clone)]
pub struct Ridge {
    mean: DVector<f64>,
    scale: DVector<f64>,
    weights: DMatrix<f64>,
    intercept: DVector<f64>,
    pub lambda: f64,
    /// Leave-one-out mean squared error at `lambda` (target units squared), when chosen by it.
    pub loo_mse: Option<f64>,
}

impl Ridge {
    /// Fits with a given ridge strength; `features` is (n x d), `targets` (n x k).
    pub fn fit_with_lambda(features: &DMatrix<f64>, targets: &DMatrix<f64>, lambda: f64) -> Self {
        let (x, mean, scale) = standardise(features);
        let (y, intercept) = centre(targets);
        let weights = ridge_weights(&x, &y, lambda);
        Self {
            mean,
            scale,
            weights,
            intercept,
            lambda,
            loo_mse: None,
        }
    }

    /// Fits with the lambda of [`lambda_grid`] that has the least leave-one-out error (the
    /// larger one on a tie).
    pub fn fit(features: &DMatrix<f64>, targets: &DMatrix<f64>) -> Self {
        let (x, mean, scale) = standardise(features);
        let (y, intercept) = centre(targets);
        let dual = Dual::new(&x);
        let n = x.nrows().max(1) as f64;
        let grid = lambda_grid(dual.s.sum() / n);
        let mut best = (f64::INFINITY, grid[grid.len() - 1]);
        for &lambda in &grid {
            let mse = dual.loo_mse(&y, lambda);
            if mse <= best.0 {
                best = (mse, lambda);
            }
        }
        let (mse, lambda) = best;
        Self {
            weights: dual.weights(&x, &y, lambda),
            mean,
            scale,
            intercept,
            lambda,
            loo_mse: Some(mse),
        }
    }

    /// Predictions (m x k) for `features` (m x d).
    pub fn predict(&self, features: &DMatrix<f64>) -> DMatrix<f64> {
        let mut x = features.clone();
        for (j, mut column) in x.column_iter_mut().enumerate() {
            column.add_scalar_mut(-self.mean[j]);
            column /= self.scale[j];
        }
        let mut y = x * &self.weights;
        for (j, mut column) in y.column_iter_mut().enumerate() {
            column.add_scalar_mut(self.intercept[j]);
        }
        y
    }
}

/// Columns centred and scaled to unit (population) variance; a constant column keeps scale 1.
fn standardise(features: &DMatrix<f64>) -> (DMatrix<f64>, DVector<f64>, DVector<f64>) {
    let (mut x, mean) = centre(features);
    let n = x.nrows().max(1) as f64;
    let scale = DVector::from_iterator(
        x.ncols(),
        x.column_iter().map(|c| {
            let sd = (c.norm_squared() / n).sqrt();
            if sd > 1e-12 {
                sd
            } else {
                1.0
            }
        }),
    );
    for (j, mut column) in x.column_iter_mut().enumerate() {
        column /= scale[j];
    }
    (x, mean, scale)
}

fn centre(m: &DMatrix<f64>) -> (DMatrix<f64>, DVector<f64>) {
    let n = m.nrows().max(1) as f64;
    let mean = DVector::from_iterator(m.ncols(), m.column_iter().map(|c| c.sum() / n));
    let mut centred = m.clone();
    for (j, mut column) in centred.column_iter_mut().enumerate() {
        column.add_scalar_mut(-mean[j]);
    }
    (centred, mean)
}

/// V as a training run with `seed` starts it (`Trainer::new`'s draw of V's weights), without S.
pub fn untrained_checkpoint(model: &ModelConfig, seed: u64, device: &Device) -> Result<Checkpoint> {
    model.validate().map_err(TrainError::Config)?;
    let (vars, _) = crate::trainer::seeded_viewpoint_net(&model.v, seed, device)?;
    let tensors = crate::trainer::detached_tensors(&vars);
    Ok(Checkpoint::new(model.clone(), tensors))
}

/// What [`baseline`] measured.
#[derive(Debug, Clone)]
pub struct BaselineOutcome {
    /// Scores on the labeled images not used for the fit.
    pub report: EvalReport,
    /// Images the regressor was fitted on.
    pub fitted: usize,
    /// Feature vector length.
    pub features: usize,
    pub lambda: f64,
    /// Root of the leave-one-out mean squared error at `lambda`, degrees.
    pub loo_rmse_deg: f64,
    pub skipped: Vec<Skipped>,
}

/// Fits the ridge baseline on `n` images drawn with `seed` (the calibration's draw) and scores
/// the other labeled images.
pub fn baseline(
    net: &ViewpointNet,
    folder: &LabeledFolder,
    n: usize,
    seed: u64,
) -> Result<BaselineOutcome> {
    let chosen = folder.choose(n, seed)?;
    if chosen.len() == folder.len() {
        return Err(TrainError::Run {
            path: folder.labels.clone(),
            reason: format!("--n {n} uses every labeled image for the fit: none is left to score"),
        });
    }
    let fitting: std::collections::HashSet<usize> = chosen.iter().copied().collect();
    let rest: Vec<usize> = (0..folder.len()).filter(|i| !fitting.contains(i)).collect();
    let mut skipped = Vec::new();
    let (fit_x, fit_truth) = features(net, folder, &chosen, &mut skipped)?;
    if fit_truth.len() < 2 {
        return Err(TrainError::Run {
            path: folder.labels.clone(),
            reason: format!(
                "the baseline needs at least 2 readable fitting images, got {}",
                fit_truth.len()
            ),
        });
    }
    let (test_x, test_truth) = features(net, folder, &rest, &mut skipped)?;
    let degrees = |v: &[Viewpoint]| {
        DMatrix::from_row_iterator(v.len(), 3, v.iter().flat_map(Viewpoint::to_deg))
    };
    let ridge = Ridge::fit(&fit_x, &degrees(&fit_truth));
    let predicted: Vec<Viewpoint> = ridge
        .predict(&test_x)
        .row_iter()
        .map(|r| Viewpoint::from_deg(r[0], r[1], r[2]))
        .collect();
    let report = metrics::score(&predicted, &test_truth).ok_or_else(|| TrainError::Run {
        path: folder.labels.clone(),
        reason: format!("none of the {} images to score could be read", rest.len()),
    })?;
    Ok(BaselineOutcome {
        report,
        fitted: fit_truth.len(),
        features: fit_x.ncols(),
        lambda: ridge.lambda,
        loo_rmse_deg: ridge.loo_mse.unwrap_or(f64::NAN).sqrt(),
        skipped,
    })
}

/// V's features (rows) and the labels of the readable images among `indices`.
fn features(
    net: &ViewpointNet,
    folder: &LabeledFolder,
    indices: &[usize],
    skipped: &mut Vec<Skipped>,
) -> Result<(DMatrix<f64>, Vec<Viewpoint>)> {
    let resolution = net.config().resolution as u32;
    let device = Device::Cpu;
    let (mut rows, mut truth) = (Vec::new(), Vec::new());
    let mut width = net.config().final_channels;
    for batch in prepared_batches(folder, indices, resolution, BATCH_SIZE) {
        skipped.extend(batch.skipped);
        if batch.images.is_empty() {
            continue;
        }
        let f = net
            .features(&to_tensor(&batch.images, &device)?)?
            .to_dtype(DType::F64)?
            .to_vec2::<f64>()?;
        for row in f {
            width = row.len();
            rows.extend(row);
        }
        truth.extend(batch.indices.iter().map(|&i| folder.images[i].truth));
    }
    Ok((DMatrix::from_row_slice(truth.len(), width, &rows), truth))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{TrainConfig, Trainer};

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    #[test]
    fn ridge_of_a_hand_solved_two_feature_case() {
        // Centred X with X^T X = [[2, 1], [1, 2]], X^T y = [4, 5]; lambda 1:
        // w = [[3, 1], [1, 3]]^{-1} [4, 5] = [[3, -1], [-1, 3]] [4, 5] / 8 = [7/8, 11/8].
        let x = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 1.0, -1.0, -1.0]);
        let y = DMatrix::from_column_slice(3, 1, &[1.0, 2.0, -3.0]);
        let w = ridge_weights(&x, &y, 1.0);
        assert!(
            close(w[0], 7.0 / 8.0, 1e-13) && close(w[1], 11.0 / 8.0, 1e-13),
            "{w}"
        );
        // Orthogonal columns, X^T X = 4 I, y = 2 x1 + x2: w = X^T y / (4 + lambda) = [8, 4] / 8.
        let x = DMatrix::from_row_slice(4, 2, &[1.0, 1.0, 1.0, -1.0, -1.0, 1.0, -1.0, -1.0]);
        let y = DMatrix::from_column_slice(4, 1, &[3.0, 1.0, -1.0, -3.0]);
        let w = ridge_weights(&x, &y, 4.0);
        assert!(close(w[0], 1.0, 1e-13) && close(w[1], 0.5, 1e-13), "{w}");
        // More features than rows: the dual form equals the primal solve.
        let x = DMatrix::from_row_slice(2, 3, &[1.0, 2.0, 0.5, -1.0, 0.0, 3.0]);
        let y = DMatrix::from_column_slice(2, 1, &[1.0, -2.0]);
        let primal = (x.transpose() * &x + DMatrix::identity(3, 3) * 0.7)
            .try_inverse()
            .unwrap()
            * x.transpose()
            * &y;
        assert!((ridge_weights(&x, &y, 0.7) - primal).abs().max() < 1e-13);
    }

    #[test]
    fn standardised_fit_recovers_a_line_with_its_intercept() {
        // y = 3 + 2 x1 - 0.5 x2 with features on very different scales; a tiny lambda
        // reproduces it, and the scale of a feature does not matter.
        let rows: Vec<[f64; 2]> = (0..9)
            .map(|k| [1000.0 * k as f64, 0.01 * ((k * k) % 7) as f64])
            .collect();
        let x = DMatrix::from_row_iterator(9, 2, rows.iter().flatten().copied());
        let y = DMatrix::from_iterator(9, 1, rows.iter().map(|r| 3.0 + 2.0 * r[0] - 0.5 * r[1]));
        let ridge = Ridge::fit_with_lambda(&x, &y, 1e-9);
        let probe = DMatrix::from_row_slice(1, 2, &[2500.0, 0.03]);
        let want = 3.0 + 5000.0 - 0.015;
        assert!(
            close(ridge.predict(&probe)[0], want, 1e-9),
            "{}",
            ridge.predict(&probe)
        );
        // A constant feature is harmless.
        let with_constant = x.clone().insert_column(2, 4.0);
        let r2 = Ridge::fit_with_lambda(&with_constant, &y, 1e-9);
        let p2 = r2.predict(&DMatrix::from_row_slice(1, 3, &[2500.0, 0.03, 4.0]))[0];
        assert!(close(p2, want, 1e-9), "{p2}");
    }

    #[test]
    fn closed_form_leave_one_out_matches_refitting() {
        // 8 images, 3 standardised features, 2 targets; brute force: refit with the intercept
        // (the mean of the other 7) and predict the one left out.
        let x = DMatrix::from_fn(8, 3, |i, j| {
            ((i * 7 + j * 3) % 5) as f64 - 0.3 * (i * j) as f64
        });
        let y = DMatrix::from_fn(8, 2, |i, j| (i as f64).sin() * (j + 1) as f64 + i as f64);
        let (xs, _, _) = standardise(&x);
        let (yc, _) = centre(&y);
        let dual = Dual::new(&xs);
        for lambda in [0.1, 1.0, 10.0] {
            let mut sum = 0.0;
            for i in 0..8 {
                let keep: Vec<usize> = (0..8).filter(|&r| r != i).collect();
                let xi = xs.select_rows(&keep);
                let yi = y.select_rows(&keep);
                let (xic, xmean) = centre(&xi);
                let (yic, ymean) = centre(&yi);
                let w = ridge_weights(&xic, &yic, lambda);
                let pred = (xs.row(i) - xmean.transpose()) * &w + ymean.transpose();
                sum += (y.row(i) - pred).norm_squared();
            }
            let brute = sum / 16.0;
            let closed = dual.loo_mse(&yc, lambda);
            assert!(
                close(closed, brute, 1e-10),
                "lambda {lambda}: {closed} vs {brute}"
            );
        }
    }

    #[test]
    fn lambda_is_chosen_from_the_grid() {
        let x = DMatrix::from_fn(20, 4, |i, j| ((i * 13 + j * 7) % 11) as f64);
        let noise = |i: usize| ((i * 37) % 17) as f64 / 17.0 - 0.5;
        let y = DMatrix::from_fn(20, 1, |i, _| 2.0 * x[(i, 0)] - x[(i, 3)] + noise(i));
        let ridge = Ridge::fit(&x, &y);
        let (xs, _, _) = standardise(&x);
        let grid = lambda_grid(Dual::new(&xs).s.sum() / 20.0);
        assert!(grid.contains(&ridge.lambda));
        let loo = ridge.loo_mse.unwrap();
        assert!(loo.is_finite() && loo < 1.0, "{loo}");
    }

    #[test]
    fn untrained_v_is_the_one_a_run_starts_from() {
        let model = ModelConfig::preset("tiny").unwrap();
        let ours = untrained_checkpoint(&model, 5, &Device::Cpu).unwrap();
        let trainer = Trainer::new(model, TrainConfig::default(), 5, &Device::Cpu).unwrap();
        let theirs = trainer.viewpoint_checkpoint();
        assert_eq!(ours.tensors.len(), theirs.tensors.len());
        for (name, t) in &ours.tensors {
            let diff = (t - &theirs.tensors[name])
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert_eq!(diff, 0.0, "{name}");
        }
        let other =
            untrained_checkpoint(&ModelConfig::preset("tiny").unwrap(), 6, &Device::Cpu).unwrap();
        let name = "v.stem.weight";
        let same = (&ours.tensors[name] - &other.tensors[name])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(same > 0.0);
    }
}
