//! Numeric building blocks of the fast path: 64-byte aligned buffers, weight matrices packed
//! into 32-column panels, a register-blocked GEMM with a fused epilogue (bias, residual,
//! ReLU / exact-erf GELU), and branch-free `exp` / `erf` that vectorise.
//!
//! Three instruction sets share every line of code above the GEMM micro-kernel: AVX-512
//! (hand-written micro-kernel with intrinsics), AVX2+FMA and plain baseline x86-64 / other
//! targets (a portable micro-kernel LLVM vectorises). The ISA is chosen once, at runtime.

/// Columns per packed weight panel (two AVX-512 registers).
pub(crate) const NR: usize = 32;
/// Rows per AVX-512 micro-kernel call: 12 × 2 accumulators + 2 weight registers + 1 broadcast.
#[cfg(target_arch = "x86_64")]
const MR_AVX512: usize = 12;
/// Rows per portable micro-kernel call.
const MR_PORTABLE: usize = 4;

/// Instruction set the fast path runs with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F micro-kernel (x86-64 with AVX-512F, AVX2 and FMA).
    Avx512,
    /// Portable micro-kernel compiled for AVX2 + FMA.
    Avx2,
    /// Portable micro-kernel for the baseline target (no FMA).
    Generic,
}

impl Isa {
    /// The best ISA this CPU supports.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma");
            if avx2 && std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if avx2 {
                return Isa::Avx2;
            }
        }
        Isa::Generic
    }

    /// Whether this CPU can run `self`.
    pub fn supported(self) -> bool {
        match self {
            Isa::Generic => true,
            Isa::Avx2 => matches!(Isa::detect(), Isa::Avx2 | Isa::Avx512),
            Isa::Avx512 => Isa::detect() == Isa::Avx512,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Aligned buffers
// ---------------------------------------------------------------------------------------

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// A growable f32 buffer whose start is 64-byte aligned. Growing is the only allocation.
#[derive(Clone, Default)]
pub(crate) struct ABuf {
    lines: Vec<Line>,
}

impl std::fmt::Debug for ABuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ABuf({} floats)", self.lines.len() * 16)
    }
}

impl ABuf {
    /// The first `len` floats (grown, zero-filled, when shorter).
    pub(crate) fn get(&mut self, len: usize) -> &mut [f32] {
        let lines = len.div_ceil(16);
        if self.lines.len() < lines {
            self.lines.resize(lines, Line([0.0; 16]));
        }
        // SAFETY: `Line` is `repr(C)` over `[f32; 16]`, so the lines are `16·lines` floats.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut f32, len) }
    }

    pub(crate) fn as_slice(&self) -> &[f32] {
        // SAFETY: as in `get`.
        unsafe {
            std::slice::from_raw_parts(self.lines.as_ptr() as *const f32, self.lines.len() * 16)
        }
    }

    /// Floats held.
    pub(crate) fn capacity(&self) -> usize {
        self.lines.len() * 16
    }
}

// ---------------------------------------------------------------------------------------
// Packed weights
// ---------------------------------------------------------------------------------------

/// A `[k, n]` weight matrix (burn's `Linear` layout, `y = x W + b`) and its bias, packed in
/// panels of [`NR`] columns: panel `p` holds rows `0..k` of columns `32p..32p+32`
/// contiguously, zero-padded past `n`.
#[derive(Clone, Debug)]
pub(crate) struct Packed {
    pub k: usize,
    pub n: usize,
    data: ABuf,
    bias: ABuf,
}

