//! The learner's numeric kernels, and the one place in `core` that calls unsafe code: a
//! broadcast GEMM that multiplies by a row-major operand without packing it, the masked
//! transposition of the backward pass, and the Adam update, each in three versions behind a
//! safe, checked front: AVX-512 (fused multiply-add, 8 × 32 register blocks, 16 × 16
//! transposes, Adam's square root and division from refined estimates, see `adam_avx512`),
//! AVX2 with FMA (the same design at 256 bits: 6 × 16 blocks, 8 × 8 transposes, see
//! `adam_avx2_fma`) and portable (plain loops that sum in the reference order and never fuse,
//! so they give the same bytes on every processor). The [`kernel`](super::kernel) in force
//! picks one.
//!
//! All matrices are row-major slices; an operand read transposed is the stored matrix read
//! with its strides swapped.

use super::kernel::Kernel;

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
        match super::kernel::current() {
            Kernel::Avx512 => {
                #[allow(unsafe_code)]
                // SAFETY: the AVX-512 kernel is only ever in force where the processor
                // supports AVX-512F (`Kernel::parse` and `kernel::with` check); the assertions
                // above bound every index the kernel touches.
                unsafe {
                    broadcast_gemm_avx512(&shape, a, b, c)
                };
                return;
            }
            Kernel::Avx2 => {
                #[allow(unsafe_code)]
                // SAFETY: the AVX2 kernel is only ever in force where the processor supports
                // AVX2 and FMA (`Kernel::parse` and `kernel::with` check); the assertions
                // above bound every index the kernel touches.
                unsafe {
                    broadcast_gemm_avx2(&shape, a, b, c)
                };
                return;
            }
            Kernel::Portable => {}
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

/// The portable GEMM: every element of C is its start (0, or C's value) plus its k products
/// added one after another in order, each rounded on its own, as the reference defines it.
/// Rows go four at a time so that each row of B, loaded once, serves four rows of C; the
/// compiler vectorises along B's row, which changes neither the order nor the rounding. Where
/// AVX2 is present the same loop is compiled for it (wider vectors, still no fused
/// multiply-add: Rust never contracts a product and a sum), so its results are the baseline
/// build's, bit for bit.
fn broadcast_gemm_portable(shape: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            #[allow(unsafe_code)]
            // SAFETY: the processor supports AVX2, checked just above; the body is safe code.
            unsafe {
                broadcast_gemm_portable_avx2(shape, a, b, c)
            };
            return;
        }
    }
    portable_body(shape, a, b, c);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn broadcast_gemm_portable_avx2(shape: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    portable_body(shape, a, b, c);
}

