//! Records the versions of the crates that shape results (from Cargo.lock) for run READMEs.

fn main() {
    println!("cargo:rerun-if-changed=../Cargo.lock");
    let lock = std::fs::read_to_string("../Cargo.lock").unwrap_or_default();
    let wanted = ["rand", "rand_xoshiro", "rand_distr", "rayon", "plotters"];
    let mut found = Vec::new();
    let mut name = None;
    for line in lock.lines() {
        if let Some(n) = line.strip_prefix("name = ") {
            name = Some(n.trim_matches('"').to_string());
        } else if let Some(v) = line.strip_prefix("version = ")
            && let Some(n) = name.take()
            && wanted.contains(&n.as_str())
        {
            found.push(format!("{n} {}", v.trim_matches('"')));
        }
    }
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let rustc_version = std::process::Command::new(rustc)
        .arg("--version")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default();
    let versions = format!(
        "stepstone {}, {}, {}",
        std::env::var("CARGO_PKG_VERSION").unwrap_or_default(),
        rustc_version,
        found.join(", ")
    );
    println!("cargo:rustc-env=STEPSTONE_VERSIONS={versions}");
}
