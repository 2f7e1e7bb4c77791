//! The live web map as a person sees it: `fusion-service demo` serves it, headless Chromium
//! (Debian's `chromium`, installed by `.ci/run`) loads it, and the DOM shows the zone turning
//! occupied and the track moving; on request (`/?detail=1`) it draws the particle clouds and
//! the target paths' ellipses. Screenshots are kept as test artefacts in
//! `$CARGO_TARGET_TMPDIR/web-map.png` and `web-map-detail.png`.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use common::{free_port, Demo};

fn chromium() -> &'static str {
    for c in ["/usr/bin/chromium", "/usr/bin/chromium-browser"] {
        if std::path::Path::new(c).exists() {
            return c;
        }
    }
    panic!("headless Chromium is needed: `apt-get install chromium` (.ci/run does it)");
}

/// Chromium's DOM of `url` once it has loaded (the page draws the state it fetches at load;
/// the event stream is tested over HTTP below), or a screenshot.
fn dump(url: &str, screenshot: Option<&PathBuf>) -> String {
    let mut cmd = Command::new(chromium());
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--window-size=1100,650",
        "--timeout=5000",
    ]);
    match screenshot {
        Some(p) => cmd.arg(format!("--screenshot={}", p.display())),
        None => cmd.arg("--dump-dom"),
    };
    let out = cmd.arg(url).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The value of `attr` on each element of `class` in the dumped DOM.
fn attrs(dom: &str, class: &str, attr: &str) -> Vec<String> {
    dom.split("<")
        .filter(|tag| tag.contains(&format!("class=\"{class}\"")))
        .filter_map(|tag| {
            let key = format!("{attr}=\"");
            let start = tag.find(&key)? + key.len();
            Some(tag[start..].split('"').next()?.to_string())
        })
        .collect()
}

/// `GET path` on the web map: the status line and the body (read until `until` is in it, or
/// the connection closes).
fn get(port: u16, path: &str, until: impl Fn(&str) -> bool) -> (String, String) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut text = String::new();
    let mut buf = [0u8; 4096];
    while let Ok(n) = s.read(&mut buf) {
        if n == 0 {
            break;
        }
        text.push_str(&String::from_utf8_lossy(&buf[..n]));
        if until(&text) {
            break;
        }
    }
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    (head.lines().next().unwrap().to_string(), body.to_string())
}

