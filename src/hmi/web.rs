//! The HTTP side of the operators' page (axum on a small tokio runtime).
//!
//! | route | method | needs | what |
//! | --- | --- | --- | --- |
//! | `/` | GET | | the page (assets embedded in the binary, nothing from a CDN) |
//! | `/assets/NAME` | GET | | the page's script, style and uPlot |
//! | `/api/status` | GET | | the daemon's status as JSON, with `up` and the HMI's counts |
//! | `/events` | GET | | Server-Sent Events: the same JSON plus the plot history, every poll (20 Hz) |
//! | `/metrics` | GET | | Prometheus text format ([`super::metrics`]) |
//! | `/api/session` | GET | | who is logged in, and the CSRF token for the page |
//! | `/api/login`, `/api/logout` | POST | | open / close a session (cookie) |
//! | `/api/profiles` | GET | | the profiles directory's files, each checked as `profile check` does |
//! | `/api/command/start`, `stop`, `fault-reset` | POST | session + CSRF | forwarded to the daemon |
//! | `/api/profile/apply` | POST | session + CSRF | `{name}` from the directory or `{toml, file}` uploaded: checked here, then forwarded |
//!
//! A change is forwarded to the daemon's control socket on behalf of the
//! logged-in user (`on_behalf_of`), so the daemon's change record names the
//! person; the daemon still authorizes the HMI process by its own credentials.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};

use super::auth::{constant_time_eq, LoginRefused, Session, Sessions, Users};
use super::watch::Watch;
use crate::operator::client;
use crate::operator::profile_file::parse_profile;
use crate::protocol::{Command, Response as Reply, MAX_PROFILE_BYTES};

/// The session cookie's name.
pub const COOKIE: &str = "vscreen_session";
/// Most live-update subscribers at once (each is one open connection).
pub const MAX_SUBSCRIBERS: usize = 32;
/// Largest request body, bytes: a profile upload with its JSON envelope.
pub const MAX_BODY_BYTES: usize = 2 * MAX_PROFILE_BYTES;

/// Everything the handlers share.
pub struct App {
    /// The daemon's view, updated by the poller.
    pub watch: Arc<RwLock<Watch>>,
    /// Who may log in.
    pub users: Users,
    /// Open sessions.
    pub sessions: Mutex<Sessions>,
    /// The daemon's control socket.
    pub socket: PathBuf,
    /// Where operators' profiles are.
    pub profiles_dir: PathBuf,
    /// The daemon's configuration, for checking profiles as `profile check` does.
    pub config: PathBuf,
    /// The latest JSON pushed to `/events` subscribers.
    pub events: tokio::sync::watch::Receiver<Arc<String>>,
    /// Live-update connections open now.
    pub subscribers: std::sync::atomic::AtomicUsize,
    /// How long a forwarded change may take.
    pub request_timeout: Duration,
}

/// The router for `app`.
pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/assets/{name}", get(asset))
        .route("/api/status", get(status))
        .route("/events", get(events))
        .route("/metrics", get(metrics))
        .route("/api/session", get(session))
        .route("/api/login", post(login))
        .route("/api/logout", post(logout))
        .route("/api/profiles", get(profiles))
        .route("/api/command/{what}", post(command))
        .route("/api/profile/apply", post(apply))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(app)
}

/// Security headers on every response: no framing (clickjacking), scripts and
/// styles only from this origin (no inline script, so an injected string
/// cannot run), no MIME sniffing.
fn harden(mut r: Response) -> Response {
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
             connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'",
        ),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    r
}

async fn page() -> Response {
    harden(
        (
            [
                (header::CONTENT_TYPE, "text/html; charset=utf-8"),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            super::assets::INDEX_HTML,
        )
            .into_response(),
    )
}

async fn asset(axum::extract::Path(name): axum::extract::Path<String>) -> Response {
    match super::assets::get(&name) {
        Some((mime, body)) => harden(
            (
                [
                    (header::CONTENT_TYPE, mime),
                    (header::CACHE_CONTROL, "public, max-age=3600"),
                ],
                body,
            )
                .into_response(),
        ),
        None => (StatusCode::NOT_FOUND, "no such asset").into_response(),
    }
}

/// The status JSON the page and `/api/status` share.
pub fn status_json(w: &Watch) -> Value {
    json!({
        "up": w.up(),
        "error": w.last_error(),
        "status": w.latest().map(|r| &r.status),
        "active_profile": w.latest().and_then(|r| r.active_profile.as_ref()),
        "faults_total": w.faults_total(),
    })
}

/// The `/events` payload: the status and the plot's history.
pub fn event_json(w: &Watch) -> String {
    let mut v = status_json(w);
    let h: Vec<_> = w.history().collect();
    v["history"] = json!({
        "t_s": h.iter().map(|s| s.t_s).collect::<Vec<_>>(),
        "z_mm": h.iter().map(|s| s.z_mm).collect::<Vec<_>>(),
        "alpha_deg": h.iter().map(|s| s.alpha_deg).collect::<Vec<_>>(),
        "beta_deg": h.iter().map(|s| s.beta_deg).collect::<Vec<_>>(),
    });
    v.to_string()
}

fn read_watch(app: &App) -> std::sync::RwLockReadGuard<'_, Watch> {
    app.watch.read().unwrap_or_else(|p| p.into_inner())
}

