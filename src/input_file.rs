//! Reading an input file whole, as bytes or as UTF-8 text, with errors that name it. A regular
//! file is read at its size; anything else (a pipe, `/dev/stdin`, a device) is read up to
//! [`STREAM_LIMIT`], so `/dev/null` is an empty input while `/dev/zero`, which has no end, is
//! refused instead of taking memory until the process is killed.

use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

/// The most bytes read from an input that is not a regular file: far past any input of this
/// engine (a scan is ≈ 2 MB, the compact preset's weights 18 MB, the paper preset's 28 MB).
pub const STREAM_LIMIT: u64 = 256 << 20;

/// The bytes of the file at `path`.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_file() {
        return std::fs::read(path).map_err(|e| Error::io(path, e));
    }
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::new();
    file.take(STREAM_LIMIT + 1).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > STREAM_LIMIT {
        return Err(Error::input(
            path,
            format!(
                "not a regular file, and it gave more than {} MiB: expected a file (a stream such as /dev/zero has no end)",
                STREAM_LIMIT >> 20
            ),
        ));
    }
    Ok(bytes)
}

/// The text of the file at `path`, refusing invalid UTF-8 (naming the byte where it starts).
pub fn read_text(path: &Path) -> Result<String> {
    String::from_utf8(read_bytes(path)?)
        .map_err(|e| Error::input(path, format!("expected UTF-8 text, found invalid UTF-8 at byte {}", e.utf8_error().valid_up_to())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(unix)]
    fn an_endless_stream_is_refused_by_name_and_dev_null_is_empty() {
        // /dev/zero would be read forever; the error must name it once the limit is passed.
        let err = read_bytes(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(err.starts_with("/dev/zero: not a regular file, and it gave more than 256 MiB"), "{err}");
        assert_eq!(read_bytes(Path::new("/dev/null")).unwrap(), Vec::<u8>::new());
    }

    #[test]
    fn a_file_reads_whole_and_invalid_utf8_is_named_by_byte() {
        let dir = std::env::temp_dir().join(format!("topodiffuser-input-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.txt");
        std::fs::write(&path, b"ab\xffc").unwrap();
        assert_eq!(read_bytes(&path).unwrap(), b"ab\xffc");
        let err = read_text(&path).unwrap_err().to_string();
        assert!(err.ends_with("expected UTF-8 text, found invalid UTF-8 at byte 2"), "{err}");
        std::fs::write(&path, "x,y\n").unwrap();
        assert_eq!(read_text(&path).unwrap(), "x,y\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
