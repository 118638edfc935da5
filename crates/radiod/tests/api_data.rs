//! The data services over real gRPC: Params, Log, Telemetry, Console and Recording, served
//! by a real-time daemon over `Config::sim(4)` on 127.0.0.1:0, called with tonic clients.
//!
//! Most tests share one server (started once, on its own runtime thread, so that a test's
//! runtime ending never stops it); each test keeps to its own Crazyflies or its own state
//! (cf3 for parameter writes, cf4 for the log budget, the recording for the recording test).
//! A second server whose radio loses every packet shows the CONNECTING and link-lost codes.
// They run the daemon over the in-process simulated air.
#![cfg(feature = "sim")]

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use radiod_api::v1 as pb;
use tonic::transport::Endpoint;
use tonic::Code;

use common::*;

/// The shared server's options: `Config::sim(4)` with quiet log blocks
/// ([`slow_log_blocks`]), and a token (the tests check that calls without it are refused).
fn options() -> ServerOptions {
    ServerOptions {
        token: Some("test-token".to_owned()),
        configure: slow_log_blocks,
        ..ServerOptions::default()
    }
}

/// The server most tests share (see [`options`]).
fn server() -> &'static TestServer {
    shared(options)
}

/// Small HTTP/2 windows, so that a client that does not read holds back the server quickly
/// (a slow consumer without waiting for 64 KiB).
fn small_windows(e: Endpoint) -> Endpoint {
    e.initial_stream_window_size(Some(2048))
        .initial_connection_window_size(Some(2048))
}

/// The first message (or status) of a server stream.
async fn first<T>(
    r: Result<tonic::Response<tonic::Streaming<T>>, tonic::Status>,
) -> Result<T, tonic::Status> {
    let mut s = r?.into_inner();
    match tokio::time::timeout(Duration::from_secs(10), s.message()).await {
        Ok(Ok(Some(m))) => Ok(m),
        Ok(Ok(None)) => Err(tonic::Status::internal("the stream ended empty")),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(tonic::Status::deadline_exceeded("no message within 10 s")),
    }
}

/// The code a server stream answers with: OK when its first message comes.
async fn first_code<T: std::fmt::Debug>(
    r: Result<tonic::Response<tonic::Streaming<T>>, tonic::Status>,
    what: &str,
) -> Code {
    code(first(r).await, what)
}

/// A GetParam request.
fn get(cf: &str, name: &str) -> pb::GetParamRequest {
    pb::GetParamRequest {
        cf: cf.into(),
        name: name.into(),
    }
}

fn int(v: i64) -> Option<pb::ParamValue> {
    Some(pb::ParamValue {
        kind: Some(pb::param_value::Kind::Integer(v)),
    })
}

fn real(v: f64) -> Option<pb::ParamValue> {
    Some(pb::ParamValue {
        kind: Some(pb::param_value::Kind::Real(v)),
    })
}