async fn status(State(app): State<Arc<App>>) -> Response {
    let v = status_json(&read_watch(&app));
    harden(([(header::CACHE_CONTROL, "no-store")], Json(v)).into_response())
}

async fn metrics(State(app): State<Arc<App>>) -> Response {
    let text = super::metrics::render(&read_watch(&app));
    ([(header::CONTENT_TYPE, super::metrics::CONTENT_TYPE)], text).into_response()
}

/// Decrements the subscriber count when an `/events` stream ends.
struct Subscriber(Arc<App>);
impl Drop for Subscriber {
    fn drop(&mut self) {
        self.0
            .subscribers
            .fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
    }
}

async fn events(State(app): State<Arc<App>>) -> Response {
    use std::sync::atomic::Ordering;
    if app.subscribers.fetch_add(1, Ordering::AcqRel) >= MAX_SUBSCRIBERS {
        app.subscribers.fetch_sub(1, Ordering::AcqRel);
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            "too many live-update connections",
        )
            .into_response();
    }
    let guard = Subscriber(Arc::clone(&app));
    let rx = app.events.clone();
    let stream = futures_util::stream::unfold((rx, guard, true), |(mut rx, g, first)| async move {
        if !first && rx.changed().await.is_err() {
            return None;
        }
        let data = rx.borrow_and_update().clone();
        let ev: Result<Event, std::convert::Infallible> =
            Ok(Event::default().event("status").data(data.as_str()));
        Some((ev, (rx, g, false)))
    });
    harden(
        Sse::new(stream)
            .keep_alive(KeepAlive::default())
            .into_response(),
    )
}

fn cookie_session(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == COOKIE)
        .map(|(_, v)| v.to_string())
}

fn current(app: &App, headers: &HeaderMap) -> Option<(String, Session)> {
    let id = cookie_session(headers)?;
    let mut s = app.sessions.lock().unwrap_or_else(|p| p.into_inner());
    s.get(&id, Instant::now()).map(|sess| (id, sess))
}

fn refuse(code: StatusCode, message: &str) -> Response {
    harden((code, Json(json!({"ok": false, "message": message}))).into_response())
}

/// The session behind a change request, or the refusal to send: no session
/// (401), wrong or missing CSRF token, or a cross-origin request (403).
fn authorize_change(app: &App, headers: &HeaderMap) -> Result<Session, Response> {
    let Some((_, sess)) = current(app, headers) else {
        return Err(refuse(
            StatusCode::UNAUTHORIZED,
            "log in first: changes need an operator's login",
        ));
    };
    let token = headers
        .get("x-csrf-token")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !constant_time_eq(token, &sess.csrf) {
        return Err(refuse(
            StatusCode::FORBIDDEN,
            "missing or wrong CSRF token: reload the page",
        ));
    }
    if let (Some(origin), Some(host)) = (headers.get(header::ORIGIN), headers.get(header::HOST)) {
        let same = origin
            .to_str()
            .ok()
            .and_then(|o| o.split_once("://"))
            .is_some_and(|(_, rest)| Some(rest) == host.to_str().ok());
        if !same {
            return Err(refuse(
                StatusCode::FORBIDDEN,
                "cross-origin request refused",
            ));
        }
    }
    Ok(sess)
}

