//! The certificates of a secured run (`zenoh.security = "tls"`): a CA, and one certificate per
//! identity ([`proto::acl::Identity`]) signed by it, made with the `openssl` command in one
//! directory (`coordinator gen-certs DIR`), and the files a process presents on its link.
//!
//! `DIR/ca.pem` is what every process trusts; `DIR/ca.key` signs and stays on the
//! coordinator's host; `DIR/{cn}.pem` and `DIR/{cn}.key` (mode 0600) are one identity's. A
//! spare machine needs `ca.pem` and its own actor's pair, nothing else.

use anyhow::{bail, Context, Result};
use proto::acl::{Identity, CA};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Days a certificate made here is valid.
const DAYS: &str = "825";

/// The files a process presents on a mutual-TLS link.
#[derive(Debug, Clone, PartialEq)]
pub struct Tls {
    /// The run's CA certificate: the only issuer this process trusts for its peer.
    pub ca: PathBuf,
    /// This process's certificate (its common name is its identity).
    pub cert: PathBuf,
    /// Its private key.
    pub key: PathBuf,
}

impl Tls {
    /// The files of `who` in `dir`, which must all exist.
    pub fn of(dir: &Path, who: &Identity) -> Result<Tls> {
        let cn = who.cn();
        let t = Tls {
            ca: dir.join(format!("{CA}.pem")),
            cert: dir.join(format!("{cn}.pem")),
            key: dir.join(format!("{cn}.key")),
        };
        for f in [&t.ca, &t.cert, &t.key] {
            if !f.is_file() {
                bail!(
                    "{} is missing: make {cn}'s certificate where the run's CA is (`coordinator gen-certs {} {}`) and copy ca.pem, {cn}.pem and {cn}.key here",
                    f.display(),
                    dir.display(),
                    match who {
                        Identity::Actor(id) => format!("--actor {id}"),
                        _ => String::new(),
                    }
                );
            }
        }
        Ok(t)
    }
}

/// The identities whose certificates `dir` holds (`{cn}.pem` of a name crl issues).
pub fn identities(dir: &Path) -> Result<Vec<Identity>> {
    let mut out = vec![];
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading the certificates in {}", dir.display()))? {
        let name = entry?.file_name().to_string_lossy().to_string();
        if let Some(who) = name.strip_suffix(".pem").and_then(Identity::from_cn) {
            out.push(who);
        }
    }
    out.sort();
    Ok(out)
}

/// The actor a directory of certificates is for: `id` when given, else the one actor
/// certificate it holds.
pub fn actor_of(dir: &Path, id: Option<&str>) -> Result<String> {
    if let Some(id) = id {
        return Ok(id.to_string());
    }
    let actors: Vec<String> =
        identities(dir)?.into_iter().filter_map(|w| if let Identity::Actor(a) = w { Some(a) } else { None }).collect();
    match actors.as_slice() {
        [one] => Ok(one.clone()),
        [] => bail!(
            "{} holds no actor certificate (actor-ID.pem): make one with `coordinator gen-certs DIR --actor ID`",
            dir.display()
        ),
        many => {
            bail!("{} holds certificates of several actors ({}): pick one with --id", dir.display(), many.join(", "))
        }
    }
}

