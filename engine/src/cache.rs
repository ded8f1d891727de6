//! The on-disk cache. Two kinds of entry, each one file written to a
//! temporary file and renamed into place, so a killed run leaves either the
//! whole entry or none:
//!
//! - `objects/<hash>`: one node output, named by its content hash (so equal
//!   outputs share one file). Header: magic, format version, type name,
//!   the content hash itself, payload length, and a payload checksum (zero
//!   when the content hash already covers the payload). Written in one
//!   streaming pass that hashes while it writes.
//! - `nodes/<key>`: what a node with that key produced: the key itself, for
//!   each output port its type, object hash and payload length, and every
//!   file it wrote with its content hash.
//!
//! A lookup reads only the node entry and each object's header (a swapped,
//! truncated or foreign file is caught there); payloads are read when a
//! running node needs the value, checked against their hash then. A corrupt
//! entry is deleted and reported, so the node re-runs. Objects are opened
//! without following symlinks, refused unless they are regular files, and
//! their sizes checked against the header and the memory budget before any
//! read. Every process using the cache holds a shared lock on `lock` for the
//! whole run; eviction and clearing take the exclusive lock without waiting
//! and skip (or fail) when another process holds it.

use crate::codec::{Reader, Writer};
use crate::data::{Data, ObjectFile, Value};
use crate::fsutil::{open_regular, write_atomic, FileStamp};
use crate::registry::Registry;
use std::fs::{self, File};
use std::io::{self, Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::SystemTime;

const OBJECT_MAGIC: &[u8; 8] = b"MESOOBJ\0";
const NODE_MAGIC: &[u8; 8] = b"MESONOD\0";
const MEMO_MAGIC: &[u8; 8] = b"MESOFIL\0";
/// Bump when the entry layout changes; older entries then read as misses.
pub const FORMAT_VERSION: u32 = 2;
/// Default size limit of the disk cache.
pub const DEFAULT_LIMIT: u64 = 10 << 30;
/// Longest type name an object header may carry.
const MAX_TYPE_NAME: u64 = 256;
/// Largest node entry read (they list a few hashes and paths).
const MAX_NODE_ENTRY: u64 = 16 << 20;

pub type Hash = blake3::Hash;

/// A cache operation that failed for a reason other than a missing or
/// corrupt entry.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("cache directory {dir}: {source}")]
    Io { dir: PathBuf, source: io::Error },
    #[error("cache {dir} is in use by another meso process; try again when it has finished")]
    Busy { dir: PathBuf },
}

/// One output of a node: its identity, and the value once loaded. A value
/// served from the disk cache is loaded only when a running node reads it,
/// and may be dropped again (the in-memory cache is bounded) when it can be
/// read back from its object.
#[derive(Debug)]
pub struct Output {
    pub port: String,
    pub ty: String,
    pub hash: Hash,
    /// Payload bytes of the stored object (0 when not stored).
    pub stored_bytes: u64,
    /// Whether `objects/<hash>` holds it, so it can be reloaded.
    pub stored: bool,
    /// Decoded into memory.
    value: Mutex<Option<Value>>,
    /// Opened file-backed (see [`crate::data::FileDecoder`]).
    backed: Mutex<Option<Value>>,
    /// Held while loading, so concurrent readers load once.
    loading: Mutex<()>,
    resident: std::sync::atomic::AtomicU64,
}

impl Output {
    pub fn new(port: &str, ty: &str, hash: Hash, value: Option<Value>) -> Self {
        Self {
            port: port.to_string(),
            ty: ty.to_string(),
            hash,
            stored_bytes: 0,
            stored: false,
            resident: std::sync::atomic::AtomicU64::new(value.as_ref().map_or(0, |v| v.resident_bytes())),
            value: Mutex::new(value),
            backed: Mutex::new(None),
            loading: Mutex::new(()),
        }
    }

    /// Marks the output as held by `objects/<hash>` with `len` payload bytes.
    pub fn stored(mut self, len: u64) -> Self {
        self.stored = true;
        self.stored_bytes = len;
        self
    }

