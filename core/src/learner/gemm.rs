//! The learner's numeric kernels, and the one place in `core` that calls unsafe code: a
//! broadcast-FMA GEMM that multiplies by a row-major operand without packing it (AVX-512, with
//! `matrixmultiply`'s single-precision GEMM behind a safe, checked front where AVX-512 is
//! missing), and the Adam update, compiled for AVX-512 (and AVX2) as well as the baseline and
//! picked at run time.
//!
//! All matrices are row-major slices; an operand read transposed is the stored matrix read
//! with its strides swapped. The baseline and AVX2 Adam updates
//! compute identical results; the AVX-512 one replaces the square root and division by
//! refined estimates (see `adam_avx512`).

/// `c (m × n) ← [c +] A · B` where B is k × n row-major (contiguous along n) and A's element
/// (row, column) sits at `a[row · a_row_stride + column · a_column_stride]`. The broadcast-FMA
/// form: each A element multiplies a contiguous row of B, so B is streamed as it is stored and
/// never packed; with AVX-512, 8 rows × 32 columns of C live in registers.
#[allow(clippy::too_many_arguments)]
pub fn broadcast_gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_row_stride: usize,
    a_column_stride: usize,
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let last_a = (m - 1) * a_row_stride + k.saturating_sub(1) * a_column_stride;
    assert!(
        k == 0 || a.len() > last_a,
        "broadcast_gemm: a holds {} values, needs {}",
        a.len(),
        last_a + 1
    );
    assert!(b.len() >= k * n, "broadcast_gemm: b holds {} values, needs {k}×{n}", b.len());
    assert!(c.len() >= m * n, "broadcast_gemm: c holds {} values, needs {m}×{n}", c.len());
    let shape = Shape { m, k, n, a_row_stride, a_column_stride, accumulate };
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX-512F, checked just above; the assertions above
            // bound every index the kernel touches.
            unsafe {
                broadcast_gemm_avx512(&shape, a, b, c)
            };
            return;
        }
    }
    broadcast_gemm_portable(&shape, a, b, c);
}

/// The shape of one [`broadcast_gemm`]: dimensions, A's strides, and whether C accumulates.
#[derive(Clone, Copy)]
struct Shape {
    m: usize,
    k: usize,
    n: usize,
    a_row_stride: usize,
    a_column_stride: usize,
    accumulate: bool,
}

