//! `gpr`: the CUQDS Gaussian-process uncertainty estimator (paper section "Gaussian
//! Process Regression Module"; SPEC §5), in two variants.
//!
//! * Kernel k(x, x') = l1² exp(−‖x − x'‖² / (2 l2²)) on flattened, standardised
//!   histories; l1, l2 and sigma_eps are kept positive as softplus(raw) + floor. With
//!   `scale_features`, two globally standardised features the per-sample
//!   standardisation removes — log of the last displacement (speed) and log of the
//!   mean second difference (roughness) — join the input with their own lengthscale
//!   l3: k = l1² exp(−‖x_a − x'_a‖²/(2 l2²) − ‖s − s'‖²/(2 l3²)).
//! * Inducing variables: PCA of the training inputs — the F×F covariance, never an
//!   N×N matrix — v_i = sqrt(λ_i) u_i for the top M eigenpairs (M ≤ F), optionally
//!   without the components whose eigenvalue is below `pca_min_eigen`·λ_max
//!   (per-sample standardisation makes two of them exactly zero: inducing points at
//!   the centre that carry no x-dependent information); or k-means centroids
//!   (`inducing: kmeans`, any M).
//! * Test-time variance: sigma² = k(x,x) − K_xM [K_MM + sigma_eps² I]⁻¹ K_Mx via an f64
//!   Cholesky factor, cached until the parameters change; retried with growing jitter
//!   if it fails; clamped at max(`variance_floor`, `relative_floor`·l1²).
//! * Training loss L2, a Gaussian NLL of the top mode's residual e over its J·D
//!   coordinates, L2 = mean_i [e_i·e_i/(2 v_i) + (JD/2) log v_i + (JD/2) log 2π]
//!   (`l2_reduction: mean` divides it by J·D, so that per coordinate it weighs like L1):
//!   - `variant: paper` — v_i = l1² mean_j r(x_i, v_j) + sigma_eps², the paper's form.
//!     It rises near the inducing points while the test-time variance falls there, so
//!     L2 does not determine the test-time scale (SPEC §5);
//!   - `variant: consistent` — v_i = sigma²(x_i) + sigma_eps², the very predictive
//!     variance used at test time (with predictive noise), through a differentiable f64
//!     Cholesky of K_MM + sigma_eps² I (+ the jitter it needs).
//! * In joint training e keeps the base model's graph (`model_grad` says which mode
//!   L2 is computed on and reaches); otherwise `fit` minimises L2 over the kernel
//!   parameters alone, on the fixed model's training residuals. `refit: validation`
//!   then re-fits them on the final model's validation residuals (held out from
//!   training).
//! * `per_step`: separate (l1, sigma_eps) per future step, giving sigma_j.
//! * `noise: scale` (consistent only; needs `scale_features`): a heteroscedastic
//!   observation noise sigma_eps² · exp(w · s(x)) on the standardised scale features s,
//!   w learnt from 0, in the predictive variance (training and test alike). K_MM keeps
//!   the homoscedastic sigma_eps². The GP's posterior variance says where the inputs
//!   are rare; this term says where the outcome is noisy, which a stationary kernel
//!   cannot express.
//!
//! Options left out (`null`) take the variant's value: `variant: paper` alone is the
//! estimator exactly as published (and as this harness had it before issue 12, pinned
//! bit for bit by a test); `variant: consistent` alone is the configuration the study
//! in `docs/uq-study.md` chose. [`Params::resolved`] lists both.
//!
//! The parts: [`params`] (options, checks, the variant's defaults), [`features`] (the
//! inputs: standardisation and scale features), [`inducing`] (PCA, k-means),
//! [`kernel`] (kernel, noise model, the posterior variance), [`loss`] (L2 and the
//! joint-training hook), [`fit_report`] (what `fit` measured); this file holds the
//! estimator: preparation, the post-hoc fit and refit, and sigma.
use crate::estimators::residuals::{rows, top_mode_residuals};
use cuqds_contract::{
    defaults, BaseModel, Estimator, Plugin, PluginError, PluginResult, Predictions, Sigmas,
    Trajectories, D,
};
use cuqds_contract_torch::torch_error;
use cuqds_contract_torch::train::JointLoss;
use cuqds_contract_torch::TorchEstimator;
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

