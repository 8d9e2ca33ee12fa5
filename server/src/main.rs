use clap::Parser;
use facestream_server::config::{Cli, Command, LogConfig, LogFormat};

fn init_tracing(log: &LogConfig) {
    let filter = tracing_subscriber::EnvFilter::try_new(&log.log).unwrap_or_else(|e| {
        eprintln!("bad --log filter {:?} ({e}); using \"info\"", log.log);
        tracing_subscriber::EnvFilter::new("info")
    });
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match log.log_format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Resolves on SIGINT or SIGTERM. The handlers are installed when this is called, not
/// when the future is first polled: a SIGTERM that arrives just after the listeners are
/// bound (an orchestrator stopping a pod that has only just started) must drain the
/// server, not kill it with the default action.
fn shutdown_signal() -> std::io::Result<impl std::future::Future<Output = ()>> {
    #[cfg(unix)]
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    #[cfg(unix)]
    let mut int = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())?;
    Ok(async move {
        #[cfg(unix)]
        tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
    })
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let cli = Cli::parse();
    let config = match cli.command {
        Some(Command::Animate(args)) => {
            init_tracing(&LogConfig {
                log_format: LogFormat::Text,
                log: "warn".into(),
            });
            return facestream_server::animate::run(args).await;
        }
        Some(Command::Serve(config)) => config,
        None => cli.serve,
    };
    init_tracing(&config.log);
    let shutdown = shutdown_signal()?;
    let server = facestream_server::Server::build(&config)?;
    let (grpc, http) = facestream_server::bind(&config).await?;
    let server = match facestream_server::bind_a2f(&config).await? {
        Some(l) => server.with_a2f_listener(l),
        None => server,
    };
    let server = match facestream_server::bind_metrics(&config).await? {
        Some(l) => server.with_metrics_listener(l),
        None => server,
    };
    #[cfg(unix)]
    {
        // SIGHUP reloads the API keys and the TLS certificate; live sessions and
        // connections keep going either way.
        let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
        let service = std::sync::Arc::clone(server.service());
        let tls = server.tls().cloned();
        tokio::spawn(async move {
            while hup.recv().await.is_some() {
                if let Some(tls) = &tls {
                    match tls.reload() {
                        Ok(()) => tracing::info!("TLS certificate reloaded"),
                        Err(e) => tracing::error!(
                            error = format!("{e:#}"),
                            "TLS certificate not reloaded; the old one stays in force"
                        ),
                    }
                }
                match service.reload_keys() {
                    Ok(n) if service.needs_keys() => tracing::info!(keys = n, "API keys reloaded"),
                    Ok(_) => tracing::info!("SIGHUP: no --api-keys-file to reload"),
                    Err(e) => {
                        tracing::error!(error = %e, "API keys not reloaded; the old ones stay in force")
                    }
                }
            }
        });
    }
    tracing::info!(ms = started.elapsed().as_millis() as u64, "ready");
    server.run(grpc, http, shutdown).await
}
