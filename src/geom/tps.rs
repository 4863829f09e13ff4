//! The 2-D thin-plate-spline warp `T(S′_m | θ)` of GaPT-DAR §4.3: `g × g` control points on a regular grid over
//! [−1, 1]², moved by the offsets `θ` (B, g², 2); every other point follows the thin-plate spline that
//! interpolates the control points.
//!
//! The TPS system `L = [[K, P], [Pᵀ, 0]]` (`K_ij = U(‖c_i − c_j‖)`, `P_i = [1, x_i, y_i]`) depends only on the grid,
//! so its inverse is computed once (f64, nalgebra) in [`Tps::new`]; [`Tps::warp`] is then two matrix products and
//! the kernel evaluation, all candle ops, differentiable with respect to `θ` and the points. Decisions (kernel
//! form, the identity part, the `U(0)` guard): `docs/gaptdar.md`, "TPS warp".
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use gaptdar::geom::tps::Tps;
//! let tps = Tps::new(3).unwrap();
//! let points = Tensor::new(&[[[0.3f32, -0.7], [0.0, 0.0]]], &Device::Cpu).unwrap();   // (B, M, 2)
//! let theta = Tensor::zeros((1, 9, 2), DType::F32, &Device::Cpu).unwrap();           // (B, g², 2)
//! // zero offsets: the identity
//! assert_eq!(tps.warp(&points, &theta).unwrap().to_vec3::<f32>().unwrap(), points.to_vec3::<f32>().unwrap());
//! ```

use candle_core::{Device, Tensor};
use nalgebra::DMatrix;

use crate::{Error, Result};

/// Added to `r²` inside the logarithm of the kernel so that `U(0) = 0 · ln(1e-20) = 0` with a finite
/// derivative; below f32 resolution for any `r² > 1e-13`, so the kernel is unchanged elsewhere.
pub const KERNEL_EPS: f64 = 1e-20;

/// The TPS kernel on squared distances, `U = r² · ln r²` (= 2 r² ln r, the factor absorbed by the weights), with
/// `U(0) = 0`.
pub fn kernel(r2: f64) -> f64 {
    if r2 <= 0.0 {
        0.0
    } else {
        r2 * r2.ln()
    }
}

/// A thin-plate-spline warp over a fixed `g × g` control grid.
#[derive(Debug, Clone)]
pub struct Tps {
    grid: usize,
    /// Control points, row-major over the grid: index `i·g + j` is `(x_j, y_i)`, `x_j = −1 + 2j/(g − 1)`.
    control: Vec<[f64; 2]>,
    /// (g² + 3, g²): the first g² columns of `L⁻¹` (the right-hand side is `[targets; 0]`).
    solve: Tensor,
    /// The same columns in f64 for the least-squares fits.
    solve_f64: DMatrix<f64>,
    /// (g², 2) control points as a tensor.
    control_t: Tensor,
}

impl Tps {
    /// A TPS on a `grid × grid` control grid over [−1, 1]² (`grid ≥ 2`). Inverts the (g² + 3)² system once.
    pub fn new(grid: usize) -> Result<Self> {
        if grid < 2 {
            return Err(Error::Config(format!(
                "TPS grid {grid}: need at least 2 × 2 control points"
            )));
        }
        let n = grid * grid;
        let step = 2.0 / (grid - 1) as f64;
        let control: Vec<[f64; 2]> = (0..n)
            .map(|k| {
                [
                    -1.0 + step * (k % grid) as f64,
                    -1.0 + step * (k / grid) as f64,
                ]
            })
            .collect();
        let mut l = DMatrix::<f64>::zeros(n + 3, n + 3);
        for i in 0..n {
            for j in 0..n {
                let (dx, dy) = (control[i][0] - control[j][0], control[i][1] - control[j][1]);
                l[(i, j)] = kernel(dx * dx + dy * dy);
            }
            let p = [1.0, control[i][0], control[i][1]];
            for k in 0..3 {
                l[(i, n + k)] = p[k];
                l[(n + k, i)] = p[k];
            }
        }
        let inv = l
            .try_inverse()
            .ok_or_else(|| Error::Config(format!("TPS system of grid {grid} is singular")))?;
        // (g² + 3, g²), row-major
        let cols: Vec<f64> = (0..n + 3)
            .flat_map(|r| (0..n).map(move |c| (r, c)))
            .map(|(r, c)| inv[(r, c)])
            .collect();
        let solve_f64 = DMatrix::from_row_slice(n + 3, n, &cols);
        let solve = Tensor::from_vec(cols, (n + 3, n), &Device::Cpu)?;
        let control_t = Tensor::from_vec(
            control.iter().flatten().copied().collect::<Vec<f64>>(),
            (n, 2),
            &Device::Cpu,
        )?;
        Ok(Tps {
            grid,
            control,
            solve,
            solve_f64,
            control_t,
        })
    }

