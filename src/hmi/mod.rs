//! # The operators' screen: `vscreen hmi`
//!
//! Operators on a plant floor watch and run a screen from a panel or a
//! tablet, and a plant watches all its screens from one Prometheus. This is a
//! separate process, a client of the daemon's control socket like the
//! `vscreen` CLI, speaking the typed [`crate::protocol`]: the daemon's
//! real-time loop never waits on it (the socket server answers from the
//! status cell the loop publishes into without blocking), and authorization
//! stays where it is: the HMI's own Unix user in `vscreen-status` lets it
//! show, in `vscreen-operator` lets it change.
//!
//! ```text
//!  browser --HTTP--> vscreen hmi --(unix socket, protocol)--> vscreen run --CAN--> drive
//!   (page, SSE)      poller thread: status at 20 Hz -> Watch -> /events, /metrics
//! ```
//!
//! - [`watch`]: what the page knows (latest status, motion history, fault counts);
//! - [`metrics`]: `/metrics` in Prometheus's text format;
//! - [`auth`]: the users file (argon2), sessions and CSRF tokens;
//! - [`web`]: the routes (axum on a two-thread tokio runtime);
//! - [`assets`]: the page, its script and uPlot, embedded in the binary.

pub mod assets;
pub mod auth;
pub mod metrics;
pub mod watch;
pub mod web;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use anyhow::Context;

use crate::operator::client;
use crate::protocol::{Command, Response};

/// Status polls per second: the page's live values and `/events` update at
/// this rate (the issue asks for at least 10 Hz; 20 leaves margin for a
/// late poll).
pub const POLL_HZ: f64 = 20.0;
/// Seconds of platform motion the live plot shows.
pub const HISTORY_S: f64 = 10.0;

/// `vscreen hmi`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The daemon's control socket.
    #[arg(long, default_value = client::DEFAULT_SOCKET)]
    pub socket: PathBuf,
    /// Address and port to serve the page on (127.0.0.1 keeps it local; put a
    /// TLS reverse proxy in front to serve a plant network).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Users who may log in to make changes: `NAME:ARGON2-HASH` lines, made with
    /// `vscreen hmi-passwd NAME`. Missing: nobody can log in (view only).
    #[arg(long, default_value = "/etc/vscreen/hmi-users")]
    pub users: PathBuf,
    /// The profiles operators choose from.
    #[arg(long, default_value = "/etc/vscreen/profiles")]
    pub profiles_dir: PathBuf,
    /// The daemon's configuration (for checking profiles as `profile check` does).
    #[arg(long, default_value = "/etc/vscreen/vscreen.toml")]
    pub config: PathBuf,
}

/// `vscreen hmi-passwd`.
#[derive(clap::Args, Debug, Clone)]
pub struct PasswdArgs {
    /// The user's name (1-32 of A-Z a-z 0-9 - _ . @).
    pub name: String,
}

/// Reads a password from standard input (first line) and prints the users
/// file line for `name`.
pub fn passwd(a: PasswdArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        auth::valid_name(&a.name),
        "user name {:?}: 1 to 32 characters of A-Z a-z 0-9 - _ . @",
        a.name
    );
    let mut line = String::new();
    std::io::stdin()
        .read_line(&mut line)
        .context("reading the password from standard input")?;
    let pw = line.trim_end_matches(['\n', '\r']);
    anyhow::ensure!(!pw.is_empty(), "empty password on standard input");
    anyhow::ensure!(
        pw.len() <= auth::MAX_PASSWORD_BYTES,
        "password longer than {} bytes",
        auth::MAX_PASSWORD_BYTES
    );
    println!("{}:{}", a.name, auth::hash_password(pw)?);
    Ok(())
}