/// Without AVX-512: `matrixmultiply` for batches, which packs both operands and picks its own
/// kernels (AVX2 and FMA where present); a plain loop for fewer than 8 rows (acting), which
/// needs no packing buffer and so allocates nothing.
fn broadcast_gemm_portable(shape: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let Shape { m, k, n, a_row_stride, a_column_stride, accumulate } = *shape;
    if m < 8 {
        for row in 0..m {
            let out = &mut c[row * n..(row + 1) * n];
            if !accumulate {
                out.fill(0.0);
            }
            for inner in 0..k {
                let scale = a[row * a_row_stride + inner * a_column_stride];
                for (value, factor) in out.iter_mut().zip(&b[inner * n..(inner + 1) * n]) {
                    *value += scale * factor;
                }
            }
        }
        return;
    }
    #[allow(unsafe_code)]
    // SAFETY: the caller's assertions bound every element the strides address inside its slice
    // (A's largest offset (m−1)·row stride + (k−1)·column stride, B's k·n, C's m·n), and `c` is
    // borrowed mutably, so it aliases neither `a` nor `b`. With beta = 0, C is only written.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            a_row_stride as isize,
            a_column_stride as isize,
            b.as_ptr(),
            n as isize,
            1,
            if accumulate { 1.0 } else { 0.0 },
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn broadcast_gemm_avx512(shape: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let Shape { m, n, .. } = *shape;
    let mut row = 0;
    while row < m {
        let rows = (m - row).min(8);
        let mut column = 0;
        while column < n {
            let columns = (n - column).min(32);
            let block = Block { row, column, columns, shape: *shape };
            match rows {
                8 => block_avx512::<8>(block, a, b, c),
                7 => block_avx512::<7>(block, a, b, c),
                6 => block_avx512::<6>(block, a, b, c),
                5 => block_avx512::<5>(block, a, b, c),
                4 => block_avx512::<4>(block, a, b, c),
                3 => block_avx512::<3>(block, a, b, c),
                2 => block_avx512::<2>(block, a, b, c),
                _ => block_avx512::<1>(block, a, b, c),
            }
            column += 32;
        }
        row += 8;
    }
}

/// One register block of [`broadcast_gemm`]: where it sits and the operands' shapes.
#[derive(Clone, Copy)]
struct Block {
    row: usize,
    column: usize,
    columns: usize,
    shape: Shape,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn block_avx512<const ROWS: usize>(block: Block, a: &[f32], b: &[f32], c: &mut [f32]) {
    use std::arch::x86_64::*;
    let Block { row, column, columns, shape } = block;
    let Shape { k, n, a_row_stride, a_column_stride, accumulate, .. } = shape;
    let mask = |count: usize| -> __mmask16 {
        if count >= 16 { 0xFFFF } else { ((1u32 << count) - 1) as __mmask16 }
    };
    let low = mask(columns);
    let high = mask(columns.saturating_sub(16));
    let mut sums = [[_mm512_setzero_ps(); 2]; ROWS];
    // SAFETY: the caller's assertions give c.len() ≥ m·n, b.len() ≥ k·n and bound a's indices;
    // rows row..row+ROWS are below m, columns column..column+columns are within n, and the
    // masks keep every load and store inside those columns. The second half's pointer is
    // made with `wrapping_add`: with 16 columns or fewer it may point past the slice (n = 3
    // for the climb network's actions), where its all-zero mask means nothing is touched, and
    // `add` would be undefined behaviour there even unread.
    #[allow(unsafe_code)]
    unsafe {
        if accumulate {
            for (r, sum) in sums.iter_mut().enumerate() {
                let pointer = c.as_ptr().add((row + r) * n + column);
                sum[0] = _mm512_maskz_loadu_ps(low, pointer);
                sum[1] = _mm512_maskz_loadu_ps(high, pointer.wrapping_add(16));
            }
        }
        for inner in 0..k {
            let pointer = b.as_ptr().add(inner * n + column);
            let b0 = _mm512_maskz_loadu_ps(low, pointer);
            let b1 = _mm512_maskz_loadu_ps(high, pointer.wrapping_add(16));
            for (r, sum) in sums.iter_mut().enumerate() {
                let index = (row + r) * a_row_stride + inner * a_column_stride;
                let scale = _mm512_set1_ps(*a.get_unchecked(index));
                sum[0] = _mm512_fmadd_ps(scale, b0, sum[0]);
                sum[1] = _mm512_fmadd_ps(scale, b1, sum[1]);
            }
        }
        for (r, sum) in sums.iter().enumerate() {
            let pointer = c.as_mut_ptr().add((row + r) * n + column);
            _mm512_mask_storeu_ps(pointer, low, sum[0]);
            _mm512_mask_storeu_ps(pointer.wrapping_add(16), high, sum[1]);
        }
    }
}

/// A back-propagated δ from its transpose, through ReLU′: for a batch × width matrix,
/// `out[row][column] = transposed[column][row]` where `active[row][column] > 0`, else 0. With
/// `write_back`, the masked values also replace `transposed`'s. AVX-512 moves 16 × 16 tiles
/// through registers; the edges, and processors without it, go element by element.
///
/// # Panics
/// If a slice holds fewer than batch × width values.
pub fn mask_transposed(
    batch: usize,
    width: usize,
    transposed: &mut [f32],
    active: &[f32],
    out: &mut [f32],
    write_back: bool,
) {
    let size = batch * width;
    assert!(
        transposed.len() >= size && active.len() >= size && out.len() >= size,
        "mask_transposed: buffers of {}, {} and {} values for {batch}×{width}",
        transposed.len(),
        active.len(),
        out.len()
    );
    let tiles = Tiles { batch, width, write_back };
    let (mut full_rows, mut full_columns) = (0, 0);
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            (full_rows, full_columns) = (batch / 16 * 16, width / 16 * 16);
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX-512F, checked just above; the assertion above
            // gives every buffer batch × width values, and only whole tiles inside that are
            // touched.
            unsafe {
                mask_transposed_avx512(&tiles, full_rows, full_columns, transposed, active, out)
            };
        }
    }
    // What the tiles left: the last rows, whole, and the last columns of the tiled rows.
    mask_transposed_range(&tiles, full_rows..batch, 0..width, transposed, active, out);
    mask_transposed_range(&tiles, 0..full_rows, full_columns..width, transposed, active, out);
}

