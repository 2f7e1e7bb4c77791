//! The live web map: one page (floor plan, devices, zones, tracks with their trails, occupancy,
//! node health) and the state it draws, served by the binary itself — no CDN, works offline.
//!
//! - `GET /` — the page (`web/index.html`, compiled in), with the state of the moment in it.
//! - `GET /state` — the latest frame: `{"map":…,"tracks":…,"zones":…,"nodes":…}`, each part the
//!   JSON of the matching `state/…` answer (docs/mesh-messages.md).
//! - `GET /events` — server-sent events: an `event: state` with each new frame (the daemon makes
//!   one every 100 ms).
//!
//! The daemon loop owns the core; it hands frames to the server through a watch channel, so a
//! slow browser never holds the loop up and a new one gets the current frame at once.

use std::convert::Infallible;
use std::future::Future;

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

/// Serve the map on `listener` until `shutdown` resolves; `frames` carries the state JSON.
pub async fn serve(
    listener: tokio::net::TcpListener,
    frames: watch::Receiver<String>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let state_frames = frames.clone();
    let page_frames = frames.clone();
    let app = Router::new()
        .route(
            "/",
            get(move || {
                let page = page(&page_frames.borrow());
                async move { Html(page) }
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
                async move {
                    let stream = futures_util::stream::unfold(rx, |mut rx| async move {
                        rx.changed().await.ok()?;
                        let frame = rx.borrow_and_update().clone();
                        Some((
                            Ok::<_, Infallible>(Event::default().event("state").data(frame)),
                            rx,
                        ))
                    });
                    Sse::new(stream).keep_alive(KeepAlive::default())
                }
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
