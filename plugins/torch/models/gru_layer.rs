//! A one-layer, batch-first GRU whose CPU recurrence and backward pass are written by
//! hand (not a plugin; `gru` is built on it). Issue 25, item 2: `gru` trained at about
//! PyTorch's speed because both ran `at::gru`, whose backward is autograd's, step by
//! step: per time step a dozen element-wise kernels and their backward nodes, the
//! `cat` of the gate chunks and small copies, around two small matrix products.
//!
//! Here, on the CPU, the whole recurrence runs on the tensors' memory, outside
//! autograd, in f32 as before:
//!
//! * **forward**, per step: two matrix products give the input and hidden projections
//!   (into buffers of one step, which stay in the cache) and one fused loop (`kernel`)
//!   the gates and the new state. The tape keeps what the backward reads: the states,
//!   the gates and the n part of the hidden projection; nothing when no backward
//!   will run.
//! * **backward** ([`GruLayer::backward`]) walks the steps in reverse: one fused loop
//!   gives the gradients of the step's pre-activations, one product carries dh back
//!   (dh ← z ⊙ dh + dgates·W_hh), two products and two column sums add the step's
//!   share of the weight and bias gradients while those gradients are in the cache.
//!
//! At batch 512 a `[T, B, 3H]` tensor is 12 MB. The first version wrote the input
//! projections and the pre-activation gradients of all steps to such tensors and read
//! them back; keeping them to one step, in the cache, made a `gru` training epoch about
//! 10 % faster (docs/paper-matrix.md).
//!
//! The products are `matrixmultiply`'s sgemm (single-threaded, AVX2/FMA chosen at run
//! time). On the 2-core AMD sandbox, with one libtorch thread, MKL took 8.6 ms for the
//! input-weight gradient (`[3H, T·B] × [T·B, 3]`, T·B = 7,680) and 12 ms for the
//! hidden-weight one, against 1.2 ms and 6.0 ms here; the per-step products cost the
//! same in both (about 0.2 ms at B = 256, H = 64). For B = 256, T = 30, H = 64 the
//! first version's forward + backward took 36 ms against `at::gru`'s 51 ms; per step, σ, tanh
//! and the state update are one pass instead of a dozen kernels and their backward
//! nodes.
//!
//! The equations and the gate order (r, z, n) are PyTorch's `nn.GRU`:
//!
//! ```text
//! r = σ(W_ir x + b_ir + W_hr h + b_hr)      z = σ(W_iz x + b_iz + W_hz h + b_hz)
//! n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))      h' = (h − n) ⊙ z + n
//! ```
//!
//! The variables are those of `tch::nn::gru` (`weight_ih_l0`, `weight_hh_l0`,
//! `bias_ih_l0`, `bias_hh_l0`, created in that order with its initialisers), so
//! parameter counts, initial weights and checkpoints are unchanged. On any device but
//! the CPU the layer runs `at::gru` (cuDNN on a GPU) with autograd, as before.
//!
//! **How the hand-written backward joins autograd.** The forward returns a *leaf*
//! tensor holding the outputs; whatever the caller computes from it is recorded as
//! usual. After `loss.backward()` the leaf's gradient is dL/d(outputs); the layer then
//! computes the parameter gradients and dL/dh0 (and dL/dx when x needs one) by hand
//! and hands them to autograd through `Σ (v ⊙ dv).sum()` over those tensors, whose
//! backward adds exactly dv to each v's gradient and continues into h0's and x's
//! graphs (the decoder's h0 comes from the encoder). The owner calls
//! [`GruLayer::backward`] for its layers in reverse order of their forward calls —
//! `Network::after_backward` — which is a valid order because a layer's inputs exist
//! before it runs. A forward pass starts a new tape ([`GruLayer::forward`] with
//! `new_tape`), so a forward without a backward (a validation pass under grad mode)
//! leaves nothing behind for the next step.
//!
//! The results differ from `at::gru` in the last bits of f32 (other summation orders,
//! and this file's own `exp`, σ and tanh, within 1.5e-7 relative); the tests below
//! check outputs (1e-6) and every gradient (1e-5) against `at::gru` with autograd.
use std::cell::RefCell;
use tch::{nn, Device, Kind, Tensor};

