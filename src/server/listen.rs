//! The accept loop: hyper's HTTP/1 per connection, with a deadline on request headers and a bound on
//! open connections that slow clients cannot use to lock fast ones out.
//!
//! - A client must send a request's headers within `header_read_timeout`, or its connection is
//!   closed: one that trickles a byte a second (slowloris) holds a connection for that long, not for
//!   ever. (axum's own `serve` sets no timer, so hyper applies no such deadline there.)
//! - At most `max_connections` are open. At the bound, the oldest connection that is not running a
//!   request (still sending its headers, or idle between keep-alive requests) is closed to make room,
//!   as nginx reuses idle keep-alive connections; so a flood of slow clients cannot keep a health
//!   probe waiting in the kernel's backlog. Only when every open connection is running a request does
//!   accepting wait for one to finish.
//! - On shutdown, accepting stops, idle connections close, and the call returns once the last
//!   request in flight has been answered (the caller bounds that wait with its shutdown deadline).

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use axum::body::Body;
use axum::response::{IntoResponse, Response};
use axum::Router;
use http_body_util::BodyExt;
use hyper::body::Incoming;
use hyper::service::Service;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Notify, Semaphore};

/// How many connections, and how long a client may take to send a request's headers.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConnectionLimits {
    pub(crate) max_connections: usize,
    pub(crate) header_read_timeout: Duration,
}

/// A connection's state as the evictor sees it: the number of requests it is running, or `EVICTED`.
const EVICTED: usize = usize::MAX;

struct OpenConnection {
    requests: Arc<AtomicUsize>,
    evict: Arc<Notify>,
}

/// The open connections by age (ids rise with accept order).
#[derive(Default)]
struct Registry {
    next_id: u64,
    open: BTreeMap<u64, OpenConnection>,
}

impl Registry {
    /// Marks the oldest connection that runs no request as evicted and tells it to close. Whether
    /// there was one.
    fn evict_oldest_idle(&mut self) -> bool {
        let victim = self.open.iter().find_map(|(id, c)| {
            c.requests
                .compare_exchange(0, EVICTED, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
                .then_some(*id)
        });
        match victim.and_then(|id| self.open.remove(&id)) {
            Some(c) => {
                c.evict.notify_one();
                true
            }
            None => false,
        }
    }
}

fn lock(registry: &Mutex<Registry>) -> MutexGuard<'_, Registry> {
    // The registry holds no invariant a panicking holder could break half-way.
    registry.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Serves `app` on `listener` until `shutdown` completes and the requests in flight are answered.
pub(crate) async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send,
) -> std::io::Result<()> {
    let max = limits.max_connections.clamp(1, Semaphore::MAX_PERMITS);
    let slots = Arc::new(Semaphore::new(max));
    let registry = Arc::new(Mutex::new(Registry::default()));
    let (stop, stopping) = watch::channel(false);
    tokio::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of file descriptors, or a connection reset before it was accepted: wait a
                    // little rather than spin (as axum's loop does), and go on.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let slot = match slots.clone().try_acquire_owned() {
            Ok(slot) => slot,
            Err(_) => {
                if !lock(&registry).evict_oldest_idle() {
                    tracing::debug!(max, "every connection is running a request: waiting for one to finish");
                }
                tokio::select! {
                    slot = slots.clone().acquire_owned() => match slot {
                        Ok(slot) => slot,
                        Err(_) => break, // never closed
                    },
                    _ = &mut shutdown => break,
                }
            }
        };
        let requests = Arc::new(AtomicUsize::new(0));
        let evict = Arc::new(Notify::new());
        let id = {
            let mut r = lock(&registry);
            let id = r.next_id;
            r.next_id += 1;
            r.open.insert(
                id,
                OpenConnection {
                    requests: requests.clone(),
                    evict: evict.clone(),
                },
            );
            id
        };
        let connection = Connection {
            app: app.clone(),
            requests,
            evict,
            header_read_timeout: limits.header_read_timeout,
        };
        let (registry, stopping) = (registry.clone(), stopping.clone());
        tokio::spawn(async move {
            connection.run(stream, stopping).await;
            lock(&registry).open.remove(&id);
            drop(slot);
        });
    }
    drop(listener);
    let _ = stop.send(true);
    // Every slot back means every connection has ended.
    let _ = slots.acquire_many(max as u32).await;
    Ok(())
}

struct Connection {
    app: Router,
    requests: Arc<AtomicUsize>,
    evict: Arc<Notify>,
    header_read_timeout: Duration,
}

impl Connection {
    async fn run(self, stream: TcpStream, mut stopping: watch::Receiver<bool>) {
        let service = Tracked {
            app: TowerToHyperService::new(self.app),
            requests: self.requests,
        };
        let mut builder = hyper::server::conn::http1::Builder::new();
        builder
            .timer(TokioTimer::new())
            .header_read_timeout(self.header_read_timeout);
        let conn = builder.serve_connection(TokioIo::new(stream), service).with_upgrades();
        tokio::pin!(conn);
        let mut draining = *stopping.borrow();
        if draining {
            conn.as_mut().graceful_shutdown();
        }
        loop {
            tokio::select! {
                done = conn.as_mut() => {
                    if let Err(e) = done {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                    return;
                }
                _ = self.evict.notified() => {
                    tracing::debug!("closing an idle connection to make room for a new one");
                    return;
                }
                changed = stopping.changed(), if !draining => {
                    draining = true;
                    if changed.is_ok() {
                        conn.as_mut().graceful_shutdown();
                    }
                }
            }
        }
    }
}

/// The router, counting the requests a connection is running: from the headers' arrival until the
/// response body has been sent (or dropped), so that only idle connections are evicted.
struct Tracked {
    app: TowerToHyperService<Router>,
    requests: Arc<AtomicUsize>,
}

/// One running request; dropping it ends the request's count.
struct Running(Arc<AtomicUsize>);

impl Running {
    /// None when the connection has just been evicted.
    fn start(requests: &Arc<AtomicUsize>) -> Option<Self> {
        requests
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n != EVICTED).then_some(n + 1))
            .ok()
            .map(|_| Self(requests.clone()))
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Service<hyper::Request<Incoming>> for Tracked {
    type Response = Response;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Response, Infallible>> + Send>>;

    fn call(&self, req: hyper::Request<Incoming>) -> Self::Future {
        let Some(running) = Running::start(&self.requests) else {
            // The connection is closing under this request; the answer is for form's sake.
            return Box::pin(async { Ok(axum::http::StatusCode::SERVICE_UNAVAILABLE.into_response()) });
        };
        let answer = self.app.call(req);
        Box::pin(async move {
            let response = answer.await?;
            Ok(response.map(|body| {
                Body::new(body.map_frame(move |frame| {
                    let _still_running = &running;
                    frame
                }))
            }))
        })
    }
}

/// Raises the soft limit on open files to the hard one (each connection is a descriptor), and
/// returns it; None where it cannot be read (off Unix, or the call fails).
pub(crate) fn raise_fd_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit / setrlimit read and write the one struct passed.
        unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
                return None;
            }
            if lim.rlim_cur < lim.rlim_max {
                let raised = libc::rlimit {
                    rlim_cur: lim.rlim_max,
                    rlim_max: lim.rlim_max,
                };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                    lim.rlim_cur = lim.rlim_max;
                }
            }
        }
        // rlim_t is u64 on Linux, but not everywhere.
        #[allow(clippy::useless_conversion)]
        u64::try_from(lim.rlim_cur).ok()
    }
    #[cfg(not(unix))]
    {
        None
    }
}
