//! The learner's numeric kernels, and the one place in `core` that calls unsafe code: a safe,
//! checked front for `matrixmultiply`'s single-precision GEMM, and the Adam update compiled for
//! AVX-512 and AVX2 as well as the baseline and picked at run time.
//!
//! All matrices are row-major slices; a transposed operand is the stored matrix read with its
//! strides swapped, so no transposition is ever copied. The Adam update is element-wise, so every
//! variant computes bit-identical results.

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
fn adam_body(parameters: &mut [f32], gradient: &[f32], first: &mut [f32], second: &mut [f32], step: AdamStep) {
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn adam_avx512(parameters: &mut [f32], gradient: &[f32], first: &mut [f32], second: &mut [f32], step: AdamStep) {
    adam_body(parameters, gradient, first, second, step);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn adam_avx2(parameters: &mut [f32], gradient: &[f32], first: &mut [f32], second: &mut [f32], step: AdamStep) {
    adam_body(parameters, gradient, first, second, step);
}

/// One Adam step over flat buffers of equal length.
pub fn adam(parameters: &mut [f32], gradient: &[f32], first: &mut [f32], second: &mut [f32], step: AdamStep) {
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
