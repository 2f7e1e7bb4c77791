//! The live web map: one page (floor plan, devices, zones, tracks with their trails, occupancy,
//! node health) and the state it draws, served by the binary itself — no CDN, works offline.
//!
//! - `GET /` — the page (`web/index.html`, compiled in), with the state of the moment in it.
//! - `GET /state` — the latest frame: `{"map":…,"tracks":…,"zones":…,"nodes":…}`, each part the
//!   JSON of the matching `state/…` answer (docs/mesh-messages.md).
//! - `GET /events` — server-sent events: an `event: state` with each new frame (the daemon makes
//!   one every 100 ms).
//! - `GET /events/detail` — the same frames with a `detail` part: the particle clouds and the
//!   ellipses of the latest target paths ([`crate::core::Core::state_detail`]). The daemon
//!   builds it only while someone watches (the page's "particles and ellipses" switch, or
//!   `/?detail=1`, whose page already carries a frame with the detail).
//!
//! The daemon loop owns the core; it hands frames to the server through watch channels, so a
//! slow browser never holds the loop up and a new one gets the current frame at once.

use std::convert::Infallible;
use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use axum::extract::RawQuery;
use axum::http::header;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse};
use axum::routing::get;
use axum::Router;
use tokio::sync::watch;

/// The page.
pub const INDEX_HTML: &str = include_str!("web/index.html");

/// The page with `frame` as its initial state (drawn before the event stream connects). The
/// frame is JSON; `</` is escaped so it cannot close the script element.
pub fn page(frame: &str) -> String {
    INDEX_HTML.replacen("/*STATE*/null", &frame.replace("</", "<\\/"), 1)
}

/// What the daemon hands the server.
#[derive(Debug, Clone)]
pub struct Frames {
    /// The state JSON, every tick.
    pub state: watch::Receiver<String>,
    /// The state JSON with its `detail` part, every tick while `detail_viewers` > 0.
    pub detail: watch::Receiver<String>,
    /// How many event streams want the detail now.
    pub detail_viewers: Arc<AtomicUsize>,
}

/// Counts a detail stream while it lives.
struct Viewer(Arc<AtomicUsize>);
impl Viewer {
    fn new(count: &Arc<AtomicUsize>) -> Self {
        count.fetch_add(1, Ordering::Relaxed);
        Self(count.clone())
    }
}
impl Drop for Viewer {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Server-sent `state` events, one per change of `rx`; `viewer` lives as long as the stream.
fn events(
    rx: watch::Receiver<String>,
    viewer: Option<Viewer>,
) -> Sse<impl futures_util::Stream<Item = Result<Event, Infallible>>> {
    let stream = futures_util::stream::unfold((rx, viewer), |(mut rx, viewer)| async move {
        rx.changed().await.ok()?;
        let frame = rx.borrow_and_update().clone();
        Some((
            Ok::<_, Infallible>(Event::default().event("state").data(frame)),
            (rx, viewer),
        ))
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}

/// Serve the map on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    frames: Frames,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let Frames {
        state: frames,
        detail,
        detail_viewers,
    } = frames;
    let state_frames = frames.clone();
    let (page_detail, page_viewers) = (detail.clone(), detail_viewers.clone());
    let page_frames = frames.clone();
    let app = Router::new()
        .route(
            "/",
            get(move |RawQuery(query): RawQuery| {
                let state = page_frames.borrow().clone();
                let wants_detail = query
                    .as_deref()
                    .is_some_and(|q| q.split('&').any(|kv| kv == "detail=1"));
                let (mut detail_rx, viewers) = (page_detail.clone(), page_viewers.clone());
                async move {
                    // `/?detail=1` carries the detail from the start: ask the loop for it and
                    // wait (at most a second) for its next frame.
                    if wants_detail {
                        let _viewer = Viewer::new(&viewers);
                        let _ = tokio::time::timeout(
                            std::time::Duration::from_secs(1),
                            detail_rx.changed(),
                        )
                        .await;
                        let frame = detail_rx.borrow().clone();
                        if !frame.is_empty() {
                            return Html(page(&frame));
                        }
                    }
                    Html(page(&state))
                }
            }),
        )
        .route(
            "/state",
            get(move || {
                let frame = state_frames.borrow().clone();
                async move { ([(header::CONTENT_TYPE, "application/json")], frame).into_response() }
            }),
        )
        .route(
            "/events",
            get(move || {
                let rx = frames.clone();
                async move { events(rx, None) }
            }),
        )
        .route(
            "/events/detail",
            get(move || {
                let rx = detail.clone();
                let viewer = Viewer::new(&detail_viewers);
                async move { events(rx, Some(viewer)) }
            }),
        );
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_carries_the_state_and_cannot_be_broken_out_of() {
        let p = page(r#"{"map":{"site":"</script><b>x"}}"#);
        assert!(p.contains(r#"const initial = {"map":{"site":"<\/script><b>x"}};"#));
        assert_eq!(p.matches("</script>").count(), 1, "only the page's own");
    }
}