    /// The value if it is in memory.
    pub fn loaded(&self) -> Option<Value> {
        self.value.lock().unwrap().clone()
    }

    /// Bytes held in memory by the loaded forms (asked of the value once,
    /// when it is set).
    pub fn resident_bytes(&self) -> u64 {
        self.resident.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// (size for a memory estimate, bytes a load into memory would add).
    pub fn size(&self) -> (u64, u64) {
        match self.loaded() {
            Some(v) => (v.resident_bytes().max(self.stored_bytes), 0),
            None => (self.stored_bytes, self.stored_bytes),
        }
    }

    /// Drops the loaded forms (they can be loaded again); returns the bytes freed.
    pub(crate) fn unload(&self) -> u64 {
        let Ok(_one) = self.loading.try_lock() else { return 0 }; // being loaded: in use
        *self.value.lock().unwrap() = None;
        *self.backed.lock().unwrap() = None;
        self.resident.swap(0, std::sync::atomic::Ordering::Relaxed)
    }

    /// The value, loading it with `load(file_backed)` when it is not in
    /// memory. A reader that accepts a file-backed form gets the in-memory
    /// value if there is one, else the file-backed one.
    pub(crate) fn get_or_load(
        &self,
        file_backed: bool,
        load: impl FnOnce(bool) -> Result<Value, LoadError>,
    ) -> Result<Value, LoadError> {
        let cell = if file_backed { &self.backed } else { &self.value };
        if let Some(v) = self.loaded().or_else(|| cell.lock().unwrap().clone()) {
            return Ok(v);
        }
        let _one = self.loading.lock().unwrap();
        if let Some(v) = self.loaded().or_else(|| cell.lock().unwrap().clone()) {
            return Ok(v);
        }
        let v = load(file_backed)?;
        self.resident.fetch_add(v.resident_bytes(), std::sync::atomic::Ordering::Relaxed);
        *cell.lock().unwrap() = Some(v.clone());
        Ok(v)
    }
}

/// What a node with some key produced.
#[derive(Debug)]
pub struct Produced {
    /// Per output port, in the kind's order.
    pub outputs: Vec<Output>,
    /// Files written, relative to the output directory when under it, with
    /// the blake3 hash of their content.
    pub files: Vec<(PathBuf, Hash)>,
}

impl Produced {
    pub fn output(&self, port: &str) -> Option<&Output> {
        self.outputs.iter().find(|o| o.port == port)
    }
    /// Bytes its loaded values hold.
    pub fn resident_bytes(&self) -> u64 {
        self.outputs.iter().map(Output::resident_bytes).sum()
    }
}

/// What a lookup found.
pub enum Lookup {
    Hit(Produced),
    Miss,
    /// The entry was unreadable, swapped or foreign and has been removed.
    Corrupt(String),
}

/// A `Write` that feeds a hasher and counts.
struct HashingWriter<W> {
    inner: W,
    content: blake3::Hasher,
    checksum: Option<blake3::Hasher>,
    len: u64,
}

impl<W: Write> Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.content.update(&buf[..n]);
        if let Some(c) = &mut self.checksum {
            c.update(&buf[..n]);
        }
        self.len += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

fn hash_prefix(type_name: &str) -> blake3::Hasher {
    let mut h = blake3::Hasher::new();
    h.update(&(type_name.len() as u64).to_le_bytes());
    h.update(type_name.as_bytes());
    h
}

/// Content hash of an encoded value whose identity is its encoding.
pub fn value_hash(type_name: &str, payload: &[u8]) -> Hash {
    let mut h = hash_prefix(type_name);
    h.update(payload);
    h.finalize()
}

/// The content hash dependents see: of [`Data::identity_to`] when the value
/// defines it, else of its encoding. Streams; never copies the value.
pub fn content_hash(v: &dyn Data) -> io::Result<Hash> {
    let mut h = hash_prefix(v.type_name());
    match v.identity_to(&mut h) {
        Some(r) => r?,
        None => v.encode_to(&mut h)?,
    }
    Ok(h.finalize())
}

/// The disk cache in one directory.
#[derive(Debug, Clone)]
pub struct DiskCache {
    dir: PathBuf,
    limit: u64,
}

/// Held for the duration of a run: a shared lock on the cache.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

/// What a garbage collection removed.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct GcReport {
    pub removed_entries: u64,
    pub removed_bytes: u64,
    pub kept_entries: u64,
    pub kept_bytes: u64,
}

