//! The on-disk cache. Two kinds of entry, each one file written to a
//! temporary file and renamed into place, so a killed run leaves either the
//! whole entry or none:
//!
//! - `objects/<hash>`: one node output, named by the blake3 hash of its
//!   encoded bytes (so equal outputs share one file). Header: magic, format
//!   version, type name, payload length, blake3 checksum of the payload.
//! - `nodes/<key>`: what a node with that key produced: for each output port
//!   its type and object hash, and every file it wrote with its content hash.
//!
//! A corrupt entry (bad magic, checksum, or a payload its decoder refuses)
//! is deleted and reported as a miss, so the node re-runs. Every process
//! using the cache holds a shared lock on `lock` for the whole run; eviction
//! and clearing take the exclusive lock without waiting and skip (or fail)
//! when another process holds it, so they never remove an entry in use.

use crate::codec::{Reader, Writer};
use crate::data::Value;
use crate::fsutil::write_atomic;
use crate::registry::Registry;
use std::fs::{self, File};
use std::io;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

const OBJECT_MAGIC: &[u8; 8] = b"MESOOBJ\0";
const NODE_MAGIC: &[u8; 8] = b"MESONOD\0";
/// Bump when the entry layout changes; older entries then read as misses.
pub const FORMAT_VERSION: u32 = 1;
/// Default size limit of the disk cache.
pub const DEFAULT_LIMIT: u64 = 10 << 30;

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

/// What a node with some key produced.
#[derive(Clone, Debug)]
pub struct Produced {
    /// Per output port, in the kind's order: name, value, content hash.
    pub outputs: Vec<(String, Value, Hash)>,
    /// Files written, relative to the output directory when under it, with
    /// the blake3 hash of their content.
    pub files: Vec<(PathBuf, Hash)>,
}

/// What a lookup found.
pub enum Lookup {
    Hit(Produced),
    Miss,
    /// The entry was unreadable and has been removed.
    Corrupt(String),
}