async fn session(State(app): State<Arc<App>>, headers: HeaderMap) -> Response {
    let v = match current(&app, &headers) {
        Some((_, s)) => json!({"user": s.user, "csrf": s.csrf}),
        None => json!({"user": null, "csrf": null, "users_configured": !app.users.is_empty()}),
    };
    harden(([(header::CACHE_CONTROL, "no-store")], Json(v)).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LoginForm {
    user: String,
    password: String,
}

async fn login(State(app): State<Arc<App>>, Json(form): Json<LoginForm>) -> Response {
    // argon2 costs tens of ms of CPU: off the async workers
    let app2 = Arc::clone(&app);
    let result = tokio::task::spawn_blocking(move || {
        let mut s = app2.sessions.lock().unwrap_or_else(|p| p.into_inner());
        s.login(&app2.users, &form.user, &form.password, Instant::now())
    })
    .await;
    match result {
        Ok(Ok((id, sess))) => {
            log::info!("hmi: {} logged in", sess.user);
            let cookie = format!("{COOKIE}={id}; HttpOnly; SameSite=Strict; Path=/");
            let mut r =
                Json(json!({"ok": true, "user": sess.user, "csrf": sess.csrf})).into_response();
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                r.headers_mut().insert(header::SET_COOKIE, v);
            }
            harden(r)
        }
        Ok(Err(LoginRefused::LockedOut)) => refuse(
            StatusCode::TOO_MANY_REQUESTS,
            "too many failed logins for this name: wait a minute",
        ),
        Ok(Err(LoginRefused::BadCredentials)) => {
            log::warn!("hmi: failed login");
            refuse(StatusCode::UNAUTHORIZED, "wrong user name or password")
        }
        Err(_) => refuse(StatusCode::INTERNAL_SERVER_ERROR, "login check failed"),
    }
}

/// `_body`: read, though unused, before the reply: a reply to a request whose body
/// is still arriving makes hyper close the connection, and the client's late body
/// then resets it, losing the reply (seen as "peer disconnected" in a test).
async fn logout(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    _body: axum::body::Bytes,
) -> Response {
    if let Some((id, _)) = current(&app, &headers) {
        app.sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .logout(&id);
    }
    let mut r = Json(json!({"ok": true})).into_response();
    r.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_static("vscreen_session=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"),
    );
    harden(r)
}

/// Sends `cmd` to the daemon for `user` (blocking socket I/O, off the async workers).
async fn forward(app: &Arc<App>, cmd: Command, user: String) -> Response {
    let app2 = Arc::clone(app);
    let what = cmd.name();
    let res = tokio::task::spawn_blocking(move || {
        client::request_for(&app2.socket, &cmd, Some(&user), app2.request_timeout)
    })
    .await;
    match res {
        Ok(Ok(Reply::Done { message })) => {
            harden(Json(json!({"ok": true, "message": message})).into_response())
        }
        Ok(Ok(Reply::Applied {
            message, warning, ..
        })) => harden(
            Json(json!({"ok": true, "message": message, "warning": warning})).into_response(),
        ),
        Ok(Ok(Reply::Refused { message, .. })) => refuse(
            StatusCode::CONFLICT,
            &format!("the daemon refused {what}: {message}"),
        ),
        Ok(Ok(other)) => refuse(
            StatusCode::BAD_GATEWAY,
            &format!("unexpected answer to {what}: {other:?}"),
        ),
        Ok(Err(e)) => refuse(StatusCode::BAD_GATEWAY, &e.to_string()),
        Err(_) => refuse(StatusCode::INTERNAL_SERVER_ERROR, "request task failed"),
    }
}

async fn command(
    State(app): State<Arc<App>>,
    axum::extract::Path(what): axum::extract::Path<String>,
    headers: HeaderMap,
    // read before the reply, as in `logout`
    _body: axum::body::Bytes,
) -> Response {
    let sess = match authorize_change(&app, &headers) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let cmd = match what.as_str() {
        "start" => Command::Start {},
        "stop" => Command::Stop {},
        "fault-reset" => Command::FaultReset {},
        _ => return refuse(StatusCode::NOT_FOUND, "unknown command"),
    };
    log::info!("hmi: {} asks {}", sess.user, cmd.name());
    forward(&app, cmd, sess.user).await
}

/// A profile file name in the profiles directory: `NAME.toml`, no path.
fn profile_path(dir: &Path, name: &str) -> Option<PathBuf> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && name.ends_with(".toml")
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
        && !name.starts_with('.');
    ok.then(|| dir.join(name))
}

/// Reads a profile as a file (no symlink, no FIFO, bounded).
fn read_profile(path: &Path) -> Result<String, String> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let meta = f
        .metadata()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if !meta.is_file() {
        return Err(format!("{}: not a regular file", path.display()));
    }
    if meta.len() > MAX_PROFILE_BYTES as u64 {
        return Err(format!(
            "{}: {} bytes, more than the {MAX_PROFILE_BYTES} a profile may have",
            path.display(),
            meta.len()
        ));
    }
    let mut s = String::new();
    f.take(MAX_PROFILE_BYTES as u64 + 1)
        .read_to_string(&mut s)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(s)
}

