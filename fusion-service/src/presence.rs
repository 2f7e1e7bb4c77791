//! Presence: which zones (rooms) are occupied, from the tracked people.
//!
//! A zone is a polygon on the floor, named after its room. It is occupied while a track is
//! inside it, and for `hold_s` after the last one left or faded — a person who stops walking
//! does not vanish at once. Its count is the number of tracks inside now. Every change of
//! occupancy or count is reported as an [`Occupancy`] message; [`Presence::snapshot`] gives all
//! zones for periodic publishing. Pure: times are passed in.

use cirrus_edge::sim::scene::point_in_polygon;
use cirrus_protocol::mesh::Occupancy;
use cirrus_protocol::Name;

/// One zone.
#[derive(Debug, Clone, PartialEq)]
pub struct Zone {
    /// Its name (a valid key chunk and MQTT level).
    pub name: Name,
    /// Its outline, metres, in order.
    pub polygon: Vec<[f64; 2]>,
}

/// A tracked person as presence sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Person {
    /// Position, metres.
    pub pos: [f64; 2],
}

#[derive(Debug, Clone)]
struct ZoneState {
    occupied: bool,
    count: u32,
    since: f64,
    last_seen: Option<f64>,
}

/// The zones and their state.
#[derive(Debug, Clone)]
pub struct Presence {
    zones: Vec<Zone>,
    hold_s: f64,
    state: Vec<ZoneState>,
}

impl Presence {
    /// Zones, all vacant since `t0`; `hold_s` seconds of hold after the last person left.
    pub fn new(zones: Vec<Zone>, hold_s: f64, t0: f64) -> Self {
        let state = zones
            .iter()
            .map(|_| ZoneState {
                occupied: false,
                count: 0,
                since: t0,
                last_seen: None,
            })
            .collect();
        Self {
            zones,
            hold_s: hold_s.max(0.0),
            state,
        }
    }

    /// The zones.
    pub fn zones(&self) -> &[Zone] {
        &self.zones
    }

    /// The people at time `t` (every live track); the zones whose occupancy or count changed.
    pub fn update(&mut self, t: f64, people: &[Person]) -> Vec<Occupancy> {
        let mut changes = Vec::new();
        for (zone, st) in self.zones.iter().zip(self.state.iter_mut()) {
            let count = people
                .iter()
                .filter(|p| point_in_polygon(p.pos, &zone.polygon))
                .count();
            let count = u32::try_from(count).unwrap_or(u32::MAX);
            if count > 0 {
                st.last_seen = Some(t);
            }
            let occupied = count > 0 || st.last_seen.is_some_and(|s| t - s < self.hold_s);
            if occupied != st.occupied {
                st.occupied = occupied;
                st.since = t;
            } else if count == st.count {
                continue;
            }
            st.count = count;
            changes.push(Occupancy {
                zone: zone.name.clone(),
                occupied: st.occupied,
                count,
                since: st.since,
            });
        }
        changes
    }

    /// Every zone's current state.
    pub fn snapshot(&self) -> Vec<Occupancy> {
        self.zones
            .iter()
            .zip(&self.state)
            .map(|(z, s)| Occupancy {
                zone: z.name.clone(),
                occupied: s.occupied,
                count: s.count,
                since: s.since,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn zones() -> Vec<Zone> {
        vec![
            // An L-shaped living room and a kitchen beside it.
            Zone {
                name: Name::new("living-room").unwrap(),
                polygon: vec![
                    [0.0, 0.0],
                    [4.0, 0.0],
                    [4.0, 2.0],
                    [2.0, 2.0],
                    [2.0, 4.0],
                    [0.0, 4.0],
                ],
            },
            Zone {
                name: Name::new("kitchen").unwrap(),
                polygon: vec![[4.0, 0.0], [7.0, 0.0], [7.0, 3.0], [4.0, 3.0]],
            },
        ]
    }

    fn at(x: f64, y: f64) -> Person {
        Person { pos: [x, y] }
    }

    #[test]
    fn entering_occupies_at_once_leaving_after_the_hold() {
        let mut p = Presence::new(zones(), 30.0, 0.0);
        assert!(p.update(1.0, &[]).is_empty());
        let c = p.update(2.0, &[at(1.0, 1.0)]);
        assert_eq!(c.len(), 1);
        assert_eq!(
            (c[0].zone.as_str(), c[0].occupied, c[0].count, c[0].since),
            ("living-room", true, 1, 2.0)
        );
        // Gone (walked out of the map, or faded): the count drops at once, occupancy holds.
        let c = p.update(10.0, &[]);
        assert_eq!((c[0].occupied, c[0].count, c[0].since), (true, 0, 2.0));
        assert!(
            p.update(31.9, &[]).is_empty(),
            "still within 30 s of the last sighting"
        );
        let c = p.update(32.0, &[]);
        assert_eq!((c[0].occupied, c[0].count, c[0].since), (false, 0, 32.0));
        assert!(p.update(40.0, &[]).is_empty());
    }

    #[test]
    fn counts_people_per_zone_and_respects_the_polygon() {
        let mut p = Presence::new(zones(), 10.0, 0.0);
        // (3, 3) is inside the L's bounding box but outside the L; (5, 1) is in the kitchen.
        let c = p.update(
            1.0,
            &[at(1.0, 3.0), at(0.5, 0.5), at(3.0, 3.0), at(5.0, 1.0)],
        );
        let by: Vec<(&str, u32)> = c.iter().map(|o| (o.zone.as_str(), o.count)).collect();
        assert_eq!(by, vec![("living-room", 2), ("kitchen", 1)]);
        // One walks from the living room into the kitchen.
        let c = p.update(2.0, &[at(1.0, 3.0), at(5.5, 1.0), at(5.0, 1.0)]);
        let by: Vec<(&str, bool, u32)> = c
            .iter()
            .map(|o| (o.zone.as_str(), o.occupied, o.count))
            .collect();
        assert_eq!(by, vec![("living-room", true, 1), ("kitchen", true, 2)]);
        let snap = p.snapshot();
        assert_eq!(snap.len(), 2);
        assert!(snap.iter().all(|o| o.occupied));
    }

    #[test]
    fn a_person_standing_still_stays_present() {
        // The tracker keeps a standing person's track (with the filter's still-person mode), so
        // presence sees them every update and never lets the hold run out.
        let mut p = Presence::new(zones(), 5.0, 0.0);
        p.update(0.0, &[at(6.0, 2.0)]);
        for k in 1..=600 {
            let c = p.update(f64::from(k) * 0.1, &[at(6.0, 2.0)]);
            assert!(c.is_empty(), "no change while they stand: {c:?}");
        }
    }
}
