//! Tags and notes on experiments, comparisons and sweeps: the rules every label and `?tag=`
//! filter is checked by, wherever it comes in (REST, the pages, sweeps).

use super::Refusal;

/// The most tags an experiment or a comparison carries.
pub const MAX_TAGS: usize = 16;
/// The longest tag, in characters.
pub const MAX_TAG_CHARS: usize = 64;
/// The longest note, in characters.
pub const MAX_NOTE_CHARS: usize = 4_000;

/// Check a set of tags and a note: at most [`MAX_TAGS`] tags of 1 to [`MAX_TAG_CHARS`]
/// ASCII letters, digits and `-_.:/+`, and a note of at most [`MAX_NOTE_CHARS`] characters with no
/// control character but line breaks and tabs. The tags come back sorted, each once.
pub fn check_labels(tags: Vec<String>, note: Option<&str>) -> Result<Vec<String>, Refusal> {
    if tags.len() > MAX_TAGS {
        return Err(Refusal::Unprocessable(format!(
            "tags: at most {MAX_TAGS}, got {}",
            tags.len()
        )));
    }
    for (index, tag) in tags.iter().enumerate() {
        let length = tag.chars().count();
        if length == 0 || length > MAX_TAG_CHARS {
            return Err(Refusal::Unprocessable(format!(
                "tags[{index}]: 1 to {MAX_TAG_CHARS} characters, got {length}"
            )));
        }
        if !tag.chars().all(|c| c.is_ascii_alphanumeric() || "-_.:/+".contains(c)) {
            return Err(Refusal::Unprocessable(format!(
                "tags[{index}]: ASCII letters, digits and -_.:/+ only, got {tag:?}"
            )));
        }
    }
    if let Some(note) = note {
        let length = note.chars().count();
        if length > MAX_NOTE_CHARS {
            return Err(Refusal::Unprocessable(format!(
                "note: at most {MAX_NOTE_CHARS} characters, got {length}"
            )));
        }
        if note.chars().any(|c| c.is_control() && !matches!(c, '\n' | '\r' | '\t')) {
            return Err(Refusal::Unprocessable(
                "note: no control characters but line breaks and tabs".into(),
            ));
        }
    }
    let mut tags = tags;
    tags.sort();
    tags.dedup();
    Ok(tags)
}

/// Check one tag as a `?tag=` filter names it: the rules of [`check_labels`], the refusal
/// naming `tag`.
pub fn check_tag(tag: &str) -> Result<(), String> {
    check_labels(vec![tag.to_owned()], None)
        .map(|_| ())
        .map_err(|e| e.to_string().replacen("tags[0]", "tag", 1))
}