pub mod features;
pub mod fit_report;
pub mod inducing;
pub mod kernel;
pub mod loss;
pub mod params;

pub use features::{raw_scale_features, standardise, Features};
pub use inducing::{pca_inducing, pca_inducing_filtered};
pub use kernel::{gp_variance, robust_cholesky, GprKernel};
pub use params::{
    Inducing, KernelOptimiser, Noise, Params, Reduction, Refit, Resolved, Standardise, Variant,
};

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary: "CUQDS Gaussian process regression (variant paper | consistent): RBF kernel, PCA inducing variables, f64 Cholesky variance",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let r = p.checked(ctx.checker())?;
        Ok(Box::new(Gpr::resolved(r, ctx.seed)))
    },
};

/// A tensor's values as f64, flattened, on the CPU.
fn f64s(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(
        t.to_kind(Kind::Double)
            .flatten(0, -1)
            .to_device(Device::Cpu),
    )
    .unwrap_or_default()
}

/// A deterministic, evenly spaced subsample of at most `max` of `n` indices.
fn subsample(n: usize, max: usize) -> Vec<usize> {
    let k = n.min(max);
    (0..k).map(|i| i * n / k).collect()
}

pub struct Gpr {
    r: Resolved,
    seed: u64,
    /// omega (raw l1, l2, sigma_eps, l3, w), f64; checkpointed by the trainer in joint
    /// training.
    vs: nn::VarStore,
    features: Features,
    kernel: Option<GprKernel>,
    /// The trainer trained the kernel jointly with the base model, or loaded it so
    /// trained (`JointLoss::finish`): `fit` then keeps it.
    trained_jointly: bool,
    /// What `fit` measured (`Estimator::fit_report`).
    report: Vec<(String, f64)>,
}

impl Gpr {
    pub fn new(p: Params, seed: u64) -> Self {
        Self::resolved(p.resolved(), seed)
    }

    /// The estimator for resolved (and checked) options.
    pub fn resolved(r: Resolved, seed: u64) -> Self {
        Self {
            r,
            seed,
            vs: nn::VarStore::new(Device::Cpu),
            features: Features::new(&r),
            kernel: None,
            trained_jointly: false,
            report: Vec::new(),
        }
    }

    pub fn kernel(&self) -> Option<&GprKernel> {
        self.kernel.as_ref()
    }

    /// The standardised inputs of `data`, `[N, F]` f64 on the var store's device.
    pub fn inputs(&self, data: &Trajectories) -> Tensor {
        self.features.of(data, self.vs.device())
    }

    /// Input statistics, inducing variables, data-driven initial parameters and the
    /// kernel's var store, from training inputs and residuals of the base model.
    pub fn prepare(&mut self, train: &Trajectories, residuals: &[f64]) -> PluginResult<()> {
        let jd = train.pred_len * D;
        let idx = subsample(train.len(), self.r.fit_samples);
        let sub = train.select(&idx);
        self.features.fit(&sub);
        let x = self.inputs(&sub);
        let inducing = inducing::inducing_variables(&x, &self.r, self.seed);
        let mut vs = nn::VarStore::new(self.vs.device());
        let res = rows(residuals, &idx, jd);
        let kernel = GprKernel::initialise(&mut vs, &x, inducing, &res, train.pred_len, &self.r);
        self.vs = vs;
        self.kernel = Some(kernel);
        self.trained_jointly = false;
        Ok(())
    }