/// The four variables of a one-layer GRU, and the tape of the current forward pass.
pub struct GruLayer {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: i64,
    tape: RefCell<Vec<Tape>>,
}

/// What one forward call keeps for its backward (all time-major, contiguous, f32).
struct Tape {
    /// The caller's input and initial state (their graphs receive dx and dh0).
    x: Tensor,
    h0: Tensor,
    /// `[T·B, I]` the input, time-major.
    xt: Tensor,
    /// `[T + 1, B, H]` the states, h0 first.
    hs: Tensor,
    /// `[T, B, 3H]` the gates r, z, n.
    gates: Tensor,
    /// `[T, B, H]` the n part of W_hh h + b_hh (the only part the backward needs).
    ghn: Tensor,
    /// `[T, B, H]` the leaf the caller's graph starts from.
    out: Tensor,
}

impl GruLayer {
    /// The variables `tch::nn::gru(vs, input, hidden, RNNConfig::default())` creates,
    /// under the same names, in the same order, with the same initialisers.
    pub fn new(vs: nn::Path, input: i64, hidden: i64) -> Self {
        let c = nn::RNNConfig::default();
        let g = 3 * hidden;
        let w_ih = vs.var("weight_ih_l0", &[g, input], c.w_ih_init);
        let w_hh = vs.var("weight_hh_l0", &[g, hidden], c.w_hh_init);
        let b_ih = vs.var(
            "bias_ih_l0",
            &[g],
            c.b_ih_init.expect("nn::gru's bias init"),
        );
        let b_hh = vs.var(
            "bias_hh_l0",
            &[g],
            c.b_hh_init.expect("nn::gru's bias init"),
        );
        Self {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            hidden,
            tape: RefCell::new(Vec::new()),
        }
    }

    fn weights(&self) -> [&Tensor; 4] {
        [&self.w_ih, &self.w_hh, &self.b_ih, &self.b_hh]
    }

    /// `[B, T, H]` the states after each step of `x` (`[B, T, I]`) from `h0`
    /// (`[B, H]`). `new_tape` drops what earlier forward calls recorded: pass it on the
    /// first call of a forward pass (every call, for a layer called once per pass).
    pub fn forward(&self, x: &Tensor, h0: &Tensor, new_tape: bool) -> Tensor {
        if new_tape {
            self.tape.borrow_mut().clear();
        }
        if x.device() != Device::Cpu || x.kind() != Kind::Float {
            let w: Vec<&Tensor> = self.weights().to_vec();
            let (out, _) = x.gru(&h0.unsqueeze(0), &w, true, 1, 0.0, true, false, true);
            return out;
        }
        let (b, t, i) = (x.size()[0], x.size()[1], x.size()[2]);
        let h = self.hidden;
        // Whether autograd would record this call: grad mode on and something to
        // differentiate (a probe op is the only way tch tells the mode).
        let record = (&self.b_hh.narrow(0, 0, 1) * 1.0).requires_grad()
            || ((x.requires_grad() || h0.requires_grad()) && grad_mode());
        let (states, tape) = tch::no_grad(|| {
            let opts = (Kind::Float, Device::Cpu);
            let xt = x.detach().transpose(0, 1).contiguous().view([t * b, i]);
            let hs = Tensor::empty([t + 1, b, h], opts);
            hs.get(0).copy_(&h0.detach().reshape([b, h]));
            // Per step, the projections go to buffers of one step, which stay in the
            // cache. Only what the backward reads is kept for all T steps, and only
            // when it will run; otherwise the gates and W_hn h + b_hn of a step are
            // written over by the next.
            let steps = if record { t } else { 1 };
            let gates = Tensor::empty([steps, b, 3 * h], opts);
            let ghn = Tensor::empty([steps, b, h], opts);
            let (gi, gh) = (
                Tensor::empty([b, 3 * h], opts),
                Tensor::empty([b, 3 * h], opts),
            );
            let w = self.contiguous_weights();
            let (b, t, i, h) = (b as usize, t as usize, i as usize, h as usize);
            // SAFETY: every tensor here is contiguous f32 on the CPU, owned by this
            // scope (or the layer's variables, which nothing writes meanwhile), and
            // no tensor op runs while the slices live.
            unsafe {
                let (w_ih, w_hh) = (f32s(&w[0]), f32s(&w[1]));
                let (b_ih, b_hh) = (f32s(&w[2]), f32s(&w[3]));
                let (gi, gh, gates, ghn, hs) = (
                    f32s_mut(&gi),
                    f32s_mut(&gh),
                    f32s_mut(&gates),
                    f32s_mut(&ghn),
                    f32s_mut(&hs),
                );
                let xt = f32s(&xt);
                let (row, step) = (b * h, b * 3 * h);
                for s in 0..t {
                    let (done, next) = hs.split_at_mut((s + 1) * row);
                    let prev = &done[s * row..];
                    // gi = x_s W_ih^T + b_ih, gh = h W_hh^T + b_hh.
                    let x = &xt[s * b * i..];
                    gemm_bias(b, i, 3 * h, x, (i, 1), w_ih, (1, i), b_ih, gi);
                    gemm_bias(b, h, 3 * h, prev, (h, 1), w_hh, (1, h), b_hh, gh);
                    let k = if record { s } else { 0 };
                    kernel::forward(
                        h,
                        gi,
                        gh,
                        prev,
                        &mut gates[k * step..(k + 1) * step],
                        &mut ghn[k * row..(k + 1) * row],
                        &mut next[..row],
                    );
                }
            }
            let states = hs.narrow(0, 1, t as i64);
            let tape = record.then(|| {
                let out = states.detach().set_requires_grad(true);
                Tape {
                    x: x.shallow_clone(),
                    h0: h0.shallow_clone(),
                    xt,
                    hs,
                    gates,
                    ghn,
                    out,
                }
            });
            (states, tape)
        });
        match tape {
            None => states.transpose(0, 1),
            Some(tape) => {
                let out = tape.out.transpose(0, 1);
                self.tape.borrow_mut().push(tape);
                out
            }
        }
    }

