//! Content-addressed artefacts over Zenoh: what a process needs that is not in its checkout
//! (the base checkpoint, a stage's adapter and checkpoint) is named by its SHA-256, served
//! in chunks by every process that holds it, and fetched by whoever lacks it, resuming a
//! cut transfer where it stopped and refusing bytes whose hash does not match.

use crate::net::IntoAnyhow;
use anyhow::{bail, Context, Result};
use proto::keys::Keys;
use proto::msg::{BlobReply, BlobRequest, FileHash};
use proto::{decode, encode};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The artefacts a process serves (hash → file); it may add more while it serves them.
pub type Blobs = Arc<Mutex<BTreeMap<String, PathBuf>>>;

/// Bytes per chunk: large enough to keep a link busy, small enough to resume cheaply.
pub const CHUNK: u32 = 1 << 20;

/// Rounds of "missing" from every holder that answered before a fetch gives up, a second
/// apart: a holder's own answer can miss a round (the fetcher's own empty store may answer
/// while the holder's chunk does not come), and a holder may be about to offer the blob.
pub const MISSING_ROUNDS: u32 = 5;

/// SHA-256 of a file, lower-case hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:x}", h.finalize()))
}

/// This process's cache of fetched artefacts: `$CRL_CACHE_DIR`, else the checkout's `.cache`.
pub fn cache_dir() -> PathBuf {
    std::env::var_os("CRL_CACHE_DIR").map(PathBuf::from).unwrap_or_else(|| crate::venv::project_root().join(".cache"))
}

/// The answer to one request, from the blobs this process owns (hash → file).
pub fn answer(blobs: &BTreeMap<String, PathBuf>, req: &BlobRequest) -> BlobReply {
    let Some(path) = blobs.get(&req.sha256) else {
        return BlobReply::Missing { reason: format!("no artefact {} here", req.sha256) };
    };
    let read = || -> std::io::Result<BlobReply> {
        let mut f = std::fs::File::open(path)?;
        let total = f.metadata()?.len();
        if req.offset > total {
            return Ok(BlobReply::Missing { reason: format!("offset {} is past the end ({total} bytes)", req.offset) });
        }
        let len = (req.len.min(CHUNK) as u64).min(total - req.offset) as usize;
        let mut data = vec![0u8; len];
        f.seek(SeekFrom::Start(req.offset))?;
        f.read_exact(&mut data)?;
        Ok(BlobReply::Chunk { total, offset: req.offset, data })
    };
    read().unwrap_or_else(|e| BlobReply::Missing { reason: format!("reading {}: {e}", path.display()) })
}

/// Serves `blobs` (hash → file) on `crl/{run}/blob/*`: a future that answers requests until
/// it is dropped (run it as a task).
pub async fn serve(
    session: &zenoh::Session,
    keys: &Keys,
    blobs: Blobs,
) -> Result<impl std::future::Future<Output = ()>> {
    let queryable = session.declare_queryable(keys.blob("*")).await.anyhow()?;
    for (sha, path) in blobs.lock().unwrap().iter() {
        tracing::info!(sha256 = %sha, path = %path.display(), "serving artefact");
    }
    Ok(async move {
        while let Ok(query) = queryable.recv_async().await {
            let reply = match query.payload().map(|p| decode::<BlobRequest>(&p.to_bytes())) {
                Some(Ok(req)) => {
                    let blobs = blobs.lock().unwrap().clone();
                    tokio::task::block_in_place(|| answer(&blobs, &req))
                }
                Some(Err(e)) => BlobReply::Missing { reason: format!("bad request: {e}") },
                None => BlobReply::Missing { reason: "empty request".into() },
            };
            let _ = query.reply(query.key_expr().clone(), encode(&reply)).await;
        }
    })
}

/// The artefact `sha256` as a file in `cache/artefacts/` (see [`fetch_into`]). The hash is
/// checked before it names the file: a path in its place would name a file anywhere.
pub async fn fetch(
    session: &zenoh::Session,
    keys: &Keys,
    sha256: &str,
    cache: &Path,
    patience: Duration,
) -> Result<PathBuf> {
    proto::names::sha256("artefact", sha256).map_err(anyhow::Error::msg)?;
    let dest = cache.join("artefacts").join(sha256);
    fetch_into(session, keys, sha256, &dest, patience).await?;
    Ok(dest)
}