    /// Minimise L2 over the kernel parameters alone (base model fixed), on `data`'s
    /// residuals.
    fn optimise(&mut self, data: &Trajectories, residuals: &[f64]) -> PluginResult<()> {
        let Some(k) = &self.kernel else { return Ok(()) };
        if self.r.fit_steps == 0 {
            return Ok(());
        }
        let idx = subsample(data.len(), self.r.fit_samples);
        let n = idx.len();
        let x = self.inputs(&data.select(&idx));
        let (j, b) = (data.pred_len, self.r.fit_batch.min(n));
        let e = Tensor::from_slice(&rows(residuals, &idx, j * D))
            .view([n as i64, j as i64, D as i64])
            .to_device(self.vs.device());
        let mut opt = nn::Adam::default()
            .build(&self.vs, self.r.fit_lr)
            .map_err(torch_error)?;
        let mut start = 0usize;
        for _ in 0..self.r.fit_steps {
            // Sequential minibatches over the fixed subsample: deterministic.
            let ids: Vec<i64> = (0..b).map(|t| ((start + t) % n) as i64).collect();
            let ids = Tensor::from_slice(&ids).to_device(self.vs.device());
            start = (start + b) % n;
            let loss = k.loss(&x.index_select(0, &ids), &e.index_select(0, &ids))?;
            opt.backward_step(&loss);
        }
        k.invalidate();
        Ok(())
    }

    /// sigma² `[N, P]` for standardised inputs (the cached test-time factor).
    pub fn variance(&self, x: &Tensor) -> PluginResult<Tensor> {
        self.kernel
            .as_ref()
            .ok_or_else(|| PluginError::runtime("gpr: sigma requested before fit"))?
            .variance(x, false)
    }

    /// The fit report: the kernel's parameters, raw sigma on the validation stream
    /// (`val`: data, predictions, residuals) and the test-time jitter.
    fn measure(&mut self, val: Option<(&Trajectories, &Predictions, &[f64])>) -> PluginResult<()> {
        let Some(k) = &self.kernel else { return Ok(()) };
        let mut r = fit_report::kernel_report(k);
        if let Some((val, preds, res)) = val {
            let sigma = self.sigma(val, preds)?.expect("gpr always gives sigma");
            r.extend(fit_report::validation_report(&sigma, res, val.pred_len));
        }
        if let Some(jitter) = self.kernel.as_ref().and_then(GprKernel::test_jitter) {
            r.push(("jitter_test".to_string(), jitter));
        }
        self.report = r;
        Ok(())
    }
}

impl Estimator for Gpr {
    fn fit(
        &mut self,
        train: &Trajectories,
        val: &Trajectories,
        model: &dyn BaseModel,
    ) -> PluginResult<()> {
        match (&self.kernel, self.trained_jointly) {
            (Some(k), true) => k.invalidate(),
            _ => {
                let preds = model.predict(train)?;
                let res = top_mode_residuals(train, &preds);
                self.prepare(train, &res)?;
                self.optimise(train, &res)?;
            }
        }
        if val.is_empty() {
            return self.measure(None);
        }
        let preds = model.predict(val)?;
        let res = top_mode_residuals(val, &preds);
        if self.r.refit == Refit::Validation {
            self.optimise(val, &res)?;
        }
        self.measure(Some((val, &preds, &res)))
    }

    fn sigma(&self, data: &Trajectories, _preds: &Predictions) -> PluginResult<Option<Sigmas>> {
        let var = self.variance(&self.inputs(data))?;
        let per = var.size()[1] as usize;
        Ok(Some(Sigmas {
            per_sample: per,
            values: f64s(&var.sqrt()),
        }))
    }

    fn fit_report(&self) -> Vec<(String, f64)> {
        self.report.clone()
    }
}

impl TorchEstimator for Gpr {
    fn joint(&mut self) -> Option<&mut dyn JointLoss> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{golden_data, stream, Stay};
    use super::*;
    use crate::estimators::residuals::magnitude;
    use proptest::prelude::*;