fn body_attr(dom: &str, attr: &str) -> u32 {
    dom.split(&format!("{attr}=\""))
        .nth(1)
        .and_then(|s| s.split('"').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

#[test]
fn the_map_shows_the_room_turn_occupied_and_the_track_move() {
    let port = free_port();
    let mut demo = Demo::start(&["--web-port", &port.to_string()]);
    demo.wait_for("live map: ");
    let url = format!("http://127.0.0.1:{port}/");
    // Before anyone is seen (the filters warm up for about 6 s): both rooms vacant.
    let early = dump(&url, None);
    let zones = attrs(&early, "zone", "data-occupied");
    assert!(zones.iter().all(|o| o == "false"), "{zones:?}");

    demo.wait_for(": occupied, 1 person");
    let first = dump(&url, None);
    assert!(
        body_attr(&first, "data-frames") >= 1,
        "the page drew the state"
    );
    let occupied = attrs(&first, "zone", "data-occupied");
    assert_eq!(occupied.len(), 2, "two zones drawn: {first}");
    assert!(
        occupied.iter().any(|o| o == "true"),
        "a zone turned occupied"
    );
    assert_eq!(
        attrs(&first, "device", "data-device"),
        vec!["1", "2", "3", "4"]
    );
    // The robot vacuum's tag is drawn, in the home (how close to its path: tests/demo.rs).
    assert_eq!(attrs(&first, "tag", "data-tag"), vec!["9"], "{first}");
    let x: f64 = attrs(&first, "tag", "data-x")[0].parse().unwrap();
    let y: f64 = attrs(&first, "tag", "data-y")[0].parse().unwrap();
    assert!(
        (0.0..=8.0).contains(&x) && (0.0..=4.0).contains(&y),
        "tag at ({x}, {y})"
    );
    let p1 = (
        attrs(&first, "track", "data-x"),
        attrs(&first, "track", "data-y"),
    );
    assert!(!p1.0.is_empty(), "a track is drawn");
    // A while later the track is elsewhere: the walker walks.
    std::thread::sleep(Duration::from_secs(2));
    let second = dump(&url, None);
    let p2 = (
        attrs(&second, "track", "data-x"),
        attrs(&second, "track", "data-y"),
    );
    assert_ne!(p1, p2, "the track did not move");

    // The pushed updates: the event stream delivers new frames, ten a second.
    // The complete frames of a stream read so far (the last one may be cut short).
    let frames_of = |events: &str| -> Vec<serde_json::Value> {
        events
            .lines()
            .filter_map(|l| l.strip_prefix("data: "))
            .filter_map(|d| serde_json::from_str(d).ok())
            .collect()
    };
    // Time as the nodes' last messages give it: it moves on while people pause (a pausing
    // person's track may be gone from a frame). A loaded machine may deliver the messages of a
    // moment in one burst, so read until it has moved on (at most 50 frames, 5 s).
    let t = |f: &serde_json::Value| {
        f["nodes"]["nodes"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|n| n["last_seen"].as_f64())
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let moved_on = |frames: &[serde_json::Value]| {
        frames.len() >= 5 && t(&frames[frames.len() - 1]) > t(&frames[0])
    };
    let (status, events) = get(port, "/events", |text| {
        let frames = frames_of(text);
        frames.len() >= 50 || moved_on(&frames)
    });
    assert!(status.contains("200"), "{status}");
    let frames = frames_of(&events);
    assert!(frames.len() >= 5, "{events}");
    for f in &frames {
        for part in ["map", "tracks", "zones", "nodes"] {
            assert_eq!(f[part]["v"], 1, "{part}: {f}");
        }
    }
    assert!(
        moved_on(&frames),
        "frames move on in time: {:?}",
        frames.iter().map(t).collect::<Vec<_>>()
    );
    // The state behind the page, as plain JSON.
    let (status, body) = get(port, "/state", |_| false);
    assert!(status.contains("200"), "{status}");
    let state: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(state["map"]["devices"].as_array().unwrap().len(), 4);

    // On request, what the filters see: the detail stream carries the particle clouds and the
    // ellipses of the latest target paths, and the page draws them.
    let ellipses_in =
        |f: &serde_json::Value| f["detail"]["ellipses"].as_array().map_or(0, Vec::len);
    let tracked = |f: &serde_json::Value| {
        f["detail"]["particles"]
            .as_array()
            .is_some_and(|c| c.iter().any(|c| !c["track"].is_null()))
    };
    let complete = |f: &serde_json::Value| ellipses_in(f) >= 3 && tracked(f);
    // A channel has an ellipse only while its target paths come, and a track lives only while
    // they agree; the demo's people pause, so read until a frame shows three ellipses and a
    // track's cloud (at most 10 s of frames).
    let (status, events) = get(port, "/events/detail", |t| {
        let frames = frames_of(t);
        frames.len() >= 100 || (frames.len() >= 2 && frames.iter().any(complete))
    });
    assert!(status.contains("200"), "{status}");
    let detail = frames_of(&events);
    assert!(detail.len() >= 2, "{events}");
    let last = &detail
        .iter()
        .find(|f| complete(f))
        .unwrap_or_else(|| panic!("no frame with three ellipses and a track: {events}"))["detail"];
    assert_eq!(last["v"], 1, "{last}");
    let ellipses = last["ellipses"].as_array().unwrap();
    // Every ellipse has its foci at two radios of the map.
    let radios: Vec<[f64; 2]> = state["map"]["devices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| [d["x"].as_f64().unwrap(), d["y"].as_f64().unwrap()])
        .collect();
    let at_radio = |p: &serde_json::Value| {
        let p = [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()];
        radios
            .iter()
            .any(|r| (r[0] - p[0]).hypot(r[1] - p[1]) < 0.2)
    };
    assert!(ellipses
        .iter()
        .all(|e| at_radio(&e["a"]) && at_radio(&e["b"])));
    // The page draws the frame of the moment, and while the demo's person pauses that frame
    // may have no ellipse: a few tries.
    let mut drawn = (0, 0);
    for _ in 0..6 {
        let detailed = dump(&format!("{url}?detail=1"), None);
        drawn = (
            body_attr(&detailed, "data-ellipses"),
            body_attr(&detailed, "data-particles"),
        );
        if drawn.0 >= 1 && drawn.1 >= 10 {
            break;
        }
    }
    assert!(
        drawn.0 >= 1 && drawn.1 >= 10,
        "the page drew {} ellipses and {} particles",
        drawn.0,
        drawn.1
    );
    let png = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("web-map-detail.png");
    dump(&format!("{url}?detail=1"), Some(&png));

    let png = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("web-map.png");
    let _ = std::fs::remove_file(&png);
    dump(&url, Some(&png));
    let size = std::fs::metadata(&png).map(|m| m.len()).unwrap_or(0);
    assert!(
        size > 10_000,
        "screenshot {} has {size} bytes",
        png.display()
    );
    demo.interrupt();
}