/// Tiles of 4 rows × 16 columns of C are summed in locals, which the compiler keeps in vector
/// registers across the k products; the last rows and columns go through the same sums one
/// row at a time. Each element sees the same additions in the same order either way.
#[inline(always)]
fn portable_body(shape: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    const ROWS: usize = 4;
    const COLUMNS: usize = 16;
    let Shape { m, k, n, a_row_stride, a_column_stride, accumulate } = *shape;
    let c = &mut c[..m * n];
    if !accumulate {
        c.fill(0.0);
    }
    let a_at = |row: usize, inner: usize| a[row * a_row_stride + inner * a_column_stride];
    let full_rows = m / ROWS * ROWS;
    let full_columns = n / COLUMNS * COLUMNS;
    for first in (0..full_rows).step_by(ROWS) {
        for column in (0..full_columns).step_by(COLUMNS) {
            let mut sums = [[0.0f32; COLUMNS]; ROWS];
            for (r, sum) in sums.iter_mut().enumerate() {
                let start = (first + r) * n + column;
                sum.copy_from_slice(&c[start..start + COLUMNS]);
            }
            for inner in 0..k {
                let start = inner * n + column;
                let b_tile: &[f32; COLUMNS] =
                    b[start..start + COLUMNS].try_into().unwrap_or(&[0.0; COLUMNS]);
                for (r, sum) in sums.iter_mut().enumerate() {
                    let scale = a_at(first + r, inner);
                    for (value, factor) in sum.iter_mut().zip(b_tile) {
                        *value += scale * factor;
                    }
                }
            }
            for (r, sum) in sums.iter().enumerate() {
                let start = (first + r) * n + column;
                c[start..start + COLUMNS].copy_from_slice(sum);
            }
        }
    }
    // The columns past the last whole tile of the tiled rows, then the last rows, whole.
    let edges =
        (0..full_rows).map(|row| (row, full_columns)).chain((full_rows..m).map(|row| (row, 0)));
    for (row, from) in edges {
        let out = &mut c[row * n + from..(row + 1) * n];
        for inner in 0..k {
            let scale = a_at(row, inner);
            for (value, factor) in out.iter_mut().zip(&b[inner * n + from..(inner + 1) * n]) {
                *value += scale * factor;
            }
        }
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

/// The AVX2 GEMM: blocks of up to 6 rows × 16 columns of C in 12 vector registers (with two
/// for B's row and one for the broadcast A element, 15 of the 16), each k product one fused
/// multiply-add. Where whole blocks would leave a thin remainder the shapes change so every
/// block keeps most registers busy: rows left over by 1 or 2 go with the last 6 as blocks of 4
/// (the batch of 32 is 6 × 4 + 4 + 4, not 6 × 5 + 2), and columns left over by 8 go with the
/// last 16 as a block of 4 rows × 24 columns (the 24 actions of the combined task).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn broadcast_gemm_avx2(shape: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let Shape { m, n, .. } = *shape;
    // Row blocks: 6 at a time, the last 7 or 8 as 4 + 3 or 4 + 4.
    let tail = if m > 6 && matches!(m % 6, 1 | 2) { 6 + m % 6 } else { 0 };
    let wide_start = if n >= 24 && n % 16 == 8 { n - 24 } else { n };
    // Column strips outer, so each strip of B is read from memory once and stays in L1 while
    // every row block uses it (each element of C sums over k in the same order either way).
    let mut column = 0;
    while column < wide_start {
        let columns = (wide_start - column).min(16);
        let mut row = 0;
        while row < m {
            let height = if tail > 0 && m - row <= tail {
                if m - row == tail { 4 } else { m - row }
            } else {
                (m - row).min(6)
            };
            let block = Block { row, column, columns, shape: *shape };
            match height {
                6 => block_avx2::<6, 2>(block, a, b, c),
                5 => block_avx2::<5, 2>(block, a, b, c),
                4 => block_avx2::<4, 2>(block, a, b, c),
                3 => block_avx2::<3, 2>(block, a, b, c),
                2 => block_avx2::<2, 2>(block, a, b, c),
                _ => block_avx2::<1, 2>(block, a, b, c),
            }
            row += height;
        }
        column += 16;
    }
    if wide_start < n {
        // The last 24 columns, 4 rows at a time.
        let mut row = 0;
        while row < m {
            let height = (m - row).min(4);
            let block = Block { row, column: wide_start, columns: 24, shape: *shape };
            match height {
                4 => block_avx2::<4, 3>(block, a, b, c),
                3 => block_avx2::<3, 3>(block, a, b, c),
                2 => block_avx2::<2, 3>(block, a, b, c),
                _ => block_avx2::<1, 3>(block, a, b, c),
            }
            row += height;
        }
    }
}

/// The lane mask of the first `count` of 8 values, for AVX2's masked loads and stores (a lane
/// whose mask is clear is neither read nor written, and cannot fault).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn lanes_avx2(count: usize) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let count = count.min(8) as i32;
    _mm256_cmpgt_epi32(_mm256_set1_epi32(count), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// One block of `ROWS` rows × `VECTORS` × 8 columns (its last `columns` may be fewer).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn block_avx2<const ROWS: usize, const VECTORS: usize>(
    block: Block,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
) {
    use std::arch::x86_64::*;
    let Block { row, column, columns, shape } = block;
    let Shape { k, n, a_row_stride, a_column_stride, accumulate, .. } = shape;
    let whole = columns == 8 * VECTORS;
    let masks: [__m256i; VECTORS] =
        std::array::from_fn(|v| lanes_avx2(columns.saturating_sub(8 * v)));
    let mut sums = [[_mm256_setzero_ps(); VECTORS]; ROWS];
    // SAFETY: the caller's assertions give c.len() ≥ m·n, b.len() ≥ k·n and bound a's indices;
    // rows row..row+ROWS are below m, columns column..column+columns are within n, and a block
    // of fewer columns than its width loads and stores through masks that keep every access
    // inside those columns. Pointers past the first vector are made with `wrapping_add`: they
    // may point past the slice, where an all-clear mask means nothing is touched.
    #[allow(unsafe_code)]
    unsafe {
        if accumulate {
            for (r, sum) in sums.iter_mut().enumerate() {
                let pointer = c.as_ptr().add((row + r) * n + column);
                for (v, value) in sum.iter_mut().enumerate() {
                    *value = if whole {
                        _mm256_loadu_ps(pointer.add(8 * v))
                    } else {
                        _mm256_maskload_ps(pointer.wrapping_add(8 * v), masks[v])
                    };
                }
            }
        }
        for inner in 0..k {
            let pointer = b.as_ptr().add(inner * n + column);
            let row_of_b: [__m256; VECTORS] = std::array::from_fn(|v| {
                if whole {
                    _mm256_loadu_ps(pointer.add(8 * v))
                } else {
                    _mm256_maskload_ps(pointer.wrapping_add(8 * v), masks[v])
                }
            });
            for (r, sum) in sums.iter_mut().enumerate() {
                let index = (row + r) * a_row_stride + inner * a_column_stride;
                let scale = _mm256_broadcast_ss(&*a.as_ptr().add(index));
                for (value, factor) in sum.iter_mut().zip(&row_of_b) {
                    *value = _mm256_fmadd_ps(scale, *factor, *value);
                }
            }
        }
        for (r, sum) in sums.iter().enumerate() {
            let pointer = c.as_mut_ptr().add((row + r) * n + column);
            for (v, value) in sum.iter().enumerate() {
                if whole {
                    _mm256_storeu_ps(pointer.add(8 * v), *value);
                } else {
                    _mm256_maskstore_ps(pointer.wrapping_add(8 * v), masks[v], *value);
                }
            }
        }
    }
}

/// One register block of [`broadcast_gemm`]: where it sits and the operands' shapes.
#[cfg(target_arch = "x86_64")]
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
    // The whole tiles the vector kernels move through registers (none for the portable one).
    #[cfg(target_arch = "x86_64")]
    let (full_rows, full_columns) = match super::kernel::current() {
        Kernel::Avx512 => (batch / 16 * 16, width / 16 * 16),
        Kernel::Avx2 => (batch / 8 * 8, width / 8 * 8),
        Kernel::Portable => (0, 0),
    };
    #[cfg(not(target_arch = "x86_64"))]
    let (full_rows, full_columns) = (0, 0);
    #[cfg(target_arch = "x86_64")]
    {
        match super::kernel::current() {
            Kernel::Avx512 => {
                #[allow(unsafe_code)]
                // SAFETY: the AVX-512 kernel is in force only where the processor supports
                // AVX-512F (`Kernel::parse` and `kernel::with` check); the assertion above
                // gives every buffer batch × width values, and only whole tiles inside that
                // are touched.
                unsafe {
                    mask_transposed_avx512(&tiles, full_rows, full_columns, transposed, active, out)
                };
            }
            Kernel::Avx2 => {
                #[allow(unsafe_code)]
                // SAFETY: the AVX2 kernel is in force only where the processor supports AVX2
                // and FMA (`Kernel::parse` and `kernel::with` check); the assertion above gives
                // every buffer batch × width values, and only whole tiles inside that are
                // touched.
                unsafe {
                    mask_transposed_avx2(&tiles, full_rows, full_columns, transposed, active, out)
                };
            }
            Kernel::Portable => {}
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn mask_transposed_avx2(
    tiles: &Tiles,
    full_rows: usize,
    full_columns: usize,
    transposed: &mut [f32],
    active: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let Tiles { batch, width, write_back } = *tiles;
    let zero = _mm256_setzero_ps();
    for row in (0..full_rows).step_by(8) {
        for column in (0..full_columns).step_by(8) {
            // SAFETY: row + 8 ≤ batch and column + 8 ≤ width, so every 8-value load and store
            // below stays inside its batch × width buffer.
            #[allow(unsafe_code)]
            unsafe {
                let mut tile = [zero; 8];
                for (i, vector) in tile.iter_mut().enumerate() {
                    *vector = _mm256_loadu_ps(transposed.as_ptr().add((column + i) * batch + row));
                }
                let mut tile = transpose_8x8(tile);
                for (j, vector) in tile.iter_mut().enumerate() {
                    let at = (row + j) * width + column;
                    let on =
                        _mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_loadu_ps(active.as_ptr().add(at)), zero);
                    *vector = _mm256_and_ps(on, *vector);
                    _mm256_storeu_ps(out.as_mut_ptr().add(at), *vector);
                }
                if write_back {
                    for (i, vector) in transpose_8x8(tile).iter().enumerate() {
                        let at = (column + i) * batch + row;
                        _mm256_storeu_ps(transposed.as_mut_ptr().add(at), *vector);
                    }
                }
            }
        }
    }
}

/// The transpose of 8 rows of 8 values, in registers: unpacks and shuffles within 128-bit
/// lanes, then the lanes exchanged (24 shuffles in all).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn transpose_8x8(rows: [std::arch::x86_64::__m256; 8]) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let mut pairs = [_mm256_setzero_ps(); 8];
    for i in 0..4 {
        pairs[2 * i] = _mm256_unpacklo_ps(rows[2 * i], rows[2 * i + 1]);
        pairs[2 * i + 1] = _mm256_unpackhi_ps(rows[2 * i], rows[2 * i + 1]);
    }
    // quads[4g + c], lane L: column 4L + c of rows 4g..4g + 4.
    let mut quads = [_mm256_setzero_ps(); 8];
    for g in 0..2 {
        let (low, high) = (pairs[4 * g], pairs[4 * g + 1]);
        let (next_low, next_high) = (pairs[4 * g + 2], pairs[4 * g + 3]);
        quads[4 * g] = _mm256_shuffle_ps::<0x44>(low, next_low);
        quads[4 * g + 1] = _mm256_shuffle_ps::<0xEE>(low, next_low);
        quads[4 * g + 2] = _mm256_shuffle_ps::<0x44>(high, next_high);
        quads[4 * g + 3] = _mm256_shuffle_ps::<0xEE>(high, next_high);
    }
    let mut columns = [_mm256_setzero_ps(); 8];
    for c in 0..4 {
        columns[c] = _mm256_permute2f128_ps::<0x20>(quads[c], quads[4 + c]);
        columns[4 + c] = _mm256_permute2f128_ps::<0x31>(quads[c], quads[4 + c]);
    }
    columns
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

/// AVX2 Adam with FMA: the moments and the denominator by fused multiply-adds; the square
/// root and the division exact (on these cores the refined `rsqrt`/`rcp` estimates that
/// AVX-512's update uses were slower: the update is bound by memory, not by the divider).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn adam_avx2_fma(
    parameters: &mut [f32],
    gradient: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    step: AdamStep,
) {
    use std::arch::x86_64::*;
    let n = parameters.len().min(gradient.len()).min(first.len()).min(second.len());
    let vectors = n / 8;
    let beta1 = _mm256_set1_ps(step.beta1);
    let one_minus_beta1 = _mm256_set1_ps(1.0 - step.beta1);
    let beta2 = _mm256_set1_ps(step.beta2);
    let one_minus_beta2 = _mm256_set1_ps(1.0 - step.beta2);
    let inverse_correction2 = _mm256_set1_ps(1.0 / step.correction2_sqrt);
    let epsilon = _mm256_set1_ps(step.epsilon);
    let step_size = _mm256_set1_ps(step.step_size);
    let flush_below = _mm256_set1_ps(FLUSH_BELOW);
    let gradient_flush_below = _mm256_set1_ps(GRADIENT_FLUSH_BELOW);
    let magnitude = _mm256_castsi256_ps(_mm256_set1_epi32(0x7FFF_FFFF));
    let keep_above = |x: __m256, threshold: __m256| {
        _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(_mm256_and_ps(x, magnitude), threshold), x)
    };
    for index in 0..vectors {
        let offset = index * 8;
        // SAFETY: offset + 8 ≤ n, which every slice's length bounds, so each unaligned load and
        // store stays inside its slice.
        #[allow(unsafe_code)]
        unsafe {
            let g =
                keep_above(_mm256_loadu_ps(gradient.as_ptr().add(offset)), gradient_flush_below);
            let m = keep_above(
                _mm256_fmadd_ps(
                    beta1,
                    _mm256_loadu_ps(first.as_ptr().add(offset)),
                    _mm256_mul_ps(one_minus_beta1, g),
                ),
                flush_below,
            );
            let v = keep_above(
                _mm256_fmadd_ps(
                    beta2,
                    _mm256_loadu_ps(second.as_ptr().add(offset)),
                    _mm256_mul_ps(one_minus_beta2, _mm256_mul_ps(g, g)),
                ),
                flush_below,
            );
            _mm256_storeu_ps(first.as_mut_ptr().add(offset), m);
            _mm256_storeu_ps(second.as_mut_ptr().add(offset), v);
            let denominator = _mm256_fmadd_ps(_mm256_sqrt_ps(v), inverse_correction2, epsilon);
            let p = _mm256_loadu_ps(parameters.as_ptr().add(offset));
            _mm256_storeu_ps(
                parameters.as_mut_ptr().add(offset),
                _mm256_sub_ps(p, _mm256_div_ps(_mm256_mul_ps(step_size, m), denominator)),
            );
        }
    }
    let tail = vectors * 8;
    adam_body(
        &mut parameters[tail..n],
        &gradient[tail..n],
        &mut first[tail..n],
        &mut second[tail..n],
        step,
    );
}