/// Makes in `dir` what is missing of: the CA, and a certificate for each of `who`. The
/// coordinator's also names `hosts` (what actors dial: DNS names or IP addresses, beside
/// localhost and 127.0.0.1). Returns the identities it made.
pub fn ensure(dir: &Path, who: &[Identity], hosts: &[String]) -> Result<Vec<Identity>> {
    // Owner-only from the start: openssl writes each key before it is made 0600, and ca.key
    // sits beside the files that are copied to other machines.
    use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .with_context(|| format!("creating {}", dir.display()))?;
    let mode = std::fs::metadata(dir)?.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        tracing::warn!(dir = %dir.display(), mode = format!("{mode:o}"), "the certificate directory is open to other users; its keys are 0600, but `chmod 700` it");
    }
    let ca_key = dir.join(format!("{CA}.key"));
    let ca = dir.join(format!("{CA}.pem"));
    if !ca.is_file() {
        openssl(&[
            "req",
            "-x509",
            "-new",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-days",
            "3650",
            "-subj",
            "/CN=crl run CA",
            "-keyout",
            path(&ca_key),
            "-out",
            path(&ca),
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
        ])?;
        private(&ca_key)?;
        tracing::info!(ca = %ca.display(), "made the run's CA");
    }
    let mut made = vec![];
    for w in who {
        let cn = w.cn();
        let (cert, key) = (dir.join(format!("{cn}.pem")), dir.join(format!("{cn}.key")));
        if cert.is_file() && key.is_file() {
            continue;
        }
        if !ca_key.is_file() {
            bail!("{} has no {CA}.key to sign {cn}'s certificate: make it where the CA is (`coordinator gen-certs DIR`) and copy it here", dir.display());
        }
        let mut sans = vec![format!("DNS:{cn}")];
        if *w == Identity::Coordinator {
            sans = vec!["DNS:localhost".into(), "IP:127.0.0.1".into(), "IP:::1".into()];
            sans.extend(hosts.iter().map(|h| {
                if h.parse::<std::net::IpAddr>().is_ok() {
                    format!("IP:{h}")
                } else {
                    format!("DNS:{h}")
                }
            }));
        }
        let csr = dir.join(format!("{cn}.csr"));
        key_and_request(&key, &csr, &cn)?;
        let signed = sign(dir, &csr, &cn, &sans, &cert);
        let _ = std::fs::remove_file(&csr);
        signed?;
        tracing::info!(cert = %cert.display(), names = %sans.join(","), "made a certificate");
        made.push(w.clone());
    }
    Ok(made)
}

/// Makes a private key at `key` (0600) and a certificate request for it at `csr`, with
/// common name `cn` (the signer may give it another).
fn key_and_request(key: &Path, csr: &Path, cn: &str) -> Result<()> {
    openssl(&[
        "req",
        "-new",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-subj",
        &format!("/CN={cn}"),
        "-keyout",
        path(key),
        "-out",
        path(csr),
    ])?;
    private(key)
}

/// Signs the request at `csr` with the CA in `dir` as `cn`, valid for `sans`, into `out`: the
/// subject is the signer's choice (`-subj`), whatever the request asked for.
fn sign(dir: &Path, csr: &Path, cn: &str, sans: &[String], out: &Path) -> Result<()> {
    let ext = dir.join(format!("{cn}.ext"));
    std::fs::write(&ext, format!("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={}\n", sans.join(",")))?;
    let signed = openssl(&[
        // No serial file: OpenSSL 3 gives each certificate a random serial of its own.
        "x509",
        "-req",
        "-in",
        path(csr),
        "-subj",
        &format!("/CN={cn}"),
        "-CA",
        path(&dir.join(format!("{CA}.pem"))),
        "-CAkey",
        path(&dir.join(format!("{CA}.key"))),
        "-days",
        DAYS,
        "-extfile",
        path(&ext),
        "-out",
        path(out),
    ]);
    let _ = std::fs::remove_file(&ext);
    signed
}

/// A new private key `{stem}.key` (0600) in `dir`, made on this machine, and a certificate
/// request for it (PEM): what a machine that joins with a token sends to be signed.
pub fn new_key_and_request(dir: &Path, stem: &str) -> Result<String> {
    let (key, csr) = (dir.join(format!("{stem}.key")), dir.join(format!("{stem}.csr")));
    key_and_request(&key, &csr, stem)?;
    let pem = std::fs::read_to_string(&csr).with_context(|| format!("reading {}", csr.display()))?;
    let _ = std::fs::remove_file(&csr);
    Ok(pem)
}