/// The shape of one [`mask_transposed`].
#[derive(Clone, Copy)]
struct Tiles {
    batch: usize,
    width: usize,
    write_back: bool,
}

fn mask_transposed_range(
    tiles: &Tiles,
    rows: std::ops::Range<usize>,
    columns: std::ops::Range<usize>,
    transposed: &mut [f32],
    active: &[f32],
    out: &mut [f32],
) {
    let Tiles { batch, width, write_back } = *tiles;
    for row in rows {
        for column in columns.clone() {
            let value = transposed[column * batch + row];
            // A select, not a branch: about half the units are off, unpredictably.
            let value = if active[row * width + column] > 0.0 { value } else { 0.0 };
            out[row * width + column] = value;
            if write_back {
                transposed[column * batch + row] = value;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn mask_transposed_avx512(
    tiles: &Tiles,
    full_rows: usize,
    full_columns: usize,
    transposed: &mut [f32],
    active: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let Tiles { batch, width, write_back } = *tiles;
    for row in (0..full_rows).step_by(16) {
        for column in (0..full_columns).step_by(16) {
            // SAFETY: row + 16 ≤ batch and column + 16 ≤ width, so every 16-value load and
            // store below stays inside its batch × width buffer.
            #[allow(unsafe_code)]
            unsafe {
                let mut tile = [_mm512_setzero_ps(); 16];
                for (i, vector) in tile.iter_mut().enumerate() {
                    *vector = _mm512_loadu_ps(transposed.as_ptr().add((column + i) * batch + row));
                }
                let mut tile = transpose_16x16(tile);
                for (j, vector) in tile.iter_mut().enumerate() {
                    let at = (row + j) * width + column;
                    let on = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(
                        _mm512_loadu_ps(active.as_ptr().add(at)),
                        _mm512_setzero_ps(),
                    );
                    *vector = _mm512_maskz_mov_ps(on, *vector);
                    _mm512_storeu_ps(out.as_mut_ptr().add(at), *vector);
                }
                if write_back {
                    for (i, vector) in transpose_16x16(tile).iter().enumerate() {
                        let at = (column + i) * batch + row;
                        _mm512_storeu_ps(transposed.as_mut_ptr().add(at), *vector);
                    }
                }
            }
        }
    }
}

/// The transpose of 16 rows of 16 values, in registers: unpacks within 128-bit lanes, then
/// shuffles of lanes (64 shuffles in all).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn transpose_16x16(rows: [std::arch::x86_64::__m512; 16]) -> [std::arch::x86_64::__m512; 16] {
    use std::arch::x86_64::*;
    let zero = _mm512_setzero_ps();
    // Within each 128-bit lane L: pairs of rows interleaved, then the 4 × 4 blocks transposed,
    // so that quads[4g + c], lane L, holds column 4L + c of rows 4g..4g + 4.
    let mut pairs = [zero; 16];
    for i in 0..8 {
        pairs[2 * i] = _mm512_unpacklo_ps(rows[2 * i], rows[2 * i + 1]);
        pairs[2 * i + 1] = _mm512_unpackhi_ps(rows[2 * i], rows[2 * i + 1]);
    }
    let mut quads = [zero; 16];
    for g in 0..4 {
        let (low, high) = (pairs[4 * g], pairs[4 * g + 1]);
        let (next_low, next_high) = (pairs[4 * g + 2], pairs[4 * g + 3]);
        quads[4 * g] = _mm512_shuffle_ps::<0x44>(low, next_low);
        quads[4 * g + 1] = _mm512_shuffle_ps::<0xEE>(low, next_low);
        quads[4 * g + 2] = _mm512_shuffle_ps::<0x44>(high, next_high);
        quads[4 * g + 3] = _mm512_shuffle_ps::<0xEE>(high, next_high);
    }
    // Gather lane L of quads[c], quads[4 + c], quads[8 + c] and quads[12 + c]: column 4L + c.
    let mut columns = [zero; 16];
    for c in 0..4 {
        let even_low = _mm512_shuffle_f32x4::<0x88>(quads[c], quads[4 + c]);
        let odd_low = _mm512_shuffle_f32x4::<0xDD>(quads[c], quads[4 + c]);
        let even_high = _mm512_shuffle_f32x4::<0x88>(quads[8 + c], quads[12 + c]);
        let odd_high = _mm512_shuffle_f32x4::<0xDD>(quads[8 + c], quads[12 + c]);
        columns[c] = _mm512_shuffle_f32x4::<0x88>(even_low, even_high);
        columns[8 + c] = _mm512_shuffle_f32x4::<0xDD>(even_low, even_high);
        columns[4 + c] = _mm512_shuffle_f32x4::<0x88>(odd_low, odd_high);
        columns[12 + c] = _mm512_shuffle_f32x4::<0xDD>(odd_low, odd_high);
    }
    columns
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

/// Below this magnitude moments and gradients are taken as zero. Moments of parameters whose
/// gradient stays zero (dead ReLU units) decay geometrically into the subnormal range, where
/// x86 arithmetic takes microcode assists and runs tens of times slower; flushing them changes
/// nothing Adam could resolve (ε = 1e-8).
const FLUSH_BELOW: f32 = 1e-30;
/// Gradients below this are zero too, so that g² never goes subnormal; Adam's step for such a
/// gradient is below 1e-7 of the learning rate either way.
const GRADIENT_FLUSH_BELOW: f32 = 1e-15;

#[inline(always)]
fn flush(value: f32) -> f32 {
    if value.abs() < FLUSH_BELOW { 0.0 } else { value }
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
        let g = if gradient[i].abs() < GRADIENT_FLUSH_BELOW { 0.0 } else { gradient[i] };
        let m = flush(step.beta1 * first[i] + (1.0 - step.beta1) * g);
        let v = flush(step.beta2 * second[i] + (1.0 - step.beta2) * g * g);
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
    let flush_below = _mm512_set1_ps(FLUSH_BELOW);
    let gradient_flush_below = _mm512_set1_ps(GRADIENT_FLUSH_BELOW);
    for index in 0..vectors {
        let offset = index * 16;
        // SAFETY: offset + 16 ≤ n, which every slice's length bounds, so each unaligned load and
        // store stays inside its slice.
        #[allow(unsafe_code)]
        unsafe {
            let keep_above = |x: __m512, threshold: __m512| {
                let magnitude = _mm512_abs_ps(x);
                _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(magnitude, threshold), x)
            };
            let keep = |x: __m512| keep_above(x, flush_below);
            let g =
                keep_above(_mm512_loadu_ps(gradient.as_ptr().add(offset)), gradient_flush_below);
            let m = keep(_mm512_fmadd_ps(
                beta1,
                _mm512_loadu_ps(first.as_ptr().add(offset)),
                _mm512_mul_ps(one_minus_beta1, g),
            ));
            let v = keep(_mm512_fmadd_ps(
                beta2,
                _mm512_loadu_ps(second.as_ptr().add(offset)),
                _mm512_mul_ps(one_minus_beta2, _mm512_mul_ps(g, g)),
            ));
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

    fn naive(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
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
    fn broadcast_gemm_matches_the_naive_product_on_every_tail() {
        // n = 3, 8, 17 and 33: a half block, a quarter, one past a half and one past a block,
        // each at the end of its slice (nothing after it to read by mistake).
        for (m, k, n) in [
            (1, 1, 1),
            (8, 7, 3),
            (9, 4, 8),
            (3, 5, 17),
            (16, 3, 17),
            (8, 6, 32),
            (9, 13, 33),
            (32, 30, 70),
            (17, 1, 48),
            (1, 40, 300),
        ] {
            let a: Vec<f32> = (0..m * k).map(|i| ((i as f32) * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i as f32) * 0.11).cos()).collect();
            for transposed in [false, true] {
                // A read either as stored (m × k) or as the transpose of a stored k × m.
                let (stored, row_stride, column_stride) =
                    if transposed { (transpose(&a, m, k), 1, m) } else { (a.clone(), k, 1) };
                for accumulate in [false, true] {
                    let mut c = vec![0.5; m * n];
                    broadcast_gemm(
                        m,
                        k,
                        n,
                        &stored,
                        row_stride,
                        column_stride,
                        &b,
                        &mut c,
                        accumulate,
                    );
                    // The fallback, whichever kernel the processor picks above.
                    let mut portable = vec![0.5; m * n];
                    let shape = Shape {
                        m,
                        k,
                        n,
                        a_row_stride: row_stride,
                        a_column_stride: column_stride,
                        accumulate,
                    };
                    broadcast_gemm_portable(&shape, &stored, &b, &mut portable);
                    let expected = naive(m, k, n, &a, &b);
                    for ((got, fallback), want) in c.iter().zip(&portable).zip(&expected) {
                        let want = want + if accumulate { 0.5 } else { 0.0 };
                        assert!(
                            (got - want).abs() < 1e-4 && (fallback - want).abs() < 1e-4,
                            "{m}×{k}×{n} {transposed} {accumulate}: {got}, {fallback} vs {want}"
                        );
                    }
                }
            }
        }
    }

    fn transpose(values: &[f32], rows: usize, columns: usize) -> Vec<f32> {
        let mut out = vec![0.0; values.len()];
        for row in 0..rows {
            for column in 0..columns {
                out[column * rows + row] = values[row * columns + column];
            }
        }
        out
    }

    #[test]
    fn mask_transposed_matches_the_definition_on_every_edge() {
        for (batch, width) in [(1, 1), (16, 16), (32, 300), (17, 33), (5, 40), (48, 15)] {
            let size = batch * width;
            let transposed: Vec<f32> = (0..size).map(|i| (i as f32 * 0.37).sin()).collect();
            let active: Vec<f32> = (0..size).map(|i| (i as f32 * 0.91).cos()).collect();
            for write_back in [false, true] {
                let mut got_transposed = transposed.clone();
                let mut out = vec![f32::NAN; size];
                mask_transposed(batch, width, &mut got_transposed, &active, &mut out, write_back);
                for row in 0..batch {
                    for column in 0..width {
                        let want = if active[row * width + column] > 0.0 {
                            transposed[column * batch + row]
                        } else {
                            0.0
                        };
                        assert_eq!(
                            out[row * width + column],
                            want,
                            "{batch}×{width} {row},{column}"
                        );
                        let stored = got_transposed[column * batch + row];
                        let kept = if write_back { want } else { transposed[column * batch + row] };
                        assert_eq!(stored, kept, "{batch}×{width} {row},{column} {write_back}");
                    }
                }
            }
        }
    }
}