/// Makes `dest` hold the artefact `sha256`: already there (verified), or fetched from any
/// holder chunk by chunk into `{dest}.partial` (a cut transfer resumes from what that file
/// holds), verified, fsynced and renamed. Gives up after `patience` without progress.
pub async fn fetch_into(
    session: &zenoh::Session,
    keys: &Keys,
    sha256: &str,
    dest: &Path,
    patience: Duration,
) -> Result<()> {
    proto::names::sha256("artefact", sha256).map_err(anyhow::Error::msg)?;
    let dir = dest.parent().with_context(|| format!("{} has no directory", dest.display()))?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    if dest.exists() {
        if sha256_file(dest)? == sha256 {
            return Ok(());
        }
        tracing::warn!(path = %dest.display(), "file does not match its artefact's hash; fetching it again");
        std::fs::remove_file(dest)?;
    }
    let partial = PathBuf::from(format!("{}.partial", dest.display()));
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&partial)
        .with_context(|| format!("opening {}", partial.display()))?;
    let mut offset = file.metadata()?.len();
    let mut last_progress = Instant::now();
    let mut announced = false;
    let mut missing = 0u32;
    loop {
        let req = encode(&BlobRequest { sha256: sha256.to_string(), offset, len: CHUNK });
        // Every holder answers; the first chunk wins (one that lacks the blob says Missing).
        let reply = crate::net::request_first(session, &keys.blob(sha256), req, Duration::from_secs(30), |b| {
            matches!(decode::<BlobReply>(b), Ok(BlobReply::Chunk { .. }))
        })
        .await?;
        match reply.map(|b| decode::<BlobReply>(&b)) {
            Some(Ok(BlobReply::Chunk { total, offset: at, data })) if at == offset => {
                if !announced {
                    tracing::info!(sha256, bytes = total, resumed_at = offset, "fetching artefact");
                    announced = true;
                }
                file.write_all(&data)?;
                missing = 0;
                offset += data.len() as u64;
                last_progress = Instant::now();
                if offset >= total {
                    break;
                }
                if data.is_empty() {
                    bail!("the owner of artefact {sha256} sent an empty chunk at {offset} of {total}");
                }
            }
            Some(Ok(BlobReply::Missing { reason })) => {
                missing += 1;
                if missing >= MISSING_ROUNDS {
                    bail!("artefact {sha256} is not available: {reason} (asked {missing} times, a second apart)");
                }
                tracing::debug!(sha256, offset, reason, "no holder sent artefact; asking again");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Some(Ok(BlobReply::Chunk { offset: at, .. })) => {
                bail!("artefact {sha256}: asked for offset {offset}, got {at}")
            }
            Some(Err(e)) => bail!("artefact {sha256}: undecodable reply: {e}"),
            None => {
                if last_progress.elapsed() > patience {
                    bail!(
                        "artefact {sha256}: no answer from its owner for {patience:?} (is the coordinator reachable?)"
                    );
                }
                tracing::warn!(sha256, offset, "no answer for artefact; retrying");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
    file.sync_all()?;
    drop(file);
    let got = sha256_file(&partial)?;
    if got != sha256 {
        std::fs::remove_file(&partial)?;
        bail!("refused artefact {sha256}: the bytes received hash to {got}");
    }
    std::fs::rename(&partial, dest)?;
    std::fs::File::open(dir).and_then(|d| d.sync_all()).with_context(|| format!("syncing {}", dir.display()))?;
    tracing::info!(sha256, path = %dest.display(), "artefact fetched and verified");
    Ok(())
}

/// Every file under `root/rel` (recursively, sorted), named relative to `root` with its hash:
/// what a learner answers EndStage with, and what a resumed learner is sent.
pub fn manifest(root: &Path, rel: &str) -> Result<Vec<FileHash>> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<FileHash>) -> Result<()> {
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .with_context(|| format!("listing {}", dir.display()))?
            .collect::<std::io::Result<_>>()?;
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let p = e.path();
            let name = e.file_name().to_string_lossy().to_string();
            if name.ends_with(".tmp") || name.ends_with(".partial") || name.starts_with('.') {
                continue;
            }
            if e.file_type()?.is_dir() {
                walk(root, &p, out)?;
            } else {
                let rel = p
                    .strip_prefix(root)?
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().to_string())
                    .collect::<Vec<_>>()
                    .join("/");
                out.push(FileHash { path: rel, sha256: sha256_file(&p)?, size: e.metadata()?.len() });
            }
        }
        Ok(())
    }
    let mut out = vec![];
    walk(root, &root.join(rel), &mut out)?;
    Ok(out)
}