    /// `g`, the control grid's side.
    pub fn grid(&self) -> usize {
        self.grid
    }

    /// The `g²` control points, row-major (`i·g + j` is column `j`, row `i`; x varies fastest).
    pub fn control_points(&self) -> &[[f64; 2]] {
        &self.control
    }

    /// Warps `points` (B, M, 2) by control-point offsets `theta` (B, g², 2): the TPS that maps control point
    /// `c_i` to `c_i + θ_i`, evaluated at every point, (B, M, 2). Computed as `x + Φ(x) · L⁻¹[:, :g²] · θ` with
    /// `Φ(x) = [U(‖x − c_i‖)…, 1, x, y]`: the TPS of the identity targets is the identity (it reproduces affine
    /// maps), so only the displacement is interpolated, and `θ = 0` is exactly the identity.
    pub fn warp(&self, points: &Tensor, theta: &Tensor) -> Result<Tensor> {
        let n = self.grid * self.grid;
        let (b, _, two) = points.dims3()?;
        if two != 2 || theta.dims() != [b, n, 2] || theta.dtype() != points.dtype() {
            return Err(Error::invalid(format!(
                "TPS warp: points {:?} ({:?}) and theta {:?} ({:?}) must be (B, M, 2) and (B, {n}, 2) of one dtype",
                points.dims(),
                points.dtype(),
                theta.dims(),
                theta.dtype()
            )));
        }
        let (dev, dt) = (points.device(), points.dtype());
        let solve = self.solve.to_dtype(dt)?.to_device(dev)?;
        // coefficients of the displacement per batch: (g² + 3, g²) · (g², B·2) -> (g² + 3, B·2)
        let theta_cols = theta.transpose(0, 1)?.contiguous()?.reshape((n, b * 2))?;
        // (g² + 3, B·2) -> (g² + 3, B, 2) -> (B, g² + 3, 2)
        let coeffs = solve
            .matmul(&theta_cols)?
            .reshape((n + 3, b, 2))?
            .transpose(0, 1)?
            .contiguous()?;
        let phi = self.features(points)?;
        // (B, M, g² + 3) · (B, g² + 3, 2) -> (B, M, 2)
        Ok((points + phi.matmul(&coeffs)?)?)
    }

    /// `Φ(x)` (B, M, g² + 3): the kernel to every control point, then `[1, x, y]`.
    fn features(&self, points: &Tensor) -> Result<Tensor> {
        let n = self.grid * self.grid;
        let (b, m, _) = points.dims3()?;
        let (dev, dt) = (points.device(), points.dtype());
        let control = self.control_t.to_dtype(dt)?.to_device(dev)?;
        // (B, M, 1) − (1, 1, g²) -> (B, M, g²) per axis; the broadcast of the points is along the last axis
        let axis = |k: usize| -> Result<Tensor> {
            let x = points.narrow(2, k, 1)?;
            let c = control.narrow(1, k, 1)?.reshape((1, 1, n))?;
            Ok(x.broadcast_sub(&c)?)
        };
        let r2 = (axis(0)?.sqr()? + axis(1)?.sqr()?)?;
        // U = r² ln(r² + ε): 0 at r = 0 with derivative ln ε (finite), times ∂r²/∂x = 0 there (docs/gaptdar.md, "TPS warp")
        let u = (&r2 * (&r2 + KERNEL_EPS)?.log()?)?;
        let ones = Tensor::ones((b, m, 1), dt, dev)?;
        Ok(Tensor::cat(&[&u, &ones, points], 2)?)
    }
}