    /// The 50 sigmas of `paper_variant_sigma_is_pinned`, recorded on an AVX2 machine
    /// (AMD EPYC, libtorch 2.13.0's default dispatch). Until 2026-12 the test pinned
    /// an FNV hash of their bits, recorded on another machine; it failed on this one.
    /// libtorch and MKL pick their kernels by CPU, and the last bits follow: on one
    /// machine, `ATEN_CPU_CAPABILITY=default` and `MKL_CBWR=COMPATIBLE` moved these
    /// values by at most 2e-15 relative. The test allows 1e-12, a thousand times that
    /// and far below any change to the method.
    #[rustfmt::skip]
    const GOLDEN_PAPER_SIGMA: [f64; 50] = [
        1.343241799316578, 1.524714218071063, 1.5313689256270298, 1.522639488330475,
        1.328709534908943, 1.532044699844693, 1.5723806518900023, 1.3445373244555856,
        1.5251876586997757, 1.5319670843182747, 1.5318922040314875, 1.530691965827194,
        1.344181908177606, 1.344639281758946, 1.3445263428428142, 1.5224624475402282,
        1.5299297141320407, 1.5237262612251166, 1.5316809908872673, 1.5300785104048884,
        1.344189699416211, 1.328420059660076, 1.5318832695211435, 1.5251814454972952,
        1.3443656723978556, 1.531902309742292, 1.3428914119463617, 1.344559572863852,
        1.328215674416777, 1.328491423879476, 1.523418489794409, 1.5204239056175346,
        1.5238862342678523, 1.5316786835421206, 1.3447302851932303, 1.5234187700044126,
        1.3446144179226245, 1.3442402714491093, 1.3517364528935472, 1.3282513313311015,
        1.3284746699593228, 1.524295009595365, 1.3277113393132245, 1.5249109354706867,
        1.3286773474490026, 1.3419462420565527, 1.3284895906043408, 1.5309201297167676,
        1.3325261706686193, 1.3283231727433837,
    ];
    const GOLDEN_TOLERANCE: f64 = 1e-12;

    /// `variant: paper` is the estimator as it was before the consistent variant was
    /// added (issue 12): its post-hoc fit and sigma are pinned to the last bits that
    /// the CPU's kernels leave alone (see [`GOLDEN_PAPER_SIGMA`]).
    #[test]
    fn paper_variant_sigma_is_pinned() {
        tch::set_num_threads(1);
        let (train, test) = (golden_data(600), golden_data(50));
        let paper = Params {
            variant: Variant::Paper,
            ..Params::default()
        };
        let mut g = Gpr::new(paper, 3);
        g.fit(&train, &golden_data(0), &Stay).unwrap();
        let s = g
            .sigma(&test, &Stay.predict(&test).unwrap())
            .unwrap()
            .unwrap();
        println!("paper sigma {:?}", &s.values);
        assert_eq!(s.values.len(), GOLDEN_PAPER_SIGMA.len());
        let worst = s
            .values
            .iter()
            .zip(GOLDEN_PAPER_SIGMA)
            .map(|(v, g)| (v - g).abs() / g)
            .fold(0.0, f64::max);
        assert!(
            worst <= GOLDEN_TOLERANCE,
            "paper sigma moved by {worst:e} relative (allowed {GOLDEN_TOLERANCE:e})"
        );
    }

    fn consistent(per_step: bool, scale: bool) -> Params {
        Params {
            variant: Variant::Consistent,
            per_step,
            scale_features: Some(scale),
            ..Params::default()
        }
    }

