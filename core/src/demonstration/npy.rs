//! The NumPy `.npy` array format (versions 1.0–3.0): enough of it to read the numeric and
//! boolean arrays of a demonstration archive and to write them back.
//!
//! Reading never trusts the header: the shape's element count must match the bytes present,
//! with overflow checked, before anything is allocated from it.

/// Element types the demonstration arrays use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElementType {
    /// IEEE float of 4 or 8 bytes.
    Float(usize),
    /// Signed integer of 1, 2, 4 or 8 bytes.
    Signed(usize),
    /// Unsigned integer of 1, 2, 4 or 8 bytes.
    Unsigned(usize),
    /// One-byte boolean.
    Bool,
}

impl ElementType {
    fn size(self) -> usize {
        match self {
            ElementType::Float(size) | ElementType::Signed(size) | ElementType::Unsigned(size) => {
                size
            }
            ElementType::Bool => 1,
        }
    }
}

/// A decoded array: its shape and its values widened to `f64` (exact for every integer type
/// a demonstration can hold, which is below 2⁵³) in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// The element type as stored.
    pub element: ElementType,
    /// The shape.
    pub shape: Vec<usize>,
    /// The values in row-major (C) order.
    pub values: Vec<f64>,
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// Decode one `.npy` file. The error text says what is wrong, without the array's name.
pub fn read(bytes: &[u8]) -> Result<Array, String> {
    read_within(bytes, usize::MAX, 0).map_err(|error| match error {
        Decoded::Invalid(message) => message,
        Decoded::TooLarge { count } => format!("{count} numbers are too many"),
    })
}

/// Why an array was not decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decoded {
    /// It is not a valid array; the text says why, without the array's name.
    Invalid(String),
    /// It would take more memory than the budget allows.
    TooLarge {
        /// The numbers it holds.
        count: usize,
    },
}

/// Decode one `.npy` file whose values (each widened to 8 bytes, so an array of 1-byte
/// elements costs eight times its size once decoded), plus `row_cost` bytes for each entry of
/// its first dimension, fit in `budget` bytes: a larger array is refused from its header,
/// before anything is allocated for it.
pub fn read_within(bytes: &[u8], budget: usize, row_cost: usize) -> Result<Array, Decoded> {
    let invalid = |message: &str| Decoded::Invalid(message.to_owned());
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(invalid("not a .npy array (bad magic)"));
    }
    let major = bytes[6];
    let (header_length, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(invalid("truncated .npy header"));
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        other => return Err(Decoded::Invalid(format!("unsupported .npy version {other}"))),
    };
    let header_end = header_start
        .checked_add(header_length)
        .filter(|end| *end <= bytes.len())
        .ok_or_else(|| invalid("truncated .npy header"))?;
    let header = std::str::from_utf8(&bytes[header_start..header_end])
        .map_err(|_| invalid("the .npy header is not text"))?;
    let descr = dictionary_value(header, "descr").and_then(quoted).ok_or_else(|| {
        Decoded::Invalid(format!("the .npy header has no dtype: {}", header.trim()))
    })?;
    let fortran = match dictionary_value(header, "fortran_order").map(str::trim_start) {
        Some(value) if value.starts_with("True") => true,
        Some(value) if value.starts_with("False") => false,
        _ => return Err(invalid("the .npy header has no fortran_order")),
    };
    let shape = dictionary_value(header, "shape").and_then(parse_shape).ok_or_else(|| {
        Decoded::Invalid(format!("the .npy header has no valid shape: {}", header.trim()))
    })?;
    let (little_endian, element) = parse_descr(descr).map_err(Decoded::Invalid)?;

    let count = shape
        .iter()
        .try_fold(1usize, |count, dimension| count.checked_mul(*dimension))
        .ok_or_else(|| invalid("the .npy shape is too large"))?;
    let size = element.size();
    let data = &bytes[header_end..];
    let needed = count.checked_mul(size).ok_or_else(|| invalid("the .npy shape is too large"))?;
    if data.len() != needed {
        return Err(Decoded::Invalid(format!(
            "shape {shape:?} of {descr} needs {needed} bytes of data, found {}",
            data.len()
        )));
    }
    let rows = shape.first().copied().unwrap_or(1);
    if count.saturating_mul(8).saturating_add(rows.saturating_mul(row_cost)) > budget {
        return Err(Decoded::TooLarge { count });
    }
    let mut values = Vec::with_capacity(count);
    for chunk in data.chunks_exact(size) {
        values.push(decode(chunk, element, little_endian));
    }
    if fortran && shape.len() == 2 {
        let (rows, columns) = (shape[0], shape[1]);
        let mut c_order = vec![0.0; count];
        for row in 0..rows {
            for column in 0..columns {
                c_order[row * columns + column] = values[column * rows + row];
            }
        }
        values = c_order;
    } else if fortran && shape.len() > 2 {
        return Err(invalid("Fortran-ordered arrays of more than 2 dimensions are not supported"));
    }
    Ok(Array { element, shape, values })
}

