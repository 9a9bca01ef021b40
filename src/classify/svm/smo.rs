//! SMO solver for the C-SVC dual with an RBF kernel, following the
//! decomposition method of libsvm (Chang & Lin): second-order working-set
//! selection (WSS2, Fan, Chen & Lin, JMLR 2005), an LRU cache of kernel
//! columns, and libsvm's rule for the offset ρ.
//!
//! Dual problem (y ∈ {−1, +1}, Q_ij = y_i y_j K_ij):
//! min ½ αᵀQα − eᵀα  s.t.  yᵀα = 0,  0 ≤ α_i ≤ C.
//! The solver keeps the gradient G = Qα − e (rebuilt in full after
//! shrinking), so the training decision values come for free at the end:
//! f(x_i) = y_i (G_i + 1) − ρ. Kernel columns always span all samples (the
//! cache needs no reindexing when the active set changes).

use std::time::Instant;

use multiversion::multiversion;
use multiversion::target::target_cfg_f;

use crate::classify::fastmath::exp2_nonpos_with;

/// libsvm's guard for non-positive curvature (duplicate samples with opposite
/// labels give a quadratic coefficient of exactly 0).
const TAU: f64 = 1e-12;

/// How often (in iterations) the deadline is checked; `Instant::now` is cheap
/// but not free compared with one SMO step on a few dozen samples.
const DEADLINE_CHECK_EVERY: usize = 256;

/// RBF kernel over `f32` samples. Distances use the expanded form
/// ‖a‖² + ‖b‖² − 2a·b in f64 (squared norms precomputed), clamped at 0; the
/// exponential is the f32 [`exp2_nonpos_with`] (relative error 3e-7), since
/// columns are cached as f32 anyway (as libsvm's `Qfloat`).
pub(crate) struct RbfKernel {
    n: usize,
    n_features: usize,
    /// Feature-major copy of the samples: feature f of sample j at `f·n + j`.
    xt: Vec<f32>,
    sq_norm: Vec<f64>,
    neg_gamma_log2e: f64,
}

impl RbfKernel {
    pub(crate) fn new(x: &[f32], n_features: usize, gamma: f64) -> RbfKernel {
        let nf = n_features.max(1);
        let n = x.len() / nf;
        let mut xt = vec![0.0f32; n * nf];
        for (j, row) in x.chunks_exact(nf).enumerate() {
            for (f, &v) in row.iter().enumerate() {
                xt[f * n + j] = v;
            }
        }
        let sq_norm = x
            .chunks_exact(nf)
            .map(|r| r.iter().map(|&v| f64::from(v) * f64::from(v)).sum())
            .collect();
        RbfKernel {
            n,
            n_features: nf,
            xt,
            sq_norm,
            neg_gamma_log2e: -gamma * std::f64::consts::LOG2_E,
        }
    }

    /// Column `i` of Q: `out[j] = y_i y_j K(x_i, x_j)`.
    fn q_column(&self, i: usize, y: &[f64], out: &mut [f32]) {
        let xi: Vec<f32> = (0..self.n_features)
            .map(|f| self.xt[f * self.n + i])
            .collect();
        rbf_column(self, &xi, self.sq_norm[i], out);
        let yi = y[i];
        for (o, &yj) in out.iter_mut().zip(y) {
            if yi != yj {
                *o = -*o;
            }
        }
    }
}

/// Lanes per step of [`rbf_column`].
const COL_LANES: usize = 16;

