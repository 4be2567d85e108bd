//! Where a process finds crl's Python: the checkout (`python/`), the venv to use, and a
//! `python -m MODULE` command in it. Every process that runs or embeds Python resolves them
//! here, so that a venv named in a config or a flag means the same to all of them.

use std::path::{Path, PathBuf};

/// The checkout whose `python/` and `.venv` this process uses: `$CRL_PROJECT_ROOT`, else the
/// nearest directory above this executable that holds `python/crl` (a binary in
/// `target/debug/` of a checkout, wherever that checkout sits), else the checkout it was
/// built from.
pub fn project_root() -> PathBuf {
    if let Some(p) = std::env::var_os("CRL_PROJECT_ROOT") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().ok();
    if let Some(root) =
        exe.as_deref().and_then(|e| e.ancestors().skip(1).find(|d| d.join("python").join("crl").is_dir()))
    {
        return root.to_path_buf();
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().map(Path::to_path_buf).unwrap_or_default()
}

/// Which venv to use: `explicit` (a flag or config key) if given, else `$CRL_VENV`, else the
/// project's `.venv`. A relative venv (".venv-libero" in a config) is the project's when it
/// does not exist relative to the working directory.
pub fn resolve(explicit: Option<&str>) -> PathBuf {
    match explicit.filter(|s| !s.is_empty()) {
        Some(p) if Path::new(p).is_relative() && !Path::new(p).exists() => project_root().join(p),
        Some(p) => PathBuf::from(p),
        None => std::env::var_os("CRL_VENV").map(PathBuf::from).unwrap_or_else(|| project_root().join(".venv")),
    }
}

/// crl's Python package directory: `$CRL_PYTHON_PATH`, else the project's `python/`.
pub fn python_path() -> PathBuf {
    std::env::var_os("CRL_PYTHON_PATH").map(PathBuf::from).unwrap_or_else(|| project_root().join("python"))
}

/// `VENV/bin/python -m MODULE` with crl's package importable.
pub fn python_module(venv: &Path, module: &str) -> std::process::Command {
    let mut cmd = std::process::Command::new(venv.join("bin").join("python"));
    cmd.args(["-m", module]).env("PYTHONPATH", python_path());
    cmd
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_explicit_absolute_venv_is_taken_as_is_and_a_missing_relative_one_is_the_projects() {
        assert_eq!(resolve(Some("/opt/venv")), PathBuf::from("/opt/venv"));
        assert_eq!(resolve(Some(".venv-crl-test-missing")), project_root().join(".venv-crl-test-missing"));
    }

    #[test]
    fn the_project_root_holds_crls_python_package() {
        assert!(project_root().join("python").join("crl").is_dir(), "{}", project_root().display());
    }
}
