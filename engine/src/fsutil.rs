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
    use std::os::unix::fs::FileTypeExt;
    let t = md.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() || t.is_block_device() {
        "a device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "a special file"
    }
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
