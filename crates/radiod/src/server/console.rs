//! `radiod.v1.Console`: each Crazyflie's console text, one message per line.
//!
//! The backlog is each session's own (`SessionHandle::console_backlog`, kept from the
//! session's start, so lines printed before the server started are there too). A collector task
//! (started with the service) follows every session, including ones added at run time, and
//! republishes every new line on one service-wide `broadcast` of [`LINES_CAPACITY`]. Each
//! StreamConsole stream reads that broadcast through its own task into a drop-oldest [`stream`]
//! buffer.
//!
//! A stream whose names are all another federated host's is served by that host and its lines
//! brought here (`federation::stream`, "Console streams").
//!
//! # Queues
//! - A session's event `broadcast` → collector: a lagging collector loses the oldest events
//!   (logged); the session never waits.
//! - Collector → the service-wide `broadcast`: a stream task that lags loses the oldest lines
//!   and adds them to its stream's `dropped`.
//! - Stream task → client: [`CONSOLE_CAPACITY`] lines, drop-oldest, counted in `dropped`.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::SystemTime;

use radiod_api::v1 as pb;
use radiod_api::v1::console_server::Console;
use tokio::sync::broadcast::{self, error::RecvError};
use tonic::{Request, Response, Status};

use super::convert::resolve;
use super::fleet::timestamp;
use super::stream::{self, DropOldestStream};
use super::Api;
use crate::fleet::CfEvent;

/// Lines kept per Crazyflie for late joiners (the proto's 1000).
pub const BACKLOG_LINES: usize = crate::fleet::session::CONSOLE_BACKLOG;
/// Lines in flight between the collector and the stream tasks.
pub const LINES_CAPACITY: usize = 1024;
/// Lines buffered per stream.
pub const CONSOLE_CAPACITY: usize = 1024;

/// One console line.
#[derive(Debug, Clone)]
pub struct Line {
    pub cf: Arc<str>,
    pub at: SystemTime,
    pub text: Arc<str>,
}

#[derive(Debug, Clone)]
pub struct ConsoleService {
    api: Api,
    lines: broadcast::Sender<Line>,
}

impl ConsoleService {
    /// The service and its collector task (needs a tokio runtime; the task ends with the
    /// daemon).
    pub fn new(api: Api) -> ConsoleService {
        let (lines, _) = broadcast::channel(LINES_CAPACITY);
        let s = ConsoleService { api, lines };
        tokio::spawn(collect(s.clone()));
        s
    }

    fn backlog_of(&self, names: &[String], n: usize) -> Vec<Line> {
        let mut out = Vec::new();
        for name in names {
            let Ok(h) = self.api.daemon.session(name) else {
                continue;
            };
            let q = h.console_backlog();
            let cf: Arc<str> = name.as_str().into();
            out.extend(
                q.iter()
                    .skip(q.len().saturating_sub(n))
                    .map(|(at, text)| Line {
                        cf: Arc::clone(&cf),
                        at: *at,
                        text: text.as_str().into(),
                    }),
            );
        }
        out.sort_by_key(|l| l.at);
        out
    }
}

/// Follow every session: one small task per session, started as sessions appear.
async fn collect(s: ConsoleService) {
    let fleet = Arc::clone(s.api.daemon.fleet());
    let mut generation = fleet.generation();
    let shutdown = s.api.daemon.shutdown_token().clone();
    let mut followed: BTreeSet<String> = BTreeSet::new();
    loop {
        let live: BTreeSet<String> = fleet.names().into_iter().collect();
        followed.retain(|n| live.contains(n));
        for (name, h) in fleet.sessions() {
            if followed.insert(name.clone()) {
                tokio::spawn(follow(s.clone(), name, h.subscribe()));
            }
        }
        tokio::select! {
            () = shutdown.cancelled() => return,
            r = generation.changed() => if r.is_err() { return },
        }
    }
}

async fn follow(s: ConsoleService, name: String, mut events: broadcast::Receiver<CfEvent>) {
    let cf: Arc<str> = name.as_str().into();
    loop {
        match events.recv().await {
            Ok(CfEvent::Console { line, .. }) => {
                let l = Line {
                    cf: Arc::clone(&cf),
                    at: SystemTime::now(),
                    text: line.into(),
                };
                // No stream listening is fine.
                let _ = s.lines.send(l);
            }
            Ok(_) => {}
            Err(RecvError::Lagged(n)) => {
                tracing::warn!(cf = %name, lost = n, "console collector fell behind");
            }
            // The session is gone (removed, or a new one under the same name follows).
            Err(RecvError::Closed) => return,
        }
    }
}

fn stamp(m: &mut pb::StreamConsoleResponse, d: u64) {
    m.dropped = d;
}

fn message(l: &Line, backlog: bool) -> pb::StreamConsoleResponse {
    pb::StreamConsoleResponse {
        cf: l.cf.to_string(),
        line: l.text.to_string(),
        receive_time: Some(timestamp(l.at)),
        backlog,
        dropped: 0,
    }
}

/// A stream's selection: fixed names, or re-resolved as the fleet changes (`all`, groups).
#[derive(Debug, Clone)]
pub struct Selection {
    target: Option<pb::Target>,
    follow: bool,
    names: Vec<String>,
}

