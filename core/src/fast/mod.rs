//! A hand-written CPU inference path for the graph encoder φ and the goal classifier c.
//!
//! Same weights, same arithmetic as the burn modules (`crate::model`), to within float
//! rounding (parity ≤ 1e-5, `core/tests/fast_parity.rs`), but single-threaded and several
//! times faster than burn's ndarray backend:
//!
//! * every linear layer runs over all real nodes of a chunk of graphs as one GEMM on weights
//!   packed once at construction (AVX-512 micro-kernel, bias / residual / ReLU / GELU fused
//!   into its epilogue); Q, K and V are one GEMM;
//! * robot and padding nodes are dropped before the first layer: burn zeroes them and masks
//!   them out of every attention row and column, so they never influence a real node (the
//!   pooling denominator still sums every node's weight, as burn does);
//! * the edge terms never materialise `[B, heads, N, N, dh]`: with `e_ij = f_ij W_e + b_e`
//!   (`f_ij` the two edge features), `q_i·e_ij = f_ij0 (q_i·W_e0) + f_ij1 (q_i·W_e1) + q_i·b_e`
//!   and `Σ_j a_ij e_ij = (Σ_j a_ij f_ij0) W_e0 + (Σ_j a_ij f_ij1) W_e1 + (Σ_j a_ij) b_e`;
//! * attention is vectorised over query nodes (16 per register), so the softmax needs no
//!   horizontal reductions;
//! * the class embedding is folded into the input layer (`E W_in[:C] + b_in`, one row per
//!   class), leaving a `2·box_dim`-wide product per node;
//! * all intermediates live in a caller-owned [`Scratch`], sized by the chunk (not the
//!   batch), so a warm call allocates nothing.
//!
//! Masks are assumed 0/1 (`node_mask != 0` means real), as [`crate::scene::GraphBatch`] produces.

mod encoder;
pub(crate) mod kernels;

use std::collections::HashMap;

use burn::store::ModuleSnapshot;

pub use encoder::FastEncoder;
pub use kernels::Isa;

use crate::model::GoalClassifier;
use kernels::{dispatch, ABuf, Act, Gemm, Kernel, Packed};

/// Reusable buffers of the fast path. Grows to the largest chunk / batch seen, then stays.
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    pub(crate) x: ABuf,
    pub(crate) qkv: ABuf,
    pub(crate) agg: ABuf,
    pub(crate) mid: ABuf,
    pub(crate) tmp: ABuf,
    /// Edge tables, one per edge feature, back to back.
    pub(crate) et: ABuf,
    pub(crate) att: ABuf,
    pub(crate) pooled: ABuf,
    pub(crate) hid: ABuf,
    pub(crate) cls: ABuf,
    /// Per chunk graph: first row (plus the end).
    pub(crate) rows: Vec<usize>,
    /// Per row: the node's index in its graph.
    pub(crate) idx: Vec<u32>,
    /// Per chunk graph: offset of its edge tables.
    pub(crate) eoff: Vec<usize>,
    /// `RewardModel::score_fast`'s embeddings and probabilities.
    pub(crate) z: Vec<f32>,
    pub(crate) probs: Vec<f32>,
}

impl Scratch {
    pub fn new() -> Self {
        Self::default()
    }

    /// Floats currently held (for memory accounting).
    pub fn floats(&self) -> usize {
        [
            &self.x,
            &self.qkv,
            &self.agg,
            &self.mid,
            &self.tmp,
            &self.et,
            &self.att,
            &self.pooled,
            &self.hid,
            &self.cls,
        ]
        .iter()
        .map(|b| b.capacity())
        .sum::<usize>()
            + self.z.capacity()
            + self.probs.capacity()
    }
}

/// A module's parameters by record name (`layers.0.query.weight`), as `(shape, f32 values)`.
pub(crate) struct Weights(HashMap<String, (Vec<usize>, Vec<f32>)>);

impl Weights {
    pub(crate) fn of<M: ModuleSnapshot>(module: &M) -> Self {
        let map = module
            .collect(None, None, false)
            .into_iter()
            .map(|t| {
                let name = t.name.clone();
                let data = burn::store::bridge::into_data(t)
                    .unwrap_or_else(|e| panic!("parameter {name}: {e:?}"));
                let shape = data.shape().to_vec();
                let values = data
                    .convert::<f32>()
                    .try_to_vec::<f32>()
                    .unwrap_or_else(|e| panic!("parameter {name}: {e:?}"));
                (name, (shape, values))
            })
            .collect();
        Self(map)
    }

    pub(crate) fn get(&self, name: &str) -> (&[usize], &[f32]) {
        let (s, v) = self
            .0
            .get(name)
            .unwrap_or_else(|| panic!("fast path: no parameter {name}"));
        (s, v)
    }