/// The exact update compiled for AVX2: the same operations (square root and division are
/// exact in IEEE 754, nothing is fused), so the same results as the baseline build, faster.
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
        match super::kernel::current() {
            Kernel::Avx512 => {
                #[allow(unsafe_code)]
                // SAFETY: the AVX-512 kernel is in force only where the processor supports
                // AVX-512F (`Kernel::parse` and `kernel::with` check).
                unsafe {
                    adam_avx512(parameters, gradient, first, second, step)
                };
                return;
            }
            Kernel::Avx2 => {
                #[allow(unsafe_code)]
                // SAFETY: the AVX2 kernel is in force only where the processor supports AVX2
                // and FMA (`Kernel::parse` and `kernel::with` check).
                unsafe {
                    adam_avx2_fma(parameters, gradient, first, second, step)
                };
                return;
            }
            Kernel::Portable => {}
        }
        // The portable kernel's exact update, built for AVX2 where the processor has it.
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

/// This core's single-thread fp32 peak for `kernel`'s arithmetic, in floating-point
/// operations per second, measured by a loop of register-only multiply-adds timed for about
/// `seconds`: independent chains of fused multiply-adds of the kernel's width (16 lanes for
/// AVX-512, 8 for AVX2), or, for the portable kernel (which never fuses), of separate
/// multiplies and adds at the width its loops are built for (8 lanes where AVX2 is present).
/// What a benchmark's figures are a fraction of, on the machine that made them.
pub fn peak_flops(kernel: Kernel, seconds: f64) -> f64 {
    assert!(kernel.available(), "this processor cannot run the {kernel} kernel");
    let deadline = std::time::Duration::from_secs_f64(seconds.max(0.01));
    let started = std::time::Instant::now();
    let mut flops = 0.0f64;
    let mut sink = 0.0f32;
    while started.elapsed() < deadline {
        let (done, value) = peak_round(kernel);
        flops += done;
        sink += value;
    }
    std::hint::black_box(sink);
    flops / started.elapsed().as_secs_f64()
}

