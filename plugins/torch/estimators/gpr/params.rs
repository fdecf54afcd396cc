//! `gpr`'s parameters: the YAML options with their checks, and [`Resolved`], the
//! options after the variant has filled in what the config left out — the only form
//! the runtime reads (module docs of [`super`]).
use cuqds_contract::Checker;
use cuqds_contract_torch::train::ModelGrad;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// The paper's L2 (module docs): the published method.
    Paper,
    /// L2 on the test-time predictive variance.
    Consistent,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Inducing {
    Pca,
    Kmeans,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Standardise {
    /// Each history by its own mean and std along time, per coordinate (the paper's).
    PerSample,
    /// Each flattened feature by the training set's mean and std.
    Global,
    None,
}

/// How L2 reduces over the J·D coordinates of a residual.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    /// Summed (the paper's NLL): per coordinate ~J·D times L1's pull.
    Sum,
    /// Averaged: the NLL per coordinate.
    Mean,
}

/// Where the kernel parameters are fitted after the base model is final.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Refit {
    /// Joint training's values (or the post-hoc fit on training residuals) are kept.
    None,
    /// Re-fit on the final model's validation residuals (held out from training).
    Validation,
}

/// The kernel parameters' optimiser in joint training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KernelOptimiser {
    /// The model's optimiser, schedule and weight decay (the paper's joint training).
    Shared,
    /// Adam at `kernel_lr`, constant, no weight decay.
    Own,
}

/// The noise term of the predictive variance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Noise {
    /// One sigma_eps² (per future step with `per_step`), the paper's.
    Constant,
    /// Heteroscedastic: sigma_eps² · exp(w · s(x)), w learnt (starts at 0).
    Scale,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub variant: Variant,
    pub inducing: Inducing,
    /// M, the number of inducing variables (`pca`: capped at the input width).
    pub inducing_points: usize,
    pub standardise: Standardise,
    /// Added to the std in standardisation (metres).
    pub std_eps: f64,
    /// Add sigma_eps² to the test-time variance (`consistent` always does: its L2 is
    /// fitted on that variance).
    pub predictive_noise: bool,
    /// One (l1, sigma_eps) per future step: sigma_j.
    pub per_step: bool,
    /// Lower clamp of the test-time variance.
    pub variance_floor: f64,
    /// Floor added after softplus to l1, l2 and sigma_eps.
    pub param_floor: f64,
    /// Optimiser steps on the kernel parameters in a post-hoc fit or refit (0 = keep
    /// the data-driven initialisation).
    pub fit_steps: usize,
    pub fit_lr: f64,
    pub fit_batch: usize,
    /// Training samples used for PCA / k-means, initialisation and fitting (a
    /// deterministic subsample when the split is larger).
    pub fit_samples: usize,
    // Options whose `null` means "the variant's value" (`Params::resolved`).
    pub l2_reduction: Option<Reduction>,
    pub model_grad: Option<ModelGrad>,
    pub refit: Option<Refit>,
    pub optimiser: Option<KernelOptimiser>,
    /// Learning rate of `optimiser: own`.
    pub kernel_lr: Option<f64>,
    /// The variance floor relative to l1² (per future step with `per_step`).
    pub relative_floor: Option<f64>,
    /// Drop PCA components whose eigenvalue is below this share of the largest.
    pub pca_min_eigen: Option<f64>,
    pub scale_features: Option<bool>,
    /// The observation noise: `constant` sigma_eps², or `scale`, sigma_eps² ·
    /// exp(w · s(x)) on the standardised scale features s (needs `scale_features`).
    pub noise: Option<Noise>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            variant: Variant::Consistent,
            inducing: Inducing::Pca,
            inducing_points: 32,
            standardise: Standardise::PerSample,
            std_eps: 1e-3,
            predictive_noise: false,
            per_step: false,
            variance_floor: 1e-9,
            param_floor: 1e-4,
            fit_steps: 300,
            fit_lr: 0.05,
            fit_batch: 1024,
            fit_samples: 20_000,
            l2_reduction: None,
            model_grad: None,
            refit: None,
            optimiser: None,
            kernel_lr: None,
            relative_floor: None,
            pca_min_eigen: None,
            scale_features: None,
            noise: None,
        }
    }
}