/// Signs `csr_pem` (a joiner's request) with the CA in `dir` as identity `cn`; the
/// certificate (PEM). The request's own subject and extensions are ignored.
pub fn sign_request(dir: &Path, csr_pem: &str, cn: &str) -> Result<String> {
    if !csr_pem.starts_with("-----BEGIN CERTIFICATE REQUEST-----") || csr_pem.len() > proto::join::MAX_LINE {
        bail!("not a PEM certificate request");
    }
    let tmp = dir.join(format!(".{cn}.{}.csr", std::process::id()));
    let out = dir.join(format!(".{cn}.{}.pem", std::process::id()));
    std::fs::write(&tmp, csr_pem)?;
    let signed = sign(dir, &tmp, cn, &[format!("DNS:{cn}")], &out);
    let _ = std::fs::remove_file(&tmp);
    signed?;
    let pem = std::fs::read_to_string(&out)?;
    let _ = std::fs::remove_file(&out);
    Ok(pem)
}

/// The names a certificate is valid for (`DNS:x`, `IP:y` as openssl prints them, normalised).
pub fn names(cert: &Path) -> Result<Vec<String>> {
    let out = Command::new("openssl")
        .args(["x509", "-noout", "-ext", "subjectAltName", "-in", path(cert)])
        .output()
        .context("running openssl (install it: apt install openssl)")?;
    let text = String::from_utf8_lossy(&out.stdout);
    Ok(text
        .lines()
        .skip(1)
        .flat_map(|l| l.split(','))
        .map(|n| n.trim().replace("IP Address:", "IP:"))
        .filter(|n| !n.is_empty())
        .collect())
}

/// Whether a certificate of these `names` is valid for `host`.
pub fn covers(names: &[String], host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    names.iter().any(|n| {
        n.strip_prefix("DNS:")
            .or_else(|| n.strip_prefix("IP:"))
            .is_some_and(|v| v.eq_ignore_ascii_case(host) || (v == "0:0:0:0:0:0:0:1" && host == "::1"))
    })
}

fn path(p: &Path) -> &str {
    p.to_str().expect("certificate paths are UTF-8")
}

/// Only the owner may read a private key.
fn private(key: &Path) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(key, std::fs::Permissions::from_mode(0o600))
        .with_context(|| format!("chmod 600 {}", key.display()))
}

fn openssl(args: &[&str]) -> Result<()> {
    let out =
        Command::new("openssl").args(args).output().context("running openssl (install it: apt install openssl)")?;
    if !out.status.success() {
        bail!("openssl {} failed: {}", args[0], String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_gets_a_ca_and_one_certificate_per_identity_once() {
        let dir = std::env::temp_dir().join(format!("crl-certs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let who = [Identity::Coordinator, Identity::Learner, Identity::Actor("gpu1".into())];
        assert_eq!(ensure(&dir, &who, &["10.0.0.1".into(), "lab-host".into()]).unwrap(), who.to_vec());
        assert!(ensure(&dir, &who, &[]).unwrap().is_empty(), "nothing is made twice");
        let mut listed = identities(&dir).unwrap();
        listed.sort();
        let mut want = who.to_vec();
        want.sort();
        assert_eq!(listed, want);
        let names = names(&dir.join("coordinator.pem")).unwrap();
        assert!(
            covers(&names, "127.0.0.1")
                && covers(&names, "10.0.0.1")
                && covers(&names, "lab-host")
                && covers(&names, "localhost"),
            "{names:?}"
        );
        assert!(!covers(&names, "10.0.0.2"));
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(dir.join("actor-gpu1.key")).unwrap().permissions().mode() & 0o777, 0o600);
        assert_eq!(std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777, 0o700, "made owner-only");
        assert_eq!(actor_of(&dir, None).unwrap(), "gpu1");
        assert!(Tls::of(&dir, &Identity::Actor("gpu2".into())).unwrap_err().to_string().contains("gen-certs"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