fn assign(name: &str, value: Option<pb::ParamValue>) -> pb::ParamAssignment {
    pb::ParamAssignment {
        name: name.into(),
        value,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn params_read_write_and_every_error() {
    let s = server();
    let _serial = serial().await;
    let mut c = pb::params_client::ParamsClient::new(s.authed().await);

    let toc = c
        .get_param_toc(pb::GetParamTocRequest { cf: "cf1".into() })
        .await
        .unwrap()
        .into_inner();
    let flash = toc.params.iter().find(|p| p.name == "cpu.flash").unwrap();
    assert!(flash.read_only);
    assert_eq!(flash.r#type, pb::ParamType::Uint16 as i32);
    assert_ne!(toc.crc, 0);

    let got = c
        .get_param(get("cf1", "hlCommander.vtoff"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.r#type, pb::ParamType::Float as i32);
    assert_eq!(got.value, real(0.5));

    // Writes need a lease covering the Crazyflie.
    let set = |cf: &str, lease: &str, a: pb::ParamAssignment| pb::SetParamRequest {
        cf: cf.into(),
        lease_id: lease.into(),
        assignment: Some(a),
    };
    assert_eq!(
        code(
            c.set_param(set("cf3", "", assign("hlCommander.vtoff", real(0.7))))
                .await,
            "a write without a lease"
        ),
        Code::PermissionDenied
    );
    let lease = s.lease(&["cf3"], "api_data test").await;
    let echoed = c
        .set_param(set("cf3", &lease, assign("hlCommander.vtoff", real(0.7))))
        .await
        .unwrap()
        .into_inner();
    // Rounded to f32 on the way.
    assert_eq!(echoed.value, real(f64::from(0.7f32)));
    let read_back = c
        .get_param(get("cf3", "hlCommander.vtoff"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(read_back.value, real(f64::from(0.7f32)));

    for (a, why) in [
        (assign("no.such", int(1)), "unknown name"),
        (assign("commander.enHighLevel", int(300)), "300 for a uint8"),
        (
            assign("commander.enHighLevel", real(1.5)),
            "a float for an integer",
        ),
        (assign("hlCommander.vtoff", real(f64::NAN)), "NaN"),
        (assign("cpu.flash", int(1)), "read-only"),
        (assign("commander.enHighLevel", None), "no value"),
    ] {
        let r = c.set_param(set("cf3", &lease, a)).await;
        assert_eq!(code(r, why), Code::InvalidArgument, "{why}");
    }
    assert_eq!(
        code(
            c.get_param(get("cf1", "no.such")).await,
            "an unknown parameter"
        ),
        Code::InvalidArgument
    );
    assert_eq!(
        code(
            c.get_param(get("cf9", "hlCommander.vtoff")).await,
            "an unknown Crazyflie"
        ),
        Code::NotFound
    );

    // SetParams: everything is checked before anything is written.
    let many = |target, a: Vec<pb::ParamAssignment>| pb::SetParamsRequest {
        target,
        lease_id: lease.clone(),
        assignments: a,
    };
    let r = c
        .set_params(many(
            Some(target(&["cf3"])),
            vec![
                assign("hlCommander.vland", real(0.3)),
                assign("commander.enHighLevel", int(256)),
            ],
        ))
        .await;
    assert_eq!(
        code(r, "a batch with an invalid value"),
        Code::InvalidArgument
    );
    let vland = c
        .get_param(get("cf3", "hlCommander.vland"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(vland.value, real(0.5), "nothing may be written");
    let done = c
        .set_params(many(
            Some(target(&["cf3"])),
            vec![
                assign("hlCommander.vland", real(0.25)),
                assign("commander.enHighLevel", int(0)),
            ],
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(done.names, vec!["cf3"]);
    let hl = c
        .get_param(get("cf3", "commander.enHighLevel"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(hl.value, int(0));
    // The lease covers cf3 only.
    assert_eq!(
        code(
            c.set_params(many(
                Some(target(&["cf2", "cf3"])),
                vec![assign("hlCommander.vland", real(0.25))]
            ))
            .await,
            "a lease that does not cover cf2"
        ),
        Code::PermissionDenied
    );
    assert_eq!(
        code(
            c.set_params(many(None, vec![assign("a.b", int(1))])).await,
            "no target"
        ),
        Code::InvalidArgument
    );
    assert_eq!(
        code(
            c.set_params(many(Some(target(&["cf3"])), vec![])).await,
            "no assignments"
        ),
        Code::InvalidArgument
    );
    assert_eq!(
        code(
            c.set_params(many(Some(target(&["nope"])), vec![assign("a.b", int(1))]))
                .await,
            "an unknown Crazyflie"
        ),
        Code::NotFound
    );

    // Without the token.
    let mut anon = pb::params_client::ParamsClient::new(s.channel().await);
    assert_eq!(
        code(
            anon.get_param_toc(pb::GetParamTocRequest { cf: "cf1".into() })
                .await,
            "without the token"
        ),
        Code::Unauthenticated
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connecting_and_lost_crazyflies_are_refused_with_their_codes() {
    let _serial = serial().await;
    // A radio that loses every packet: the Crazyflies stay CONNECTING, then become LOST.
    // A server of its own over plain `Config::sim(4)`, which does not wait for them to be Ready.
    let s = start_own(ServerOptions {
        ready: false,
        configure: |_| {},
        daemon: |d| d.sim.link.packet_loss = 1.0,
        ..options()
    });
    let mut params = pb::params_client::ParamsClient::new(s.authed().await);
    let mut log = pb::log_client::LogClient::new(s.authed().await);
    let toc = pb::GetParamTocRequest { cf: "cf1".into() };
    assert_eq!(
        code(
            params.get_param_toc(toc.clone()).await,
            "the param TOC of a connecting CF"
        ),
        Code::FailedPrecondition
    );
    assert_eq!(
        code(
            log.get_log_toc(pb::GetLogTocRequest { cf: "cf1".into() })
                .await,
            "the log TOC of a connecting CF"
        ),
        Code::FailedPrecondition
    );
    let sub = pb::SubscribeLogRequest {
        target: Some(target(&["cf1"])),
        variables: vec!["pm.vbat".into()],
        rate_hz: 10,
    };
    assert_eq!(
        first_code(
            log.subscribe_log(sub.clone()).await,
            "a log stream from a connecting CF"
        )
        .await,
        Code::FailedPrecondition
    );
    let h = s.daemon().session("cf1").unwrap();
    tokio::time::timeout(
        Duration::from_secs(20),
        h.wait_for(|st| st == radiod::fleet::SessionState::Lost),
    )
    .await
    .expect("cf1 never became Lost");
    assert_eq!(
        code(
            params.get_param_toc(toc).await,
            "the param TOC of a lost CF"
        ),
        Code::Unavailable
    );
    assert_eq!(
        code(
            params.get_param(get("cf1", "cpu.flash")).await,
            "a parameter of a lost CF"
        ),
        Code::Unavailable
    );
    assert_eq!(
        first_code(log.subscribe_log(sub).await, "a log stream from a lost CF").await,
        Code::Unavailable
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn log_toc_subscriptions_and_their_errors() {
    let s = server();
    let _serial = serial().await;
    let mut c = pb::log_client::LogClient::new(s.authed().await);
    let toc = c
        .get_log_toc(pb::GetLogTocRequest { cf: "cf2".into() })
        .await
        .unwrap()
        .into_inner();
    let vbat = toc.variables.iter().find(|v| v.name == "pm.vbat").unwrap();
    assert_eq!(vbat.r#type, pb::LogType::Float as i32);
    assert_eq!(
        code(
            c.get_log_toc(pb::GetLogTocRequest { cf: "x".into() }).await,
            "an unknown Crazyflie"
        ),
        Code::NotFound
    );

    let req = |target, vars: &[&str], rate_hz| pb::SubscribeLogRequest {
        target,
        variables: vars.iter().map(|v| (*v).to_owned()).collect(),
        rate_hz,
    };
    let sample = first(
        c.subscribe_log(req(
            Some(target(&["cf2"])),
            &["pm.vbat", "stateEstimate.z"],
            33,
        ))
        .await,
    )
    .await
    .unwrap();
    assert_eq!(sample.cf, "cf2");
    assert!((sample.rate_hz - 1000.0 / 30.0).abs() < 1e-9);
    let v = sample.values.get("pm.vbat").copied().unwrap();
    assert!(v > 3.0 && v < 4.3, "pm.vbat {v}");
    assert!(sample.values.contains_key("stateEstimate.z"));
    assert!(sample.receive_time.is_some());

    let seven_floats = [
        "stateEstimate.x",
        "stateEstimate.y",
        "stateEstimate.z",
        "stateEstimate.vx",
        "stateEstimate.vy",
        "stateEstimate.vz",
        "stateEstimate.qx",
    ];
    for (r, why) in [
        (req(Some(target(&["cf2"])), &[], 10), "no variables"),
        (
            req(Some(target(&["cf2"])), &["pm.vbat", "pm.vbat"], 10),
            "twice",
        ),
        (req(Some(target(&["cf2"])), &["pm.vbat"], 0), "rate 0"),
        (req(Some(target(&["cf2"])), &["pm.vbat"], 101), "rate 101"),
        (
            req(Some(target(&["cf2"])), &["no.such"], 10),
            "unknown variable",
        ),
        (req(Some(target(&["cf2"])), &seven_floats, 10), "28 bytes"),
        (req(None, &["pm.vbat"], 10), "no target"),
    ] {
        assert_eq!(
            first_code(c.subscribe_log(r).await, why).await,
            Code::InvalidArgument,
            "{why}"
        );
    }
    assert_eq!(
        code(
            first(
                c.subscribe_log(req(Some(target(&["cf9"])), &["pm.vbat"], 10))
                    .await
            )
            .await,
            "an unknown Crazyflie"
        ),
        Code::NotFound
    );
    assert_eq!(
        code(
            first(
                c.subscribe_log(req(Some(group("nobody")), &["pm.vbat"], 10))
                    .await
            )
            .await,
            "an unknown group"
        ),
        Code::NotFound
    );
    let mut anon = pb::log_client::LogClient::new(s.channel().await);
    assert_eq!(
        code(
            first(
                anon.subscribe_log(req(Some(target(&["cf2"])), &["pm.vbat"], 10))
                    .await
            )
            .await,
            "without the token"
        ),
        Code::Unauthenticated
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_log_budget_runs_out_cleanly_and_comes_back() {
    let s = server();
    let _serial = serial().await;
    let mut c = pb::log_client::LogClient::new(s.authed().await);
    // Startup holds three of cf4's sixteen blocks (the config's two and radiod.health);
    // thirteen streams of one different variable each (so no two share a block), at 1 Hz to
    // keep the air quiet, take the rest.
    let vars = [
        "pm.vbat",
        "stateEstimate.x",
        "stateEstimate.y",
        "stateEstimate.z",
        "stateEstimate.vx",
        "stateEstimate.vy",
        "stateEstimate.vz",
        "stateEstimate.roll",
        "stateEstimate.pitch",
        "stateEstimate.yaw",
        "stateEstimate.qx",
        "stateEstimate.qy",
        "stateEstimate.qz",
    ];
    let req = |v: &str| pb::SubscribeLogRequest {
        target: Some(target(&["cf4"])),
        variables: vec![v.to_owned()],
        rate_hz: 1,
    };
    let mut open = Vec::new();
    for v in vars {
        // The response (headers) comes once the block runs on the Crazyflie.
        open.push(c.subscribe_log(req(v)).await.unwrap().into_inner());
    }
    let e = c.subscribe_log(req("motor.m1")).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("0 of 16 blocks"), "{}", e.message());
    // The same variable at the same rate shares the running block: no new block needed.
    let shared = first(c.subscribe_log(req("pm.vbat")).await).await.unwrap();
    assert_eq!(shared.cf, "cf4");
    assert!(shared.values.contains_key("pm.vbat"));
    // Other Crazyflies have their own budget.
    let other = pb::SubscribeLogRequest {
        target: Some(target(&["cf1"])),
        ..req("motor.m1")
    };
    drop(c.subscribe_log(other).await.unwrap());
    // Ending a stream frees its block (asynchronously: the delete goes over the air).
    drop(open.pop());
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        match c.subscribe_log(req("motor.m1")).await {
            Ok(_) => break,
            Err(e) => {
                assert_eq!(e.code(), Code::ResourceExhausted);
                assert!(
                    std::time::Instant::now() < deadline,
                    "the block never came back"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
}

/// Read a stream of `dropped`-stamped messages for `window`, or until it has seen drops.
async fn read_for<T>(
    s: &mut tonic::Streaming<T>,
    window: Duration,
    dropped: impl Fn(&T) -> u64,
) -> (usize, u64) {
    let end = tokio::time::Instant::now() + window;
    let (mut n, mut d) = (0, 0);
    while let Ok(Ok(Some(m))) = tokio::time::timeout_at(end, s.message()).await {
        n += 1;
        d = d.max(dropped(&m));
    }
    (n, d)
}

/// Reads `fast` for `window`, then `slow` (opened over [`small_windows`] and not read
/// meanwhile) for half of it: the slow stream has dropped the oldest, the fast one lost no
/// `items` and read more. `context` is printed beside the counts.
async fn slow_drops_while_fast_keeps_up<T>(
    fast: &mut tonic::Streaming<T>,
    slow: &mut tonic::Streaming<T>,
    window: Duration,
    dropped: impl Fn(&T) -> u64 + Copy,
    items: &str,
    context: impl FnOnce() -> String,
) {
    let (fast_n, fast_dropped) = read_for(fast, window, dropped).await;
    let (slow_n, slow_dropped) = read_for(slow, window / 2, dropped).await;
    eprintln!(
        "fast {fast_n} (dropped {fast_dropped}), slow {slow_n} (dropped {slow_dropped}){}",
        context()
    );
    assert!(slow_dropped > 0, "the slow stream never dropped");
    assert_eq!(fast_dropped, 0, "the fast stream lost {items}");
    assert!(fast_n > slow_n, "fast {fast_n} vs slow {slow_n}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_log_consumer_loses_the_oldest_while_a_fast_one_keeps_up() {
    let _serial = serial().await;
    // A server of its own: 100 Hz on four Crazyflies is more than this simulated air
    // carries in real time (see `slow_log_blocks`), and the backlog it leaves in the vehicles'
    // TX queues must not reach the other tests.
    let s = start_own(options());
    let req = pb::SubscribeLogRequest {
        target: Some(all()),
        variables: vec!["stateEstimate.x".into(), "stateEstimate.y".into()],
        rate_hz: 100,
    };
    // All four Crazyflies, so that the slow client's buffer fills quickly.
    // Separate connections: HTTP/2 flow control is per connection too.
    let mut fast = pb::log_client::LogClient::new(s.authed().await)
        .subscribe_log(req.clone())
        .await
        .unwrap()
        .into_inner();
    let mut slow = pb::log_client::LogClient::new(s.authed_tuned(small_windows).await)
        .subscribe_log(req)
        .await
        .unwrap()
        .into_inner();
    // The slow client reads nothing for a while; the fast one reads everything meanwhile.
    let world = || {
        let stats = radiod::sim_fleet::world::lock(s.daemon().sim_world().unwrap()).stats();
        format!("; {stats:?}")
    };
    let window = Duration::from_secs(6);
    slow_drops_while_fast_keeps_up(
        &mut fast,
        &mut slow,
        window,
        |m| m.dropped,
        "samples",
        world,
    )
    .await;
    drop((fast, slow));
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn telemetry_streams_state_and_a_slow_consumer_drops_the_oldest() {
    let s = server();
    let _serial = serial().await;
    let mut c = pb::telemetry_client::TelemetryClient::new(s.authed().await);
    let batch = first(
        c.stream_state(pb::StreamStateRequest {
            target: None,
            rate_hz: 0,
        })
        .await,
    )
    .await
    .unwrap();
    let cfs: Vec<&str> = batch.states.iter().map(|st| st.cf.as_str()).collect();
    assert_eq!(cfs, ["cf1", "cf2", "cf3", "cf4"]);
    // Poses and estimates arrive shortly after startup; wait for a complete batch.
    let mut st = c
        .stream_state(pb::StreamStateRequest {
            target: Some(target(&["cf2"])),
            rate_hz: 20,
        })
        .await
        .unwrap()
        .into_inner();
    let full = loop {
        let b = tokio::time::timeout(Duration::from_secs(10), st.message())
            .await
            .expect("no batch")
            .unwrap()
            .unwrap();
        let x = b.states.first().cloned().unwrap();
        if x.pose.is_some() && x.attitude.is_some() && x.battery.is_some() && x.velocity.is_some() {
            break x;
        }
    };
    assert_eq!(full.cf, "cf2");
    assert_eq!(full.state, pb::FlightState::Ready as i32);
    let z = full.pose.unwrap().position.unwrap().z;
    assert!(z.abs() < 0.2, "on the ground, z up: {z}");
    assert!(full.pose_time.is_some() && full.link.is_some());
    assert!(full.setpoint.is_none(), "no setpoint on the ground");
    drop(st);

    let req = |target, rate_hz| pb::StreamStateRequest { target, rate_hz };
    let no_selector = Some(pb::Target { selector: None });
    for (r, want) in [
        (req(None, 101), Code::InvalidArgument),
        (req(no_selector, 10), Code::InvalidArgument),
        (req(Some(target(&["cf7"])), 10), Code::NotFound),
    ] {
        let r = c.stream_state(r).await;
        assert_eq!(first_code(r, "a bad state stream request").await, want);
    }
    let mut anon = pb::telemetry_client::TelemetryClient::new(s.channel().await);
    let r = anon.stream_state(req(None, 10)).await;
    assert_eq!(
        first_code(r, "without the token").await,
        Code::Unauthenticated
    );

    // Slow and fast consumers at 100 Hz on their own connections.
    let req = pb::StreamStateRequest {
        target: None,
        rate_hz: 100,
    };
    let mut fast = pb::telemetry_client::TelemetryClient::new(s.authed().await)
        .stream_state(req.clone())
        .await
        .unwrap()
        .into_inner();
    let mut slow = pb::telemetry_client::TelemetryClient::new(s.authed_tuned(small_windows).await)
        .stream_state(req)
        .await
        .unwrap()
        .into_inner();
    let window = Duration::from_secs(4);
    slow_drops_while_fast_keeps_up(
        &mut fast,
        &mut slow,
        window,
        |m| m.dropped,
        "batches",
        String::new,
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn console_lines_with_backlog_and_errors() {
    let s = server();
    let _serial = serial().await;
    let mut c = pb::console_client::ConsoleClient::new(s.authed().await);
    // The simulated firmware prints a banner when it boots; the backlog has kept it.
    let mut st = c
        .stream_console(pb::StreamConsoleRequest {
            target: Some(target(&["cf1"])),
            backlog_lines: 1000,
        })
        .await
        .unwrap()
        .into_inner();
    let line = tokio::time::timeout(Duration::from_secs(10), st.message())
        .await
        .expect("no console line")
        .unwrap()
        .unwrap();
    assert_eq!(line.cf, "cf1");
    assert!(line.line.contains("Crazyflie sim"), "{line:?}");
    assert!(line.backlog);
    let req = |target, backlog_lines| pb::StreamConsoleRequest {
        target,
        backlog_lines,
    };
    let no_selector = Some(pb::Target { selector: None });
    for (r, want) in [
        (req(None, 1001), Code::InvalidArgument),
        (req(no_selector, 0), Code::InvalidArgument),
        (req(Some(target(&["cf5"])), 0), Code::NotFound),
    ] {
        let r = c.stream_console(r).await;
        assert_eq!(first_code(r, "a bad console stream request").await, want);
    }
    let mut anon = pb::console_client::ConsoleClient::new(s.channel().await);
    let r = anon.stream_console(req(None, 0)).await;
    assert_eq!(
        first_code(r, "without the token").await,
        Code::Unauthenticated
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recording_start_mark_stop_and_the_file_reads_back() {
    let s = server();
    let _serial = serial().await;
    let mut c = pb::recording_client::RecordingClient::new(s.authed().await);
    assert_eq!(
        code(
            c.stop_recording(pb::StopRecordingRequest {}).await,
            "a stop with no recording"
        ),
        Code::FailedPrecondition
    );
    let mark = |label: &str| pb::AddMarkRequest {
        label: label.into(),
        note: String::new(),
    };
    assert_eq!(
        code(c.add_mark(mark("early")).await, "a mark with no recording"),
        Code::FailedPrecondition
    );
    let none = c
        .get_recording(pb::GetRecordingRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(none.recording.is_none());
    // A NUL and a 300-byte name used to return OK and `active: true` with no file, and the
    // next StopRecording failed INTERNAL.
    let long = format!("{}.mcap", "n".repeat(300));
    for bad in [
        "/abs.mcap",
        "../up.mcap",
        "x.txt",
        "nul\0.mcap",
        long.as_str(),
    ] {
        let r = c
            .start_recording(pb::StartRecordingRequest {
                path: bad.into(),
                metadata: Default::default(),
            })
            .await;
        assert_eq!(code(r, bad), Code::InvalidArgument, "{bad}");
        let now = c
            .get_recording(pb::GetRecordingRequest {})
            .await
            .unwrap()
            .into_inner();
        assert!(now.recording.is_none(), "{bad}: {now:?}");
    }
    for bad in [
        std::collections::HashMap::from([(String::new(), "v".to_owned())]),
        std::collections::HashMap::from([("k".to_owned(), "v".repeat(65 * 1024))]),
    ] {
        let r = c
            .start_recording(pb::StartRecordingRequest {
                path: "runs/bad-metadata.mcap".into(),
                metadata: bad,
            })
            .await;
        assert_eq!(code(r, "bad metadata"), Code::InvalidArgument);
    }
    let started = c
        .start_recording(pb::StartRecordingRequest {
            path: "runs/first.mcap".into(),
            metadata: std::collections::HashMap::from([
                ("operator".to_owned(), "ada".to_owned()),
                ("description".to_owned(), "z step, gains 2/0.5".to_owned()),
            ]),
        })
        .await
        .unwrap()
        .into_inner()
        .recording
        .unwrap();
    assert!(started.active);
    assert_eq!(started.path, "runs/first.mcap");
    assert_eq!(started.files, ["runs/first.mcap"]);
    assert_eq!(
        code(
            c.start_recording(pb::StartRecordingRequest {
                path: String::new(),
                metadata: Default::default(),
            })
            .await,
            "a second recording"
        ),
        Code::FailedPrecondition
    );
    assert_eq!(
        code(c.add_mark(mark("")).await, "an empty label"),
        Code::InvalidArgument
    );
    assert_eq!(
        code(c.add_mark(mark(&"x".repeat(257))).await, "a 257-byte label"),
        Code::InvalidArgument
    );
    tokio::time::sleep(Duration::from_millis(600)).await;
    let at = c
        .add_mark(pb::AddMarkRequest {
            label: "wind on".into(),
            note: "fan at 3".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(at.time.is_some());
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let running = c
        .get_recording(pb::GetRecordingRequest {})
        .await
        .unwrap()
        .into_inner()
        .recording
        .unwrap();
    assert!(running.active);
    assert_eq!(running.marks, 1);
    let stopped = c
        .stop_recording(pb::StopRecordingRequest {})
        .await
        .unwrap()
        .into_inner()
        .recording
        .unwrap();
    assert!(!stopped.active);
    assert_eq!(
        stopped.stop_reason,
        pb::RecordingStopReason::Requested as i32
    );
    assert!(stopped.messages > 0);
    let last = c
        .get_recording(pb::GetRecordingRequest {})
        .await
        .unwrap()
        .into_inner()
        .recording
        .unwrap();
    assert_eq!(last.path, "runs/first.mcap");
    // Two seconds stay in one file (a file lasts `split_after_s`, 300 s by default).
    assert_eq!(last.files, ["runs/first.mcap"]);
    assert!(!last.active);
    // The same file again is refused; the file is never overwritten.
    assert_eq!(
        code(
            c.start_recording(pb::StartRecordingRequest {
                path: "runs/first.mcap".into(),
                metadata: Default::default(),
            })
            .await,
            "the same file again"
        ),
        Code::AlreadyExists
    );

    let bytes = std::fs::read(s.dir.path().join("rec/runs/first.mcap")).unwrap();
    let mut topics = BTreeSet::new();
    let mut marks = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/marks" {
            marks.push(m.data.to_vec());
        }
        topics.insert(m.channel.topic.clone());
    }
    for t in [
        "/cf/cf1/pose",
        "/cf/cf2/log",
        "/cf/cf3/radio",
        "/marks",
        "/tf",
    ] {
        assert!(topics.contains(t), "no {t} in {topics:?}");
    }
    assert_eq!(marks.len(), 1);
    let summary = mcap::read::Summary::read(&bytes).unwrap().unwrap();
    let metadata: BTreeMap<String, BTreeMap<String, String>> = summary
        .metadata_indexes
        .iter()
        .map(|i| {
            let m = mcap::read::metadata(&bytes, i).unwrap();
            (m.name, m.metadata)
        })
        .collect();
    assert_eq!(metadata["experiment"]["operator"], "ada");
    assert_eq!(metadata["experiment"]["description"], "z step, gains 2/0.5");
    assert_eq!(metadata["radiod"]["version"], env!("CARGO_PKG_VERSION"));
    assert!(!s.dir.path().join("rec/runs/bad-metadata.mcap").exists());
    assert!(
        String::from_utf8_lossy(&marks[0]).contains("wind on: fan at 3"),
        "{marks:?}"
    );

    let mut anon = pb::recording_client::RecordingClient::new(s.channel().await);
    assert_eq!(
        code(
            anon.get_recording(pb::GetRecordingRequest {}).await,
            "without the token"
        ),
        Code::Unauthenticated
    );
}