/// `out[j] = K(x_i, x_j)` for all j, vectorised over j.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "x86_64+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "aarch64+neon",
))]
fn rbf_column(k: &RbfKernel, xi: &[f32], sq_i: f64, out: &mut [f32]) {
    const FMA: bool = target_cfg_f!(target_feature = "fma") || cfg!(target_arch = "aarch64");
    let n = k.n;
    let lanes_end = n / COL_LANES * COL_LANES;
    let exponent = |dot: f64, sq_j: f64| {
        let d2 = sq_i + sq_j - 2.0 * dot;
        let d2 = if d2 > 0.0 { d2 } else { 0.0 };
        exp2_nonpos_with::<FMA>((d2 * k.neg_gamma_log2e) as f32)
    };
    for j0 in (0..lanes_end).step_by(COL_LANES) {
        let mut dot = [0.0f64; COL_LANES];
        for (f, &a) in xi.iter().enumerate() {
            let a = f64::from(a);
            let col: &[f32; COL_LANES] = k.xt[f * n + j0..][..COL_LANES]
                .try_into()
                .unwrap_or(&[0.0; COL_LANES]);
            for t in 0..COL_LANES {
                dot[t] += a * f64::from(col[t]);
            }
        }
        let sq: &[f64; COL_LANES] = k.sq_norm[j0..][..COL_LANES]
            .try_into()
            .unwrap_or(&[0.0; COL_LANES]);
        let o: &mut [f32] = &mut out[j0..j0 + COL_LANES];
        for t in 0..COL_LANES {
            o[t] = exponent(dot[t], sq[t]);
        }
    }
    for (j, o) in out.iter_mut().enumerate().take(n).skip(lanes_end) {
        let dot: f64 = xi
            .iter()
            .enumerate()
            .map(|(f, &a)| f64::from(a) * f64::from(k.xt[f * n + j]))
            .sum();
        *o = exponent(dot, k.sq_norm[j]);
    }
}

/// LRU cache of Q columns under a byte budget (always room for two columns:
/// one SMO step needs columns i and j at the same time).
struct ColumnCache {
    len: usize,
    max_cols: usize,
    cols: Vec<Option<Box<[f32]>>>,
    // Intrusive doubly linked LRU list over sample indices; head = most recent.
    prev: Vec<usize>,
    next: Vec<usize>,
    head: usize,
    tail: usize,
    n_cached: usize,
    hits: u64,
    misses: u64,
}

const NIL: usize = usize::MAX;

impl ColumnCache {
    fn new(len: usize, budget_bytes: usize) -> ColumnCache {
        let col_bytes = (len * std::mem::size_of::<f32>()).max(1);
        let max_cols = (budget_bytes / col_bytes).clamp(2, len.max(2));
        ColumnCache {
            len,
            max_cols,
            cols: (0..len).map(|_| None).collect(),
            prev: vec![NIL; len],
            next: vec![NIL; len],
            head: NIL,
            tail: NIL,
            n_cached: 0,
            hits: 0,
            misses: 0,
        }
    }

    fn unlink(&mut self, i: usize) {
        let (p, n) = (self.prev[i], self.next[i]);
        if p != NIL {
            self.next[p] = n;
        } else {
            self.head = n;
        }
        if n != NIL {
            self.prev[n] = p;
        } else {
            self.tail = p;
        }
        self.prev[i] = NIL;
        self.next[i] = NIL;
    }

    fn push_front(&mut self, i: usize) {
        self.prev[i] = NIL;
        self.next[i] = self.head;
        if self.head != NIL {
            self.prev[self.head] = i;
        }
        self.head = i;
        if self.tail == NIL {
            self.tail = i;
        }
    }

    /// Makes column `i` resident (computing it on a miss), never evicting
    /// `pinned`.
    fn ensure(&mut self, i: usize, pinned: usize, compute: impl FnOnce(&mut [f32])) {
        if self.cols[i].is_some() {
            self.hits += 1;
            self.unlink(i);
            self.push_front(i);
            return;
        }
        self.misses += 1;
        let mut buf = None;
        if self.n_cached >= self.max_cols {
            let mut victim = self.tail;
            if victim == pinned {
                victim = self.prev[victim];
            }
            if victim != NIL {
                self.unlink(victim);
                buf = self.cols[victim].take();
                self.n_cached -= 1;
            }
        }
        let mut col = buf.unwrap_or_else(|| vec![0.0; self.len].into_boxed_slice());
        compute(&mut col);
        self.cols[i] = Some(col);
        self.n_cached += 1;
        self.push_front(i);
    }

    fn get(&self, i: usize) -> &[f32] {
        self.cols[i].as_deref().unwrap_or(&[])
    }
}

