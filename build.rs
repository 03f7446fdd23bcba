//! Build script: records the git commit the binary is built from as `SATD_GIT_COMMIT`, which
//! `satd --version` and every manifest's provenance name. A tree with uncommitted changes to
//! tracked files gets a `-dirty` suffix; outside a git checkout (a source tarball) it is
//! "unknown".

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = match git(&["rev-parse", "--short=12", "HEAD"]).filter(|c| !c.is_empty()) {
        Some(c) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{c}-dirty")
            } else {
                c
            }
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=SATD_GIT_COMMIT={commit}");
    // A new commit moves HEAD or the branch it points at; staging or editing changes the index.
    for path in [".git/HEAD", ".git/index", ".git/refs/heads"] {
        println!("cargo:rerun-if-changed={path}");
    }
}
