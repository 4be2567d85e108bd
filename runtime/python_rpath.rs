// Shared by the build scripts of the crates whose binaries embed Python (actor, learner):
// `include!`d from their build.rs. It gives the binary an rpath to the venv interpreter's
// LIBDIR, so that no user sets LD_LIBRARY_PATH: without it the dynamic loader finds Debian's
// system libpython first, whose `sys.prefix` is the system's, and the venv's packages are
// missing. Where `.venv` and `python/` are at run time is `runtime::venv`'s business.
fn main() {
    let python = std::env::var("PYO3_PYTHON").unwrap_or_else(|_| "python3".into());
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    let out = std::process::Command::new(&python)
        .args(["-c", "import sysconfig; print(sysconfig.get_config_var('LIBDIR'))"])
        .output()
        .unwrap_or_else(|e| panic!("cannot run {python} to find libpython: {e}; run `make setup` first"));
    let libdir = String::from_utf8_lossy(&out.stdout).trim().to_string();
    println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
}
