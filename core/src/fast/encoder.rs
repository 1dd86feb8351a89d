//! The graph encoder φ on the fast path (see the module docs of `crate::fast`).

use super::kernels::{self, dispatch, Act, Gemm, Isa, Kernel, Packed};
use super::{Scratch, Weights};
use crate::model::GraphEncoder;
use crate::scene::{GraphBatch, MAX_EDGE_FEATURES};

/// burn's `LayerNormConfig` default, which the encoder uses.
const LN_EPS: f32 = 1e-5;
/// Rows (real nodes) per chunk: the chunk's activations stay in L2 while the weights stream.
const CHUNK_ROWS: usize = 256;
/// Query nodes per attention register.
const L: usize = 16;

#[derive(Debug, Clone)]
struct Layer {
    /// `[H, 3H]`: query | key | value.
    qkv: Packed,
    out: Packed,
    mlp_in: Packed,
    mlp_out: Packed,
    ln1: (Vec<f32>, Vec<f32>),
    ln2: (Vec<f32>, Vec<f32>),
    /// Edge projection rows `W_e[c]` (`E` of them) and bias `b_e`, each `[H]`.
    we: Vec<Vec<f32>>,
    be: Vec<f32>,
}

/// The graph encoder φ with its weights repacked for the fast path.
#[derive(Debug, Clone)]
pub struct FastEncoder {
    isa: Isa,
    hidden: usize,
    heads: usize,
    embedding: usize,
    geometry: usize,
    /// Edge feature width `E`.
    edges: usize,
    num_classes: usize,
    /// `[C, H]`: `E W_in[:ce] + b_in`, the input layer's class part per class.
    class_table: Vec<f32>,
    /// `[2·box_dim, H]`: the input layer's geometry rows.
    geo_w: Vec<f32>,
    layers: Vec<Layer>,
    head_in: Packed,
    head_out: Packed,
}

impl FastEncoder {
    /// Copies and repacks the weights of `encoder` (`heads` attention heads per layer).
    pub fn new(encoder: &GraphEncoder, heads: usize) -> Self {
        let w = Weights::of(encoder);
        let (eshape, emb) = w.get("class_embedding.weight");
        let (num_classes, ce) = (eshape[0], eshape[1]);
        let (win, bin, k_in, hidden) = w.linear("input");
        assert!(k_in > ce, "input layer narrower than the class embedding");
        assert!(
            heads > 0 && hidden % heads == 0,
            "hidden {hidden} is not a multiple of heads {heads}"
        );
        let geometry = k_in - ce;
        let bin = bin.unwrap_or_else(|| vec![0.0; hidden]);
        let mut class_table = vec![0.0f32; num_classes * hidden];
        for c in 0..num_classes {
            let row = &mut class_table[c * hidden..(c + 1) * hidden];
            row.copy_from_slice(&bin);
            for k in 0..ce {
                let e = emb[c * ce + k];
                for (o, wv) in row.iter_mut().zip(&win[k * hidden..(k + 1) * hidden]) {
                    *o += e * wv;
                }
            }
        }
        let geo_w = win[ce * hidden..].to_vec();
        let mut layers: Vec<Layer> = Vec::new();
        while w
            .opt(&format!("layers.{}.query.weight", layers.len()))
            .is_some()
        {
            let p = format!("layers.{}", layers.len());
            let (q, qb, _, _) = w.linear(&format!("{p}.query"));
            let (k, kb, _, _) = w.linear(&format!("{p}.key"));
            let (v, vb, _, _) = w.linear(&format!("{p}.value"));
            let h = hidden;
            let mut wqkv = vec![0.0f32; h * 3 * h];
            for r in 0..h {
                for (part, m) in [&q, &k, &v].into_iter().enumerate() {
                    wqkv[r * 3 * h + part * h..r * 3 * h + (part + 1) * h]
                        .copy_from_slice(&m[r * h..(r + 1) * h]);
                }
            }
            let zeros = vec![0.0f32; h];
            let bqkv: Vec<f32> = [qb, kb, vb]
                .iter()
                .flat_map(|b| b.as_deref().unwrap_or(&zeros).to_vec())
                .collect();
            let (we, eb, ek, en) = w.linear(&format!("{p}.edge"));
            assert!(
                (1..=MAX_EDGE_FEATURES).contains(&ek) && en == h,
                "edge projection must be [E <= {MAX_EDGE_FEATURES}, {h}], not [{ek}, {en}]"
            );
            assert!(
                layers.first().is_none_or(|l| l.we.len() == ek),
                "layers disagree on the edge width"
            );
            let norm = |n: &str| {
                let g = w.get(&format!("{p}.{n}.gamma")).1.to_vec();
                let b = w
                    .opt(&format!("{p}.{n}.beta"))
                    .map_or_else(|| vec![0.0; h], |b| b.to_vec());
                (g, b)
            };
            layers.push(Layer {
                qkv: Packed::new(&wqkv, Some(&bqkv), h, 3 * h),
                out: w.packed(&format!("{p}.out")),
                mlp_in: w.packed(&format!("{p}.mlp_in")),
                mlp_out: w.packed(&format!("{p}.mlp_out")),
                ln1: norm("norm1"),
                ln2: norm("norm2"),
                we: we.chunks(h).map(<[f32]>::to_vec).collect(),
                be: eb.unwrap_or_else(|| vec![0.0; h]),
            });
        }
        let edges = layers.first().map_or(2, |l| l.we.len());
        let head_in = w.packed("head_in");
        let head_out = w.packed("head_out");
        Self {
            isa: Isa::detect(),
            hidden,
            heads,
            embedding: head_out.n,
            geometry,
            edges,
            num_classes,
            class_table,
            geo_w,
            layers,
            head_in,
            head_out,
        }
    }