    /// The variables as contiguous tensors (they are; a copy only if not).
    fn contiguous_weights(&self) -> [Tensor; 4] {
        self.weights().map(|w| w.detach().contiguous())
    }

    /// Back-propagate the recorded forward calls, newest first, once autograd's
    /// backward has filled their output leaves' gradients (see the module docs).
    pub fn backward(&self) {
        let tapes: Vec<Tape> = self.tape.borrow_mut().drain(..).collect();
        for tape in tapes.iter().rev() {
            self.backward_one(tape);
        }
    }

    /// One tape: the reverse walk over the steps with the weight gradients, then the
    /// gradients handed to autograd.
    fn backward_one(&self, tp: &Tape) {
        let mut pairs: Vec<(Tensor, Tensor)> = Vec::new();
        tch::no_grad(|| {
            let wants_dx = tp.x.requires_grad();
            let (grads, dh0, dgi) = self.reverse_steps(tp, wants_dx);
            for (v, g) in self.weights().into_iter().zip(grads) {
                if v.requires_grad() {
                    pairs.push((v.shallow_clone(), g));
                }
            }
            if tp.h0.requires_grad() {
                pairs.push((tp.h0.shallow_clone(), dh0.reshape(tp.h0.size())));
            }
            if let Some(dgi) = dgi {
                let (t, b) = (tp.out.size()[0], tp.out.size()[1]);
                let dx = dgi
                    .view([t * b, -1])
                    .mm(&self.w_ih)
                    .view([t, b, -1])
                    .transpose(0, 1);
                pairs.push((tp.x.shallow_clone(), dx));
            }
        });
        if pairs.is_empty() {
            return;
        }
        // d/dv Σ (v ⊙ dv) = dv: autograd adds each gradient where it belongs.
        let surrogate = pairs
            .iter()
            .map(|(v, g)| (v * g).sum(Kind::Float))
            .reduce(|a, c| a + c)
            .expect("non-empty");
        surrogate.backward();
    }