pub(crate) struct SmoConfig {
    /// Upper bounds of α for "in" (y = +1) and "out" (y = −1) samples
    /// (libsvm's `C·w₊` and `C·w₋`; equal without class weights).
    pub c_pos: f64,
    pub c_neg: f64,
    pub eps: f64,
    pub max_iter: usize,
    pub cache_bytes: usize,
    pub deadline: Option<Instant>,
    /// libsvm's shrinking heuristic: variables stuck at a bound are left out
    /// of selection and gradient updates until the end (or until close to
    /// convergence), then the full gradient is rebuilt and re-checked.
    pub shrinking: bool,
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stop {
    /// Maximal violating pair below `eps` (libsvm's stopping rule).
    Converged,
    MaxIter,
    Deadline,
}

pub(crate) struct SmoSolution {
    pub alpha: Vec<f64>,
    /// Offset: decision f(x) = Σ α_i y_i K(x_i, x) − ρ.
    pub rho: f64,
    /// f(x_i) on the training samples.
    pub train_decision: Vec<f64>,
    pub iterations: usize,
    pub stop: Stop,
    pub cache_hits: u64,
    pub cache_misses: u64,
}

struct Solver<'a> {
    kernel: &'a RbfKernel,
    y: &'a [f64],
    c_pos: f64,
    c_neg: f64,
    eps: f64,
    alpha: Vec<f64>,
    /// G = Qα − e, exact on the active set (all of it without shrinking).
    grad: Vec<f64>,
    /// Ḡ_i = Σ_{α_j = C_j} C_j Q_ij (maintained only when shrinking), so that
    /// inactive gradients can be rebuilt from the free α alone.
    g_bar: Vec<f64>,
    /// Indices taking part in selection and updates.
    active: Vec<usize>,
    shrinking: bool,
    unshrunk: bool,
    cache: ColumnCache,
}