impl Selection {
    /// Resolve `target` (unset: all) with the stream rules of common.proto.
    pub fn new(api: &Api, target: Option<pb::Target>) -> Result<Selection, Status> {
        use pb::target::Selector;
        if target.as_ref().is_some_and(|t| t.selector.is_none()) {
            return Err(Status::invalid_argument(
                "target: set one of names, group or all (or leave target unset for all)",
            ));
        }
        let names = resolve(api, target.as_ref(), true)?;
        let follow = !matches!(
            target.as_ref().and_then(|t| t.selector.as_ref()),
            Some(Selector::Names(_))
        );
        Ok(Selection {
            target,
            follow,
            names,
        })
    }

    /// The names selected now (a group that became empty selects nothing).
    pub fn current(&mut self, api: &Api) -> &[String] {
        if self.follow {
            self.names = resolve(api, self.target.as_ref(), true).unwrap_or_default();
        }
        &self.names
    }
}

#[tonic::async_trait]
impl Console for ConsoleService {
    type StreamConsoleStream = DropOldestStream<pb::StreamConsoleResponse>;

    async fn stream_console(
        &self,
        request: Request<pb::StreamConsoleRequest>,
    ) -> Result<Response<Self::StreamConsoleStream>, Status> {
        // Counted first: a full server starts nothing (docs/api.md, "Limits").
        let permit = self.api.streams.acquire(request.remote_addr())?;
        // Another host's Crazyflies: served by that host, its lines brought here
        // (`federation::stream`).
        let target = request.get_ref().target.clone();
        if let Some((f, owner)) =
            crate::federation::stream::server_stream_owner(&self.api, &request, target.as_ref())?
        {
            let rx = f.forward_console(&owner, request.into_inner()).await?;
            return Ok(Response::new(rx.holding(permit)));
        }
        let r = request.into_inner();
        let backlog = usize::try_from(r.backlog_lines).unwrap_or(usize::MAX);
        if backlog > BACKLOG_LINES {
            return Err(Status::invalid_argument(format!(
                "backlog_lines: at most {BACKLOG_LINES}, got {}",
                r.backlog_lines
            )));
        }
        let mut selection = Selection::new(&self.api, r.target)?;
        let mut lines = self.lines.subscribe();
        let (tx, rx) = stream::channel(CONSOLE_CAPACITY, stamp);
        if backlog > 0 {
            for l in self.backlog_of(selection.current(&self.api), backlog) {
                tx.send(message(&l, true));
            }
        }
        let api = self.api.clone();
        tokio::spawn(async move {
            let shutdown = api.daemon.shutdown_token().clone();
            let mut generation = api.daemon.fleet().generation();
            let mut names: BTreeSet<String> = selection.current(&api).iter().cloned().collect();
            loop {
                tokio::select! {
                    () = shutdown.cancelled() => {
                        tx.fail(Status::unavailable("radiod is shutting down"));
                        return;
                    }
                    () = tx.cancelled() => return,
                    r = generation.changed() => {
                        if r.is_ok() {
                            names = selection.current(&api).iter().cloned().collect();
                        }
                    }
                    l = lines.recv() => match l {
                        Ok(l) => {
                            if names.contains(&*l.cf) && !tx.send(message(&l, false)) {
                                return;
                            }
                        }
                        Err(RecvError::Lagged(n)) => tx.count_dropped(n),
                        Err(RecvError::Closed) => return,
                    },
                }
            }
        });
        Ok(Response::new(rx.holding(permit)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use tokio_stream::StreamExt;

    /// A console reader that falls behind loses the oldest lines, is told how many, and
    /// nothing goes missing uncounted: what it reads plus what it is told it lost is what was
    /// printed.
    #[tokio::test(start_paused = true)]
    async fn a_console_reader_that_falls_behind_loses_the_oldest_lines_counted() {
        let dir = tempfile::tempdir().unwrap();
        let api = super::super::sim_api(1, dir.path()).await;
        let s = ConsoleService::new(api);
        let rx = s
            .stream_console(Request::new(pb::StreamConsoleRequest {
                target: None,
                backlog_lines: 0,
            }))
            .await
            .unwrap()
            .into_inner();
        const PRINTED: usize = 3 * CONSOLE_CAPACITY;
        let cf: Arc<str> = "cf1".into();
        for i in 0..PRINTED {
            let _ = s.lines.send(Line {
                cf: Arc::clone(&cf),
                at: SystemTime::now(),
                text: format!("line {i}").into(),
            });
            // Let the stream's task keep up with the broadcast now and then, so both of its
            // losses (the broadcast lagging, the stream's own buffer) are exercised.
            if i % 512 == 0 {
                tokio::task::yield_now().await;
            }
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
        let mut rx = rx;
        let mut got = Vec::new();
        while let Ok(Some(m)) = tokio::time::timeout(Duration::from_millis(10), rx.next()).await {
            got.push(m.unwrap());
        }
        assert_eq!(got.len(), CONSOLE_CAPACITY);
        let dropped = usize::try_from(got[0].dropped).unwrap();
        assert_eq!(got.len() + dropped, PRINTED, "dropped {dropped}");
        assert_eq!(got.last().unwrap().line, format!("line {}", PRINTED - 1));
        assert!(got.iter().all(|m| !m.backlog && m.cf == "cf1"));
    }
}
