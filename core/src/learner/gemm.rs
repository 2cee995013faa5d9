//! The learner's numeric kernels, and the one place in `core` that calls unsafe code: a safe,
//! checked front for `matrixmultiply`'s single-precision GEMM, and the Adam update compiled for
//! AVX-512 and AVX2 as well as the baseline and picked at run time.
//!
//! All matrices are row-major slices; a transposed operand is the stored matrix read with its
//! strides swapped, so no transposition is ever copied. The baseline and AVX2 Adam updates
//! compute identical results; the AVX-512 one replaces the square root and division by
//! refined estimates (see `adam_avx512`).

/// How an operand is read: as stored, or transposed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// The stored matrix.
    Plain,
    /// Its transpose.
    Transposed,
}

/// `c ← alpha · op(a) · op(b) + beta · c`, where `op(a)` is m × k, `op(b)` is k × n and `c`
/// is m × n, all row-major.
///
/// # Panics
/// If a slice is shorter than its dimensions need (a programming error, never data).
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    op_a: Op,
    b: &[f32],
    op_b: Op,
    beta: f32,
    c: &mut [f32],
) {
    assert!(a.len() >= m * k, "gemm: a holds {} values, needs {m}×{k}", a.len());
    assert!(b.len() >= k * n, "gemm: b holds {} values, needs {k}×{n}", b.len());
    assert!(c.len() >= m * n, "gemm: c holds {} values, needs {m}×{n}", c.len());
    if m == 0 || n == 0 {
        return;
    }
    // Strides of op(a) (m × k): stored as m × k (row stride k) or as k × m (column stride m).
    let (row_stride_a, column_stride_a) = match op_a {
        Op::Plain => (k as isize, 1),
        Op::Transposed => (1, m as isize),
    };
    let (row_stride_b, column_stride_b) = match op_b {
        Op::Plain => (n as isize, 1),
        Op::Transposed => (1, k as isize),
    };
    #[allow(unsafe_code)]
    // SAFETY: the assertions above guarantee that every element the strides address lies inside
    // its slice (the largest offset of op(a) is (m−1)·k + (k−1) < m·k either way, and likewise
    // for b and c), and `c` is borrowed mutably, so it aliases neither `a` nor `b`.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            alpha,
            a.as_ptr(),
            row_stride_a,
            column_stride_a,
            b.as_ptr(),
            row_stride_b,
            column_stride_b,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

#[inline(always)]
fn matvec_body(weights: &[f32], inputs: usize, input: &[f32], output: &mut [f32]) {
    // Sixteen independent partial sums per row: a fixed summation order that the compiler can
    // keep in vector registers, whatever their width.
    let input = &input[..inputs];
    for (row, out) in weights.chunks_exact(inputs).zip(output.iter_mut()) {
        let mut lanes = [0.0f32; 16];
        let mut chunks = row.chunks_exact(16);
        let mut values = input.chunks_exact(16);
        for (w, x) in (&mut chunks).zip(&mut values) {
            for lane in 0..16 {
                lanes[lane] += w[lane] * x[lane];
            }
        }
        let mut sum = 0.0f32;
        for (w, x) in chunks.remainder().iter().zip(values.remainder()) {
            sum += w * x;
        }
        *out += lanes.iter().sum::<f32>() + sum;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn matvec_avx512(weights: &[f32], inputs: usize, input: &[f32], output: &mut [f32]) {
    matvec_body(weights, inputs, input, output);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn matvec_avx2(weights: &[f32], inputs: usize, input: &[f32], output: &mut [f32]) {
    matvec_body(weights, inputs, input, output);
}

/// `output += W · input` for a row-major W of `output.len()` rows and `inputs` columns: the
/// batch-of-one product used when acting, where a GEMM's packing costs more than the work.
pub fn matvec(weights: &[f32], inputs: usize, input: &[f32], output: &mut [f32]) {
    assert!(weights.len() >= inputs * output.len() && input.len() >= inputs, "matvec: shapes");
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX-512F, checked just above.
            unsafe {
                matvec_avx512(weights, inputs, input, output)
            };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX2, checked just above.
            unsafe {
                matvec_avx2(weights, inputs, input, output)
            };
            return;
        }
    }
    matvec_body(weights, inputs, input, output);
}

/// Adam's per-element coefficients for one step (PyTorch's formulation).
#[derive(Debug, Clone, Copy)]
pub struct AdamStep {
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// Learning rate over the first bias correction.
    pub step_size: f32,
    /// √ of the second bias correction.
    pub correction2_sqrt: f32,
    /// ε.
    pub epsilon: f32,
}

#[inline(always)]
fn adam_body(
    parameters: &mut [f32],
    gradient: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    step: AdamStep,
) {
    let n = parameters.len().min(gradient.len()).min(first.len()).min(second.len());
    let (parameters, gradient) = (&mut parameters[..n], &gradient[..n]);
    let (first, second) = (&mut first[..n], &mut second[..n]);
    for i in 0..n {
        let g = gradient[i];
        let m = step.beta1 * first[i] + (1.0 - step.beta1) * g;
        let v = step.beta2 * second[i] + (1.0 - step.beta2) * g * g;
        first[i] = m;
        second[i] = v;
        parameters[i] -= step.step_size * m / (v.sqrt() / step.correction2_sqrt + step.epsilon);
    }
}

/// AVX-512 Adam: the square root and the division, whose throughput bounds the exact loop,
/// become `rsqrt14`/`rcp14` estimates refined by one Newton step each (relative error below
/// 1e-6 of the step, far inside Adam's own ε-level noise).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn adam_avx512(
    parameters: &mut [f32],
    gradient: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    step: AdamStep,
) {
    use std::arch::x86_64::*;
    let n = parameters.len().min(gradient.len()).min(first.len()).min(second.len());
    let vectors = n / 16;
    let beta1 = _mm512_set1_ps(step.beta1);
    let one_minus_beta1 = _mm512_set1_ps(1.0 - step.beta1);
    let beta2 = _mm512_set1_ps(step.beta2);
    let one_minus_beta2 = _mm512_set1_ps(1.0 - step.beta2);
    let inverse_correction2 = _mm512_set1_ps(1.0 / step.correction2_sqrt);
    let epsilon = _mm512_set1_ps(step.epsilon);
    let step_size = _mm512_set1_ps(step.step_size);
    let half = _mm512_set1_ps(0.5);
    let three_halves = _mm512_set1_ps(1.5);
    let two = _mm512_set1_ps(2.0);
    let tiny = _mm512_set1_ps(1e-30);
    for index in 0..vectors {
        let offset = index * 16;
        // SAFETY: offset + 16 ≤ n, which every slice's length bounds, so each unaligned load and
        // store stays inside its slice.
        #[allow(unsafe_code)]
        unsafe {
            let g = _mm512_loadu_ps(gradient.as_ptr().add(offset));
            let m = _mm512_fmadd_ps(
                beta1,
                _mm512_loadu_ps(first.as_ptr().add(offset)),
                _mm512_mul_ps(one_minus_beta1, g),
            );
            let v = _mm512_fmadd_ps(
                beta2,
                _mm512_loadu_ps(second.as_ptr().add(offset)),
                _mm512_mul_ps(one_minus_beta2, _mm512_mul_ps(g, g)),
            );
            _mm512_storeu_ps(first.as_mut_ptr().add(offset), m);
            _mm512_storeu_ps(second.as_mut_ptr().add(offset), v);
            // √v = v · rsqrt(v), with one Newton step on rsqrt; v = 0 gives 0.
            let safe = _mm512_max_ps(v, tiny);
            let mut r = _mm512_rsqrt14_ps(safe);
            r = _mm512_mul_ps(
                r,
                _mm512_fnmadd_ps(_mm512_mul_ps(half, safe), _mm512_mul_ps(r, r), three_halves),
            );
            let denominator = _mm512_fmadd_ps(_mm512_mul_ps(v, r), inverse_correction2, epsilon);
            // 1 / denominator, with one Newton step on rcp.
            let mut q = _mm512_rcp14_ps(denominator);
            q = _mm512_mul_ps(q, _mm512_fnmadd_ps(denominator, q, two));
            let p = _mm512_loadu_ps(parameters.as_ptr().add(offset));
            _mm512_storeu_ps(
                parameters.as_mut_ptr().add(offset),
                _mm512_fnmadd_ps(_mm512_mul_ps(step_size, m), q, p),
            );
        }
    }
    let tail = vectors * 16;
    adam_body(
        &mut parameters[tail..n],
        &gradient[tail..n],
        &mut first[tail..n],
        &mut second[tail..n],
        step,
    );
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn adam_avx2(
    parameters: &mut [f32],
    gradient: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    step: AdamStep,
) {
    adam_body(parameters, gradient, first, second, step);
}

/// One Adam step over flat buffers of equal length.
pub fn adam(
    parameters: &mut [f32],
    gradient: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    step: AdamStep,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX-512F, checked just above.
            unsafe {
                adam_avx512(parameters, gradient, first, second, step)
            };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX2, checked just above.
            unsafe {
                adam_avx2(parameters, gradient, first, second, step)
            };
            return;
        }
    }
    adam_body(parameters, gradient, first, second, step);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, k: usize, n: usize, a: &[f32], op_a: Op, b: &[f32], op_b: Op) -> Vec<f32> {
        let at = |i: usize, j: usize| if op_a == Op::Plain { a[i * k + j] } else { a[j * m + i] };
        let bt = |i: usize, j: usize| if op_b == Op::Plain { b[i * n + j] } else { b[j * k + i] };
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| at(i, p) * bt(p, j)).sum();
            }
        }
        c
    }

    #[test]
    fn every_adam_variant_agrees_with_the_exact_update() {
        let n = 1000 + 7;
        let gradient: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.71).sin() * 1e-2).collect();
        let step = AdamStep {
            beta1: 0.9,
            beta2: 0.999,
            step_size: 2.5e-4 / 0.1,
            correction2_sqrt: 0.0316,
            epsilon: 1e-8,
        };
        let mut exact = (vec![0.5f32; n], vec![0.01f32; n], vec![0.0001f32; n]);
        adam_body(&mut exact.0, &gradient, &mut exact.1, &mut exact.2, step);
        let mut fast = (vec![0.5f32; n], vec![0.01f32; n], vec![0.0001f32; n]);
        adam(&mut fast.0, &gradient, &mut fast.1, &mut fast.2, step);
        for i in 0..n {
            let moved = (exact.0[i] - 0.5).abs();
            // Within a millionth of the step, or one rounding of the parameter itself.
            let tolerance = 1e-6 * moved + f32::EPSILON * exact.0[i].abs();
            assert!(
                (fast.0[i] - exact.0[i]).abs() <= tolerance,
                "{i}: {} vs {}",
                fast.0[i],
                exact.0[i]
            );
            assert!((fast.1[i] - exact.1[i]).abs() <= 1e-6 * exact.1[i].abs(), "{i}");
        }
        // v = 0 (a parameter that never had a gradient) stays put.
        let mut zero = (vec![1.0f32; 32], vec![0.0f32; 32], vec![0.0f32; 32]);
        adam(&mut zero.0, &[0.0; 32], &mut zero.1, &mut zero.2, step);
        assert!(zero.0.iter().all(|p| *p == 1.0));
    }

    #[test]
    fn matvec_matches_the_naive_product() {
        let (rows, columns) = (7, 37);
        let w: Vec<f32> = (0..rows * columns).map(|i| (i as f32 * 0.37).sin()).collect();
        let x: Vec<f32> = (0..columns).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut out = vec![1.0; rows];
        matvec(&w, columns, &x, &mut out);
        let expected = naive(rows, columns, 1, &w, Op::Plain, &x, Op::Plain);
        for (got, want) in out.iter().zip(&expected) {
            assert!((got - (want + 1.0)).abs() < 1e-4);
        }
    }

    #[test]
    fn every_transposition_matches_the_naive_product() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        for op_a in [Op::Plain, Op::Transposed] {
            for op_b in [Op::Plain, Op::Transposed] {
                let mut c = vec![1.0; m * n];
                gemm(m, k, n, 2.0, &a, op_a, &b, op_b, 0.5, &mut c);
                let expected = naive(m, k, n, &a, op_a, &b, op_b);
                for (got, want) in c.iter().zip(&expected) {
                    assert!((got - (2.0 * want + 0.5)).abs() < 1e-4, "{op_a:?} {op_b:?}");
                }
            }
        }
    }
}
