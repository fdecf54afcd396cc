//! Per-step 2×2 residual shapes in the heading frame (not a plugin), shared by
//! `ellipse` and `modes` with `shape: ellipse` (SPEC §4).
//!
//! For every validation sample i and step j the top mode's residual e_ij is turned
//! into the sample's heading frame (last observed velocity; the world frame below the
//! speed floor) and divided by the estimator's sigma_ij: z_ij = Rᵢᵀ e_ij / sigma_ij.
//! S_j is the second moment mean_i z zᵀ (about 0, not the mean: the region is centred
//! on the mode, so a bias must widen it), shrunk towards its isotropic part,
//! S ← (1 − λ) S + λ (tr S / 2) I, which keeps it invertible unless every residual is
//! 0; a floor of 1e-6 · tr S / 2 on the diagonal covers λ = 0 with residuals on a line,
//! and S = I when there is nothing to fit. S_j is then divided by sqrt(det S_j), so it
//! carries the step's orientation and aspect ratio only: its size is the `horizon`
//! option's business (flat: one size for all steps; fitted: s_j = the RMS of the
//! Mahalanobis norm, which with det S_j = 1 gives the same regions as the unnormalised
//! second moment would).
use super::common::{heading, norm, to_frame, Keys};
use cuqds_contract::{PluginResult, StreamView};

/// The shape P_j (det 1) of one step through its Cholesky factor P = L Lᵀ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepShape {
    /// P = [[p00, p01], [p01, p11]].
    pub p: [f64; 3],
    l00: f64,
    l10: f64,
    l11: f64,
}

impl StepShape {
    /// The identity (a disc).
    pub const ROUND: StepShape = StepShape {
        p: [1.0, 0.0, 1.0],
        l00: 1.0,
        l10: 0.0,
        l11: 1.0,
    };

    /// From a 2×2 second moment [m00, m01, m11]: shrink, floor, normalise to det 1.
    pub fn from_moment(m: [f64; 3], shrinkage: f64) -> Self {
        let half_tr = 0.5 * (m[0] + m[2]);
        if !(half_tr > 0.0 && half_tr.is_finite() && m[1].is_finite()) {
            return Self::ROUND;
        }
        let floor = 1e-6 * half_tr;
        let lam = shrinkage;
        let a = (1.0 - lam) * m[0] + lam * half_tr + floor;
        let b = (1.0 - lam) * m[1];
        let c = (1.0 - lam) * m[2] + lam * half_tr + floor;
        let det = a * c - b * b;
        if det.is_nan() || det <= 0.0 {
            return Self::ROUND;
        }
        let k = 1.0 / det.sqrt();
        let p = [a * k, b * k, c * k];
        let l00 = p[0].sqrt();
        let l10 = p[1] / l00;
        let l11 = (p[2] - l10 * l10).max(f64::MIN_POSITIVE).sqrt();
        StepShape { p, l00, l10, l11 }
    }

    /// L⁻¹ z: heading-frame coordinates whitened (‖L⁻¹ z‖² = zᵀ P⁻¹ z).
    #[inline]
    pub fn whiten(&self, z0: f64, z1: f64) -> (f64, f64) {
        let w0 = z0 / self.l00;
        (w0, (z1 - self.l10 * w0) / self.l11)
    }

    /// sqrt(zᵀ P⁻¹ z).
    #[inline]
    pub fn norm(&self, z0: f64, z1: f64) -> f64 {
        let (w0, w1) = self.whiten(z0, z1);
        norm(w0, w1)
    }

    /// sqrt(det P) (1 up to rounding; kept so that the area formula reads as SPEC §4).
    #[inline]
    pub fn sqrt_det(&self) -> f64 {
        self.l00 * self.l11
    }