impl Solver<'_> {
    /// Upper bound of α_t (its class's C).
    fn c_of(&self, t: usize) -> f64 {
        if self.y[t] > 0.0 {
            self.c_pos
        } else {
            self.c_neg
        }
    }
    fn is_upper(&self, t: usize) -> bool {
        self.alpha[t] >= self.c_of(t)
    }
    fn is_lower(&self, t: usize) -> bool {
        self.alpha[t] <= 0.0
    }

    fn column(&mut self, i: usize, pinned: usize) {
        let (kernel, y) = (self.kernel, self.y);
        self.cache
            .ensure(i, pinned, |out| kernel.q_column(i, y, out));
    }

    /// WSS2 over the active set: i maximises the violation in I_up, j the
    /// second-order decrease in I_low. None when the maximal violating pair
    /// is below eps.
    fn select(&mut self) -> Option<(usize, usize)> {
        let mut gmax = f64::NEG_INFINITY;
        let mut i_sel = NIL;
        for &t in &self.active {
            let g = self.grad[t];
            if self.y[t] > 0.0 {
                if !self.is_upper(t) && -g >= gmax {
                    gmax = -g;
                    i_sel = t;
                }
            } else if !self.is_lower(t) && g >= gmax {
                gmax = g;
                i_sel = t;
            }
        }
        if i_sel == NIL {
            return None;
        }
        let i = i_sel;
        self.column(i, NIL);

        let mut gmax2 = f64::NEG_INFINITY;
        let mut j_sel = NIL;
        let mut obj_diff_min = f64::INFINITY;
        let q_i = self.cache.get(i);
        let yi = self.y[i];
        for &t in &self.active {
            let g = self.grad[t];
            let (viol, quad) = if self.y[t] > 0.0 {
                if self.alpha[t] <= 0.0 {
                    continue;
                }
                gmax2 = gmax2.max(g);
                (gmax + g, 2.0 - 2.0 * yi * f64::from(q_i[t]))
            } else {
                if self.alpha[t] >= self.c_neg {
                    continue;
                }
                gmax2 = gmax2.max(-g);
                (gmax - g, 2.0 + 2.0 * yi * f64::from(q_i[t]))
            };
            if viol > 0.0 {
                let obj_diff = -(viol * viol) / if quad > 0.0 { quad } else { TAU };
                if obj_diff <= obj_diff_min {
                    obj_diff_min = obj_diff;
                    j_sel = t;
                }
            }
        }
        if gmax + gmax2 < self.eps || j_sel == NIL {
            return None;
        }
        Some((i, j_sel))
    }

    /// Analytic two-variable update with clipping to the box (libsvm's,
    /// with per-variable bounds C_i and C_j).
    fn update(&mut self, i: usize, j: usize) {
        self.column(j, i);
        let (c_i, c_j) = (self.c_of(i), self.c_of(j));
        let q_ij = f64::from(self.cache.get(i)[j]);
        let (old_ai, old_aj) = (self.alpha[i], self.alpha[j]);
        let (mut ai, mut aj) = (old_ai, old_aj);
        let (gi, gj) = (self.grad[i], self.grad[j]);
        if self.y[i] != self.y[j] {
            let quad = (2.0 + 2.0 * q_ij).max(TAU);
            let delta = (-gi - gj) / quad;
            let diff = ai - aj;
            ai += delta;
            aj += delta;
            if diff > 0.0 {
                if aj < 0.0 {
                    aj = 0.0;
                    ai = diff;
                }
            } else if ai < 0.0 {
                ai = 0.0;
                aj = -diff;
            }
            if diff > c_i - c_j {
                if ai > c_i {
                    ai = c_i;
                    aj = c_i - diff;
                }
            } else if aj > c_j {
                aj = c_j;
                ai = c_j + diff;
            }
        } else {
            let quad = (2.0 - 2.0 * q_ij).max(TAU);
            let delta = (gi - gj) / quad;
            let sum = ai + aj;
            ai -= delta;
            aj += delta;
            if sum > c_i {
                if ai > c_i {
                    ai = c_i;
                    aj = sum - c_i;
                }
            } else if aj < 0.0 {
                aj = 0.0;
                ai = sum;
            }
            if sum > c_j {
                if aj > c_j {
                    aj = c_j;
                    ai = sum - c_j;
                }
            } else if ai < 0.0 {
                ai = 0.0;
                aj = sum;
            }
        }
        self.alpha[i] = ai;
        self.alpha[j] = aj;
        let (d_i, d_j) = (ai - old_ai, aj - old_aj);
        let (q_i, q_j) = (self.cache.get(i), self.cache.get(j));
        if self.active.len() == self.grad.len() {
            for ((g, &qi), &qj) in self.grad.iter_mut().zip(q_i).zip(q_j) {
                *g += f64::from(qi) * d_i + f64::from(qj) * d_j;
            }
        } else {
            for &t in &self.active {
                self.grad[t] += f64::from(q_i[t]) * d_i + f64::from(q_j[t]) * d_j;
            }
        }
        if self.shrinking {
            for (t, old, c) in [(i, old_ai, c_i), (j, old_aj, c_j)] {
                let (was, is) = (old >= c, self.alpha[t] >= c);
                if was != is {
                    let sign = if is { c } else { -c };
                    let q_t = self.cache.get(t);
                    for (gb, &q) in self.g_bar.iter_mut().zip(q_t) {
                        *gb += sign * f64::from(q);
                    }
                }
            }
        }
    }

    /// Rebuilds the gradient of inactive variables and reactivates all.
    fn unshrink_all(&mut self) {
        let l = self.grad.len();
        if self.active.len() == l {
            return;
        }
        let mut is_active = vec![false; l];
        for &t in &self.active {
            is_active[t] = true;
        }
        let inactive: Vec<usize> = (0..l).filter(|&t| !is_active[t]).collect();
        for &t in &inactive {
            self.grad[t] = self.g_bar[t] - 1.0;
        }
        for j in 0..l {
            let aj = self.alpha[j];
            if aj > 0.0 && aj < self.c_of(j) {
                self.column(j, NIL);
                let q_j = self.cache.get(j);
                for &t in &inactive {
                    self.grad[t] += aj * f64::from(q_j[t]);
                }
            }
        }
        self.active = (0..l).collect();
    }

    /// libsvm's shrinking: drop bounded variables whose gradient says they
    /// will stay at their bound; unshrink once near convergence.
    fn shrink(&mut self) {
        let (mut gmax1, mut gmax2) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &t in &self.active {
            let g = self.grad[t];
            if self.y[t] > 0.0 {
                if !self.is_upper(t) {
                    gmax1 = gmax1.max(-g);
                }
                if !self.is_lower(t) {
                    gmax2 = gmax2.max(g);
                }
            } else {
                if !self.is_upper(t) {
                    gmax2 = gmax2.max(-g);
                }
                if !self.is_lower(t) {
                    gmax1 = gmax1.max(g);
                }
            }
        }
        if !self.unshrunk && gmax1 + gmax2 <= self.eps * 10.0 {
            self.unshrunk = true;
            self.unshrink_all();
        }
        let mut active = std::mem::take(&mut self.active);
        active.retain(|&t| {
            let g = self.grad[t];
            let pos = self.y[t] > 0.0;
            if self.is_upper(t) {
                !(if pos { -g > gmax1 } else { -g > gmax2 })
            } else if self.is_lower(t) {
                !(if pos { g > gmax2 } else { g > gmax1 })
            } else {
                true
            }
        });
        self.active = active;
    }
}