impl Packed {
    /// `w` row-major `[k, n]`; `bias` of length `n` (zeros when `None`).
    pub(crate) fn new(w: &[f32], bias: Option<&[f32]>, k: usize, n: usize) -> Self {
        assert_eq!(w.len(), k * n, "weight shape");
        let panels = n.div_ceil(NR);
        let mut data = ABuf::default();
        let d = data.get(panels * k * NR);
        for p in 0..panels {
            for kk in 0..k {
                for j in 0..NR {
                    let col = p * NR + j;
                    d[(p * k + kk) * NR + j] = if col < n { w[kk * n + col] } else { 0.0 };
                }
            }
        }
        let mut b = ABuf::default();
        let bd = b.get(panels * NR);
        if let Some(bias) = bias {
            assert_eq!(bias.len(), n, "bias shape");
            bd[..n].copy_from_slice(bias);
        }
        Self {
            k,
            n,
            data,
            bias: b,
        }
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(NR)
    }

    fn panel(&self, p: usize) -> *const f32 {
        self.data.as_slice()[p * self.k * NR..].as_ptr()
    }

    fn bias_panel(&self, p: usize) -> *const f32 {
        self.bias.as_slice()[p * NR..].as_ptr()
    }
}

/// What the GEMM applies to `x W + b` before storing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Act {
    None,
    Relu,
    Gelu,
}

/// `c[m, n] = act(a[m, k] · W + b (+ res[m, n]))`, row strides `lda`, `ldc`, `ldr`.
pub(crate) struct Gemm<'a> {
    pub m: usize,
    pub a: &'a [f32],
    pub lda: usize,
    pub w: &'a Packed,
    pub res: Option<(&'a [f32], usize)>,
    pub act: Act,
}