/// One round of [`peak_flops`]'s loop: the operations done and a value that depends on them.
fn peak_round(kernel: Kernel) -> (f64, f32) {
    const ROUNDS: usize = 100_000;
    #[cfg(target_arch = "x86_64")]
    {
        match kernel {
            #[allow(unsafe_code)]
            // SAFETY: `peak_flops` checked that the processor runs this kernel.
            Kernel::Avx512 => return unsafe { peak_avx512(ROUNDS) },
            #[allow(unsafe_code)]
            // SAFETY: as above.
            Kernel::Avx2 => return unsafe { peak_avx2::<true>(ROUNDS) },
            Kernel::Portable
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma") =>
            {
                #[allow(unsafe_code)]
                // SAFETY: the processor supports AVX2 and FMA, checked just above.
                return unsafe { peak_avx2::<false>(ROUNDS) };
            }
            Kernel::Portable => {}
        }
    }
    let _ = kernel;
    // Scalar multiplies and adds in 8 independent chains.
    let mut sums = [1.0f32; 8];
    let (factor, term) = (std::hint::black_box(0.999_999f32), std::hint::black_box(1e-7f32));
    for _ in 0..ROUNDS {
        for sum in &mut sums {
            *sum = *sum * factor + term;
        }
    }
    ((ROUNDS * 8 * 2) as f64, sums.iter().sum())
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn peak_avx512(rounds: usize) -> (f64, f32) {
    use std::arch::x86_64::*;
    let factor = _mm512_set1_ps(std::hint::black_box(0.999_999));
    let term = _mm512_set1_ps(std::hint::black_box(1e-7));
    let mut sums = [_mm512_set1_ps(1.0); 12];
    for _ in 0..rounds {
        for sum in &mut sums {
            *sum = _mm512_fmadd_ps(*sum, factor, term);
        }
    }
    let total = sums.iter().fold(_mm512_setzero_ps(), |a, b| _mm512_add_ps(a, *b));
    ((rounds * 12 * 16 * 2) as f64, _mm512_reduce_add_ps(total))
}

/// The AVX2 peak loop, 12 independent chains of 8 lanes: each step one fused multiply-add
/// (`FUSED`, the avx2 kernel's) or a multiply and then an add (the portable kernel's, which
/// fuses nothing; without fast-math the compiler never contracts the two).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn peak_avx2<const FUSED: bool>(rounds: usize) -> (f64, f32) {
    use std::arch::x86_64::*;
    let factor = _mm256_set1_ps(std::hint::black_box(0.999_999));
    let term = _mm256_set1_ps(std::hint::black_box(1e-7));
    let mut sums = [_mm256_set1_ps(1.0); 12];
    for _ in 0..rounds {
        for sum in &mut sums {
            *sum = if FUSED {
                _mm256_fmadd_ps(*sum, factor, term)
            } else {
                _mm256_add_ps(_mm256_mul_ps(*sum, factor), term)
            };
        }
    }
    let total = sums.iter().fold(_mm256_setzero_ps(), |a, b| _mm256_add_ps(a, *b));
    let mut lanes = [0.0f32; 8];
    // SAFETY: `lanes` holds the 8 values stored.
    #[allow(unsafe_code)]
    unsafe {
        _mm256_storeu_ps(lanes.as_mut_ptr(), total)
    };
    ((rounds * 12 * 8 * 2) as f64, lanes.iter().sum())
}

