//! `blob/{sha256}`: the artefacts this coordinator owns (the base checkpoint, the stage
//! checkpoints it keeps), for machines that lack them.

use super::prelude::*;
use runtime::artefact::Blobs;

/// Starts the handler over `blobs` (hash → file), which the run adds to as it goes.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks, blobs: Blobs) -> Result<()> {
    tasks.spawn("blob", runtime::artefact::serve(c.session, c.keys, blobs).await?);
    Ok(())
}