/// Content hash of an encoded value (its object name).
pub fn value_hash(type_name: &str, payload: &[u8]) -> Hash {
    let mut h = blake3::Hasher::new();
    h.update(&(type_name.len() as u64).to_le_bytes());
    h.update(type_name.as_bytes());
    h.update(payload);
    h.finalize()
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

impl DiskCache {
    /// Opens (creating) the cache in `dir` with a size limit in bytes.
    pub fn open(dir: &Path, limit: u64) -> Result<Self, CacheError> {
        let io = |source| CacheError::Io { dir: dir.to_path_buf(), source };
        fs::create_dir_all(dir.join("objects")).map_err(io)?;
        fs::create_dir_all(dir.join("nodes")).map_err(io)?;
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
    /// reading them (for `meso graph`). Returns the output hashes.
    pub fn peek(&self, key: &Hash) -> Option<Vec<(String, Hash)>> {
        let (outputs, _) = read_node(&fs::read(self.node_path(key)).ok()?).ok()?;
        outputs
            .iter()
            .all(|(_, _, h)| self.object_path(h).is_file())
            .then(|| outputs.into_iter().map(|(p, _, h)| (p, h)).collect())
    }

    /// Reads, verifies and decodes the entry of node key `key`.
    pub fn lookup(&self, key: &Hash, registry: &Registry) -> Lookup {
        let npath = self.node_path(key);
        let bytes = match fs::read(&npath) {
            Ok(b) => b,
            Err(_) => return Lookup::Miss,
        };
        let (outputs, files) = match read_node(&bytes) {
            Ok(x) => x,
            Err(reason) => {
                let _ = fs::remove_file(&npath);
                return Lookup::Corrupt(format!("node entry {}: {reason}", npath.display()));
            }
        };
        let mut values = Vec::new();
        for (port, ty, h) in outputs {
            let opath = self.object_path(&h);
            let Ok(obytes) = fs::read(&opath) else { return Lookup::Miss };
            let decoded = read_object(&obytes, &ty, &h).and_then(|payload| {
                let dec = registry.decoder(&ty).ok_or_else(|| format!("no decoder for type {ty}"))?;
                dec(payload).map_err(|e| e.to_string())
            });
            match decoded {
                Ok(v) if v.type_name() == ty => {
                    touch(&opath);
                    values.push((port, v, h));
                }
                Ok(v) => {
                    let _ = fs::remove_file(&opath);
                    return Lookup::Corrupt(format!(
                        "object {} decodes to {}, not {ty}",
                        opath.display(),
                        v.type_name()
                    ));
                }
                Err(reason) => {
                    let _ = fs::remove_file(&opath);
                    return Lookup::Corrupt(format!("object {}: {reason}", opath.display()));
                }
            }
        }
        touch(&npath);
        Lookup::Hit(Produced { outputs: values, files })
    }

    /// Stores what a node produced. Outputs whose type has no decoder are
    /// not stored, and then neither is the node entry.
    pub fn store(&self, key: &Hash, p: &Produced, registry: &Registry) -> Result<(), CacheError> {
        for (_, v, _) in &p.outputs {
            if registry.decoder(v.type_name()).is_none() {
                return Ok(());
            }
        }
        for (_, v, h) in &p.outputs {
            let opath = self.object_path(h);
            if opath.is_file() {
                touch(&opath);
                continue;
            }
            let mut payload = Vec::new();
            v.encode(&mut payload);
            write_atomic(&opath, &object_bytes(v.type_name(), &payload)).map_err(|e| self.io_err(e))?;
        }
        let mut body = Vec::new();
        let mut w = Writer::new(&mut body);
        w.u64(p.outputs.len() as u64);
        for (port, v, h) in &p.outputs {
            w.str(port);
            w.str(v.type_name());
            w.bytes(h.as_bytes());
        }
        w.u64(p.files.len() as u64);
        for (path, h) in &p.files {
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

    /// Evicts least recently used entries until the cache is within its
    /// limit, and removes temporary files of killed runs. Skips (returns
    /// `Busy`) if another process is using the cache.
    pub fn gc(&self) -> Result<GcReport, CacheError> {
        let _lock = self.lock_exclusive()?;
        let mut entries = Vec::new();
        for sub in ["objects", "nodes"] {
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
        for sub in ["objects", "nodes"] {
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
        ["objects", "nodes"]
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

fn object_bytes(type_name: &str, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(payload.len() + 64 + type_name.len());
    out.extend_from_slice(OBJECT_MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    let mut w = Writer::new(&mut out);
    w.str(type_name);
    w.u64(payload.len() as u64);
    out.extend_from_slice(blake3::hash(payload).as_bytes());
    out.extend_from_slice(payload);
    out
}

/// Checks an object's header and checksum; returns the payload.
fn read_object<'a>(bytes: &'a [u8], ty: &str, name: &Hash) -> Result<&'a [u8], String> {
    if bytes.len() < 12 || &bytes[..8] != OBJECT_MAGIC {
        return Err("not a meso cache object".into());
    }
    if bytes[8..12] != FORMAT_VERSION.to_le_bytes() {
        return Err("written by another cache format version".into());
    }
    let mut r = Reader::new(&bytes[12..], "cache object");
    let t = r.string().map_err(|e| e.to_string())?;
    let len = r.u64().map_err(|e| e.to_string())?;
    let header = 12 + 8 + t.len() + 8;
    if t != ty {
        return Err(format!("holds a {t}, expected {ty}"));
    }
    let rest = &bytes[header..];
    if rest.len() < 32 || (rest.len() - 32) as u64 != len {
        return Err("truncated".into());
    }
    let payload = &rest[32..];
    if blake3::hash(payload).as_bytes() != &rest[..32] {
        return Err("checksum mismatch".into());
    }
    if value_hash(ty, payload) != *name {
        return Err("content does not match its name".into());
    }
    Ok(payload)
}

type NodeEntry = (Vec<(String, String, Hash)>, Vec<(PathBuf, Hash)>);

fn read_node(bytes: &[u8]) -> Result<NodeEntry, String> {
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
    let n = r.len(8).map_err(|e| e.to_string())?;
    let mut outputs = Vec::new();
    for _ in 0..n {
        let port = r.string().map_err(|e| e.to_string())?;
        let ty = r.string().map_err(|e| e.to_string())?;
        outputs.push((port, ty, hash(&mut r)?));
    }
    let n = r.len(8).map_err(|e| e.to_string())?;
    let mut files = Vec::new();
    for _ in 0..n {
        let p = PathBuf::from(r.string().map_err(|e| e.to_string())?);
        files.push((p, hash(&mut r)?));
    }
    r.finish().map_err(|e| e.to_string())?;
    Ok((outputs, files))
}

/// Describes a cache entry file for `meso inspect`, or `None` if `bytes` is
/// not one.
pub fn describe_entry(bytes: &[u8]) -> Option<String> {
    if bytes.len() >= 12 && &bytes[..8] == OBJECT_MAGIC {
        let mut r = Reader::new(&bytes[12..], "cache object");
        let t = r.string().ok()?;
        let len = r.u64().ok()?;
        let header = 12 + 8 + t.len() + 8;
        let ok = bytes.len() >= header + 32
            && (bytes.len() - header - 32) as u64 == len
            && blake3::hash(&bytes[header + 32..]).as_bytes() == &bytes[header..header + 32];
        return Some(format!(
            "meso cache object (format {}): {t}, {len} payload bytes, checksum {}",
            u32::from_le_bytes(bytes[8..12].try_into().ok()?),
            if ok { "ok" } else { "BAD" }
        ));
    }
    if bytes.len() >= 12 && &bytes[..8] == NODE_MAGIC {
        return Some(match read_node(bytes) {
            Ok((outs, files)) => {
                let outs: Vec<String> =
                    outs.iter().map(|(p, t, h)| format!("{p}: {t} {}", &h.to_hex()[..16])).collect();
                let files: Vec<String> = files.iter().map(|(p, _)| p.display().to_string()).collect();
                format!("meso cache node entry: outputs [{}], files written [{}]", outs.join(", "), files.join(", "))
            }
            Err(e) => format!("meso cache node entry, unreadable: {e}"),
        });
    }
    None
}