#[cfg(test)]
mod tests {
    use super::super::kernel;
    use super::*;

    /// The reference order: C's start, then the k products added one after another.
    fn reference(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], start: f32) -> Vec<f32> {
        let mut c = vec![start; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a[i * k + p] * b[p * n + j];
                }
            }
        }
        c
    }

    fn available() -> impl Iterator<Item = Kernel> {
        Kernel::ALL.into_iter().filter(|kernel| kernel.available())
    }

    /// The peak is measured for every kernel this processor runs.
    #[test]
    fn the_peak_is_measured_for_every_kernel() {
        for kernel in available() {
            let peak = peak_flops(kernel, 0.02);
            assert!(peak > 1e8, "{kernel}: {peak} flop/s");
        }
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
        for kernel in available() {
            let mut fast = (vec![0.5f32; n], vec![0.01f32; n], vec![0.0001f32; n]);
            kernel::with(kernel, || adam(&mut fast.0, &gradient, &mut fast.1, &mut fast.2, step));
            for i in 0..n {
                if kernel == Kernel::Portable {
                    assert_eq!(fast.0[i].to_bits(), exact.0[i].to_bits(), "{i}");
                    continue;
                }
                let moved = (exact.0[i] - 0.5).abs();
                // Within a millionth of the step, or one rounding of the parameter itself.
                let tolerance = 1e-6 * moved + f32::EPSILON * exact.0[i].abs();
                assert!(
                    (fast.0[i] - exact.0[i]).abs() <= tolerance,
                    "{kernel} {i}: {} vs {}",
                    fast.0[i],
                    exact.0[i]
                );
                assert!((fast.1[i] - exact.1[i]).abs() <= 1e-6 * exact.1[i].abs(), "{i}");
            }
            // v = 0 (a parameter that never had a gradient) stays put.
            let mut zero = (vec![1.0f32; 32], vec![0.0f32; 32], vec![0.0f32; 32]);
            kernel::with(kernel, || {
                adam(&mut zero.0, &[0.0; 32], &mut zero.1, &mut zero.2, step);
            });
            assert!(zero.0.iter().all(|p| *p == 1.0), "{kernel}");
        }
    }

    #[test]
    fn broadcast_gemm_matches_the_reference_on_every_tail() {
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
            (6, 0, 5),
        ] {
            let a: Vec<f32> = (0..m * k).map(|i| ((i as f32) * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i as f32) * 0.11).cos()).collect();
            for transposed in [false, true] {
                // A read either as stored (m × k) or as the transpose of a stored k × m.
                let (stored, row_stride, column_stride) =
                    if transposed { (transpose(&a, m, k), 1, m) } else { (a.clone(), k, 1) };
                for accumulate in [false, true] {
                    let start = if accumulate { 0.5 } else { 0.0 };
                    let expected = reference(m, k, n, &a, &b, start);
                    // The portable loop as the baseline build compiles it (the kernel above may
                    // run its AVX2 build): the reference's bits too.
                    let mut baseline = vec![0.5; m * n];
                    let shape = Shape {
                        m,
                        k,
                        n,
                        a_row_stride: row_stride,
                        a_column_stride: column_stride,
                        accumulate,
                    };
                    portable_body(&shape, &stored, &b, &mut baseline);
                    let bits =
                        |values: &[f32]| values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert!(bits(&baseline) == bits(&expected), "baseline {m}×{k}×{n}");
                    for kernel in available() {
                        let mut c = vec![0.5; m * n];
                        kernel::with(kernel, || {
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
                        });
                        for (index, (got, want)) in c.iter().zip(&expected).enumerate() {
                            let case = format!("{kernel} {m}×{k}×{n} {transposed} {accumulate}");
                            if kernel == Kernel::Portable {
                                // The reference's order exactly: the same bits.
                                assert_eq!(got.to_bits(), want.to_bits(), "{case} at {index}");
                            } else {
                                assert!((got - want).abs() < 1e-4, "{case}: {got} vs {want}");
                            }
                        }
                    }
                }
            }
        }
    }

    /// The three products of every network the learner trains, at the batch (32) and when
    /// acting (1): forward (batch × in · W), ∂W (inᵀ · δ) and δ's transpose (W · δᵀ), on every
    /// kernel against the reference.
    #[test]
    fn broadcast_gemm_matches_the_reference_on_every_network_shape() {
        for sizes in [[4usize, 100, 50, 8], [2, 100, 50, 3], [6, 300, 300, 24]] {
            for (inputs, outputs) in sizes.windows(2).map(|pair| (pair[0], pair[1])) {
                for batch in [32, 1] {
                    for (m, k, n) in [
                        (batch, inputs, outputs),
                        (inputs, batch, outputs),
                        (inputs, outputs, batch),
                    ] {
                        let a: Vec<f32> = (0..m * k).map(|i| ((i as f32) * 0.13).sin()).collect();
                        let b: Vec<f32> = (0..k * n).map(|i| ((i as f32) * 0.29).cos()).collect();
                        let expected = reference(m, k, n, &a, &b, 0.25);
                        for kernel in available() {
                            let mut c = vec![0.25; m * n];
                            kernel::with(kernel, || {
                                broadcast_gemm(m, k, n, &a, k, 1, &b, &mut c, true);
                            });
                            for (got, want) in c.iter().zip(&expected) {
                                let close = (got - want).abs() <= 1e-4 * (1.0 + want.abs());
                                assert!(close, "{kernel} {m}×{k}×{n}: {got} vs {want}");
                            }
                        }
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
            for (write_back, kernel) in
                [false, true].into_iter().flat_map(|w| available().map(move |k| (w, k)))
            {
                let mut got_transposed = transposed.clone();
                let mut out = vec![f32::NAN; size];
                kernel::with(kernel, || {
                    mask_transposed(
                        batch,
                        width,
                        &mut got_transposed,
                        &active,
                        &mut out,
                        write_back,
                    );
                });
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