/// The file `f` names under `root`, refusing a path that would leave it (`..`, absolute) or
/// whose components are not safe names ([`proto::names::name`]), and a hash that is not one.
pub fn place(root: &Path, f: &FileHash) -> Result<PathBuf> {
    let rel = Path::new(&f.path);
    let safe = |c: std::path::Component| match c {
        std::path::Component::Normal(n) => n.to_str().is_some_and(|n| proto::names::name("", n).is_ok()),
        _ => false,
    };
    if f.path.is_empty() || !rel.components().all(safe) {
        bail!("refused artefact path {:?}: it must be relative and stay inside the run directory", f.path);
    }
    proto::names::sha256(&format!("the hash of {}", f.path), &f.sha256).map_err(anyhow::Error::msg)?;
    Ok(root.join(rel))
}

/// Makes every file of `files` present under `root` with its hash, fetching those missing or
/// different from whoever holds them; returns how many were fetched. Every path must pass
/// `allowed` (the files the message that listed them may carry: [`proto::names::stage_file`],
/// [`proto::names::checkpoint_file`]) before anything is fetched or written.
pub async fn collect(
    session: &zenoh::Session,
    keys: &Keys,
    root: &Path,
    files: &[FileHash],
    allowed: &dyn Fn(&str) -> Result<(), String>,
    patience: Duration,
) -> Result<usize> {
    for f in files {
        allowed(&f.path).map_err(anyhow::Error::msg)?;
        place(root, f)?;
    }
    let mut fetched = 0;
    for f in files {
        let dest = place(root, f)?;
        if dest.is_file() && sha256_file(&dest)? == f.sha256 {
            continue;
        }
        fetch_into(session, keys, &f.sha256, &dest, patience).await.with_context(|| format!("getting {}", f.path))?;
        fetched += 1;
    }
    Ok(fetched)
}

/// Adds `files` (under `root`) to the artefacts `blobs` serves.
pub fn offer(blobs: &Blobs, root: &Path, files: &[FileHash]) -> Result<()> {
    let mut b = blobs.lock().unwrap();
    for f in files {
        b.insert(f.sha256.clone(), place(root, f)?);
    }
    Ok(())
}

