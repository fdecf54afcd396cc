//! `gpr`'s inducing variables: PCA of the training inputs — the F×F covariance, never
//! an N×N matrix — v_i = sqrt(λ_i) u_i for the top M eigenpairs (M ≤ F), optionally
//! without the components whose eigenvalue is below `pca_min_eigen`·λ_max; or k-means
//! centroids (`inducing: kmeans`, any M).
use super::f64s;
use super::params::{Inducing, Resolved};
use cuqds_contract_torch::train::derive_seed;
use tch::{Device, Kind, Tensor};

/// The inducing variables `[M, F]` of the training inputs `x` `[n, F]`.
pub fn inducing_variables(x: &Tensor, r: &Resolved, seed: u64) -> Tensor {
    let (n, width) = (x.size()[0] as usize, x.size()[1] as usize);
    let m = r.inducing_points;
    match r.inducing {
        // PCA has at most F components: the default (32) is capped there so that
        // short histories (ETH/UCY: L·D = 16) work without configuration.
        Inducing::Pca => pca_inducing_filtered(x, m.min(width), r.pca_min_eigen),
        Inducing::Kmeans => {
            let m = m.min(n);
            // The models' k-means (k-means++ seeding, Lloyd), with its own seed stream.
            let seed = derive_seed(seed, "gpr-kmeans");
            let c = crate::models::nets::kmeans(&f64s(x), width, m, seed, 20);
            Tensor::from_slice(&c).view([m as i64, width as i64])
        }
    }
}

/// PCA of the rows of `x` `[N, F]` from the (F×F) covariance: the top `m` components
/// v_i = sqrt(λ_i) u_i `[m, F]`, largest first, and their eigenvalues λ_i.
fn pca_components(x: &Tensor, m: usize) -> (Tensor, Vec<f64>) {
    let n = x.size()[0].max(1) as f64;
    let xc = x - x.mean_dim(0, true, Kind::Double);
    let cov = xc.transpose(0, 1).matmul(&xc) / n;
    let (evals, evecs) = cov.linalg_eigh("L");
    // eigh sorts ascending: take the last m, largest first.
    let f = evals.size()[0];
    let idx = Tensor::arange_start_step(f - 1, f - 1 - m as i64, -1, (Kind::Int64, Device::Cpu));
    let lam = evals.index_select(0, &idx).clamp_min(0.0);
    let u = evecs.index_select(1, &idx); // [F, m]
    let v = (u * lam.sqrt().unsqueeze(0)).transpose(0, 1).contiguous();
    (v, f64s(&lam))
}

/// PCA inducing variables v_i = sqrt(λ_i) u_i, the top `m`.
pub fn pca_inducing(x: &Tensor, m: usize) -> Tensor {
    pca_components(x, m).0
}

/// PCA inducing variables without the components whose eigenvalue is below
/// `min_eigen`·λ_max (`min_eigen = 0` keeps all, as [`pca_inducing`]); at least one.
pub fn pca_inducing_filtered(x: &Tensor, m: usize, min_eigen: f64) -> Tensor {
    let (v, lam) = pca_components(x, m);
    if min_eigen <= 0.0 {
        return v;
    }
    let max = lam.first().copied().unwrap_or(0.0);
    let keep = lam
        .iter()
        .take_while(|&&l| l >= min_eigen * max && l > 0.0)
        .count()
        .max(1);
    v.narrow(0, 0, keep as i64).contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pca_inducing_spans_the_top_components() {
        // Data along the x axis with variance 4, y small: the first inducing vector is ±(2, 0).
        let rows: Vec<f64> = (0..400)
            .flat_map(|i| {
                [
                    if i % 2 == 0 { 2.0 } else { -2.0 },
                    if i % 4 < 2 { 0.1 } else { -0.1 },
                ]
            })
            .collect();
        let x = Tensor::from_slice(&rows).view([400, 2]);
        let v = f64s(&pca_inducing(&x, 2));
        assert!(
            (v[0].abs() - 2.0).abs() < 1e-9 && v[1].abs() < 1e-9,
            "{v:?}"
        );
        assert!((v[3].abs() - 0.1).abs() < 1e-9, "{v:?}");
    }
}