    /// The steps in reverse, from the output leaf's gradient: dW_ih, dW_hh, db_ih,
    /// db_hh (accumulated step by step), dL/dh0 (`[B, H]`) and, when x needs a
    /// gradient, the input pre-activations' gradients of all steps (`[T, B, 3H]`).
    ///
    /// Per step: one fused loop gives the gradients of the input and hidden
    /// pre-activations; one product carries dh back (dh ← z ⊙ dh + dgh·W_hh) and two
    /// add the step's share of the weight gradients (dW += dG^T [x | h]), while dG is
    /// still in the cache, so no `[T, B, 3H]` gradient is written out.
    fn reverse_steps(&self, tp: &Tape, keep_dgi: bool) -> ([Tensor; 4], Tensor, Option<Tensor>) {
        let (t, b, h) = (tp.out.size()[0], tp.out.size()[1], self.hidden);
        let i = tp.xt.size()[1];
        let opts = (Kind::Float, Device::Cpu);
        let g = tp.out.grad();
        let dout = if g.defined() {
            g.contiguous()
        } else {
            Tensor::zeros([t, b, h], opts)
        };
        let grads = [
            Tensor::zeros([3 * h, i], opts),
            Tensor::zeros([3 * h, h], opts),
            Tensor::zeros([3 * h], opts),
            Tensor::zeros([3 * h], opts),
        ];
        let dgi = Tensor::empty([if keep_dgi { t } else { 1 }, b, 3 * h], opts);
        let dgh = Tensor::empty([b, 3 * h], opts);
        let (dh, spare) = (Tensor::zeros([b, h], opts), Tensor::empty([b, h], opts));
        let w_hh = self.w_hh.detach().contiguous();
        let (b, t, h, i) = (b as usize, t as usize, h as usize, i as usize);
        // SAFETY: as in `forward`.
        unsafe {
            let w_hh = f32s(&w_hh);
            let (dgi_all, dgh) = (f32s_mut(&dgi), f32s_mut(&dgh));
            let (dout, gates, ghn) = (f32s(&dout), f32s(&tp.gates), f32s(&tp.ghn));
            let (hs, xt) = (f32s(&tp.hs), f32s(&tp.xt));
            let [dw_ih, dw_hh, db_ih, db_hh] = grads.each_ref().map(|g| f32s_mut(g));
            let (mut dh, mut spare) = (f32s_mut(&dh), f32s_mut(&spare));
            let (row, step) = (b * h, b * 3 * h);
            for s in (0..t).rev() {
                let k = if keep_dgi { s } else { 0 };
                let dgi = &mut dgi_all[k * step..(k + 1) * step];
                let prev = &hs[s * row..(s + 1) * row];
                kernel::backward(
                    h,
                    &dout[s * row..(s + 1) * row],
                    dh,
                    &gates[s * step..(s + 1) * step],
                    &ghn[s * row..(s + 1) * row],
                    prev,
                    dgi,
                    dgh,
                    spare,
                );
                // dh(s − 1) = (z ⊙ dh, in `spare`) + dgh W_hh.
                gemm(b, 3 * h, h, dgh, (3 * h, 1), w_hh, (h, 1), 1.0, spare);
                std::mem::swap(&mut dh, &mut spare);
                let x = &xt[s * b * i..(s + 1) * b * i];
                gemm(3 * h, b, i, dgi, (1, 3 * h), x, (i, 1), 1.0, dw_ih);
                gemm(3 * h, b, h, dgh, (1, 3 * h), prev, (h, 1), 1.0, dw_hh);
                add_column_sums(dgi, 3 * h, db_ih);
                add_column_sums(dgh, 3 * h, db_hh);
            }
        }
        // Each step swapped the two buffers: after an odd number of steps dL/dh0 is in
        // `spare`'s tensor.
        let dh0 = if t % 2 == 1 { spare } else { dh };
        (grads, dh0, keep_dgi.then_some(dgi))
    }
}