impl Tps {
    /// Per batch element, the least-squares affine map `y ≈ A x + t` from `from` to `to` (B·N rows each), as
    /// control displacements θ = `A c + t − c` (B·g²·2 values, θ's layout): the TPS reproduces an affine map
    /// exactly, so `warp(from, θ)` is that affine map. GaPT-DAR starts its θ here (docs/gaptdar.md).
    pub fn affine_theta(&self, from: &[[f32; 2]], to: &[[f32; 2]], b: usize) -> Result<Vec<f32>> {
        self.affine_theta_ridge(from, to, b, 0.0)
    }

    /// [`Tps::affine_theta`] with `A` pulled towards the identity by a ridge of weight `ridge · N`
    /// (`‖A − I‖²`, the translation free): a `from` set that collapses onto a line (tracked NOCS that have drifted
    /// to one colour) then keeps the identity across the line instead of sending every point onto it.
    pub fn affine_theta_ridge(
        &self,
        from: &[[f32; 2]],
        to: &[[f32; 2]],
        b: usize,
        ridge: f64,
    ) -> Result<Vec<f32>> {
        let n = self.check_fit("TPS affine fit", from, to, b)?;
        let lambda = ridge.max(0.0) * n as f64;
        let mut out = Vec::with_capacity(b * self.control.len() * 2);
        for i in 0..b {
            // Normal equations of [x, y, 1] · W = target, W (3 × 2); a small ridge keeps degenerate sets solvable.
            let mut xtx = nalgebra::Matrix3::<f64>::identity() * 1e-6;
            let mut xty = nalgebra::Matrix3x2::<f64>::zeros();
            for k in 0..2 {
                xtx[(k, k)] += lambda;
                xty[(k, k)] += lambda;
            }
            for (p, q) in from[i * n..(i + 1) * n].iter().zip(&to[i * n..(i + 1) * n]) {
                let x = nalgebra::Vector3::new(f64::from(p[0]), f64::from(p[1]), 1.0);
                let y = nalgebra::RowVector2::new(f64::from(q[0]), f64::from(q[1]));
                xtx += x * x.transpose();
                xty += x * y;
            }
            let w = xtx
                .try_inverse()
                .ok_or_else(|| Error::invalid("TPS affine initialisation: singular point set"))?
                * xty;
            if w.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid("TPS affine initialisation: non-finite map"));
            }
            for c in &self.control {
                let x = nalgebra::RowVector3::new(c[0], c[1], 1.0);
                let y = x * w;
                out.push((y[0] - c[0]) as f32);
                out.push((y[1] - c[1]) as f32);
            }
        }
        Ok(out)
    }

    /// Per batch element, the control displacements θ whose warp best maps `from` onto `to` (B·N rows each) in
    /// least squares, pulled towards `prior` (B·g²·2 values, θ's layout; e.g. [`Tps::affine_theta_ridge`]) by a
    /// ridge of weight `ridge · N / g²`: `(AᵀA + λI) θ = Aᵀ(to − from) + λ θ_prior` per axis, with `A` (N × g²) the
    /// warp's linear map from θ to the displacements at `from`. The ridge holds control points that no
    /// correspondence reaches near the prior. GaPT-DAR starts its θ here when `tps_fit_ridge > 0` (docs/gaptdar.md, "TPS initialisation").
    pub fn fit_theta(
        &self,
        from: &[[f32; 2]],
        to: &[[f32; 2]],
        b: usize,
        prior: &[f32],
        ridge: f64,
    ) -> Result<Vec<f32>> {
        let n = self.check_fit("TPS fit", from, to, b)?;
        let g2 = self.control.len();
        if prior.len() != b * g2 * 2 || !(ridge > 0.0 && ridge.is_finite()) {
            return Err(Error::invalid(format!(
                "TPS fit: prior of {} values for {b} × {g2} × 2, ridge {ridge} (must be > 0)",
                prior.len()
            )));
        }
        let lambda = ridge * n as f64 / g2 as f64;
        let mut out = Vec::with_capacity(b * g2 * 2);
        for i in 0..b {
            let pts = &from[i * n..(i + 1) * n];
            let a = self.displacement_map(pts); // (N, g²)
            let mut rhs = nalgebra::DMatrix::<f64>::zeros(n, 2);
            for (r, (p, q)) in pts.iter().zip(&to[i * n..(i + 1) * n]).enumerate() {
                for k in 0..2 {
                    rhs[(r, k)] = f64::from(q[k]) - f64::from(p[k]);
                }
            }
            let theta0 =
                nalgebra::DMatrix::from_fn(g2, 2, |r, k| f64::from(prior[(i * g2 + r) * 2 + k]));
            let lhs = a.transpose() * &a + nalgebra::DMatrix::<f64>::identity(g2, g2) * lambda;
            let rhs = a.transpose() * rhs + theta0 * lambda;
            out.extend(solve_regularised(lhs, &rhs, "TPS fit")?);
        }
        Ok(out)
    }

    /// The warp's linear map at fixed `points` (one batch element), for fitting θ many times on the same points:
    /// `warp(p_k, θ) = p_k + a_k θ` with `a_k` row `k` of `Φ(points) · L⁻¹[:, :g²]`. Built once, it makes each
    /// further warp and fit of those points a product with a stored matrix instead of a new kernel evaluation.
    pub fn design(&self, points: &[[f32; 2]]) -> Result<TpsDesign> {
        let g2 = self.control.len();
        let a = self.displacement_map(points); // (M, g²)
        Ok(TpsDesign {
            points: points.to_vec(),
            controls: g2,
            // column-major storage of Aᵀ is A row-major
            a: a.transpose().as_slice().to_vec(),
        })
    }

    /// `Φ(points) · L⁻¹[:, :g²]` (N, g²): the warp's displacements at `points` as a linear map of θ (per axis).
    fn displacement_map(&self, points: &[[f32; 2]]) -> DMatrix<f64> {
        let g2 = self.control.len();
        let mut phi = DMatrix::<f64>::zeros(points.len(), g2 + 3);
        for (r, p) in points.iter().enumerate() {
            let (x, y) = (f64::from(p[0]), f64::from(p[1]));
            for (j, c) in self.control.iter().enumerate() {
                phi[(r, j)] = kernel((x - c[0]).powi(2) + (y - c[1]).powi(2));
            }
            phi[(r, g2)] = 1.0;
            phi[(r, g2 + 1)] = x;
            phi[(r, g2 + 2)] = y;
        }
        phi * &self.solve_f64
    }

    /// Checks a fit's point sets (`b` elements of at least 3 finite rows each) and returns the rows per element.
    fn check_fit(&self, what: &str, from: &[[f32; 2]], to: &[[f32; 2]], b: usize) -> Result<usize> {
        if b == 0 || from.len() != to.len() || !from.len().is_multiple_of(b) || from.len() < 3 * b {
            return Err(Error::invalid(format!(
                "{what}: {} and {} points for {b} batch elements (at least 3 each)",
                from.len(),
                to.len()
            )));
        }
        Ok(from.len() / b)
    }
}