    /// Forces an instruction set (tests and benchmarks). Panics if the CPU lacks it.
    pub fn with_isa(mut self, isa: Isa) -> Self {
        assert!(isa.supported(), "{isa:?} is not supported by this CPU");
        self.isa = isa;
        self
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Embedding size D.
    pub fn embedding_dim(&self) -> usize {
        self.embedding
    }

    pub fn hidden(&self) -> usize {
        self.hidden
    }

    pub fn layers(&self) -> usize {
        self.layers.len()
    }

    /// Embeddings `[B, D]` of `batch`, row-major into `out` (`out.len() == B·D`).
    pub fn embed(&self, batch: &GraphBatch, scratch: &mut Scratch, out: &mut [f32]) {
        let (b, n) = (batch.len, batch.nodes);
        assert_eq!(out.len(), b * self.embedding, "out must be [B, D]");
        assert_eq!(
            2 * batch.box_dim,
            self.geometry,
            "batch box_dim does not match the encoder"
        );
        assert!(
            batch.class_ids.len() == b * n
                && batch.node_mask.len() == b * n
                && batch.pool_weight.len() == b * n
                && batch.geometry.len() == b * n * self.geometry
                && batch.edge_width == self.edges
                && batch.edges.len() == b * n * n * self.edges,
            "inconsistent GraphBatch buffers"
        );
        if b == 0 {
            return;
        }
        let per_chunk = (CHUNK_ROWS / n.max(1)).max(1);
        dispatch!(self.isa, K => {
            let mut g0 = 0;
            while g0 < b {
                let g1 = (g0 + per_chunk).min(b);
                let d = self.embedding;
                self.chunk::<K>(batch, g0, g1, scratch, &mut out[g0 * d..g1 * d]);
                g0 = g1;
            }
        });
    }

    /// Graphs `g0..g1` of `bt` into `out: [g1 − g0, D]`.
    #[inline(always)]
    fn chunk<K: Kernel>(
        &self,
        bt: &GraphBatch,
        g0: usize,
        g1: usize,
        s: &mut Scratch,
        out: &mut [f32],
    ) {
        let (n, h, geo) = (bt.nodes, self.hidden, self.geometry);
        let ng = g1 - g0;
        // Real nodes of each graph, in order.
        s.rows.clear();
        s.idx.clear();
        s.eoff.clear();
        let mut eo = 0;
        for gb in g0..g1 {
            let start = s.idx.len();
            s.rows.push(start);
            s.eoff.push(eo);
            for i in 0..n {
                if bt.node_mask[gb * n + i] != 0.0 {
                    s.idx.push(i as u32);
                }
            }
            let nn = s.idx.len() - start;
            eo += nn * nn.div_ceil(L) * L;
        }
        s.rows.push(s.idx.len());
        let m = s.idx.len();
        let Scratch {
            x,
            qkv,
            agg,
            mid,
            tmp,
            et,
            att,
            pooled,
            hid,
            rows,
            idx,
            eoff,
            ..
        } = s;
        let (rows, idx, eoff) = (&rows[..], &idx[..], &eoff[..]);
        let x = x.get(m * h);
        let qkv = qkv.get(m * 3 * h);
        let agg = agg.get(m * h);
        let mid = mid.get(m * 2 * h);
        let tmp = tmp.get(m * h);
        let ne = self.edges;
        let et = et.get(ne * eo);
        let dh = h / self.heads;
        let att = att.get(dh * L + n * L);

        // Input layer: class row + geometry · W_geo.
        for (gi, gb) in (g0..g1).enumerate() {
            for r in rows[gi]..rows[gi + 1] {
                let node = gb * n + idx[r] as usize;
                let cid = bt.class_ids[node] as usize;
                let xr = &mut x[r * h..(r + 1) * h];
                xr.copy_from_slice(&self.class_table[cid * h..(cid + 1) * h]);
                for (kk, &g) in bt.geometry[node * geo..(node + 1) * geo].iter().enumerate() {
                    for (o, &wv) in xr.iter_mut().zip(&self.geo_w[kk * h..(kk + 1) * h]) {
                        *o = K::madd(g, wv, *o);
                    }
                }
            }
        }
        // Edge tables, transposed, one per feature c (at c·eo): et_c[j][i] = feature c of the
        // edge i → j (query i, key j).
        for (gi, gb) in (g0..g1).enumerate() {
            let (r0, nn) = (rows[gi], rows[gi + 1] - rows[gi]);
            let np = nn.div_ceil(L) * L;
            for j in 0..nn {
                let oj = idx[r0 + j] as usize;
                for i in 0..np {
                    let t = eoff[gi] + j * np + i;
                    let e = ((gb * n + idx[r0 + i.min(nn - 1)] as usize) * n + oj) * ne;
                    for c in 0..ne {
                        et[c * eo + t] = if i < nn { bt.edges[e + c] } else { 0.0 };
                    }
                }
            }
        }

        for l in &self.layers {
            K::gemm(
                &Gemm {
                    m,
                    a: x,
                    lda: h,
                    w: &l.qkv,
                    res: None,
                    act: Act::None,
                },
                qkv,
                3 * h,
            );
            self.attention::<K>(l, qkv, agg, rows, eoff, (et, eo), att);
            K::gemm(
                &Gemm {
                    m,
                    a: agg,
                    lda: h,
                    w: &l.out,
                    res: Some((x, h)),
                    act: Act::None,
                },
                tmp,
                h,
            );
            kernels::layer_norm(tmp, x, h, &l.ln1.0, &l.ln1.1, LN_EPS);
            K::gemm(
                &Gemm {
                    m,
                    a: x,
                    lda: h,
                    w: &l.mlp_in,
                    res: None,
                    act: Act::Gelu,
                },
                mid,
                2 * h,
            );
            K::gemm(
                &Gemm {
                    m,
                    a: mid,
                    lda: 2 * h,
                    w: &l.mlp_out,
                    res: Some((x, h)),
                    act: Act::None,
                },
                tmp,
                h,
            );
            kernels::layer_norm(tmp, x, h, &l.ln2.0, &l.ln2.1, LN_EPS);
        }

        // h̄ = Σ w_i h_i / max(Σ w_i, 1e-12) (masked nodes are zero but count in Σ w).
        let pooled = pooled.get(ng * h);
        for (gi, gb) in (g0..g1).enumerate() {
            let w = &bt.pool_weight[gb * n..(gb + 1) * n];
            let total = w.iter().sum::<f32>().max(1e-12);
            let pr = &mut pooled[gi * h..(gi + 1) * h];
            pr.fill(0.0);
            for r in rows[gi]..rows[gi + 1] {
                let wi = w[idx[r] as usize];
                for (o, &v) in pr.iter_mut().zip(&x[r * h..(r + 1) * h]) {
                    *o = K::madd(v, wi, *o);
                }
            }
            for o in pr.iter_mut() {
                *o /= total;
            }
        }
        let hid = hid.get(ng * h);
        K::gemm(
            &Gemm {
                m: ng,
                a: pooled,
                lda: h,
                w: &self.head_in,
                res: None,
                act: Act::Relu,
            },
            hid,
            h,
        );
        K::gemm(
            &Gemm {
                m: ng,
                a: hid,
                lda: h,
                w: &self.head_out,
                res: None,
                act: Act::None,
            },
            out,
            self.embedding,
        );
    }

    /// Masked multi-head attention with edge terms, per graph, vectorised over query nodes
    /// (16 per register, so the softmax needs no horizontal reductions). Loops carry several
    /// independent accumulators: one FMA chain is bound by latency, not throughput.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn attention<K: Kernel>(
        &self,
        l: &Layer,
        qkv: &[f32],
        agg: &mut [f32],
        rows: &[usize],
        eoff: &[usize],
        (et, eo): (&[f32], usize),
        att: &mut [f32],
    ) {
        let h = self.hidden;
        let (heads, dh) = (self.heads, h / self.heads);
        let ld = 3 * h;
        let inv_sqrt_dh = 1.0 / (dh as f32).sqrt();
        let m = *rows.last().unwrap();
        let nmax = (0..rows.len() - 1)
            .map(|g| rows[g + 1] - rows[g])
            .max()
            .unwrap_or(0);
        assert!(qkv.len() >= m * ld && agg.len() >= m * h && att.len() >= dh * L + nmax * L);
        let (qt, lt) = att.split_at_mut(dh * L);
        let (qt, lt) = (qt.as_mut_ptr(), lt.as_mut_ptr());
        for gi in 0..rows.len() - 1 {
            let (r0, nn) = (rows[gi], rows[gi + 1] - rows[gi]);
            if nn <= 1 {
                // A lone node attends to nothing: burn's masked softmax gives it a zero row.
                agg[r0 * h..(r0 + nn) * h].fill(0.0);
                continue;
            }
            let np = nn.div_ceil(L) * L;
            let ne = l.we.len();
            let eg: [*const f32; MAX_EDGE_FEATURES] = std::array::from_fn(|c| {
                if c < ne {
                    et[c * eo + eoff[gi]..c * eo + eoff[gi] + nn * np].as_ptr()
                } else {
                    std::ptr::null()
                }
            });
            // SAFETY: every pointer below stays inside the slices bounded above: rows
            // r0..r0+nn of qkv / agg, nn·np edge entries, dh·16 + nn·16 floats of att.
            unsafe {
                let row = |r: usize| qkv.as_ptr().add((r0 + r) * ld);
                for hd in 0..heads {
                    let off = hd * dh;
                    let we: [&[f32]; MAX_EDGE_FEATURES] = std::array::from_fn(|c| {
                        if c < ne {
                            &l.we[c][off..off + dh]
                        } else {
                            &[][..]
                        }
                    });
                    let be = &l.be[off..off + dh];
                    for ib in (0..nn).step_by(L) {
                        let ni = L.min(nn - ib);
                        let block: u16 = if ni == L { u16::MAX } else { (1u16 << ni) - 1 };
                        // Valid keys of the block's queries: real, not the query itself.
                        let valid = |j: usize| {
                            if (ib..ib + L).contains(&j) {
                                block & !(1u16 << (j - ib))
                            } else {
                                block
                            }
                        };
                        // Qt[d][i]: the block's queries, transposed (lanes past the block 0).
                        for li in 0..L {
                            let q = row(ib + li.min(ni - 1)).add(off);
                            let keep = li < ni;
                            for d in 0..dh {
                                *qt.add(d * L + li) = if keep { *q.add(d) } else { 0.0 };
                            }
                        }
                        // u_c = q · W_e[c], q · b_e: two chains each (even / odd d).
                        let z = K::vsplat(0.0);
                        let (mut u, mut ub, mut v, mut vb) =
                            ([z; MAX_EDGE_FEATURES], z, [z; MAX_EDGE_FEATURES], z);
                        let mut d = 0;
                        while d + 1 < dh {
                            let (qa, qb) = (K::vload(qt.add(d * L)), K::vload(qt.add((d + 1) * L)));
                            for c in 0..ne {
                                u[c] = K::vfma(K::vsplat(we[c][d]), qa, u[c]);
                                v[c] = K::vfma(K::vsplat(we[c][d + 1]), qb, v[c]);
                            }
                            ub = K::vfma(K::vsplat(be[d]), qa, ub);
                            vb = K::vfma(K::vsplat(be[d + 1]), qb, vb);
                            d += 2;
                        }
                        if d < dh {
                            let qa = K::vload(qt.add(d * L));
                            for c in 0..ne {
                                u[c] = K::vfma(K::vsplat(we[c][d]), qa, u[c]);
                            }
                            ub = K::vfma(K::vsplat(be[d]), qa, ub);
                        }
                        for c in 0..ne {
                            u[c] = K::vadd(u[c], v[c]);
                        }
                        let ub = K::vadd(ub, vb);
                        // Logits (q·k + q·e) / √dh of four keys at a time; row maxima.
                        let scale = K::vsplat(inv_sqrt_dh);
                        let ninf = K::vsplat(f32::NEG_INFINITY);
                        let mut mx = ninf;
                        for j0 in (0..nn).step_by(4) {
                            let nj = 4.min(nn - j0);
                            let kp = [0, 1, 2, 3].map(|t| row(j0 + t.min(nj - 1)).add(h + off));
                            let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
                            for d in 0..dh {
                                let qd = K::vload(qt.add(d * L));
                                a0 = K::vfma(K::vsplat(*kp[0].add(d)), qd, a0);
                                a1 = K::vfma(K::vsplat(*kp[1].add(d)), qd, a1);
                                a2 = K::vfma(K::vsplat(*kp[2].add(d)), qd, a2);
                                a3 = K::vfma(K::vsplat(*kp[3].add(d)), qd, a3);
                            }
                            for (t, acc) in [a0, a1, a2, a3].into_iter().enumerate().take(nj) {
                                let j = j0 + t;
                                let mut qe = ub;
                                for c in (0..ne).rev() {
                                    qe = K::vfma(K::vload(eg[c].add(j * np + ib)), u[c], qe);
                                }
                                let v = K::vblend(valid(j), K::vmul(K::vadd(acc, qe), scale), ninf);
                                mx = K::vmax(mx, v);
                                K::vstore(lt.add(j * L), v);
                            }
                        }
                        // Softmax over keys (masked keys exactly 0, as burn's `· mask`).
                        let mut total = z;
                        for j in 0..nn {
                            let v = K::vload(lt.add(j * L));
                            let p = K::vblend(valid(j), K::vexp(K::vsub(v, mx)), z);
                            K::vstore(lt.add(j * L), p);
                            total = K::vadd(total, p);
                        }
                        let inv = K::vblend(block, K::vdiv(K::vsplat(1.0), total), z);
                        let (mut sv, mut ss) = ([z; MAX_EDGE_FEATURES], z);
                        for j in 0..nn {
                            let a = K::vmul(K::vload(lt.add(j * L)), inv);
                            K::vstore(lt.add(j * L), a);
                            for c in 0..ne {
                                sv[c] = K::vfma(a, K::vload(eg[c].add(j * np + ib)), sv[c]);
                            }
                            ss = K::vadd(ss, a);
                        }
                        let (mut sa, mut ssa) = ([[0.0f32; L]; MAX_EDGE_FEATURES], [0.0f32; L]);
                        for c in 0..ne {
                            K::vstore(sa[c].as_mut_ptr(), sv[c]);
                        }
                        K::vstore(ssa.as_mut_ptr(), ss);
                        // out_i = Σ_j a_ij v_j + Σ_c s_ci W_ec + s_i b_e: four queries
                        // and 16 features at a time.
                        for i0 in (0..ni).step_by(4) {
                            let nr = 4.min(ni - i0);
                            let lis = [0, 1, 2, 3].map(|t| i0 + t.min(nr - 1));
                            let init = |li: usize, d: usize| {
                                (0..ne).rev().fold(ssa[li] * be[d], |acc, c| {
                                    K::madd(sa[c][li], we[c][d], acc)
                                })
                            };
                            let mut dc = 0;
                            while dc + 16 <= dh {
                                let wb = K::vload(be[dc..].as_ptr());
                                let mut acc = lis.map(|li| {
                                    (0..ne)
                                        .rev()
                                        .fold(K::vmul(K::vsplat(ssa[li]), wb), |acc, c| {
                                            K::vfma(
                                                K::vsplat(sa[c][li]),
                                                K::vload(we[c][dc..].as_ptr()),
                                                acc,
                                            )
                                        })
                                });
                                for j in 0..nn {
                                    let v = K::vload(row(j).add(2 * h + off + dc));
                                    let ar = lt.add(j * L);
                                    acc[0] = K::vfma(K::vsplat(*ar.add(lis[0])), v, acc[0]);
                                    acc[1] = K::vfma(K::vsplat(*ar.add(lis[1])), v, acc[1]);
                                    acc[2] = K::vfma(K::vsplat(*ar.add(lis[2])), v, acc[2]);
                                    acc[3] = K::vfma(K::vsplat(*ar.add(lis[3])), v, acc[3]);
                                }
                                for (t, acc) in acc.iter().enumerate().take(nr) {
                                    K::vstore(
                                        agg.as_mut_ptr().add((r0 + ib + i0 + t) * h + off + dc),
                                        *acc,
                                    );
                                }
                                dc += 16;
                            }
                            // Head sizes that are not a multiple of 16: the rest, lane by lane.
                            for &li in lis.iter().take(nr) {
                                let o = agg.as_mut_ptr().add((r0 + ib + li) * h + off);
                                for d in dc..dh {
                                    let mut acc = init(li, d);
                                    for j in 0..nn {
                                        acc = K::madd(
                                            *lt.add(j * L + li),
                                            *row(j).add(2 * h + off + d),
                                            acc,
                                        );
                                    }
                                    *o.add(d) = acc;
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// Classes the input layer knows.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }
}