/// C (m × n, row-major, contiguous) ← A B + beta C, with A m × k and B k × n given by
/// their (row, column) strides: `matrixmultiply`'s sgemm, single-threaded, with the
/// AVX2/FMA kernels it picks at run time (for these shapes about twice MKL's speed on
/// the 2-core AMD sandbox; MKL was slowest on the tall products of the weight
/// gradients).
#[allow(clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    sa: (usize, usize),
    b: &[f32],
    sb: (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    assert!(
        c.len() >= m * n
            && (m == 0
                || k == 0
                || (a.len() > (m - 1) * sa.0 + (k - 1) * sa.1
                    && b.len() > (k - 1) * sb.0 + (n - 1) * sb.1))
    );
    // SAFETY: the assertion keeps every index matrixmultiply reads or writes in bounds.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            sa.0 as isize,
            sa.1 as isize,
            b.as_ptr(),
            sb.0 as isize,
            sb.1 as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// [`gemm`] plus a bias row: C ← A B + bias (bias broadcast over the m rows).
#[allow(clippy::too_many_arguments)]
fn gemm_bias(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    sa: (usize, usize),
    b: &[f32],
    sb: (usize, usize),
    bias: &[f32],
    c: &mut [f32],
) {
    for row in c[..m * n].chunks_exact_mut(n) {
        row.copy_from_slice(&bias[..n]);
    }
    gemm(m, k, n, a, sa, b, sb, 1.0, c);
}

/// Adds the sums over the rows of a row-major `[rows, n]` matrix to `out`.
fn add_column_sums(a: &[f32], n: usize, out: &mut [f32]) {
    let out = &mut out[..n];
    for row in a.chunks_exact(n) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
}

/// Whether autograd's grad mode is on (tch has no getter; a probe op tells).
fn grad_mode() -> bool {
    (Tensor::zeros([1], (Kind::Float, Device::Cpu)).set_requires_grad(true) * 1.0).requires_grad()
}

/// The elements of a contiguous CPU f32 tensor.
///
/// # Safety
/// The caller keeps `t` alive and runs no tensor op that writes it while the slice
/// lives.
unsafe fn f32s(t: &Tensor) -> &'static [f32] {
    debug_assert!(t.is_contiguous() && t.kind() == Kind::Float && t.device() == Device::Cpu);
    std::slice::from_raw_parts(t.data_ptr() as *const f32, t.numel())
}

/// [`f32s`], writable; the same safety rules, and no other slice of the same elements.
#[allow(clippy::mut_from_ref)]
unsafe fn f32s_mut(t: &Tensor) -> &'static mut [f32] {
    debug_assert!(t.is_contiguous() && t.kind() == Kind::Float && t.device() == Device::Cpu);
    std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel())
}

/// The fused per-step loops and their `exp`/`tanh`, plain f32 arithmetic that LLVM
/// vectorises (AVX2 where the CPU has it, chosen at run time; no FMA contraction, so
/// both paths give the same bits).
mod kernel {
    /// `pub fn name(args) { body }`, compiled twice: for the baseline target and with
    /// AVX2, the AVX2 copy taken when the CPU has it (checked at run time; `std` caches
    /// the answer). The body is inlined into both copies, so LLVM vectorises each for
    /// its target.
    macro_rules! dispatch {
        ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
            $(#[$doc])*
            #[allow(clippy::too_many_arguments)]
            pub fn $name($($arg: $ty),*) {
                #[inline(always)]
                #[allow(clippy::too_many_arguments)]
                fn imp($($arg: $ty),*) $body
                #[cfg(target_arch = "x86_64")]
                if std::is_x86_feature_detected!("avx2") {
                    #[target_feature(enable = "avx2")]
                    #[allow(clippy::too_many_arguments)]
                    unsafe fn avx2($($arg: $ty),*) {
                        imp($($arg),*)
                    }
                    // SAFETY: the CPU has AVX2.
                    return unsafe { avx2($($arg),*) };
                }
                imp($($arg),*)
            }
        };
    }

