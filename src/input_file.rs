//! Reading an input file whole, as bytes or as UTF-8 text, with errors that name it. A device
//! file (`/dev/zero`, `/dev/urandom`) is refused before reading: it has no end, and reading it
//! whole would take memory until the process is killed.

use std::path::Path;

use crate::error::{Error, Result};

/// The bytes of the file at `path`.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    refuse_device(path)?;
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// The text of the file at `path`, refusing invalid UTF-8 (naming the byte where it starts).
pub fn read_text(path: &Path) -> Result<String> {
    String::from_utf8(read_bytes(path)?)
        .map_err(|e| Error::input(path, format!("expected UTF-8 text, found invalid UTF-8 at byte {}", e.utf8_error().valid_up_to())))
}

#[cfg(unix)]
fn refuse_device(path: &Path) -> Result<()> {
    use std::os::unix::fs::FileTypeExt;
    let kind = std::fs::metadata(path).map_err(|e| Error::io(path, e))?.file_type();
    if kind.is_char_device() || kind.is_block_device() {
        return Err(Error::input(path, "a device, not a file: expected a file (a device such as /dev/zero has no end)"));
    }
    Ok(())
}

#[cfg(not(unix))]
fn refuse_device(_: &Path) -> Result<()> {
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_is_refused_by_name_before_it_is_read() {
        // /dev/zero would be read forever; the error must come at once and name it.
        let err = read_bytes(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(err.starts_with("/dev/zero: a device, not a file"), "{err}");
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