    /// Square roots of the eigenvalues of P (major first) and the angle of the major
    /// axis in the heading frame: the ellipse zᵀP⁻¹z ≤ ρ² has semi-axes ρ·sqrt(λ).
    pub fn axes(&self) -> ([f64; 2], f64) {
        let [a, b, c] = self.p;
        let mid = 0.5 * (a + c);
        let rad = (0.5 * (a - c)).hypot(b);
        let angle = 0.5 * (2.0 * b).atan2(a - c);
        (
            [(mid + rad).max(0.0).sqrt(), (mid - rad).max(0.0).sqrt()],
            angle,
        )
    }
}

/// `S_j` for every step, fitted on the validation stream (see the module docs); an
/// empty stream is an error naming `path`.
pub fn fit_shapes(
    val: &StreamView,
    keys: &Keys,
    path: String,
    shrinkage: f64,
    speed_floor: f64,
) -> PluginResult<Vec<StepShape>> {
    keys.need_validation(val, path, "the per-step covariances S_j are fitted")?;
    let j_len = val.pred_len();
    let mut m = vec![[0.0f64; 3]; j_len];
    let mut n = vec![0usize; j_len];
    for i in 0..val.len() {
        let s = val.sample(i);
        let (mode, truth) = (s.top_mode(), val.truth(i));
        let frame = heading(&s, speed_floor);
        for j in 0..j_len {
            let sig = s.sigma_at(j);
            let (z0, z1) = to_frame(
                frame,
                (truth[2 * j] - mode[2 * j]) / sig,
                (truth[2 * j + 1] - mode[2 * j + 1]) / sig,
            );
            if z0.is_finite() && z1.is_finite() {
                m[j][0] += z0 * z0;
                m[j][1] += z0 * z1;
                m[j][2] += z1 * z1;
                n[j] += 1;
            }
        }
    }
    Ok(m.iter()
        .zip(&n)
        .map(|(mj, &nj)| {
            let k = 1.0 / nj.max(1) as f64;
            StepShape::from_moment([mj[0] * k, mj[1] * k, mj[2] * k], shrinkage)
        })
        .collect())
}

/// The whitened error ‖L⁻¹ Rᵀ e‖ / sigma of a world-frame residual e = (ex, ey).
#[inline]
pub fn mahalanobis(shape: &StepShape, frame: (f64, f64), ex: f64, ey: f64, sigma: f64) -> f64 {
    let (z0, z1) = to_frame(frame, ex, ey);
    shape.norm(z0, z1) / sigma
}

/// The residual truth_j − mode_j of step j.
#[inline]
pub fn residual(mode: &[f64], truth: &[f64], j: usize) -> (f64, f64) {
    (
        truth[2 * j] - mode[2 * j],
        truth[2 * j + 1] - mode[2 * j + 1],
    )
}

/// The shape of step j (a disc past the fitted horizon, which the harness never asks).
#[inline]
pub fn shape_at(shapes: &[StepShape], j: usize) -> &StepShape {
    shapes.get(j).unwrap_or(&StepShape::ROUND)
}

/// Fit-report entries `S_j.00`, `S_j.01`, `S_j.11` of every step.
pub fn report(shapes: &[StepShape], out: &mut Vec<(String, f64)>) {
    for (j, s) in shapes.iter().enumerate() {
        out.push((format!("S_{j}.00"), s.p[0]));
        out.push((format!("S_{j}.01"), s.p[1]));
        out.push((format!("S_{j}.11"), s.p[2]));
    }
}

/// The ellipse of one step in the sample's frame at radius ρ (whitened units times
/// sigma): centre, semi-axes and world angle.
pub fn ellipse_shape(
    shape: &StepShape,
    frame: (f64, f64),
    centre: [f64; 2],
    rho: f64,
) -> cuqds_contract::Shape {
    let (axes, local) = shape.axes();
    cuqds_contract::Shape::Ellipse {
        centre,
        semi: [rho * axes[0], rho * axes[1]],
        angle: frame.1.atan2(frame.0) + local,
    }
}