    dispatch! {
        /// One step forward for a batch: gates `[B, 3H]` (r, z, n), the n part of the
        /// hidden projection `[B, H]` (for the backward) and the new state `[B, H]`
        /// from the input and hidden projections `[B, 3H]` and the state `[B, H]`.
        pub fn forward(
            h: usize,
            gi: &[f32],
            gh: &[f32],
            prev: &[f32],
            gates: &mut [f32],
            ghn: &mut [f32],
            next: &mut [f32],
        ) {
            let rows = gi
                .chunks_exact(3 * h)
                .zip(gh.chunks_exact(3 * h))
                .zip(prev.chunks_exact(h))
                .zip(gates.chunks_exact_mut(3 * h))
                .zip(ghn.chunks_exact_mut(h))
                .zip(next.chunks_exact_mut(h));
            for (((((gi, gh), hp), g), gn_h), hn) in rows {
                // Every slice cut to exactly h, so that the loop has no bounds checks and
                // vectorises.
                let (gr, rest) = g.split_at_mut(h);
                let (gz, gn) = rest.split_at_mut(h);
                let (gz, gn, hp, hn) = (&mut gz[..h], &mut gn[..h], &hp[..h], &mut hn[..h]);
                let gn_h = &mut gn_h[..h];
                let (ir, iz, inn) = (&gi[..h], &gi[h..2 * h], &gi[2 * h..3 * h]);
                let (hr, hz, hh) = (&gh[..h], &gh[h..2 * h], &gh[2 * h..3 * h]);
                for j in 0..h {
                    let r = sigmoid(ir[j] + hr[j]);
                    let z = sigmoid(iz[j] + hz[j]);
                    let n = tanh(inn[j] + r * hh[j]);
                    gr[j] = r;
                    gz[j] = z;
                    gn[j] = n;
                    gn_h[j] = hh[j];
                    hn[j] = (hp[j] - n) * z + n;
                }
            }
        }
    }

    dispatch! {
        /// One step backward for a batch. `dout` is dL/d(output of this step) and `dh`
        /// the gradient carried from the step after it; writes the gradients of the input
        /// and hidden pre-activations (`[B, 3H]` each) and dL/dh through the `z ⊙ h` path
        /// (`direct`); the caller adds the path through W_hh.
        pub fn backward(
            h: usize,
            dout: &[f32],
            dh: &[f32],
            gates: &[f32],
            ghn: &[f32],
            prev: &[f32],
            dgi: &mut [f32],
            dgh: &mut [f32],
            direct: &mut [f32],
        ) {
            let rows = dout
                .chunks_exact(h)
                .zip(dh.chunks_exact(h))
                .zip(gates.chunks_exact(3 * h))
                .zip(ghn.chunks_exact(h))
                .zip(prev.chunks_exact(h))
                .zip(dgi.chunks_exact_mut(3 * h))
                .zip(dgh.chunks_exact_mut(3 * h))
                .zip(direct.chunks_exact_mut(h));
            for (((((((dout, dh), g), gh), hp), dgi), dgh), dir) in rows {
                let (r, z, n) = (&g[..h], &g[h..2 * h], &g[2 * h..3 * h]);
                let (hh, dout, dh, hp) = (&gh[..h], &dout[..h], &dh[..h], &hp[..h]);
                let (di_r, rest) = dgi.split_at_mut(h);
                let (di_z, di_n) = rest.split_at_mut(h);
                let (dh_r, rest) = dgh.split_at_mut(h);
                let (dh_z, dh_n) = rest.split_at_mut(h);
                let (di_z, di_n, dh_z, dh_n) = (
                    &mut di_z[..h],
                    &mut di_n[..h],
                    &mut dh_z[..h],
                    &mut dh_n[..h],
                );
                let dir = &mut dir[..h];
                for j in 0..h {
                    let d = dout[j] + dh[j];
                    let (r, z, n) = (r[j], z[j], n[j]);
                    let dn = d * (1.0 - z) * (1.0 - n * n);
                    let dz = d * (hp[j] - n) * z * (1.0 - z);
                    let dr = dn * hh[j] * r * (1.0 - r);
                    di_r[j] = dr;
                    di_z[j] = dz;
                    di_n[j] = dn;
                    dh_r[j] = dr;
                    dh_z[j] = dz;
                    dh_n[j] = dn * r;
                    dir[j] = d * z;
                }
            }
        }
    }

