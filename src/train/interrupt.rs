//! SIGTERM and SIGINT for a training run: the first asks the run to stop at the next step (the
//! trainer then keeps the last finished epoch as its checkpoint, writes the loss curve and exports
//! the best weights); a second one exits at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Installs the handlers on a background thread and returns the flag the first signal sets.
pub fn on_signal() -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    let set = flag.clone();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    std::thread::Builder::new()
        .name("surgwam-signals".into())
        .spawn(move || {
            runtime.block_on(async move {
                let name = crate::signals::termination().await;
                eprintln!("{name}: stopping at the next step and saving (send it again to quit at once)");
                set.store(true, Ordering::SeqCst);
                let name = crate::signals::termination().await;
                eprintln!("{name} again: quitting now; resume from the last finished epoch with --resume");
                std::process::exit(130);
            })
        })?;
    Ok(flag)
}