/// [`Tps::design`]: the TPS warp of a fixed point set as a linear map of θ, `warp = points + A θ` (A: M × g²).
#[derive(Debug, Clone)]
pub struct TpsDesign {
    points: Vec<[f32; 2]>,
    /// `g²`
    controls: usize,
    /// (M, g²), row-major: a point's row is contiguous for the per-row sums of [`TpsDesign::fit`].
    a: Vec<f64>,
}

impl TpsDesign {
    /// The number of points `M`.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the design holds no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    fn row(&self, k: usize) -> &[f64] {
        &self.a[k * self.controls..(k + 1) * self.controls]
    }

    /// The warped points `p_k + a_k θ` (θ: g²·2 values, θ's layout), the values [`Tps::warp`] gives, in f64.
    pub fn warp(&self, theta: &[f32]) -> Result<Vec<[f32; 2]>> {
        let g2 = self.controls;
        if theta.len() != g2 * 2 {
            return Err(Error::invalid(format!(
                "TPS design warp: θ of {} values for {g2} × 2",
                theta.len()
            )));
        }
        let theta: Vec<f64> = theta.iter().map(|&v| f64::from(v)).collect();
        Ok(self
            .points
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let (mut dx, mut dy) = (0f64, 0f64);
                for (a, t) in self.row(k).iter().zip(theta.chunks_exact(2)) {
                    dx += a * t[0];
                    dy += a * t[1];
                }
                [(f64::from(p[0]) + dx) as f32, (f64::from(p[1]) + dy) as f32]
            })
            .collect())
    }

    /// [`Tps::fit_theta`] for one element whose sources are design points: pair `j` maps point `rows[j]` onto
    /// `to[j]`. A point paired several times adds its row with that multiplicity, so the normal equations cost
    /// one pass over the distinct rows; the result equals `fit_theta` on the gathered points (to rounding).
    pub fn fit(
        &self,
        rows: &[usize],
        to: &[[f32; 2]],
        prior: &[f32],
        ridge: f64,
    ) -> Result<Vec<f32>> {
        let (m, g2) = (self.points.len(), self.controls);
        if rows.len() != to.len() || rows.len() < 3 || rows.iter().any(|&k| k >= m) {
            return Err(Error::invalid(format!(
                "TPS design fit: {} rows (each < {m}) and {} targets (at least 3)",
                rows.len(),
                to.len()
            )));
        }
        if prior.len() != g2 * 2 || !(ridge > 0.0 && ridge.is_finite()) {
            return Err(Error::invalid(format!(
                "TPS design fit: prior of {} values for {g2} × 2, ridge {ridge} (must be > 0)",
                prior.len()
            )));
        }
        // per design row: multiplicity and summed residual (target − source)
        let mut count = vec![0f64; m];
        let mut resid = vec![[0f64; 2]; m];
        for (&k, q) in rows.iter().zip(to) {
            count[k] += 1.0;
            for c in 0..2 {
                resid[k][c] += f64::from(q[c]) - f64::from(self.points[k][c]);
            }
        }
        let lambda = ridge * rows.len() as f64 / g2 as f64;
        // AᵀA (g², g²) row-major and Aᵀr (g², 2): one weighted rank-one update per distinct row
        let mut ata = vec![0f64; g2 * g2];
        let mut atr = vec![[0f64; 2]; g2];
        for k in (0..m).filter(|&k| count[k] > 0.0) {
            let row = self.row(k);
            for ((&ai, out), r) in row.iter().zip(ata.chunks_exact_mut(g2)).zip(&mut atr) {
                let wi = count[k] * ai;
                for (acc, &aj) in out.iter_mut().zip(row) {
                    *acc += wi * aj;
                }
                r[0] += ai * resid[k][0];
                r[1] += ai * resid[k][1];
            }
        }
        let lhs = DMatrix::from_fn(g2, g2, |i, j| {
            ata[i * g2 + j] + if i == j { lambda } else { 0.0 }
        });
        let rhs = DMatrix::from_fn(g2, 2, |r, c| {
            atr[r][c] + lambda * f64::from(prior[r * 2 + c])
        });
        solve_regularised(lhs, &rhs, "TPS design fit")
    }
}

/// The regularised normal equations `lhs θ = rhs` (g² × g², g² × 2) of both fits, solved by Cholesky, as θ's
/// layout in f32; `what` names the fit in the typed errors.
fn solve_regularised(lhs: DMatrix<f64>, rhs: &DMatrix<f64>, what: &str) -> Result<Vec<f32>> {
    let theta = lhs
        .cholesky()
        .ok_or_else(|| {
            Error::invalid(format!(
                "{what}: the regularised system is not positive definite"
            ))
        })?
        .solve(rhs);
    if theta.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(format!("{what}: non-finite displacements")));
    }
    Ok((0..theta.nrows())
        .flat_map(|r| [theta[(r, 0)] as f32, theta[(r, 1)] as f32])
        .collect())
}