/// Polls the daemon's status into `watch` and publishes each result to the
/// `/events` channel, until `stop` is set.
fn poll_loop(
    socket: PathBuf,
    watch: Arc<RwLock<Watch>>,
    events: tokio::sync::watch::Sender<Arc<String>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
) {
    let period = Duration::from_secs_f64(1.0 / POLL_HZ);
    let mut next = std::time::Instant::now();
    while !stop.load(std::sync::atomic::Ordering::Acquire) {
        let r = client::request(&socket, &Command::Status {}, Duration::from_secs(1));
        {
            let mut w = watch.write().unwrap_or_else(|p| p.into_inner());
            match r {
                Ok(Response::Status(s)) => w.on_status(*s),
                Ok(Response::Refused { message, .. }) => {
                    w.on_error(format!("the daemon refused status: {message}"))
                }
                Ok(other) => w.on_error(format!("unexpected answer to status: {other:?}")),
                Err(e) => w.on_error(e.to_string()),
            }
            events.send_replace(Arc::new(web::event_json(&w)));
        }
        // absolute schedule: a slow poll does not shift the ones after it
        next += period;
        let now = std::time::Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
}

pub use watch::Watch;

/// A running HMI (for tests and `run`).
pub struct Running {
    /// The address it serves on.
    pub addr: SocketAddr,
    stop: Arc<std::sync::atomic::AtomicBool>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
    poller: Option<std::thread::JoinHandle<()>>,
}

impl Running {
    /// Stops serving and polling.
    pub fn stop(mut self) -> anyhow::Result<()> {
        self.halt()
    }

    /// Blocks until the server ends (it ends on its own only on an error).
    pub fn wait(mut self) -> anyhow::Result<()> {
        let r = match self.server.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| anyhow::bail!("the HTTP server panicked")),
            None => Ok(()),
        };
        self.halt()?;
        r
    }

    fn halt(&mut self) -> anyhow::Result<()> {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        if let Some(s) = self.shutdown.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.server.take() {
            h.join()
                .unwrap_or_else(|_| anyhow::bail!("the HTTP server panicked"))?;
        }
        if let Some(p) = self.poller.take() {
            let _ = p.join();
        }
        Ok(())
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.halt();
    }
}

/// Starts the HMI: binds `a.listen`, starts the poller and the server.
pub fn start(a: &Args) -> anyhow::Result<Running> {
    let users = match auth::Users::load(&a.users) {
        Ok(u) => u,
        Err(auth::AuthError::Io { source, .. })
            if source.kind() == std::io::ErrorKind::NotFound =>
        {
            log::warn!(
                "hmi: no users file at {}: view only, nobody can log in",
                a.users.display()
            );
            auth::Users::default()
        }
        Err(e) => return Err(e).context("loading the HMI's users"),
    };
    log::info!("hmi: {} user(s) may log in", users.len());
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(8)
        .thread_name("vscreen-hmi")
        .enable_all()
        .build()
        .context("starting the HMI's runtime")?;
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(a.listen))
        .with_context(|| format!("listening on {}", a.listen))?;
    let addr = listener.local_addr().context("the listening address")?;
    let watch = Arc::new(RwLock::new(Watch::new(HISTORY_S)));
    let (tx, rx) = tokio::sync::watch::channel(Arc::new(web::event_json(
        &watch.read().unwrap_or_else(|p| p.into_inner()),
    )));
    let app = Arc::new(web::App {
        watch: Arc::clone(&watch),
        users,
        sessions: Mutex::new(auth::Sessions::default()),
        socket: a.socket.clone(),
        profiles_dir: a.profiles_dir.clone(),
        config: a.config.clone(),
        events: rx,
        subscribers: std::sync::atomic::AtomicUsize::new(0),
        request_timeout: Duration::from_secs(10),
    });
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let poller = {
        let (socket, watch, stop) = (a.socket.clone(), Arc::clone(&watch), Arc::clone(&stop));
        std::thread::Builder::new()
            .name("vscreen-hmi-poll".into())
            .spawn(move || poll_loop(socket, watch, tx, stop))
            .context("starting the status poller")?
    };
    let (sd_tx, sd_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::Builder::new()
        .name("vscreen-hmi-http".into())
        .spawn(move || {
            runtime
                .block_on(web::serve(listener, app, async {
                    let _ = sd_rx.await;
                }))
                .context("serving HTTP")
        })
        .context("starting the HTTP server")?;
    Ok(Running {
        addr,
        stop,
        shutdown: Some(sd_tx),
        server: Some(server),
        poller: Some(poller),
    })
}

/// `vscreen hmi`: serve until SIGTERM or SIGINT.
pub fn run(a: Args) -> anyhow::Result<()> {
    let _ = crate::operator::journal::init(log::LevelFilter::Info);
    let running = start(&a)?;
    log::info!(
        "hmi: serving http://{} for the daemon at {}",
        running.addr,
        a.socket.display()
    );
    println!("vscreen hmi: serving http://{}", running.addr);
    use crate::daemon::runner::{install_signal_handlers, signals_received};
    anyhow::ensure!(
        install_signal_handlers(),
        "cannot install the SIGTERM/SIGINT handlers"
    );
    let at_start = signals_received();
    while signals_received() == at_start {
        std::thread::sleep(Duration::from_millis(100));
    }
    log::info!("hmi: stopping");
    running.stop()
}
