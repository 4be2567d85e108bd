//! `config`: the resolved run config, for actors that join with only `--connect`.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, cfg, .. } = *c;
    let config_q = session.declare_queryable(keys.config()).await.anyhow()?;
    let text = cfg.to_toml();
    tasks.spawn("config", async move {
        while let Ok(q) = config_q.recv_async().await {
            let _ = q.reply(q.key_expr().clone(), text.clone()).await;
        }
    });
    Ok(())
}
