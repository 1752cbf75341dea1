//! Shared by the end-to-end tests: the workspace's binaries, built on demand.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

/// A binary as `cargo test --workspace` builds it (for its own package's integration tests).
/// Cargo builds another package's binaries only for that package's tests, so a
/// `cargo test -p ssv-e2e` alone could find a stale one or none: the same build is asked for
/// again, a no-op when fresh. (A plain `cargo build -p ssv-infer` would resolve features
/// without dev-dependencies and compile the crates a second time.)
pub fn binary(name: &str) -> &'static Path {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    static PATHS: OnceLock<Mutex<HashMap<String, &'static Path>>> = OnceLock::new();
    let profile_dir = BUILT.get_or_init(|| {
        // target/<profile>/deps/<test>-<hash>
        let exe = std::env::current_exe().expect("the test's own path");
        let profile_dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("target/<profile>");
        let target_dir = profile_dir.parent().expect("target");
        let profile = match profile_dir.file_name().unwrap().to_string_lossy().as_ref() {
            "debug" => "dev".to_string(),
            other => other.to_string(),
        };
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(cargo)
            .args([
                "test",
                "--quiet",
                "--workspace",
                "--no-run",
                "--profile",
                &profile,
            ])
            .arg("--target-dir")
            .arg(target_dir)
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building the workspace's binaries failed");
        profile_dir.to_path_buf()
    });
    let mut paths = PATHS.get_or_init(Default::default).lock().unwrap();
    paths.entry(name.to_string()).or_insert_with(|| {
        let path = profile_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
        Box::leak(path.into_boxed_path())
    })
}