impl Gemm<'_> {
    fn check(&self, c: &[f32], ldc: usize) {
        let (m, k, n) = (self.m, self.w.k, self.w.n);
        if m == 0 {
            return;
        }
        assert!(self.lda >= k && ldc >= n, "gemm strides");
        assert!(self.a.len() >= (m - 1) * self.lda + k, "gemm lhs too short");
        assert!(c.len() >= (m - 1) * ldc + n, "gemm output too short");
        if let Some((r, ldr)) = self.res {
            assert!(
                ldr >= n && r.len() >= (m - 1) * ldr + n,
                "gemm residual too short"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------
// Scalar math (inlined into vectorised loops)
// ---------------------------------------------------------------------------------------

#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

// Eigen's / XLA's coefficients, as published (rounded to f32 by the compiler).
#[allow(clippy::excessive_precision)]
const ERF_ALPHA: [f32; 7] = [
    -2.72614225801306e-10,
    2.77068142495902e-08,
    -2.10102402082508e-06,
    -5.69250639462346e-05,
    -7.34990630326855e-04,
    -2.95459980854025e-03,
    -1.60960333262415e-02,
];
#[allow(clippy::excessive_precision)]
const ERF_BETA: [f32; 5] = [
    -1.45660718464996e-05,
    -2.13374055278905e-04,
    -1.68282697438203e-03,
    -7.37332916720468e-03,
    -1.42647390514189e-02,
];
// Cephes `expf`: ln 2 in two parts and the polynomial, highest degree first.
#[allow(clippy::excessive_precision)]
const EXP_C1: f32 = 0.693359375;
#[allow(clippy::excessive_precision)]
const EXP_C2: f32 = -2.12194440e-4;
#[allow(clippy::excessive_precision)]
const EXP_P: [f32; 6] = [
    1.9875691500e-4,
    1.3981999507e-3,
    8.3334519073e-3,
    4.1665795894e-2,
    1.6666665459e-1,
    5.0000001201e-1,
];

/// `erf` by Eigen's / XLA's rational approximation (absolute error < 2e-7, clamped to ±4).
#[inline(always)]
#[allow(clippy::manual_clamp)] // max/min: the form that vectorises, NaN-free
pub(crate) fn erf<const FMA: bool>(x: f32) -> f32 {
    let x = x.max(-4.0).min(4.0);
    let x2 = x * x;
    let mut p = ERF_ALPHA[0];
    for &c in &ERF_ALPHA[1..] {
        p = madd::<FMA>(x2, p, c);
    }
    let mut q = ERF_BETA[0];
    for &c in &ERF_BETA[1..] {
        q = madd::<FMA>(x2, q, c);
    }
    x * p / q
}

/// Exact (erf) GELU, as burn's `gelu`.
#[inline(always)]
pub(crate) fn gelu<const FMA: bool>(x: f32) -> f32 {
    0.5 * x * (1.0 + erf::<FMA>(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// `exp` (Cephes `expf`: reduction to `[-ln2/2, ln2/2]`, degree-6 polynomial, `2ⁿ` by
/// exponent bits). Relative error ~2e-7 on `[-87.3, 88.7]`, the range it clamps to.
#[inline(always)]
#[allow(clippy::manual_clamp)]
pub(crate) fn exp<const FMA: bool>(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding and subtracting rounds to an integer
    let x = x.max(-87.3).min(88.7);
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = madd::<FMA>(n, -EXP_C2, madd::<FMA>(n, -EXP_C1, x));
    let mut y = EXP_P[0];
    for &c in &EXP_P[1..] {
        y = madd::<FMA>(y, r, c);
    }
    let y = madd::<FMA>(y, r * r, r) + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[inline(always)]
fn activate<const FMA: bool>(v: f32, act: Act) -> f32 {
    match act {
        Act::None => v,
        Act::Relu => v.max(0.0),
        Act::Gelu => gelu::<FMA>(v),
    }
}

// ---------------------------------------------------------------------------------------
// Portable GEMM (AVX2 / generic builds)
// ---------------------------------------------------------------------------------------

/// # Safety
/// `a` covers `MR` rows of `k` floats at stride `lda`, `b` one packed panel, `bias` 32 floats,
/// `res` (unless null) and `c` `MR` rows of `ncols ≤ 32` floats at their strides.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn ukr_portable<const MR: usize, const FMA: bool>(
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    bias: *const f32,
    res: *const f32,
    ldr: usize,
    c: *mut f32,
    ldc: usize,
    ncols: usize,
    act: Act,
) {
    unsafe {
        let bias = &*(bias as *const [f32; NR]);
        let mut acc = [*bias; MR];
        for kk in 0..k {
            let bv = &*(b.add(kk * NR) as *const [f32; NR]);
            for (i, row) in acc.iter_mut().enumerate() {
                let av = *a.add(i * lda + kk);
                for j in 0..NR {
                    row[j] = madd::<FMA>(av, bv[j], row[j]);
                }
            }
        }
        for (i, row) in acc.iter_mut().enumerate() {
            if !res.is_null() {
                for (j, v) in row.iter_mut().enumerate().take(ncols) {
                    *v += *res.add(i * ldr + j);
                }
            }
            for (j, v) in row.iter().enumerate().take(ncols) {
                *c.add(i * ldc + j) = activate::<FMA>(*v, act);
            }
        }
    }
}

#[inline(always)]
pub(crate) fn gemm_portable<const FMA: bool>(g: &Gemm, c: &mut [f32], ldc: usize) {
    g.check(c, ldc);
    let (k, n) = (g.w.k, g.w.n);
    let (res, ldr) = g
        .res
        .map_or((std::ptr::null(), 0), |(r, l)| (r.as_ptr(), l));
    let mut i = 0;
    while i < g.m {
        let mr = MR_PORTABLE.min(g.m - i);
        for p in 0..g.w.panels() {
            let ncols = NR.min(n - p * NR);
            // SAFETY: bounds checked in `check`; the micro-kernel touches rows i..i+mr,
            // columns 32p..32p+ncols.
            unsafe {
                let a = g.a.as_ptr().add(i * g.lda);
                let r = if res.is_null() {
                    res
                } else {
                    res.add(i * ldr + p * NR)
                };
                let cc = c.as_mut_ptr().add(i * ldc + p * NR);
                let (b, bias) = (g.w.panel(p), g.w.bias_panel(p));
                match mr {
                    4 => {
                        ukr_portable::<4, FMA>(k, a, g.lda, b, bias, r, ldr, cc, ldc, ncols, g.act)
                    }
                    3 => {
                        ukr_portable::<3, FMA>(k, a, g.lda, b, bias, r, ldr, cc, ldc, ncols, g.act)
                    }
                    2 => {
                        ukr_portable::<2, FMA>(k, a, g.lda, b, bias, r, ldr, cc, ldc, ncols, g.act)
                    }
                    _ => {
                        ukr_portable::<1, FMA>(k, a, g.lda, b, bias, r, ldr, cc, ldc, ncols, g.act)
                    }
                }
            }
        }
        i += mr;
    }
}

// ---------------------------------------------------------------------------------------
// AVX-512 GEMM
// ---------------------------------------------------------------------------------------

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Act, Gemm, ERF_ALPHA, ERF_BETA, MR_AVX512, NR};
    use std::arch::x86_64::*;

    pub(crate) struct KAvx512;

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn erf(x: __m512) -> __m512 {
        let x = _mm512_max_ps(_mm512_min_ps(x, _mm512_set1_ps(4.0)), _mm512_set1_ps(-4.0));
        let x2 = _mm512_mul_ps(x, x);
        let mut p = _mm512_set1_ps(ERF_ALPHA[0]);
        for &c in &ERF_ALPHA[1..] {
            p = _mm512_fmadd_ps(x2, p, _mm512_set1_ps(c));
        }
        let mut q = _mm512_set1_ps(ERF_BETA[0]);
        for &c in &ERF_BETA[1..] {
            q = _mm512_fmadd_ps(x2, q, _mm512_set1_ps(c));
        }
        _mm512_div_ps(_mm512_mul_ps(x, p), q)
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn activate(v: __m512, act: Act) -> __m512 {
        match act {
            Act::None => v,
            Act::Relu => _mm512_max_ps(v, _mm512_setzero_ps()),
            Act::Gelu => {
                let e = erf(_mm512_mul_ps(
                    v,
                    _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2),
                ));
                _mm512_mul_ps(
                    _mm512_mul_ps(_mm512_set1_ps(0.5), v),
                    _mm512_add_ps(_mm512_set1_ps(1.0), e),
                )
            }
        }
    }

    /// # Safety
    /// As `ukr_portable`; `b` and `bias` are 64-byte aligned.
    #[inline]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn ukr<const MR: usize>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        bias: *const f32,
        res: *const f32,
        ldr: usize,
        c: *mut f32,
        ldc: usize,
        ncols: usize,
        act: Act,
    ) {
        unsafe {
            let mut c0 = [_mm512_load_ps(bias); MR];
            let mut c1 = [_mm512_load_ps(bias.add(16)); MR];
            let mut ap = a;
            let mut bp = b;
            for _ in 0..k {
                let b0 = _mm512_load_ps(bp);
                let b1 = _mm512_load_ps(bp.add(16));
                for i in 0..MR {
                    let av = _mm512_set1_ps(*ap.add(i * lda));
                    c0[i] = _mm512_fmadd_ps(av, b0, c0[i]);
                    c1[i] = _mm512_fmadd_ps(av, b1, c1[i]);
                }
                ap = ap.add(1);
                bp = bp.add(NR);
            }
            let m0: __mmask16 = if ncols >= 16 {
                0xffff
            } else {
                ((1u32 << ncols) - 1) as u16
            };
            let m1: __mmask16 = if ncols >= 32 {
                0xffff
            } else if ncols > 16 {
                ((1u32 << (ncols - 16)) - 1) as u16
            } else {
                0
            };
            for i in 0..MR {
                let (mut v0, mut v1) = (c0[i], c1[i]);
                if !res.is_null() {
                    let r = res.add(i * ldr);
                    v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, r));
                    v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, r.add(16)));
                }
                let o = c.add(i * ldc);
                _mm512_mask_storeu_ps(o, m0, activate(v0, act));
                _mm512_mask_storeu_ps(o.add(16), m1, activate(v1, act));
            }
        }
    }

    /// # Safety
    /// The CPU supports AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm(g: &Gemm, c: &mut [f32], ldc: usize) {
        unsafe {
            g.check(c, ldc);
            let (k, n) = (g.w.k, g.w.n);
            let (res, ldr) = g
                .res
                .map_or((std::ptr::null(), 0), |(r, l)| (r.as_ptr(), l));
            let mut i = 0;
            while i < g.m {
                let mr = MR_AVX512.min(g.m - i);
                for p in 0..g.w.panels() {
                    let ncols = NR.min(n - p * NR);
                    let a = g.a.as_ptr().add(i * g.lda);
                    let r = if res.is_null() {
                        res
                    } else {
                        res.add(i * ldr + p * NR)
                    };
                    let cc = c.as_mut_ptr().add(i * ldc + p * NR);
                    let (b, bias) = (g.w.panel(p), g.w.bias_panel(p));
                    macro_rules! call {
                    ($($n:literal)*) => {
                        match mr {
                            $($n => ukr::<$n>(k, a, g.lda, b, bias, r, ldr, cc, ldc, ncols, g.act),)*
                            _ => unreachable!(),
                        }
                    };
                }
                    call!(12 11 10 9 8 7 6 5 4 3 2 1);
                }
                i += mr;
            }
        }
    }
}

