//! Rebuilds the crate when a migration is added or changed (`sqlx::migrate!` embeds the
//! migrations at compile time, and cargo does not otherwise watch that directory), and
//! names the git commit the binary is built from (`CLICKER_COMMIT`, "unknown" outside a
//! checkout), so a study's records say which build ran it.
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
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=CLICKER_COMMIT={commit}");
    // A new commit moves HEAD or the branch it names.
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        println!("cargo:rerun-if-changed={dir}/HEAD");
        // A missing file would rerun this script at every build: a packed branch is in
        // `packed-refs`.
        let branch = git(&["symbolic-ref", "-q", "HEAD"]).map(|b| format!("{dir}/{b}"));
        let packed = format!("{dir}/packed-refs");
        for file in branch.iter().chain([&packed]) {
            if std::path::Path::new(file).exists() {
                println!("cargo:rerun-if-changed={file}");
            }
        }
    }
}
