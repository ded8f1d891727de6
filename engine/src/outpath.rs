//! Output paths stay inside the output directory. A recipe names output
//! files relative to `--out`; a path that is absolute, climbs out with `..`,
//! or goes through a symbolic link would let a recipe overwrite anything the
//! user can write (the recipe itself, its inputs, files elsewhere). The
//! lexical rules are checked at load time ([`relative`]); the symbolic-link
//! rule again when writing ([`write_under`]), component by component.

use std::io;
use std::path::{Component, Path, PathBuf};

/// `p` as a normal relative path (`.` components dropped), or why it is not one.
pub fn relative(p: &Path) -> Result<PathBuf, String> {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::Normal(n) => out.push(n),
            Component::CurDir => {}
            Component::ParentDir => return Err(format!("`{}` climbs out of the output directory with `..`", shown(p))),
            Component::RootDir | Component::Prefix(_) => {
                return Err(format!("`{}` is absolute; output paths are relative to the output directory", shown(p)))
            }
        }
    }
    if out.as_os_str().is_empty() {
        return Err(format!("`{}` names no file", shown(p)));
    }
    Ok(out)
}

/// A path for messages, cut to a readable length.
pub fn shown(p: &Path) -> String {
    crate::recipe::truncate(&p.to_string_lossy(), 200)
}

/// Writes `bytes` to `out_dir/rel` atomically, creating the directories on
/// the way one at a time and refusing any that is a symbolic link or not a
/// directory, so the file lands inside `out_dir` whatever the tree holds.
/// (`out_dir` itself is the user's choice and may be a link.)
pub fn write_under(out_dir: &Path, rel: &Path, bytes: &[u8]) -> io::Result<()> {
    let rel = relative(rel).map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
    let mut dir = out_dir.to_path_buf();
    std::fs::create_dir_all(&dir)?;
    let parts: Vec<_> = rel.components().collect();
    let (file, dirs) = parts.split_last().expect("relative() returns a non-empty path");
    for c in dirs {
        dir.push(c);
        match std::fs::symlink_metadata(&dir) {
            Ok(m) if m.file_type().is_symlink() => return Err(refused(&dir, "is a symbolic link")),
            Ok(m) if !m.is_dir() => return Err(refused(&dir, "is not a directory")),
            Ok(_) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => match std::fs::create_dir(&dir) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists && is_real_dir(&dir) => {}
                Err(e) => return Err(e),
            },
            Err(e) => return Err(e),
        }
    }
    let path = dir.join(file);
    // Renaming over a link replaces the link, not its target; still refuse
    // it: a link in the output was not put there by meso.
    if let Ok(m) = std::fs::symlink_metadata(&path) {
        if m.file_type().is_symlink() {
            return Err(refused(&path, "is a symbolic link"));
        }
        if m.is_dir() {
            return Err(refused(&path, "is a directory"));
        }
    }
    crate::fsutil::write_atomic(&path, bytes)
}

fn is_real_dir(p: &Path) -> bool {
    std::fs::symlink_metadata(p).is_ok_and(|m| m.is_dir())
}

fn refused(p: &Path, why: &str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, format!("{} {why}; refusing to write through it", p.display()))
}

/// Where `out_dir/rel` is, with symbolic links in the existing part resolved,
/// to compare with the files a recipe reads. The file need not exist.
pub fn resolved(out_dir: &Path, rel: &Path) -> PathBuf {
    let full = std::path::absolute(out_dir.join(rel)).unwrap_or_else(|_| out_dir.join(rel));
    let mut existing = full.as_path();
    let mut rest = Vec::new();
    loop {
        if let Ok(c) = existing.canonicalize() {
            let mut p = c;
            p.extend(rest.iter().rev());
            return p;
        }
        match (existing.parent(), existing.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                existing = parent;
            }
            _ => return full,
        }
    }
}

/// The first component of `out_dir/rel` below `out_dir` that is a symbolic
/// link, if any (checked at load time too, so the error names the node).
pub fn symlink_on_the_way(out_dir: &Path, rel: &Path) -> Option<PathBuf> {
    let mut p = out_dir.to_path_buf();
    for c in rel.components() {
        p.push(c);
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => return Some(p),
            Ok(_) => {}
            Err(_) => return None,
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lexical_rules() {
        assert_eq!(relative(Path::new("./a/./b.png")).unwrap(), PathBuf::from("a/b.png"));
        for bad in ["../x.png", "a/../../x.png", "a/../b.png", "/etc/x.png", "", ".", "./"] {
            assert!(relative(Path::new(bad)).is_err(), "{bad}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn a_symlinked_directory_inside_the_output_is_not_followed() {
        let root = std::env::temp_dir().join(format!("meso-outpath-{}", std::process::id()));
        let out = root.join("out");
        let outside = root.join("outside");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::create_dir_all(&outside).unwrap();
        std::os::unix::fs::symlink(&outside, out.join("link")).unwrap();
        let err = write_under(&out, Path::new("link/x.png"), b"x").unwrap_err();
        assert!(err.to_string().contains("symbolic link"), "{err}");
        assert!(!outside.join("x.png").exists());
        assert_eq!(symlink_on_the_way(&out, Path::new("link/x.png")), Some(out.join("link")));
        std::os::unix::fs::symlink(outside.join("f"), out.join("f")).unwrap();
        assert!(write_under(&out, Path::new("f"), b"x").is_err());
        assert!(!outside.join("f").exists());
        write_under(&out, Path::new("sub/dir/y.png"), b"y").unwrap();
        assert_eq!(std::fs::read(out.join("sub/dir/y.png")).unwrap(), b"y");
        assert_eq!(resolved(&out, Path::new("sub/new/z")), out.canonicalize().unwrap().join("sub/new/z"));
        std::fs::remove_dir_all(&root).unwrap();
    }
}
