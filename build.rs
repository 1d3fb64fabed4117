//! Build script: rebuilds on a changed migration, and names the git commit of the build.
//!
//! `sqlx::migrate!` embeds the migrations at compile time, and cargo does not otherwise
//! watch that directory. `CLICKER_COMMIT` is HEAD's commit ("unknown" outside a checkout,
//! unless the environment's `CLICKER_COMMIT` names it; `-dirty` after it when tracked files
//! differ from it), so a study's records say which build ran it.
fn main() {
    println!("cargo:rerun-if-changed=migrations");
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|out| out.status.success())
            .and_then(|out| String::from_utf8(out.stdout).ok())
            .map(|text| text.trim().to_string())
    };
    // A build without the repository (a Docker image's: `.git` is not sent) may be told it.
    println!("cargo:rerun-if-env-changed=CLICKER_COMMIT");
    let commit = std::env::var("CLICKER_COMMIT")
        .ok()
        .filter(|given| !given.trim().is_empty())
        .or_else(|| {
            let head = git(&["rev-parse", "--short=12", "HEAD"])?;
            // Tracked files that differ from HEAD: the build is not that commit.
            let clean = std::process::Command::new("git")
                .args(["diff", "--quiet", "HEAD", "--"])
                .status()
                .is_ok_and(|status| status.success());
            Some(if clean { head } else { format!("{head}-dirty") })
        })
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=CLICKER_COMMIT={commit}");
    // A new commit moves HEAD, or the branch it names: a loose ref in `refs/heads` (a
    // watched directory is scanned, so a new file there counts) or a line of `packed-refs`.
    // `--git-path` finds them in a worktree too. A missing path would rerun this script at
    // every build, so only existing ones are watched.
    // An edit makes the build dirty and undoing it clean again: the sources are watched too.
    for dir in [
        "src",
        "migrations",
        "templates",
        "static",
        "Cargo.toml",
        "Cargo.lock",
    ] {
        println!("cargo:rerun-if-changed={dir}");
    }
    for path in ["HEAD", "refs/heads", "packed-refs", "index"] {
        if let Some(file) = git(&["rev-parse", "--git-path", path]) {
            if std::path::Path::new(&file).exists() {
                println!("cargo:rerun-if-changed={file}");
            }
        }
    }
}