/// Checks a profile's text as `vscreen profile check` does: `Ok(summary)`
/// or the located error messages.
pub fn check_profile(config: &Path, file: &str, text: &str) -> Result<String, String> {
    if text.len() > MAX_PROFILE_BYTES {
        return Err(format!(
            "{file}: {} bytes, more than the {MAX_PROFILE_BYTES} a profile may have",
            text.len()
        ));
    }
    let ctx = crate::operator::cli::check_context(config).map_err(|e| format!("{e:#}"))?;
    parse_profile(file, text, &ctx.limits, ctx.model.as_ref(), &ctx.judge)
        .map(|c| c.summary())
        .map_err(|e| e.to_string())
}

async fn profiles(State(app): State<Arc<App>>) -> Response {
    let app2 = Arc::clone(&app);
    let list = tokio::task::spawn_blocking(move || {
        let mut out = Vec::new();
        let Ok(rd) = std::fs::read_dir(&app2.profiles_dir) else {
            return out;
        };
        let mut names: Vec<String> = rd
            .flatten()
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| profile_path(&app2.profiles_dir, n).is_some())
            .collect();
        names.sort();
        names.truncate(256);
        for n in names {
            let p = app2.profiles_dir.join(&n);
            let checked = read_profile(&p).and_then(|t| check_profile(&app2.config, &n, &t));
            out.push(match checked {
                Ok(summary) => json!({"name": n, "ok": true, "summary": summary}),
                Err(e) => json!({"name": n, "ok": false, "message": e}),
            });
        }
        out
    })
    .await
    .unwrap_or_default();
    harden(Json(json!({"dir": app.profiles_dir, "profiles": list})).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ApplyForm {
    /// A file of the profiles directory.
    #[serde(default)]
    name: Option<String>,
    /// Or an uploaded profile's text...
    #[serde(default)]
    toml: Option<String>,
    /// ... and its file name (for messages).
    #[serde(default)]
    file: Option<String>,
}

async fn apply(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    Json(form): Json<ApplyForm>,
) -> Response {
    let sess = match authorize_change(&app, &headers) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let (file, text) = match (form.name, form.toml) {
        (Some(name), None) => {
            let Some(p) = profile_path(&app.profiles_dir, &name) else {
                return refuse(
                    StatusCode::BAD_REQUEST,
                    &format!("{name:?} is not a profile file name (NAME.toml, no path)"),
                );
            };
            match read_profile(&p) {
                Ok(t) => (name, t),
                Err(e) => return refuse(StatusCode::BAD_REQUEST, &e),
            }
        }
        (None, Some(text)) => {
            let file = form
                .file
                .filter(|f| f.len() <= 128 && !f.contains(['/', '\n', '\0']))
                .unwrap_or_else(|| "uploaded.toml".into());
            (file, text)
        }
        _ => {
            return refuse(
                StatusCode::BAD_REQUEST,
                "give either `name` (a profile of the directory) or `toml` (an upload)",
            )
        }
    };
    // checked here first, as `profile check` does, so the operator sees every
    // located error; the daemon checks again against its own limits and model
    let config = app.config.clone();
    let (f2, t2) = (file.clone(), text.clone());
    let checked = tokio::task::spawn_blocking(move || check_profile(&config, &f2, &t2)).await;
    match checked {
        Ok(Ok(_)) => {}
        Ok(Err(msg)) => return refuse(StatusCode::UNPROCESSABLE_ENTITY, &msg),
        Err(_) => return refuse(StatusCode::INTERNAL_SERVER_ERROR, "check task failed"),
    }
    log::info!("hmi: {} applies profile {file}", sess.user);
    forward(
        &app,
        Command::ProfileApply {
            toml: text,
            file: Some(file),
        },
        sess.user,
    )
    .await
}

/// Serves `app` on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    app: Arc<App>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(
        listener,
        router(app).into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(shutdown)
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_names_cannot_leave_the_directory() {
        let d = Path::new("/etc/vscreen/profiles");
        assert!(profile_path(d, "speed-5hz.toml").is_some());
        for bad in [
            "../x.toml",
            "a/b.toml",
            ".hidden.toml",
            "x.txt",
            "",
            "a b.toml",
        ] {
            assert!(profile_path(d, bad).is_none(), "{bad}");
        }
    }

    #[test]
    fn the_session_cookie_is_found_among_others() {
        let mut h = HeaderMap::new();
        h.insert(
            header::COOKIE,
            HeaderValue::from_static("a=1; vscreen_session=abc; b=2"),
        );
        assert_eq!(cookie_session(&h).as_deref(), Some("abc"));
    }
}