    /// A consistent gpr prepared on `data` (not optimised) with raw parameters
    /// overwritten by `raw` = (l1, l2, eps, l3), each broadcast to its shape.
    fn prepared(p: Params, data: &Trajectories, raw: [f64; 4]) -> Gpr {
        let mut g = Gpr::new(p, 1);
        let res = top_mode_residuals(data, &Stay.predict(data).unwrap());
        g.prepare(data, &res).unwrap();
        let k = g.kernel.as_ref().unwrap();
        tch::no_grad(|| {
            let mut l3 = k.raw_l3.as_ref().map(Tensor::shallow_clone);
            for (t, v) in [&k.raw_l1, &k.raw_l2, &k.raw_eps]
                .into_iter()
                .zip(raw)
                .chain(l3.iter_mut().map(|t| (&*t, raw[3])))
            {
                let _ = t.shallow_clone().fill_(v);
            }
        });
        g
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, rng_seed: proptest::test_runner::RngSeed::Fixed(11), ..ProptestConfig::default() })]

        /// `variant: consistent` trains on the variance it predicts with: on the
        /// training inputs, L2's v_i equals the test-time sigma² (+ sigma_eps²).
        #[test]
        fn consistent_training_variance_is_the_test_variance(
            per_step in any::<bool>(), scale in any::<bool>(),
            raw in (-3.0f64..2.0, -1.0f64..2.0, -6.0f64..0.0, -1.0f64..2.0),
            w in (-1.0f64..1.0, -1.0f64..1.0),
        ) {
            let data = golden_data(120);
            let g = prepared(consistent(per_step, scale), &data, [raw.0, raw.1, raw.2, raw.3]);
            if let Some(nw) = &g.kernel.as_ref().unwrap().noise_w {
                tch::no_grad(|| nw.shallow_clone().copy_(&Tensor::from_slice(&[w.0, w.1])));
            }
            let x = g.inputs(&data);
            let train = g.kernel.as_ref().unwrap().variance(&x, true).unwrap().detach();
            let test = g.variance(&x).unwrap();
            prop_assert_eq!(train.size(), test.size());
            let (a, b) = (f64s(&train), f64s(&test));
            for (u, v) in a.iter().zip(&b) {
                prop_assert!((u - v).abs() <= 1e-9 * v.abs(), "train {u} vs test {v}");
            }
            // The minibatch inputs of joint training are the same features (one path).
            let h = Tensor::from_slice(&data.history).view([120, 8, 2]);
            let diff = (g.features.of_batch(&h) - &x).abs().max().double_value(&[]);
            prop_assert!(diff == 0.0, "batch inputs differ by {diff}");
        }
    }

    #[test]
    fn mean_reduction_is_the_sum_per_coordinate() {
        let data = golden_data(50);
        let res = top_mode_residuals(&data, &Stay.predict(&data).unwrap());
        let e = Tensor::from_slice(&res).view([50, 6, 2]);
        for variant in [Variant::Paper, Variant::Consistent] {
            let loss = |red| {
                let p = Params {
                    variant,
                    l2_reduction: Some(red),
                    ..Params::default()
                };
                let mut g = Gpr::new(p, 1);
                g.prepare(&data, &res).unwrap();
                g.kernel
                    .as_ref()
                    .unwrap()
                    .loss(&g.inputs(&data), &e)
                    .unwrap()
                    .double_value(&[])
            };
            let (sum, mean) = (loss(Reduction::Sum), loss(Reduction::Mean));
            assert!(
                (sum / 12.0 - mean).abs() <= 1e-12 * sum.abs(),
                "{variant:?}: {sum} / 12 vs {mean}"
            );
        }
    }

    #[test]
    fn pca_cut_drops_the_components_per_sample_standardisation_zeroes() {
        // Per-sample standardisation centres each coordinate's series: 2 of the 16
        // covariance eigenvalues are zero, the inducing points at the centre.
        let data = golden_data(300);
        let res = top_mode_residuals(&data, &Stay.predict(&data).unwrap());
        let m = |eig| {
            let mut g = Gpr::new(
                Params {
                    variant: Variant::Paper,
                    pca_min_eigen: Some(eig),
                    ..Params::default()
                },
                1,
            );
            g.prepare(&data, &res).unwrap();
            g.kernel.as_ref().unwrap().inducing.size()[0]
        };
        assert_eq!((m(0.0), m(1e-6)), (16, 14));
    }

    /// Spearman's rho by ranks (no ties in continuous test data).
    fn spearman(a: &[f64], b: &[f64]) -> f64 {
        let rank = |v: &[f64]| {
            let mut idx: Vec<usize> = (0..v.len()).collect();
            idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
            let mut r = vec![0.0; v.len()];
            for (k, &i) in idx.iter().enumerate() {
                r[i] = k as f64;
            }
            r
        };
        let (ra, rb) = (rank(a), rank(b));
        let n = a.len() as f64;
        let m = (n - 1.0) / 2.0;
        let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - m) * (y - m)).sum();
        let var: f64 = ra.iter().map(|x| (x - m) * (x - m)).sum();
        cov / var
    }

    /// The consistent variant fits the *size* of its raw sigma: trained on the variance
    /// it predicts with and re-fitted on held-out residuals, E z² ≈ 1 on new data of
    /// the same distribution, where the paper's L2 leaves the test-time scale to the
    /// initialisation (SPEC §5). Ranking the errors is another matter: a stationary
    /// GP's posterior variance grows where inputs are rare, which on this stream
    /// (uniform speeds, errors ∝ speed) is the *slow* end — with `noise: constant` the
    /// rank correlation is negative; the heteroscedastic noise on the scale features
    /// (`noise: scale`, the consistent default) finds the speed.
    #[test]
    fn consistent_variant_sigma_has_the_size_and_the_ranking_of_the_error() {
        tch::set_num_threads(1);
        let (train, val, test) = (stream(800, 21), stream(400, 22), stream(400, 23));
        let preds = Stay.predict(&test).unwrap();
        let res = top_mode_residuals(&test, &preds);
        let err: Vec<f64> = res.chunks_exact(12).map(magnitude).collect();
        let fitted = |p: Params| {
            let mut g = Gpr::new(p, 1);
            g.fit(&train, &val, &Stay).unwrap();
            let s = g.sigma(&test, &preds).unwrap().unwrap().values;
            let z2 = res
                .chunks_exact(12)
                .zip(&s)
                .map(|(e, s)| e.iter().map(|v| (v / s).powi(2)).sum::<f64>() / 12.0)
                .sum::<f64>()
                / s.len() as f64;
            (spearman(&s, &err), z2)
        };
        let (rho_s, z2_s) = fitted(Params {
            variant: Variant::Consistent,
            ..Params::default()
        });
        let (rho_c, z2_c) = fitted(Params {
            variant: Variant::Consistent,
            noise: Some(Noise::Constant),
            ..Params::default()
        });
        let (rho_p, z2_p) = fitted(Params {
            variant: Variant::Paper,
            ..Params::default()
        });
        println!("rho: consistent {rho_s:.3}, with constant noise {rho_c:.3}, paper {rho_p:.3}; E z²: {z2_s:.3}, {z2_c:.3}, {z2_p:.3}");
        for z2 in [z2_s, z2_c] {
            assert!((0.8..1.25).contains(&z2), "consistent: E z² = {z2}");
        }
        assert!(
            !(0.8..1.25).contains(&z2_p),
            "paper: E z² = {z2_p} (its scale is not fitted)"
        );
        assert!(
            rho_s > 0.8,
            "consistent with heteroscedastic noise: rank correlation {rho_s}"
        );
        assert!(
            rho_c < 0.2,
            "the posterior variance alone does not rank these errors: {rho_c}"
        );
    }

    #[test]
    fn heteroscedastic_noise_needs_the_consistent_variant_and_the_scale_features() {
        use cuqds_contract::{BuildCtx, PluginSpec};
        let build = |yaml: &str| {
            let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
            let ctx = BuildCtx::standalone("estimator");
            crate::ESTIMATORS
                .build(&spec, &ctx)
                .err()
                .map(|e| e.to_string())
        };
        assert_eq!(build("{name: gpr}"), None);
        assert_eq!(build("{name: gpr, params: {variant: paper}}"), None);
        // Without scale features the consistent default falls back to constant noise.
        assert_eq!(build("{name: gpr, params: {scale_features: false}}"), None);
        let e = build("{name: gpr, params: {scale_features: false, noise: scale}}").unwrap();
        assert!(
            e.contains("estimator.params.noise") && e.contains("scale_features: true"),
            "{e}"
        );
        let e = build("{name: gpr, params: {variant: paper, scale_features: true, noise: scale}}")
            .unwrap();
        assert!(
            e.contains("estimator.params.noise") && e.contains("variant: paper"),
            "{e}"
        );
    }

    #[test]
    fn kmeans_inducing_variables_give_a_finite_sigma() {
        let data = golden_data(200);
        let mut g = Gpr::new(
            Params {
                inducing: Inducing::Kmeans,
                inducing_points: 40,
                ..Params::default()
            },
            2,
        );
        g.fit(&data, &golden_data(0), &Stay).unwrap();
        // 40 centroids of the 18 input features (more than PCA's 18 components).
        assert_eq!(g.kernel.as_ref().unwrap().inducing.size(), [40, 18]);
        let s = g
            .sigma(&data, &Stay.predict(&data).unwrap())
            .unwrap()
            .unwrap();
        assert!(s.values.iter().all(|v| v.is_finite() && *v > 0.0));
    }
}