fn decode(chunk: &[u8], element: ElementType, little_endian: bool) -> f64 {
    let mut buffer = [0u8; 8];
    let size = chunk.len();
    buffer[..size].copy_from_slice(chunk);
    if !little_endian {
        buffer[..size].reverse();
    }
    match element {
        ElementType::Float(4) => {
            f32::from_le_bytes([buffer[0], buffer[1], buffer[2], buffer[3]]) as f64
        }
        ElementType::Float(_) => f64::from_le_bytes(buffer),
        ElementType::Signed(size) => {
            // Sign-extend from `size` bytes.
            let shift = 64 - 8 * size as u32;
            ((i64::from_le_bytes(buffer) << shift) >> shift) as f64
        }
        ElementType::Unsigned(_) => u64::from_le_bytes(buffer) as f64,
        ElementType::Bool => f64::from(u8::from(buffer[0] != 0)),
    }
}

fn parse_descr(descr: &str) -> Result<(bool, ElementType), String> {
    let unsupported = || format!("unsupported dtype {descr:?}: expected a float, integer or bool");
    let mut characters = descr.chars();
    let order = characters.next().ok_or_else(unsupported)?;
    let little_endian = match order {
        '<' | '|' | '=' => true,
        '>' => false,
        _ => return Err(unsupported()),
    };
    let kind = characters.next().ok_or_else(unsupported)?;
    let size: usize = characters.as_str().parse().map_err(|_| unsupported())?;
    let element = match (kind, size) {
        ('f', 4 | 8) => ElementType::Float(size),
        ('i', 1 | 2 | 4 | 8) => ElementType::Signed(size),
        ('u', 1 | 2 | 4 | 8) => ElementType::Unsigned(size),
        ('b', 1) => ElementType::Bool,
        _ => return Err(unsupported()),
    };
    Ok((little_endian, element))
}

/// The text after `'key':` in a Python dict literal.
fn dictionary_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    for quote in ['\'', '"'] {
        let pattern = format!("{quote}{key}{quote}");
        if let Some(position) = header.find(&pattern) {
            let rest = &header[position + pattern.len()..];
            let rest = rest.trim_start().strip_prefix(':')?;
            return Some(rest.trim_start());
        }
    }
    None
}

fn quoted(text: &str) -> Option<&str> {
    let quote = text.chars().next().filter(|c| *c == '\'' || *c == '"')?;
    let rest = &text[1..];
    let end = rest.find(quote)?;
    Some(&rest[..end])
}

fn parse_shape(text: &str) -> Option<Vec<usize>> {
    let inner = text.strip_prefix('(')?;
    let end = inner.find(')')?;
    inner[..end]
        .split(',')
        .map(str::trim)
        .filter(|part| !part.is_empty())
        .map(|part| part.trim_end_matches('L').parse().ok())
        .collect()
}

/// Encode a C-ordered array as `.npy` version 1.0. `descr` is `<f8`, `<i8` or `|b1`.
pub fn write(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let shape_text = match shape {
        [single] => format!("({single},)"),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so the data starts on a 64-byte boundary, as NumPy does.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut bytes = Vec::with_capacity(MAGIC.len() + 4 + header.len() + data.len());
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&[1, 0]);
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(data);
    bytes
}

/// Encode `f64` values.
pub fn write_f64(shape: &[usize], values: &[f64]) -> Vec<u8> {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    write("<f8", shape, &data)
}

/// Encode `i64` values.
pub fn write_i64(shape: &[usize], values: &[i64]) -> Vec<u8> {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    write("<i8", shape, &data)
}

/// Encode booleans.
pub fn write_bool(shape: &[usize], values: &[bool]) -> Vec<u8> {
    let data: Vec<u8> = values.iter().map(|v| u8::from(*v)).collect();
    write("|b1", shape, &data)
}

