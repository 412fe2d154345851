//! Files and folders only their owner can read: run folders (0700) and what they hold
//! (checkpoints, records, tokens, keys: 0600), each file with its mode from its first byte
//! and written atomically (a temporary name, then a rename), so a reader never sees a
//! half-written file and a crash never leaves one.

use std::io::Write;
use std::path::Path;

/// Creates `dir` (and its parents) and makes `dir` itself 0700.
pub fn create_dir(dir: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)?;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
}

/// Opens `path` for appending, created 0600 if it is new.
pub fn append(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .mode(0o600)
        .open(path)
}

/// Writes `bytes` to `path` atomically, mode 0600 from the first byte: into a fresh temporary
/// file beside it, synced, then renamed over `path`.
pub fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let result = (|| {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn files_are_0600_and_folders_0700_even_over_existing_ones() {
        let d = std::env::temp_dir().join(format!("boxpush-private-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        super::create_dir(&d.join("run")).unwrap();
        let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&d.join("run")), 0o700);
        let f = d.join("run/key.pem");
        std::fs::write(&f, "old").unwrap();
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o644)).unwrap();
        super::write(&f, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&f).unwrap(), "new");
        assert_eq!(
            mode(&f),
            0o600,
            "a rewritten file gets 0600, not the old mode"
        );
        super::append(&d.join("run/rows.jsonl")).unwrap();
        assert_eq!(mode(&d.join("run/rows.jsonl")), 0o600);
        let _ = std::fs::remove_dir_all(&d);
    }
}