/// Solves the C-SVC dual. `y` holds ±1; `init_alpha`, when given, must be
/// feasible (0 ≤ α_t ≤ C_t, yᵀα = 0) and warm-starts the solver.
pub(crate) fn solve(
    kernel: &RbfKernel,
    y: &[f64],
    init_alpha: Option<&[f64]>,
    cfg: &SmoConfig,
) -> SmoSolution {
    let l = y.len();
    let c_of = |t: usize| if y[t] > 0.0 { cfg.c_pos } else { cfg.c_neg };
    let alpha: Vec<f64> = match init_alpha {
        Some(a) if a.len() == l => a
            .iter()
            .enumerate()
            .map(|(t, &v)| v.clamp(0.0, c_of(t)))
            .collect(),
        _ => vec![0.0; l],
    };
    let mut s = Solver {
        kernel,
        y,
        c_pos: cfg.c_pos,
        c_neg: cfg.c_neg,
        eps: cfg.eps,
        alpha,
        grad: vec![-1.0; l],
        g_bar: vec![0.0; l],
        active: (0..l).collect(),
        shrinking: cfg.shrinking,
        unshrunk: false,
        cache: ColumnCache::new(l, cfg.cache_bytes),
    };
    for j in 0..l {
        let aj = s.alpha[j];
        if aj > 0.0 {
            s.column(j, NIL);
            let q_j = s.cache.get(j);
            for (g, &q) in s.grad.iter_mut().zip(q_j) {
                *g += aj * f64::from(q);
            }
            let c = c_of(j);
            if aj >= c {
                for (gb, &q) in s.g_bar.iter_mut().zip(q_j) {
                    *gb += c * f64::from(q);
                }
            }
        }
    }

    let shrink_every = l.clamp(1, 1000);
    let mut countdown = shrink_every;
    let mut iterations = 0usize;
    let stop = loop {
        if iterations >= cfg.max_iter {
            break Stop::MaxIter;
        }
        if iterations.is_multiple_of(DEADLINE_CHECK_EVERY) {
            if let Some(d) = cfg.deadline {
                if Instant::now() >= d {
                    break Stop::Deadline;
                }
            }
        }
        if s.shrinking {
            countdown -= 1;
            if countdown == 0 {
                countdown = shrink_every;
                s.shrink();
            }
        }
        let (i, j) = match s.select() {
            Some(p) => p,
            None if s.active.len() < l => {
                // Optimal on the shrunk problem: re-check on the full one.
                s.unshrink_all();
                countdown = 1;
                match s.select() {
                    Some(p) => p,
                    None => break Stop::Converged,
                }
            }
            None => break Stop::Converged,
        };
        iterations += 1;
        s.update(i, j);
    };
    s.unshrink_all();

    let rho = compute_rho(&s.alpha, &s.grad, y, cfg.c_pos, cfg.c_neg);
    let train_decision = (0..l).map(|t| y[t] * (s.grad[t] + 1.0) - rho).collect();
    SmoSolution {
        alpha: s.alpha,
        rho,
        train_decision,
        iterations,
        stop,
        cache_hits: s.cache.hits,
        cache_misses: s.cache.misses,
    }
}