    pub(crate) fn opt(&self, name: &str) -> Option<&[f32]> {
        self.0.get(name).map(|(_, v)| v.as_slice())
    }

    /// A `Linear` at `prefix`: `(weight [in, out], bias, in, out)`.
    pub(crate) fn linear(&self, prefix: &str) -> (Vec<f32>, Option<Vec<f32>>, usize, usize) {
        let (shape, w) = self.get(&format!("{prefix}.weight"));
        assert_eq!(shape.len(), 2, "{prefix}.weight is not a matrix");
        (
            w.to_vec(),
            self.opt(&format!("{prefix}.bias")).map(|b| b.to_vec()),
            shape[0],
            shape[1],
        )
    }

    pub(crate) fn packed(&self, prefix: &str) -> Packed {
        let (w, b, k, n) = self.linear(prefix);
        Packed::new(&w, b.as_deref(), k, n)
    }
}

/// The goal classifier `σ(c(z))` on the fast path.
#[derive(Debug, Clone)]
pub struct FastClassifier {
    isa: Isa,
    embedding: usize,
    hidden: Packed,
    logit_w: Vec<f32>,
    logit_b: f32,
}

impl FastClassifier {
    pub fn new(classifier: &GoalClassifier) -> Self {
        let w = Weights::of(classifier);
        let hidden = w.packed("hidden");
        let (lw, lb, k, n) = w.linear("logit");
        assert!(
            k == hidden.n && n == 1,
            "classifier logit layer must be [{}, 1]",
            hidden.n
        );
        Self {
            isa: Isa::detect(),
            embedding: hidden.k,
            hidden,
            logit_w: lw,
            logit_b: lb.map_or(0.0, |b| b[0]),
        }
    }

    /// Forces an instruction set (tests and benchmarks). Panics if the CPU lacks it.
    pub fn with_isa(mut self, isa: Isa) -> Self {
        assert!(isa.supported(), "{isa:?} is not supported by this CPU");
        self.isa = isa;
        self
    }

    pub fn embedding_dim(&self) -> usize {
        self.embedding
    }

    /// Goal probabilities `[B]` of embeddings `z: [B, D]`, written to `out[..b]`.
    pub fn probs(&self, z: &[f32], b: usize, scratch: &mut Scratch, out: &mut [f32]) {
        let (d, hd) = (self.embedding, self.hidden.n);
        assert_eq!(z.len(), b * d, "z must be [B, D]");
        assert!(out.len() >= b, "out shorter than the batch");
        if b == 0 {
            return;
        }
        let hbuf = scratch.cls.get(b * hd);
        let g = Gemm {
            m: b,
            a: z,
            lda: d,
            w: &self.hidden,
            res: None,
            act: Act::Relu,
        };
        dispatch!(self.isa, K => K::gemm(&g, hbuf, hd));
        for (o, h) in out.iter_mut().zip(hbuf.chunks_exact(hd)) {
            let logit = kernels::sum_products(h, &self.logit_w) + self.logit_b;
            *o = sigmoid(logit);
        }
    }
}

/// burn's sigmoid, `exp(−ln(1 + exp(−x)))`, in the same float operations.
#[inline]
pub(crate) fn sigmoid(x: f32) -> f32 {
    (-((-x).exp() + 1.0).ln()).exp()
}

/// The fast path's elementwise functions through the real kernels, for tests.
#[doc(hidden)]
pub mod testing {
    use super::kernels::{dispatch, Act, Gemm, Kernel, Packed};
    use super::Isa;

    /// `out = gelu(xs)` through the GEMM epilogue (a 1×1 identity layer).
    pub fn gelu(isa: Isa, xs: &[f32], out: &mut [f32]) {
        assert!(isa.supported());
        let w = Packed::new(&[1.0], None, 1, 1);
        let g = Gemm {
            m: xs.len(),
            a: xs,
            lda: 1,
            w: &w,
            res: None,
            act: Act::Gelu,
        };
        dispatch!(isa, K => K::gemm(&g, out, 1));
    }

    /// `out = exp(xs)` through the softmax's 16-lane `exp` (the tail through the scalar one).
    pub fn exp(isa: Isa, xs: &[f32], out: &mut [f32]) {
        assert!(isa.supported());
        assert_eq!(xs.len(), out.len());
        dispatch!(isa, K => {
            let full = xs.len() / 16 * 16;
            for i in (0..full).step_by(16) {
                // SAFETY: i + 16 ≤ len for both slices.
                unsafe { K::vstore(out.as_mut_ptr().add(i), K::vexp(K::vload(xs.as_ptr().add(i)))) }
            }
            for (o, &x) in out[full..].iter_mut().zip(&xs[full..]) {
                *o = K::exp(x);
            }
        });
    }
}