/// Every option, after the variant has filled in what the config left out: what the
/// estimator holds and reads at run time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resolved {
    pub variant: Variant,
    pub inducing: Inducing,
    pub inducing_points: usize,
    pub standardise: Standardise,
    pub std_eps: f64,
    pub per_step: bool,
    pub variance_floor: f64,
    pub param_floor: f64,
    pub fit_steps: usize,
    pub fit_lr: f64,
    pub fit_batch: usize,
    pub fit_samples: usize,
    pub l2_reduction: Reduction,
    pub model_grad: ModelGrad,
    pub refit: Refit,
    pub optimiser: KernelOptimiser,
    pub kernel_lr: f64,
    pub relative_floor: f64,
    pub pca_min_eigen: f64,
    pub scale_features: bool,
    pub noise: Noise,
    /// sigma_eps² is part of the test-time variance.
    pub predictive_noise: bool,
}

/// `variant: consistent`'s noise model (the study's choice).
const NOISE_CONSISTENT: Noise = Noise::Scale;

impl Params {
    /// Check every option (errors name the key), then resolve them.
    pub fn checked(&self, mut c: Checker) -> Result<Resolved, cuqds_contract::Problems> {
        c.at_least("inducing_points", self.inducing_points, 1);
        c.positive("variance_floor", self.variance_floor);
        c.positive("param_floor", self.param_floor);
        c.positive("std_eps", self.std_eps);
        c.positive("fit_lr", self.fit_lr);
        c.at_least("fit_batch", self.fit_batch, 1);
        c.at_least("fit_samples", self.fit_samples, 2);
        if let Some(lr) = self.kernel_lr {
            c.positive("kernel_lr", lr);
        }
        let unit = "a number in [0, 1)";
        if let Some(f) = self.relative_floor {
            c.require("relative_floor", (0.0..1.0).contains(&f), unit, f);
        }
        if let Some(t) = self.pca_min_eigen {
            c.require("pca_min_eigen", (0.0..1.0).contains(&t), unit, t);
        }
        let r = self.resolved();
        c.require(
            "noise",
            r.noise == Noise::Constant || r.scale_features,
            "`constant` unless `scale_features: true` (`scale` reads the scale features)",
            "scale",
        );
        c.require(
            "noise",
            r.noise == Noise::Constant || self.variant == Variant::Consistent,
            "`constant` with `variant: paper` (its L2 has no place for it)",
            "scale",
        );
        c.finish()?;
        Ok(r)
    }

    /// `variant: paper` fills in the published method (sum, top mode, no refit, the
    /// model's optimiser, no extra floor, every PCA component, no scale features);
    /// `variant: consistent` the choices of the study (`docs/uq-study.md`).
    pub fn resolved(&self) -> Resolved {
        let (red, grad, refit, opt, rel, eig, scale) = match self.variant {
            Variant::Paper => (
                Reduction::Sum,
                ModelGrad::Top,
                Refit::None,
                KernelOptimiser::Shared,
                0.0,
                0.0,
                false,
            ),
            Variant::Consistent => (
                Reduction::Mean,
                ModelGrad::Top,
                Refit::Validation,
                KernelOptimiser::Own,
                1e-3,
                1e-6,
                true,
            ),
        };
        let scale_features = self.scale_features.unwrap_or(scale);
        // The heteroscedastic noise reads the scale features: without them the
        // consistent default falls back to a constant noise.
        let default_noise = if self.variant == Variant::Consistent && scale_features {
            NOISE_CONSISTENT
        } else {
            Noise::Constant
        };
        Resolved {
            variant: self.variant,
            inducing: self.inducing,
            inducing_points: self.inducing_points,
            standardise: self.standardise,
            std_eps: self.std_eps,
            per_step: self.per_step,
            variance_floor: self.variance_floor,
            param_floor: self.param_floor,
            fit_steps: self.fit_steps,
            fit_lr: self.fit_lr,
            fit_batch: self.fit_batch,
            fit_samples: self.fit_samples,
            l2_reduction: self.l2_reduction.unwrap_or(red),
            model_grad: self.model_grad.unwrap_or(grad),
            refit: self.refit.unwrap_or(refit),
            optimiser: self.optimiser.unwrap_or(opt),
            kernel_lr: self.kernel_lr.unwrap_or(0.01),
            relative_floor: self.relative_floor.unwrap_or(rel),
            pca_min_eigen: self.pca_min_eigen.unwrap_or(eig),
            scale_features,
            noise: self.noise.unwrap_or(default_noise),
            predictive_noise: self.predictive_noise || self.variant == Variant::Consistent,
        }
    }
}