/// Points `cfg.policy.base` at a local copy of the base checkpoint: the configured file when
/// it is here with the right hash, else the copy fetched by `policy.base_sha256` into this
/// process's cache. Nothing to do when the config names no hash.
pub async fn localise_base(session: &zenoh::Session, keys: &Keys, cfg: &mut proto::config::RunConfig) -> Result<()> {
    let sha = cfg.policy.base_sha256.clone();
    if sha.is_empty() {
        return Ok(());
    }
    let configured = Path::new(&cfg.policy.base);
    if configured.is_file() && sha256_file(configured)? == sha {
        return Ok(());
    }
    let path = fetch(session, keys, &sha, &cache_dir(), Duration::from_secs(600))
        .await
        .with_context(|| format!("getting the base checkpoint {sha} from the coordinator"))?;
    cfg.policy.base = path.to_string_lossy().to_string();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_the_file_and_unknown_hashes_or_offsets_are_missing() {
        let dir = std::env::temp_dir().join(format!("crl-artefact-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("blob");
        let bytes: Vec<u8> = (0..(CHUNK as usize + 10)).map(|i| (i % 251) as u8).collect();
        std::fs::write(&p, &bytes).unwrap();
        let sha = sha256_file(&p).unwrap();
        assert_eq!(sha.len(), 64);
        let blobs = BTreeMap::from([(sha.clone(), p.clone())]);
        let mut got = vec![];
        let mut offset = 0;
        loop {
            match answer(&blobs, &BlobRequest { sha256: sha.clone(), offset, len: u32::MAX }) {
                BlobReply::Chunk { total, offset: at, data } => {
                    assert_eq!((total, at), (bytes.len() as u64, offset));
                    assert!(data.len() <= CHUNK as usize);
                    offset += data.len() as u64;
                    got.extend(data);
                    if offset == total {
                        break;
                    }
                }
                BlobReply::Missing { reason } => panic!("{reason}"),
            }
        }
        assert_eq!(got, bytes);
        assert!(matches!(
            answer(&blobs, &BlobRequest { sha256: "00".into(), offset: 0, len: 8 }),
            BlobReply::Missing { .. }
        ));
        assert!(matches!(
            answer(&blobs, &BlobRequest { sha256: sha, offset: bytes.len() as u64 + 1, len: 8 }),
            BlobReply::Missing { .. }
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Two real Zenoh sessions on loopback: the owner serves, the other fetches.
    async fn pair(port: u16) -> (zenoh::Session, zenoh::Session) {
        let ep = format!("tcp/127.0.0.1:{port}");
        let owner = crate::net::open(&crate::net::NetOptions::router(vec![ep.clone()], false)).await.unwrap();
        let peer = crate::net::open(&crate::net::NetOptions::peer(vec![ep], false)).await.unwrap();
        (owner, peer)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_fetch_over_zenoh_resumes_verifies_and_refuses_wrong_bytes() {
        let dir = std::env::temp_dir().join(format!("crl-fetch-{}", std::process::id()));
        let (own, cache) = (dir.join("own"), dir.join("cache"));
        std::fs::create_dir_all(&own).unwrap();
        let blob = own.join("base.pt");
        let bytes: Vec<u8> = (0..(2 * CHUNK as usize + 123)).map(|i| (i * 7 % 256) as u8).collect();
        std::fs::write(&blob, &bytes).unwrap();
        let sha = sha256_file(&blob).unwrap();
        // A lying owner: it serves other bytes under the same hash.
        let liar = own.join("liar.pt");
        std::fs::write(&liar, b"not the base").unwrap();
        let keys = Keys::new("artefact-test");
        let (owner, peer) = pair(17391).await;
        let mut tasks = crate::shutdown::Tasks::new();
        tasks.spawn(
            "liar",
            serve(&owner, &keys, Arc::new(Mutex::new(BTreeMap::from([(sha.clone(), liar)])))).await.unwrap(),
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
        let e = fetch(&peer, &keys, &sha, &cache, Duration::from_secs(10)).await.unwrap_err().to_string();
        assert!(e.contains("refused"), "{e}");
        assert!(!cache.join("artefacts").join(&sha).exists());
        tasks.shutdown().await;

        // A transfer cut after one chunk resumes from the partial file; a holder without the
        // blob (here the fetcher's own, answering first) does not stop it.
        std::fs::write(cache.join("artefacts").join(format!("{sha}.partial")), &bytes[..CHUNK as usize]).unwrap();
        let mut tasks = crate::shutdown::Tasks::new();
        let (sha_late, blob_late) = (sha.clone(), blob.clone());
        tasks.spawn(
            "owner",
            serve(&owner, &keys, Arc::new(Mutex::new(BTreeMap::from([(sha.clone(), blob)])))).await.unwrap(),
        );
        tasks.spawn("empty", serve(&peer, &keys, Blobs::default()).await.unwrap());
        tokio::time::sleep(Duration::from_millis(500)).await;
        let got = fetch(&peer, &keys, &sha, &cache, Duration::from_secs(10)).await.unwrap();
        assert_eq!(std::fs::read(&got).unwrap(), bytes);
        // Cached: a second fetch needs no owner.
        tasks.shutdown().await;
        assert_eq!(fetch(&peer, &keys, &sha, &cache, Duration::from_secs(1)).await.unwrap(), got);

        // Only a holder without the blob answers at first; the owner offers it a moment later:
        // the fetch asks again rather than give up on the first "missing".
        std::fs::remove_file(&got).unwrap();
        let mut tasks = crate::shutdown::Tasks::new();
        tasks.spawn("empty", serve(&peer, &keys, Blobs::default()).await.unwrap());
        let blobs = Blobs::default();
        tasks.spawn("owner", serve(&owner, &keys, blobs.clone()).await.unwrap());
        tokio::time::sleep(Duration::from_millis(500)).await;
        let late = tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(1500)).await;
            blobs.lock().unwrap().insert(sha_late, blob_late);
        });
        assert_eq!(
            std::fs::read(fetch(&peer, &keys, &sha, &cache, Duration::from_secs(10)).await.unwrap()).unwrap(),
            bytes
        );
        late.await.unwrap();
        // Nobody holds it: the fetch gives up after MISSING_ROUNDS, naming the artefact.
        let e = fetch(&peer, &keys, &"0".repeat(64), &cache, Duration::from_secs(10)).await.unwrap_err().to_string();
        assert!(e.contains("is not available") && e.contains(&"0".repeat(64)), "{e}");
        tasks.shutdown().await;
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_directory_travels_by_its_manifest_and_paths_stay_inside_the_root() {
        let dir = std::env::temp_dir().join(format!("crl-collect-{}", std::process::id()));
        let (theirs, ours) = (dir.join("learner-host"), dir.join("run"));
        std::fs::create_dir_all(theirs.join("learner/stage-1/trainer/adapter")).unwrap();
        std::fs::write(theirs.join("learner/stage-1/state.json"), b"{}").unwrap();
        std::fs::write(theirs.join("learner/stage-1/trainer/adapter/w.safetensors"), vec![7u8; 3000]).unwrap();
        std::fs::write(theirs.join("learner/stage-1/trainer/.x.tmp1"), b"half").unwrap();
        let files = manifest(&theirs, "learner/stage-1").unwrap();
        let paths: Vec<&str> = files.iter().map(|f| f.path.as_str()).collect();
        assert_eq!(
            paths,
            ["learner/stage-1/state.json", "learner/stage-1/trainer/adapter/w.safetensors"],
            "sorted, relative, no temporaries"
        );
        let keys = Keys::new("collect-test");
        let (owner, peer) = pair(17392).await;
        let blobs = Blobs::default();
        offer(&blobs, &theirs, &files).unwrap();
        let mut tasks = crate::shutdown::Tasks::new();
        tasks.spawn("owner", serve(&owner, &keys, blobs).await.unwrap());
        tokio::time::sleep(Duration::from_millis(500)).await;
        let any = |_: &str| Ok(());
        assert_eq!(collect(&peer, &keys, &ours, &files, &any, Duration::from_secs(10)).await.unwrap(), 2);
        assert_eq!(manifest(&ours, "learner/stage-1").unwrap(), files);
        assert_eq!(
            collect(&peer, &keys, &ours, &files, &any, Duration::from_secs(1)).await.unwrap(),
            0,
            "present files are not fetched again"
        );
        tasks.shutdown().await;
        for bad in ["../escape", "/etc/passwd", "", "a/.venv/x.pth", "a//-b"] {
            let f = FileHash { path: bad.into(), sha256: files[0].sha256.clone(), size: 2 };
            assert!(place(&ours, &f).unwrap_err().to_string().contains("inside the run directory"), "{bad}");
        }
        // A listed file the message may not carry stops the whole collection before any write.
        let mut forged = vec![files[0].clone()];
        forged.push(FileHash { path: "config.toml".into(), sha256: files[0].sha256.clone(), size: 2 });
        let only_stage = |p: &str| proto::names::stage_file(1, p);
        std::fs::remove_dir_all(&ours).unwrap();
        let e = collect(&peer, &keys, &ours, &forged, &only_stage, Duration::from_secs(1)).await.unwrap_err();
        assert!(e.to_string().contains("refused stage file \"config.toml\""), "{e}");
        assert!(!ours.exists(), "nothing was written");
        // A hash that is a path is refused where it would name the cache file.
        let e = fetch(&peer, &keys, "/etc/hostname", &ours, Duration::from_secs(1)).await.unwrap_err();
        assert!(e.to_string().contains("is not a SHA-256"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
