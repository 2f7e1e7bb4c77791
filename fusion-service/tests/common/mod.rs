//! What the tests that run `fusion-service` share: a run of the command to its end, a free
//! loopback port, the demo as a child process with its stdout as lines, waiting for a line,
//! stopping it; simulated vacuum captures (`vacuum`).

#![allow(dead_code, unreachable_pub)]

pub mod vacuum;

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

/// Run `fusion-service` with `args` to its end: whether it succeeded, its stdout, its stderr.
pub fn fusion(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A two-worker tokio runtime, for the tests' zenoh sessions.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The demo, running; killed when dropped.
pub struct Demo {
    child: Option<Child>,
    lines: Receiver<String>,
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
    /// Every line read so far.
    pub seen: Vec<String>,
}

impl Demo {
    /// `fusion-service demo ARGS…`.
    pub fn start(args: &[&str]) -> Demo {
        let mut child = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
            .arg("demo")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let mut err_pipe = child.stderr.take().unwrap();
        let stderr = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let sink = stderr.clone();
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = std::io::Read::read_to_string(&mut err_pipe, &mut text);
            if let Ok(mut s) = sink.lock() {
                *s = text;
            }
        });
        let (tx, lines) = std::sync::mpsc::channel();
        // A thread reads, so that a silent demo fails a test instead of hanging it, and the
        // demo never blocks on a full pipe.
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Demo {
            child: Some(child),
            lines,
            stderr,
            seen: Vec::new(),
        }
    }

    /// Wait, at most 40 s, for a line containing `want`; returns it.
    pub fn wait_for(&mut self, want: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(40);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(want) {
                        return line;
                    }
                }
                Err(_) => panic!(
                    "no {want:?} within 40 s; the demo said:\n{}",
                    self.seen.join("\n")
                ),
            }
        }
    }

    /// Send SIGINT (Ctrl-C) and wait, at most 5 s, for a clean exit; returns its stderr.
    pub fn interrupt(mut self) -> String {
        let mut child = self.child.take().unwrap();
        let sent = Command::new("kill")
            .args(["-INT", &child.id().to_string()])
            .status()
            .unwrap();
        assert!(sent.success());
        let t = Instant::now();
        loop {
            if let Some(s) = child.try_wait().unwrap() {
                assert!(s.success(), "exit status {s}");
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "still running 5 s after SIGINT"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        // The reader thread sees the pipe close with the process.
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(2) {
            if let Ok(s) = self.stderr.lock() {
                if !s.is_empty() {
                    return s.clone();
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        String::new()
    }

    /// Kill it (SIGKILL: no clean shutdown).
    pub fn kill(mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Demo {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