/// What the forward pass needs from an instruction set: its GEMM, scalar helpers, and
/// 16-lane vectors (`V`) for the attention. The vector operations are `unsafe`: the AVX-512
/// ones may only run where `Isa::Avx512` was detected, and all of them take raw pointers.
pub(crate) trait Kernel {
    type V: Copy;
    fn gemm(g: &Gemm, c: &mut [f32], ldc: usize);
    /// `a·b + c`, fused where the ISA has FMA.
    fn madd(a: f32, b: f32, c: f32) -> f32;
    fn exp(x: f32) -> f32;
    unsafe fn vsplat(x: f32) -> Self::V;
    unsafe fn vload(p: *const f32) -> Self::V;
    unsafe fn vstore(p: *mut f32, v: Self::V);
    unsafe fn vadd(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn vsub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn vmul(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn vdiv(a: Self::V, b: Self::V) -> Self::V;
    /// `a·b + c`
    unsafe fn vfma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn vmax(a: Self::V, b: Self::V) -> Self::V;
    /// Lane `i` from `a` where bit `i` of `m` is set, else from `b`.
    unsafe fn vblend(m: u16, a: Self::V, b: Self::V) -> Self::V;
    unsafe fn vexp(a: Self::V) -> Self::V;
}

pub(crate) struct KAvx2;
pub(crate) struct KGeneric;

macro_rules! portable_kernel {
    ($name:ident, $fma:literal) => {
        impl Kernel for $name {
            type V = [f32; 16];
            #[inline(always)]
            fn gemm(g: &Gemm, c: &mut [f32], ldc: usize) {
                gemm_portable::<$fma>(g, c, ldc)
            }
            #[inline(always)]
            fn madd(a: f32, b: f32, c: f32) -> f32 {
                madd::<$fma>(a, b, c)
            }
            #[inline(always)]
            fn exp(x: f32) -> f32 {
                exp::<$fma>(x)
            }
            #[inline(always)]
            unsafe fn vsplat(x: f32) -> Self::V {
                [x; 16]
            }
            #[inline(always)]
            unsafe fn vload(p: *const f32) -> Self::V {
                unsafe { std::ptr::read_unaligned(p as *const [f32; 16]) }
            }
            #[inline(always)]
            unsafe fn vstore(p: *mut f32, v: Self::V) {
                unsafe { std::ptr::write_unaligned(p as *mut [f32; 16], v) }
            }
            #[inline(always)]
            unsafe fn vadd(a: Self::V, b: Self::V) -> Self::V {
                std::array::from_fn(|i| a[i] + b[i])
            }
            #[inline(always)]
            unsafe fn vsub(a: Self::V, b: Self::V) -> Self::V {
                std::array::from_fn(|i| a[i] - b[i])
            }
            #[inline(always)]
            unsafe fn vmul(a: Self::V, b: Self::V) -> Self::V {
                std::array::from_fn(|i| a[i] * b[i])
            }
            #[inline(always)]
            unsafe fn vdiv(a: Self::V, b: Self::V) -> Self::V {
                std::array::from_fn(|i| a[i] / b[i])
            }
            #[inline(always)]
            unsafe fn vfma(a: Self::V, b: Self::V, c: Self::V) -> Self::V {
                std::array::from_fn(|i| madd::<$fma>(a[i], b[i], c[i]))
            }
            #[inline(always)]
            unsafe fn vmax(a: Self::V, b: Self::V) -> Self::V {
                std::array::from_fn(|i| if a[i] > b[i] { a[i] } else { b[i] })
            }
            #[inline(always)]
            unsafe fn vblend(m: u16, a: Self::V, b: Self::V) -> Self::V {
                std::array::from_fn(|i| if m >> i & 1 == 1 { a[i] } else { b[i] })
            }
            #[inline(always)]
            unsafe fn vexp(a: Self::V) -> Self::V {
                std::array::from_fn(|i| exp::<$fma>(a[i]))
            }
        }
    };
}
portable_kernel!(KAvx2, true);
portable_kernel!(KGeneric, false);

#[cfg(target_arch = "x86_64")]
pub(crate) use avx512::KAvx512;

#[cfg(target_arch = "x86_64")]
mod avx512_kernel {
    use super::avx512::{gemm, KAvx512};
    use super::{exp, madd, Gemm, Kernel, EXP_C1, EXP_C2, EXP_P};
    use std::arch::x86_64::*;

    impl Kernel for KAvx512 {
        type V = __m512;
        #[inline(always)]
        fn gemm(g: &Gemm, c: &mut [f32], ldc: usize) {
            // SAFETY: `KAvx512` is only instantiated behind `Isa::Avx512`, which checked the CPU.
            unsafe { gemm(g, c, ldc) }
        }
        #[inline(always)]
        fn madd(a: f32, b: f32, c: f32) -> f32 {
            madd::<true>(a, b, c)
        }
        #[inline(always)]
        fn exp(x: f32) -> f32 {
            exp::<true>(x)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vsplat(x: f32) -> __m512 {
            _mm512_set1_ps(x)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vload(p: *const f32) -> __m512 {
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vstore(p: *mut f32, v: __m512) {
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vadd(a: __m512, b: __m512) -> __m512 {
            _mm512_add_ps(a, b)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vsub(a: __m512, b: __m512) -> __m512 {
            _mm512_sub_ps(a, b)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vmul(a: __m512, b: __m512) -> __m512 {
            _mm512_mul_ps(a, b)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vdiv(a: __m512, b: __m512) -> __m512 {
            _mm512_div_ps(a, b)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vfma(a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_fmadd_ps(a, b, c)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vmax(a: __m512, b: __m512) -> __m512 {
            _mm512_max_ps(a, b)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vblend(m: u16, a: __m512, b: __m512) -> __m512 {
            _mm512_mask_blend_ps(m, b, a)
        }
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn vexp(x: __m512) -> __m512 {
            // As the scalar `exp`: n = round(x·log2 e), r = x − n·ln2 (two parts), degree-6
            // polynomial, then scale by 2ⁿ.
            let x = _mm512_max_ps(
                _mm512_min_ps(x, _mm512_set1_ps(88.7)),
                _mm512_set1_ps(-87.3),
            );
            let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
            );
            let r = _mm512_fmadd_ps(
                n,
                _mm512_set1_ps(-EXP_C2),
                _mm512_fmadd_ps(n, _mm512_set1_ps(-EXP_C1), x),
            );
            let mut y = _mm512_set1_ps(EXP_P[0]);
            for &c in &EXP_P[1..] {
                y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(c));
            }
            let y = _mm512_add_ps(
                _mm512_fmadd_ps(y, _mm512_mul_ps(r, r), r),
                _mm512_set1_ps(1.0),
            );
            _mm512_scalef_ps(y, n)
        }
    }
}

/// Runs `$body` (an expression generic over a `Kernel` type named `$k`) compiled for `$isa`:
/// the body is an `#[inline(always)]` closure called from a `#[target_feature]` function, so
/// it is compiled (and auto-vectorised) for that ISA.
macro_rules! dispatch {
    ($isa:expr, $k:ident => $body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
            unsafe fn on_avx512<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn on_avx2<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            // SAFETY (both): the ISA was checked against the CPU when the module was built
            // (`Isa::detect` / `with_isa`).
            #[inline(always)]
            fn avx512<R>(f: impl FnOnce() -> R) -> R {
                unsafe { on_avx512(f) }
            }
            #[inline(always)]
            fn avx2<R>(f: impl FnOnce() -> R) -> R {
                unsafe { on_avx2(f) }
            }
            match $isa {
                $crate::fast::kernels::Isa::Avx512 => {
                    type $k = $crate::fast::kernels::KAvx512;
                    avx512(
                        #[inline(always)]
                        || $body,
                    )
                }
                $crate::fast::kernels::Isa::Avx2 => {
                    type $k = $crate::fast::kernels::KAvx2;
                    avx2(
                        #[inline(always)]
                        || $body,
                    )
                }
                $crate::fast::kernels::Isa::Generic => {
                    type $k = $crate::fast::kernels::KGeneric;
                    $body
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = $isa;
            type $k = $crate::fast::kernels::KGeneric;
            $body
        }
    }};
}
pub(crate) use dispatch;

// ---------------------------------------------------------------------------------------
// Row helpers (vectorised through 16-lane accumulators: float sums do not reassociate)
// ---------------------------------------------------------------------------------------

#[inline(always)]
pub(crate) fn hsum16(v: [f32; 16]) -> f32 {
    let mut a = [0.0f32; 8];
    for j in 0..8 {
        a[j] = v[j] + v[j + 8];
    }
    let mut b = [0.0f32; 4];
    for j in 0..4 {
        b[j] = a[j] + a[j + 4];
    }
    (b[0] + b[2]) + (b[1] + b[3])
}

#[inline(always)]
pub(crate) fn sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for j in 0..16 {
            acc[j] += c[j];
        }
    }
    hsum16(acc) + chunks.remainder().iter().sum::<f32>()
}

/// Sum of squared deviations from `mean`.
#[inline(always)]
fn sq_dev(x: &[f32], mean: f32) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for j in 0..16 {
            let d = c[j] - mean;
            acc[j] += d * d;
        }
    }
    hsum16(acc)
        + chunks
            .remainder()
            .iter()
            .map(|v| (v - mean) * (v - mean))
            .sum::<f32>()
}

/// Burn's LayerNorm on each `h`-wide row of `x` (stride `h`) into `y`: biased variance,
/// `(x − μ) / √(σ² + ε) · γ + β`.
#[inline(always)]
pub(crate) fn layer_norm(
    x: &[f32],
    y: &mut [f32],
    h: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    for (xr, yr) in x.chunks_exact(h).zip(y.chunks_exact_mut(h)) {
        let mean = sum(xr) / h as f32;
        let var = sq_dev(xr, mean) / h as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &g), &b) in yr.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *o = (v - mean) * inv * g + b;
        }
    }
}

/// `Σ a_i b_i` over 16 lanes.
#[inline(always)]
pub(crate) fn sum_products(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 16];
    let (mut ca, mut cb) = (a.chunks_exact(16), b.chunks_exact(16));
    for (x, y) in (&mut ca).zip(&mut cb) {
        for j in 0..16 {
            acc[j] += x[j] * y[j];
        }
    }
    hsum16(acc)
        + ca.remainder()
            .iter()
            .zip(cb.remainder())
            .map(|(x, y)| x * y)
            .sum::<f32>()
}
