//! File system helpers shared by the cache and the nodes' outputs.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to a temporary file beside `path`, syncs it, then renames it
/// over `path`: readers see the old file or the new one, never a half-written
/// one, and a failed write (full disk) leaves the old file intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.{}.tmp", std::process::id(), unique()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

/// What kind of file system object `path` is, when it is not a regular file
/// ("a directory", "a FIFO", "a device", ..); `None` for a regular file.
/// Uses `stat` only, so a FIFO is not opened (opening one blocks).
pub fn not_regular(meta: &std::fs::Metadata) -> Option<&'static str> {
    let t = meta.file_type();
    if t.is_file() {
        return None;
    }
    if t.is_dir() {
        return Some("a directory");
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return Some("a FIFO");
        }
        if t.is_char_device() || t.is_block_device() {
            return Some("a device");
        }
        if t.is_socket() {
            return Some("a socket");
        }
    }
    Some("not a regular file")
}

/// Checks that `path` is a regular file (following links) and returns its
/// length; the error says what it is instead ("is a FIFO", "does not exist").
pub fn regular_file_len(path: &Path) -> Result<u64, String> {
    regular_file(path).map_err(|why| format!("{} {why}", path.display()))
}

/// [`regular_file_len`] with an error that leaves the path out ("does not
/// exist", "is a FIFO, not a regular file"), for messages that show it cut.
pub fn regular_file(path: &Path) -> Result<u64, String> {
    match std::fs::metadata(path) {
        Ok(m) => match not_regular(&m) {
            None => Ok(m.len()),
            Some(kind) => Err(format!("is {kind}, not a regular file")),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err("does not exist".into()),
        Err(e) => Err(format!("cannot be read: {e}")),
    }
}

/// Reads a regular file of at most `limit` bytes as UTF-8 text, refusing
/// special files by type and larger files before reading them.
pub fn read_text_bounded(path: &Path, limit: u64) -> Result<String, String> {
    use std::io::Read;
    let len = regular_file_len(path)?;
    if len > limit {
        return Err(format!("{} is {len} bytes, more than the {limit} bytes allowed", path.display()));
    }
    let f = std::fs::File::open(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut bytes = Vec::with_capacity(len as usize);
    // The length may grow between stat and read; read one byte past the limit to tell.
    f.take(limit + 1).read_to_end(&mut bytes).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    if bytes.len() as u64 > limit {
        return Err(format!("{} grew past the {limit} bytes allowed while being read", path.display()));
    }
    String::from_utf8(bytes).map_err(|e| format!("{} is not UTF-8 text: {e}", path.display()))
}
