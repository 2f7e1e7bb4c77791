//! What every Cirrus daemon binary does around its `run(config, shutdown)`: exit 64 on a bad
//! configuration, log to stderr, a small runtime, SIGTERM or SIGINT as the shutdown signal,
//! and only a short wait for zenoh's background tasks afterwards. `edge-node run` and
//! `fusion-service run` share it.

use std::future::Future;
use std::pin::Pin;
use std::process::ExitCode;
use std::time::Duration;

use crate::config::ConfigError;

/// The shutdown signal handed to a daemon's `run`.
pub type Shutdown = Pin<Box<dyn Future<Output = ()> + Send>>;

/// Exit status for bad configuration (sysexits EX_USAGE), before anything is opened.
pub const EXIT_CONFIG: u8 = 64;

/// A daemon binary's `run` command once its configuration is read. A bad configuration is
/// reported (`program: bad configuration: …`, naming key and file) with exit status
/// [`EXIT_CONFIG`]. Otherwise: log to stderr with the filter `log(&config)` (`RUST_LOG` in the
/// environment wins), run `daemon(config, shutdown)` on a two-thread runtime until it returns
/// — `shutdown` resolves on SIGTERM or SIGINT — and exit 0, or 1 with its error.
pub fn run<C, E: std::fmt::Display, Fut: Future<Output = Result<(), E>>>(
    program: &str,
    config: Result<C, ConfigError>,
    log: impl FnOnce(&C) -> String,
    daemon: impl FnOnce(C, Shutdown) -> Fut,
) -> ExitCode {
    let config = match config {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{program}: bad configuration: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(log(&config)))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr)
        .init();
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("{program}: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    // The signal handlers are installed when `terminated` is first polled, inside the runtime.
    let result = runtime.block_on(daemon(config, Box::pin(terminated())));
    // Do not wait for zenoh's background tasks beyond a moment.
    runtime.shutdown_timeout(Duration::from_millis(300));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{program}: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Resolves on SIGTERM or SIGINT (only Ctrl-C where there are no Unix signals).
pub async fn terminated() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let Ok(mut term) = signal(SignalKind::terminate()) else {
            let _ = tokio::signal::ctrl_c().await;
            return;
        };
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