/// A checked object header.
struct ObjectHeader {
    /// Where the payload starts.
    offset: u64,
    len: u64,
    checksum: [u8; 32],
}

const SUBDIRS: [&str; 3] = ["objects", "nodes", "files"];

impl DiskCache {
    /// Opens (creating) the cache in `dir` with a size limit in bytes.
    pub fn open(dir: &Path, limit: u64) -> Result<Self, CacheError> {
        let io = |source| CacheError::Io { dir: dir.to_path_buf(), source };
        for sub in SUBDIRS {
            fs::create_dir_all(dir.join(sub)).map_err(io)?;
        }
        Ok(Self { dir: dir.to_path_buf(), limit })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn limit(&self) -> u64 {
        self.limit
    }

    fn io_err(&self, source: io::Error) -> CacheError {
        CacheError::Io { dir: self.dir.clone(), source }
    }

    fn lock_file(&self) -> Result<File, CacheError> {
        File::options()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(self.dir.join("lock"))
            .map_err(|e| self.io_err(e))
    }

    /// A shared lock held while a run uses the cache (waits while a gc runs).
    pub fn lock_run(&self) -> Result<RunLock, CacheError> {
        let f = self.lock_file()?;
        f.lock_shared().map_err(|e| self.io_err(e))?;
        Ok(RunLock { _file: f })
    }

    fn lock_exclusive(&self) -> Result<File, CacheError> {
        let f = self.lock_file()?;
        match f.try_lock() {
            Ok(()) => Ok(f),
            Err(fs::TryLockError::WouldBlock) => Err(CacheError::Busy { dir: self.dir.clone() }),
            Err(fs::TryLockError::Error(e)) => Err(self.io_err(e)),
        }
    }

    fn object_path(&self, h: &Hash) -> PathBuf {
        self.dir.join("objects").join(h.to_hex().as_str())
    }

    fn node_path(&self, key: &Hash) -> PathBuf {
        self.dir.join("nodes").join(key.to_hex().as_str())
    }

    /// Whether an entry for `key` exists with all its objects, without
    /// reading payloads (for `meso graph`). Returns the output hashes.
    pub fn peek(&self, key: &Hash) -> Option<Vec<(String, Hash)>> {
        let entry = read_node(&read_bounded(&self.node_path(key), MAX_NODE_ENTRY).ok()?, key).ok()?;
        entry
            .outputs
            .iter()
            .all(|o| self.object_header(&o.hash, &o.ty).is_ok())
            .then(|| entry.outputs.into_iter().map(|o| (o.port, o.hash)).collect())
    }

    /// Finds the entry of node key `key`: reads and verifies the node entry
    /// (bound to its key) and the header of every object it names, and
    /// decodes nothing. A corrupt, swapped or foreign file is removed.
    pub fn lookup(&self, key: &Hash) -> Lookup {
        let npath = self.node_path(key);
        let bytes = match read_bounded(&npath, MAX_NODE_ENTRY) {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Lookup::Miss,
            Err(e) => {
                let _ = fs::remove_file(&npath);
                return Lookup::Corrupt(format!("node entry {}: {e}", npath.display()));
            }
        };
        let entry = match read_node(&bytes, key) {
            Ok(x) => x,
            Err(reason) => {
                let _ = fs::remove_file(&npath);
                return Lookup::Corrupt(format!("node entry {}: {reason}", npath.display()));
            }
        };
        let mut outputs = Vec::new();
        for o in entry.outputs {
            let opath = self.object_path(&o.hash);
            match self.object_header(&o.hash, &o.ty) {
                Ok(h) if h.len == o.len => {}
                Ok(_) => {
                    let _ = fs::remove_file(&opath);
                    return Lookup::Corrupt(format!("object {}: not the size its node entry records", opath.display()));
                }
                Err(e) if e.kind() == io::ErrorKind::NotFound => return Lookup::Miss,
                Err(e) => {
                    let _ = fs::remove_file(&opath);
                    return Lookup::Corrupt(format!("object {}: {e}", opath.display()));
                }
            }
            touch(&opath);
            outputs.push(Output::new(&o.port, &o.ty, o.hash, None).stored(o.len));
        }
        touch(&npath);
        Lookup::Hit(Produced { outputs, files: entry.files })
    }

    /// Opens and checks an object's header: a regular file (no symlink, no
    /// FIFO), the expected type, named by the hash it carries, and exactly
    /// as long as the header says. Reads nothing but the header.
    fn object_header(&self, name: &Hash, ty: &str) -> io::Result<ObjectHeader> {
        self.open_object(name, ty).map(|(_, h)| h)
    }

    fn open_object(&self, name: &Hash, ty: &str) -> io::Result<(File, ObjectHeader)> {
        let bad = |m: String| io::Error::new(io::ErrorKind::InvalidData, m);
        let mut f = open_regular(&self.object_path(name))?;
        let file_len = f.metadata()?.len();
        let mut fixed = [0u8; 20];
        f.read_exact(&mut fixed).map_err(|_| bad("not a meso cache object".into()))?;
        if &fixed[..8] != OBJECT_MAGIC {
            return Err(bad("not a meso cache object".into()));
        }
        if fixed[8..12] != FORMAT_VERSION.to_le_bytes() {
            return Err(bad("written by another cache format version".into()));
        }
        let tlen = u64::from_le_bytes(fixed[12..20].try_into().unwrap());
        if tlen > MAX_TYPE_NAME {
            return Err(bad("type name too long".into()));
        }
        let mut rest = vec![0u8; tlen as usize + 72];
        f.read_exact(&mut rest).map_err(|_| bad("truncated header".into()))?;
        let t = &rest[..tlen as usize];
        if t != ty.as_bytes() {
            return Err(bad(format!("holds a {}, expected {ty}", String::from_utf8_lossy(t))));
        }
        let at = tlen as usize;
        if &rest[at..at + 32] != name.as_bytes() {
            return Err(bad("holds another value than its name says (swapped entry)".into()));
        }
        let len = u64::from_le_bytes(rest[at + 32..at + 40].try_into().unwrap());
        let checksum: [u8; 32] = rest[at + 40..at + 72].try_into().unwrap();
        let offset = 20 + tlen + 72;
        if file_len.checked_sub(offset) != Some(len) {
            return Err(bad(format!(
                "truncated or padded: {file_len} bytes, its header says {}",
                offset.saturating_add(len)
            )));
        }
        Ok((f, ObjectHeader { offset, len, checksum }))
    }

    /// Reads, verifies and decodes one stored output. With `file_backed`
    /// and a file decoder registered for its type, the value is opened for
    /// positioned reads instead of decoded into memory; a stream decoder
    /// decodes into memory from the file without a copy of the payload.
    /// Either way the payload is checked first, in bounded chunks. A decode
    /// into memory is refused before reading when the payload exceeds
    /// `budget`. A failing
    /// object is removed; the error says why.
    pub fn load(&self, out: &Output, registry: &Registry, budget: u64, file_backed: bool) -> Result<Value, LoadError> {
        let opath = self.object_path(&out.hash);
        let result = self.load_inner(out, registry, budget, file_backed);
        if let Err(LoadError::Corrupt(_)) = &result {
            let _ = fs::remove_file(&opath);
        }
        result.map_err(|e| match e {
            LoadError::Corrupt(m) => LoadError::Corrupt(format!("object {}: {m}", opath.display())),
            e => e,
        })
    }

    fn load_inner(
        &self,
        out: &Output,
        registry: &Registry,
        budget: u64,
        file_backed: bool,
    ) -> Result<Value, LoadError> {
        let corrupt = |m: String| LoadError::Corrupt(m);
        let (mut f, h) = self.open_object(&out.hash, &out.ty).map_err(|e| corrupt(e.to_string()))?;
        let covered = h.checksum == [0u8; 32];
        let backed = registry.file_decoder(&out.ty).filter(|_| file_backed);
        if backed.is_none() && h.len > budget {
            return Err(LoadError::Refused(format!(
                "cached {} of {} bytes exceeds the memory budget of {budget} bytes",
                out.ty, h.len
            )));
        }
        let value = if let Some(dec) = backed.or(registry.stream_decoder(&out.ty)) {
            // One bounded pass over the payload checks it before use.
            let mut content = hash_prefix(&out.ty);
            let mut sum = blake3::Hasher::new();
            let mut buf = vec![0u8; 1 << 20];
            let mut left = h.len;
            while left > 0 {
                let n = left.min(buf.len() as u64) as usize;
                f.read_exact(&mut buf[..n]).map_err(|e| corrupt(format!("read failed: {e}")))?;
                if covered {
                    content.update(&buf[..n]);
                } else {
                    sum.update(&buf[..n]);
                }
                left -= n as u64;
            }
            check_sums(covered, &content, &sum, &out.hash, &h.checksum)?;
            let path = self.object_path(&out.hash);
            dec(ObjectFile { file: f, offset: h.offset, len: h.len, path }).map_err(|e| corrupt(e.to_string()))?
        } else {
            let dec = registry.decoder(&out.ty).ok_or_else(|| corrupt(format!("no decoder for type {}", out.ty)))?;
            let mut payload = Vec::new();
            payload.try_reserve_exact(h.len as usize).map_err(|e| LoadError::Refused(e.to_string()))?;
            (&mut f).take(h.len).read_to_end(&mut payload).map_err(|e| corrupt(format!("read failed: {e}")))?;
            if payload.len() as u64 != h.len {
                return Err(corrupt("truncated".into()));
            }
            let mut content = hash_prefix(&out.ty);
            let mut sum = blake3::Hasher::new();
            if covered {
                content.update(&payload);
            } else {
                sum.update(&payload);
            }
            check_sums(covered, &content, &sum, &out.hash, &h.checksum)?;
            dec(&payload).map_err(|e| corrupt(e.to_string()))?
        };
        if value.type_name() != out.ty {
            return Err(corrupt(format!("decodes to {}, not {}", value.type_name(), out.ty)));
        }
        if !covered && content_hash(value.as_ref()).map_err(|e| corrupt(e.to_string()))? != out.hash {
            return Err(corrupt("content does not match its name".into()));
        }
        Ok(value)
    }

    /// Stores a value as `objects/<content hash>` in one streaming pass
    /// (encode, hash and write together into a temporary file, then rename),
    /// and returns its content hash and payload length. An existing object
    /// of that hash is kept (equal values share one file).
    pub fn store_value(&self, v: &dyn Data) -> Result<(Hash, u64), CacheError> {
        let ty = v.type_name();
        let dir = self.dir.join("objects");
        let tmp = dir.join(format!(".obj.{}.{}.tmp", std::process::id(), crate::fsutil::unique()));
        let result = (|| -> io::Result<(Hash, u64)> {
            let mut file = File::create(&tmp)?;
            let mut head = Vec::new();
            head.extend_from_slice(OBJECT_MAGIC);
            head.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
            Writer::new(&mut head).str(ty);
            let fixed = head.len() as u64;
            head.extend_from_slice(&[0u8; 72]);
            file.write_all(&head)?;
            let mut probe = Vec::new();
            let identity = v.identity_to(&mut probe).transpose()?.is_some();
            let mut w = HashingWriter {
                inner: io::BufWriter::with_capacity(1 << 20, &mut file),
                content: hash_prefix(ty),
                checksum: identity.then(blake3::Hasher::new),
                len: 0,
            };
            v.encode_to(&mut w)?;
            w.flush()?;
            let len = w.len;
            let (hash, checksum) = if identity {
                let mut h = hash_prefix(ty);
                h.update(&probe);
                (h.finalize(), *w.checksum.as_ref().unwrap().finalize().as_bytes())
            } else {
                (w.content.finalize(), [0u8; 32])
            };
            drop(w);
            let mut tail = Vec::with_capacity(72);
            tail.extend_from_slice(hash.as_bytes());
            tail.extend_from_slice(&len.to_le_bytes());
            tail.extend_from_slice(&checksum);
            file.seek(io::SeekFrom::Start(fixed))?;
            file.write_all(&tail)?;
            let opath = self.object_path(&hash);
            if self.object_header(&hash, ty).is_ok_and(|h| h.len == len) {
                touch(&opath);
                let _ = fs::remove_file(&tmp);
            } else {
                file.sync_all()?;
                fs::rename(&tmp, &opath)?;
            }
            Ok((hash, len))
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result.map_err(|e| self.io_err(e))
    }

    /// Writes the node entry of `key`: its outputs (port, type, object hash,
    /// payload length) and written files. Outputs must be stored already.
    pub fn store_node(
        &self,
        key: &Hash,
        outputs: &[(&str, &str, Hash, u64)],
        files: &[(PathBuf, Hash)],
    ) -> Result<(), CacheError> {
        let mut body = Vec::new();
        let mut w = Writer::new(&mut body);
        w.bytes(key.as_bytes());
        w.u64(outputs.len() as u64);
        for (port, ty, h, len) in outputs {
            w.str(port);
            w.str(ty);
            w.bytes(h.as_bytes());
            w.u64(*len);
        }
        w.u64(files.len() as u64);
        for (path, h) in files {
            w.str(&path.to_string_lossy());
            w.bytes(h.as_bytes());
        }
        let mut out = Vec::with_capacity(body.len() + 48);
        out.extend_from_slice(NODE_MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(blake3::hash(&body).as_bytes());
        out.extend_from_slice(&body);
        write_atomic(&self.node_path(key), &out).map_err(|e| self.io_err(e))
    }

    fn memo_path(&self, path: &Path) -> PathBuf {
        let h = blake3::hash(path.as_os_str().as_encoded_bytes());
        self.dir.join("files").join(h.to_hex().as_str())
    }

    /// The hash of input file `path` recorded by an earlier run, if its
    /// stamp (size, mtime, inode) is unchanged.
    pub fn file_memo(&self, path: &Path, stamp: &FileStamp) -> Option<Hash> {
        let b = read_bounded(&self.memo_path(path), 4096).ok()?;
        let mut r = Reader::new(b.get(8..)?, "file memo");
        if b.get(..8)? != MEMO_MAGIC || r.bytes().ok()? != path.as_os_str().as_encoded_bytes() {
            return None;
        }
        let got = FileStamp {
            len: r.u64().ok()?,
            mtime_ns: (r.u64().ok()? as i128) << 64 | r.u64().ok()? as i128,
            inode: r.u64().ok()?,
            dev: r.u64().ok()?,
        };
        let h = <[u8; 32]>::try_from(r.bytes().ok()?).ok()?;
        r.finish().ok()?;
        (got == *stamp).then(|| Hash::from(h))
    }

    /// Records the hash of input file `path` (not for files modified in
    /// the last two seconds: a later write in the same tick would hide).
    pub fn put_file_memo(&self, path: &Path, stamp: &FileStamp, hash: &Hash) {
        if stamp.is_racy() {
            return;
        }
        let mut b = MEMO_MAGIC.to_vec();
        let mut w = Writer::new(&mut b);
        w.bytes(path.as_os_str().as_encoded_bytes());
        w.u64(stamp.len);
        w.u64((stamp.mtime_ns >> 64) as u64);
        w.u64(stamp.mtime_ns as u64);
        w.u64(stamp.inode);
        w.u64(stamp.dev);
        w.bytes(hash.as_bytes());
        let _ = write_atomic(&self.memo_path(path), &b);
    }

    /// Evicts least recently used entries until the cache is within its
    /// limit, and removes temporary files of killed runs. Skips (returns
    /// `Busy`) if another process is using the cache.
    pub fn gc(&self) -> Result<GcReport, CacheError> {
        let _lock = self.lock_exclusive()?;
        let mut entries = Vec::new();
        for sub in SUBDIRS {
            let rd = match fs::read_dir(self.dir.join(sub)) {
                Ok(rd) => rd,
                Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
                Err(e) => return Err(self.io_err(e)),
            };
            for e in rd.flatten() {
                let Ok(md) = e.metadata() else { continue };
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with('.') && name.ends_with(".tmp") {
                    // Only this process holds the lock: a temporary file is a killed run's leftover.
                    let _ = fs::remove_file(e.path());
                    continue;
                }
                entries.push((md.modified().unwrap_or(SystemTime::UNIX_EPOCH), md.len(), e.path()));
            }
        }
        entries.sort();
        let mut total: u64 = entries.iter().map(|e| e.1).sum();
        let mut report = GcReport::default();
        for (_, len, path) in &entries {
            if total <= self.limit {
                report.kept_entries += 1;
                report.kept_bytes += len;
                continue;
            }
            if fs::remove_file(path).is_ok() {
                total -= len;
                report.removed_entries += 1;
                report.removed_bytes += len;
            }
        }
        Ok(report)
    }

    /// Removes every entry. Fails with `Busy` if another process uses the cache.
    pub fn clear(&self) -> Result<GcReport, CacheError> {
        let _lock = self.lock_exclusive()?;
        let mut report = GcReport::default();
        for sub in SUBDIRS {
            let Ok(rd) = fs::read_dir(self.dir.join(sub)) else { continue };
            for e in rd.flatten() {
                let len = e.metadata().map(|m| m.len()).unwrap_or(0);
                if fs::remove_file(e.path()).is_ok() {
                    report.removed_entries += 1;
                    report.removed_bytes += len;
                }
            }
        }
        Ok(report)
    }

    /// Total bytes of entries.
    pub fn size(&self) -> u64 {
        SUBDIRS
            .iter()
            .filter_map(|s| fs::read_dir(self.dir.join(s)).ok())
            .flat_map(|rd| rd.flatten())
            .filter_map(|e| e.metadata().ok())
            .map(|m| m.len())
            .sum()
    }
}

/// Marks an entry as recently used (for eviction order).
fn touch(p: &Path) {
    if let Ok(f) = File::options().write(true).open(p) {
        let _ = f.set_modified(SystemTime::now());
    }
}

/// Why a stored value could not be loaded.
#[derive(Debug)]
pub enum LoadError {
    /// The object is damaged or not what its name says: it has been
    /// removed, and its node must run again.
    Corrupt(String),
    /// The object is fine but cannot be loaded here (over the budget).
    Refused(String),
}

impl LoadError {
    pub fn message(&self) -> &str {
        match self {
            LoadError::Corrupt(m) | LoadError::Refused(m) => m,
        }
    }
}

fn check_sums(
    covered: bool,
    content: &blake3::Hasher,
    sum: &blake3::Hasher,
    name: &Hash,
    checksum: &[u8; 32],
) -> Result<(), LoadError> {
    let ok = if covered { content.finalize() == *name } else { sum.finalize().as_bytes() == checksum };
    if ok {
        Ok(())
    } else {
        Err(LoadError::Corrupt("checksum mismatch".into()))
    }
}

/// Reads a regular file of at most `max` bytes (no symlink, no FIFO).
fn read_bounded(path: &Path, max: u64) -> io::Result<Vec<u8>> {
    let f = open_regular(path)?;
    let len = f.metadata()?.len();
    if len > max {
        return Err(io::Error::new(io::ErrorKind::InvalidData, format!("{len} bytes, more than an entry can be")));
    }
    let mut b = Vec::with_capacity(len as usize);
    f.take(max).read_to_end(&mut b)?;
    Ok(b)
}

struct EntryOutput {
    port: String,
    ty: String,
    hash: Hash,
    len: u64,
}

struct NodeEntry {
    outputs: Vec<EntryOutput>,
    files: Vec<(PathBuf, Hash)>,
}

fn read_node(bytes: &[u8], key: &Hash) -> Result<NodeEntry, String> {
    let entry = parse_node(bytes)?;
    if entry.0 != *key {
        return Err("belongs to another node key (swapped entry)".into());
    }
    Ok(entry.1)
}

fn parse_node(bytes: &[u8]) -> Result<(Hash, NodeEntry), String> {
    if bytes.len() < 44 || &bytes[..8] != NODE_MAGIC {
        return Err("not a meso node entry".into());
    }
    if bytes[8..12] != FORMAT_VERSION.to_le_bytes() {
        return Err("written by another cache format version".into());
    }
    let body = &bytes[44..];
    if blake3::hash(body).as_bytes() != &bytes[12..44] {
        return Err("checksum mismatch".into());
    }
    let mut r = Reader::new(body, "node entry");
    let hash = |r: &mut Reader| -> Result<Hash, String> {
        let b = r.bytes().map_err(|e| e.to_string())?;
        <[u8; 32]>::try_from(b).map(Hash::from).map_err(|_| "bad hash length".to_string())
    };
    let key = hash(&mut r)?;
    let n = r.len(8).map_err(|e| e.to_string())?;
    let mut outputs = Vec::new();
    for _ in 0..n {
        let port = r.string().map_err(|e| e.to_string())?;
        let ty = r.string().map_err(|e| e.to_string())?;
        let h = hash(&mut r)?;
        let len = r.u64().map_err(|e| e.to_string())?;
        outputs.push(EntryOutput { port, ty, hash: h, len });
    }
    let n = r.len(8).map_err(|e| e.to_string())?;
    let mut files = Vec::new();
    for _ in 0..n {
        let p = PathBuf::from(r.string().map_err(|e| e.to_string())?);
        files.push((p, hash(&mut r)?));
    }
    r.finish().map_err(|e| e.to_string())?;
    Ok((key, NodeEntry { outputs, files }))
}

/// Describes a cache entry file for `meso inspect`, or `None` if `bytes` is
/// not one.
pub fn describe_entry(bytes: &[u8]) -> Option<String> {
    if bytes.len() >= 12 && &bytes[..8] == OBJECT_MAGIC {
        let version = u32::from_le_bytes(bytes[8..12].try_into().ok()?);
        let mut r = Reader::new(&bytes[12..], "cache object");
        let t = r.string().ok()?;
        let name = <[u8; 32]>::try_from(r.bytes_fixed(32).ok()?).ok()?;
        let len = r.u64().ok()?;
        let sum = <[u8; 32]>::try_from(r.bytes_fixed(32).ok()?).ok()?;
        let payload = &bytes[12 + r.position()..];
        let ok = payload.len() as u64 == len
            && if sum == [0u8; 32] {
                value_hash(&t, payload).as_bytes() == &name
            } else {
                blake3::hash(payload).as_bytes() == &sum
            };
        return Some(format!(
            "meso cache object (format {version}): {t}, {len} payload bytes, checksum {}",
            if ok { "ok" } else { "BAD" }
        ));
    }
    if bytes.len() >= 12 && &bytes[..8] == NODE_MAGIC {
        return Some(match parse_node(bytes) {
            Ok((_, e)) => {
                let outs: Vec<String> =
                    e.outputs.iter().map(|o| format!("{}: {} {}", o.port, o.ty, &o.hash.to_hex()[..16])).collect();
                let files: Vec<String> = e.files.iter().map(|(p, _)| p.display().to_string()).collect();
                format!("meso cache node entry: outputs [{}], files written [{}]", outs.join(", "), files.join(", "))
            }
            Err(e) => format!("meso cache node entry, unreadable: {e}"),
        });
    }
    None
}