    /// e^x in f32 (Cephes' `expf`: range reduction by ln 2 in two parts, a degree-5
    /// minimax polynomial, the exponent set in the bits), branch-free so that it
    /// vectorises. x is clamped to [−87.3, 88.3] (a NaN stays NaN).
    #[inline(always)]
    #[allow(clippy::excessive_precision)] // Cephes' coefficients as published
    pub fn exp(x: f32) -> f32 {
        let x = x.clamp(-87.3, 88.3);
        // Round x·log2(e) to the nearest integer with the 1.5·2^23 trick: the sum's low
        // mantissa bits then hold n.
        const MAGIC: f32 = 12_582_912.0;
        let k = x * std::f32::consts::LOG2_E + MAGIC;
        let n = k - MAGIC;
        let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
        let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2)
            * r
            + 1.666_666_5e-1)
            * r
            + 5.000_000_1e-1;
        let e = p * r * r + r + 1.0;
        let bits = (k.to_bits().wrapping_sub(MAGIC.to_bits()) as i32 + 127) << 23;
        e * f32::from_bits(bits as u32)
    }

    /// 1 / (1 + e^−x).
    #[inline(always)]
    pub fn sigmoid(x: f32) -> f32 {
        1.0 / (1.0 + exp(-x))
    }

    /// tanh x: Cephes' odd polynomial below |x| = 0.625, 1 − 2 / (e^2|x| + 1) above,
    /// with x's sign; both computed and one selected, so that it vectorises.
    #[inline(always)]
    #[allow(clippy::excessive_precision)] // Cephes' coefficients as published
    pub fn tanh(x: f32) -> f32 {
        let a = x.abs();
        let z = x * x;
        let small = ((((-5.704_988_7e-3 * z + 2.063_908_9e-2) * z - 5.373_971_6e-2) * z
            + 1.333_144_2e-1)
            * z
            - 3.333_328_2e-1)
            * z
            * x
            + x;
        let large = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
        if a < 0.625 {
            small
        } else {
            large.copysign(x)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
    }

    #[test]
    fn exp_sigmoid_and_tanh_are_within_a_few_ulp() {
        let (mut e, mut s, mut t) = (0f64, 0f64, 0f64);
        for i in -200_000..=200_000 {
            let x = i as f32 * 4e-4; // [−80, 80]
            let xd = x as f64;
            e = e.max(rel(kernel::exp(x) as f64, xd.exp()));
            s = s.max(rel(kernel::sigmoid(x) as f64, 1.0 / (1.0 + (-xd).exp())));
            if x != 0.0 {
                t = t.max(rel(kernel::tanh(x) as f64, xd.tanh()));
            }
        }
        println!("largest relative errors: exp {e:e}, sigmoid {s:e}, tanh {t:e}");
        // f32's ulp is 1.19e-7 relative at most: these are about 2 ulp.
        assert!(e < 3e-7, "exp: {e:e}");
        assert!(s < 3e-7, "sigmoid: {s:e}");
        assert!(t < 3e-7, "tanh: {t:e}");
        assert_eq!(kernel::tanh(0.0), 0.0);
        assert!(kernel::exp(f32::NAN).is_nan() && kernel::sigmoid(f32::NAN).is_nan());
        let tiny = kernel::sigmoid(-1e4); // e^x clamped at 88.3
        assert!((0.0..1e-37).contains(&tiny), "{tiny:e}");
        assert_eq!(kernel::sigmoid(1e4), 1.0);
        assert_eq!(kernel::tanh(1e4), 1.0);
        assert_eq!(kernel::tanh(-1e4), -1.0);
    }

    /// The layer and `at::gru` (through `nn::gru`, autograd) with the same variables:
    /// same outputs, and the same gradients of a loss that uses the outputs and the
    /// last state, for the weights, for h0 (from another layer, as the decoder's) and
    /// for x; and the same weight and h0 gradients when x needs none (the path that
    /// keeps no per-step input gradients, as in training on data).
    #[test]
    fn matches_at_gru_forward_and_backward() {
        tch::manual_seed(3);
        let (b, t, i, h) = (5i64, 7i64, 4i64, 6i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let layer = GruLayer::new(vs.root() / "g", i, h);
        let cfg = nn::RNNConfig {
            batch_first: true,
            ..Default::default()
        };
        let vs2 = nn::VarStore::new(Device::Cpu);
        let reference = nn::gru(vs2.root() / "g", i, h, cfg);
        let mut vs2 = vs2;
        vs2.copy(&vs).unwrap();
        let x = Tensor::randn([b, t, i], (Kind::Float, Device::Cpu));
        let a = Tensor::randn([b, h], (Kind::Float, Device::Cpu));
        let target = Tensor::randn([b, t, h], (Kind::Float, Device::Cpu));

        let run_with = |own: bool, x_grad: bool| -> (Tensor, Vec<Tensor>) {
            let xg = x.detach().set_requires_grad(x_grad);
            let ag = a.detach().set_requires_grad(true);
            let h0 = ag.tanh() * 0.5; // h0 with a graph of its own
            let out = if own {
                layer.forward(&xg, &h0, true)
            } else {
                use tch::nn::RNN;
                reference.seq_init(&xg, &nn::GRUState(h0.unsqueeze(0))).0
            };
            let loss = (&out - &target).square().sum(Kind::Float)
                + out.select(1, t - 1).sin().sum(Kind::Float);
            loss.backward();
            if own {
                layer.backward();
            }
            let store = if own { &vs } else { &vs2 };
            let mut grads: Vec<Tensor> =
                ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"]
                    .iter()
                    .map(|n| store.variables()[&format!("g.{n}")].grad().copy())
                    .collect();
            if x_grad {
                grads.push(xg.grad().copy());
            }
            grads.push(ag.grad().copy());
            (out.detach().contiguous(), grads)
        };
        let run = |own: bool| run_with(own, true);
        let (o1, g1) = run(true);
        let (o2, g2) = run(false);
        let close = |p: &Tensor, q: &Tensor| {
            let d = (p - q).abs().max().double_value(&[]);
            let s = q.abs().max().double_value(&[]).max(1.0);
            d / s
        };
        assert!(
            close(&o1, &o2) < 1e-6,
            "outputs differ: {}",
            close(&o1, &o2)
        );
        for (k, (p, q)) in g1.iter().zip(&g2).enumerate() {
            assert!(close(p, q) < 1e-5, "gradient {k} differs: {}", close(p, q));
        }

        // A second step accumulates into the same gradients (as autograd does).
        let before = vs.variables()["g.weight_hh_l0"].grad().copy();
        let _ = run(true);
        let after = vs.variables()["g.weight_hh_l0"].grad();
        assert!(close(&after, &(&before * 2.0)) < 1e-6);
        // Without a gradient for x, from zeroed gradients.
        for v in vs
            .trainable_variables()
            .iter()
            .chain(&vs2.trainable_variables())
        {
            let _ = v.grad().zero_();
        }
        let ((_, n1), (_, n2)) = (run_with(true, false), run_with(false, false));
        assert_eq!(n1.len(), 5);
        for (k, (p, q)) in n1.iter().zip(&n2).enumerate() {
            assert!(
                close(p, q) < 1e-5,
                "without dx, gradient {k} differs: {}",
                close(p, q)
            );
        }
        // x's gradient or not, dW_hh is that of one step (the first run's).
        assert!(close(&n1[1], &before) < 1e-6);
    }

    #[test]
    fn under_no_grad_it_records_nothing_and_a_new_forward_drops_the_tape() {
        let vs = nn::VarStore::new(Device::Cpu);
        let layer = GruLayer::new(vs.root(), 3, 4);
        let x = Tensor::randn([2, 5, 3], (Kind::Float, Device::Cpu));
        let h0 = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
        let out = tch::no_grad(|| layer.forward(&x, &h0, true));
        assert!(!out.requires_grad());
        assert!(layer.tape.borrow().is_empty());
        let _ = layer.forward(&x, &h0, true);
        let _ = layer.forward(&x, &h0, false);
        assert_eq!(layer.tape.borrow().len(), 2);
        let _ = layer.forward(&x, &h0, true);
        assert_eq!(layer.tape.borrow().len(), 1);
        let same = tch::no_grad(|| layer.forward(&x, &h0, true));
        assert!(close_eq(&same, &out));
    }

    fn close_eq(a: &Tensor, b: &Tensor) -> bool {
        a.equal(b)
    }
}