/// Encode a one-dimensional object array of `count` empty dictionaries, as NumPy saves one:
/// the header's `|O` dtype, then the array pickled (protocol 3, the opcodes `numpy.save`
/// writes, without memo entries). It is what `imitation`'s layout holds as `infos`, and only
/// ever written here: [`read`] refuses object arrays, so nothing is unpickled.
pub fn write_empty_dicts(count: usize) -> Vec<u8> {
    let count_i32 = i32::try_from(count).unwrap_or(i32::MAX);
    let mut pickle: Vec<u8> = vec![0x80, 3];
    // numpy.core.multiarray._reconstruct(numpy.ndarray, (0,), b"b")
    pickle.extend_from_slice(b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n");
    pickle.extend_from_slice(b"K\x00\x85C\x01b\x87R");
    // .__setstate__((1, (count,), dtype("O8"), False, [{}, ...]))
    pickle.extend_from_slice(b"(K\x01J");
    pickle.extend_from_slice(&count_i32.to_le_bytes());
    pickle.extend_from_slice(b"\x85cnumpy\ndtype\nX\x02\x00\x00\x00O8\x89\x88\x87R");
    pickle.extend_from_slice(b"(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK?tb");
    pickle.extend_from_slice(b"\x89](");
    pickle.extend(std::iter::repeat_n(b'}', count));
    pickle.extend_from_slice(b"etb.");
    write("|O", &[count], &pickle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn object_arrays_are_written_but_never_read() {
        let bytes = write_empty_dicts(300);
        let header_end = bytes.iter().position(|b| *b == b'\n').unwrap();
        let header = std::str::from_utf8(&bytes[10..header_end]).unwrap();
        assert!(header.contains("'descr': '|O'") && header.contains("(300,)"), "{header}");
        let pickle = &bytes[header_end + 1..];
        assert_eq!(&pickle[..2], &[0x80, 3]);
        assert_eq!(pickle.iter().filter(|b| **b == b'}').count(), 300);
        assert!(pickle.ends_with(b"etb."));
        assert!(read(&bytes).is_err(), "an object array is not read");
    }

    #[test]
    fn written_arrays_read_back() {
        let bytes = write_f64(&[2, 3], &[1.0, 2.5, -3.0, 4.0, 5.0, 6.25]);
        assert_eq!(bytes.iter().position(|b| *b == b'\n').unwrap() % 64, 63);
        let array = read(&bytes).unwrap();
        assert_eq!(array.shape, [2, 3]);
        assert_eq!(array.values, [1.0, 2.5, -3.0, 4.0, 5.0, 6.25]);
        let array = read(&write_i64(&[3], &[-1, 0, 7])).unwrap();
        assert_eq!((array.element, array.values), (ElementType::Signed(8), vec![-1.0, 0.0, 7.0]));
        let array = read(&write_bool(&[0], &[])).unwrap();
        assert_eq!(array.shape, [0]);
    }

    #[test]
    fn numpy_headers_with_other_types_orders_and_spacing_decode() {
        // What `np.save` writes for np.array([[1, 2], [3, 4]], dtype='>i2', order='F').
        let header = "{'descr': '>i2', 'fortran_order': True, 'shape': (2, 2), }";
        let data = [0u8, 1, 0, 3, 0, 2, 0, 4]; // column-major, big-endian
        let array = read(&write_raw(header, &data)).unwrap();
        assert_eq!(array.values, [1.0, 2.0, 3.0, 4.0]);
        let header = "{\"descr\":\"<f4\",\"fortran_order\":False,\"shape\":(1,)}";
        let array = read(&write_raw(header, &1.5f32.to_le_bytes())).unwrap();
        assert_eq!(array.values, [1.5]);
        let header = "{'descr': '<i1', 'fortran_order': False, 'shape': (2,), }";
        assert_eq!(read(&write_raw(header, &[0xff, 0x05])).unwrap().values, [-1.0, 5.0]);
    }

    #[test]
    fn bad_arrays_are_rejected_with_a_reason() {
        assert_eq!(read(b"hello world").unwrap_err(), "not a .npy array (bad magic)");
        let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (4,), }";
        assert_eq!(
            read(&write_raw(header, &[0u8; 16])).unwrap_err(),
            "shape [4] of <f8 needs 32 bytes of data, found 16"
        );
        let header = "{'descr': '<c16', 'fortran_order': False, 'shape': (1,), }";
        assert!(read(&write_raw(header, &[0u8; 16])).unwrap_err().contains("unsupported dtype"));
        let header =
            "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296, 16), }";
        assert_eq!(read(&write_raw(header, &[])).unwrap_err(), "the .npy shape is too large");
        let header = "{'descr': '<f8', 'shape': (1,), }";
        assert!(read(&write_raw(header, &[0u8; 8])).unwrap_err().contains("fortran_order"));
    }

    fn write_raw(header: &str, data: &[u8]) -> Vec<u8> {
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&[1, 0]);
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(data);
        bytes
    }
}
