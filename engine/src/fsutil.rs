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

pub(crate) fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

/// Opens `path` for reading only if it is a regular file: a symlink is not
/// followed, and a FIFO or device is refused by type before any read (the
/// open does not block on a FIFO).
pub fn open_regular(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    let f = std::fs::File::options().read(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK).open(path).map_err(
        |e| {
            if e.raw_os_error() == Some(libc::ELOOP) {
                std::io::Error::new(std::io::ErrorKind::InvalidInput, "is a symbolic link")
            } else {
                e
            }
        },
    )?;
    let md = f.metadata()?;
    if !md.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is not a regular file ({})", kind(&md)),
        ));
    }
    Ok(f)
}

/// Opens a file a recipe names for reading: symlinks are followed (a user's
/// own link to a data set is fine), but the target must be a regular file.
pub fn open_input(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    let f = std::fs::File::options().read(true).custom_flags(libc::O_NONBLOCK).open(path)?;
    let md = f.metadata()?;
    if !md.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is not a regular file ({})", kind(&md)),
        ));
    }
    Ok(f)
}

fn kind(md: &std::fs::Metadata) -> &'static str {
    not_regular(md).unwrap_or("a special file")
}

/// The blake3 hash of a regular file's bytes, read in bounded chunks.
pub fn hash_file(path: &Path) -> std::io::Result<blake3::Hash> {
    let f = open_input(path)?;
    let mut h = blake3::Hasher::new();
    h.update_reader(std::io::BufReader::with_capacity(1 << 20, f))?;
    Ok(h.finalize())
}

/// What identifies a file's version without reading it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FileStamp {
    pub len: u64,
    pub mtime_ns: i128,
    pub inode: u64,
    pub dev: u64,
}

impl FileStamp {
    pub fn of(path: &Path) -> std::io::Result<Self> {
        use std::os::unix::fs::MetadataExt;
        let md = std::fs::metadata(path)?;
        Ok(Self {
            len: md.len(),
            mtime_ns: md.mtime() as i128 * 1_000_000_000 + md.mtime_nsec() as i128,
            inode: md.ino(),
            dev: md.dev(),
        })
    }

    /// Whether the file was modified so recently that a later write in the
    /// same clock tick could leave the stamp unchanged (then a memo of its
    /// hash is not trusted).
    pub fn is_racy(&self) -> bool {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i128)
            .unwrap_or(0);
        now - self.mtime_ns < 2_000_000_000
    }
}

/// Hashes of input files by path, valid while their [`FileStamp`] is
/// unchanged, so an unchanged multi-GB input is not re-read on every run or
/// watch event.
#[derive(Debug, Default)]
pub struct FileMemo {
    map: std::sync::Mutex<std::collections::HashMap<std::path::PathBuf, (FileStamp, blake3::Hash)>>,
}

impl FileMemo {
    pub fn get(&self, path: &Path, stamp: &FileStamp) -> Option<blake3::Hash> {
        self.map.lock().unwrap().get(path).filter(|(s, _)| s == stamp).map(|(_, h)| *h)
    }
    pub fn put(&self, path: &Path, stamp: FileStamp, hash: blake3::Hash) {
        if !stamp.is_racy() {
            self.map.lock().unwrap().insert(path.to_path_buf(), (stamp, hash));
        }
    }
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