/// libsvm's ρ: the mean of y_i G_i over free α, else the midpoint of the
/// feasible interval given by the bounded ones.
fn compute_rho(alpha: &[f64], grad: &[f64], y: &[f64], c_pos: f64, c_neg: f64) -> f64 {
    let (mut ub, mut lb) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut n_free, mut sum_free) = (0usize, 0.0f64);
    for t in 0..alpha.len() {
        let yg = y[t] * grad[t];
        let c = if y[t] > 0.0 { c_pos } else { c_neg };
        if alpha[t] >= c {
            if y[t] < 0.0 {
                ub = ub.min(yg);
            } else {
                lb = lb.max(yg);
            }
        } else if alpha[t] <= 0.0 {
            if y[t] > 0.0 {
                ub = ub.min(yg);
            } else {
                lb = lb.max(yg);
            }
        } else {
            n_free += 1;
            sum_free += yg;
        }
    }
    if n_free > 0 {
        sum_free / n_free as f64
    } else if ub.is_finite() && lb.is_finite() {
        (ub + lb) / 2.0
    } else if ub.is_finite() {
        ub
    } else if lb.is_finite() {
        lb
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_keeps_pinned_and_evicts_lru() {
        // Budget for exactly 2 columns of 3 floats.
        let mut cache = ColumnCache::new(3, 2 * 3 * 4);
        let mut computed = Vec::new();
        for &(i, pin) in &[(0, NIL), (1, 0), (0, NIL), (2, 0), (1, NIL)] {
            cache.ensure(i, pin, |out| {
                computed.push(i);
                out.fill(i as f32);
            });
            assert_eq!(cache.get(i), &[i as f32; 3]);
        }
        // 0 and 1 computed; 0 hit; 2 evicts 1 (LRU, 0 pinned); 1 recomputed.
        assert_eq!(computed, vec![0, 1, 2, 1]);
        assert_eq!(cache.hits, 1);
    }

    #[test]
    fn kkt_conditions_hold_at_convergence() {
        for (c_pos, c_neg) in [(1.0, 1.0), (0.4, 2.5), (3.0, 0.2)] {
            kkt_check(false, c_pos, c_neg);
            kkt_check(true, c_pos, c_neg);
        }
    }

    fn kkt_check(shrinking: bool, c_pos: f64, c_neg: f64) {
        // Two overlapping 1-D classes: some α at C, some free.
        let x: Vec<f32> = (0..30).map(|i| (i as f32) * 0.1).collect();
        let y: Vec<f64> = (0..30)
            .map(|i| {
                if (i * 7919) % 30 < 15 + i / 3 {
                    1.0
                } else {
                    -1.0
                }
            })
            .collect();
        let kernel = RbfKernel::new(&x, 1, 2.0);
        let cfg = SmoConfig {
            c_pos,
            c_neg,
            eps: 1e-3,
            max_iter: 100_000,
            cache_bytes: 1 << 20,
            deadline: None,
            shrinking,
        };
        let sol = solve(&kernel, &y, None, &cfg);
        assert_eq!(sol.stop, Stop::Converged);
        let sum: f64 = sol.alpha.iter().zip(&y).map(|(a, y)| a * y).sum();
        // yᵀα = 0 is kept exactly by the pairwise updates, up to rounding.
        assert!(sum.abs() < 1e-9, "yᵀα = {sum}");
        // KKT with the libsvm tolerance: y f ≥ 1 − eps at α = 0,
        // y f ≤ 1 + eps at α = C_t, |y f − 1| ≤ eps when free; and the box.
        for (t, ((&yt, &ft), &a)) in y
            .iter()
            .zip(&sol.train_decision)
            .zip(&sol.alpha)
            .enumerate()
        {
            let m = yt * ft;
            let c_t = if yt > 0.0 { cfg.c_pos } else { cfg.c_neg };
            assert!((0.0..=c_t).contains(&a), "t={t} α={a} outside [0, {c_t}]");
            if a <= 0.0 {
                assert!(m >= 1.0 - 1e-3, "t={t} α=0 margin {m}");
            } else if a >= c_t {
                assert!(m <= 1.0 + 1e-3, "t={t} α=C margin {m}");
            } else {
                assert!((m - 1.0).abs() <= 1e-3, "t={t} free margin {m}");
            }
        }
    }
}
