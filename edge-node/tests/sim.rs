//! The simulated radio against independent expectations: geometry, the physics of a walking
//! versus a standing person, the ALOHA formula, configured range statistics, determinism, and
//! the scene files.

use std::f64::consts::PI;
use std::path::PathBuf;

use cirrus_edge::sim::channel::{self, PathKind, C_M_PER_NS};
use cirrus_edge::sim::scene::{Device, PersonKind, PersonSpec, Posture, Scene};
use cirrus_edge::sim::{Event, Simulator};
use cirrus_protocol::capture::CirRecord;
use cirrus_protocol::DeviceId;

fn scenes_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes")
}

fn load(name: &str) -> Scene {
    Scene::from_toml_str(&std::fs::read_to_string(scenes_dir().join(name)).unwrap()).unwrap()
}

/// Two radios 4 m apart across a 5 m × 5 m room; nobody in it; ranging off.
fn pair() -> Scene {
    Scene::from_toml_str(
        r#"
        seed = 7
        [room]
        size = [5.0, 5.0]
        [ranging]
        rate_hz = 0.0
        [[device]]
        id = 1
        pos = [0.5, 2.0, 1.2]
        [[device]]
        id = 2
        pos = [4.5, 2.0, 1.2]
        "#,
    )
    .unwrap()
}

fn events(sim: &mut Simulator, until: f64) -> Vec<Event> {
    let mut out = Vec::new();
    sim.run_until(until, &mut |e| out.push(e));
    out
}

/// Every range among `events`, metres.
fn ranges(events: &[Event]) -> Vec<f64> {
    events
        .iter()
        .filter_map(|e| {
            if let Event::Range(r) = e {
                Some(r.range_m)
            } else {
                None
            }
        })
        .collect()
}

fn cirs(events: &[Event], rx: u16, tx: u16) -> Vec<CirRecord> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Cir(c) if c.rx == DeviceId(rx) && c.tx == DeviceId(tx) => Some(c.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn every_example_scene_parses_and_round_trips() {
    let mut names: Vec<String> = std::fs::read_dir(scenes_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".toml"))
        .collect();
    names.sort();
    assert!(names.len() >= 5, "{names:?}");
    for n in &names {
        let s = load(n);
        let back = Scene::from_toml_str(&s.to_toml_string()).unwrap_or_else(|e| panic!("{n}: {e}"));
        assert_eq!(back, s, "{n}");
    }
}

#[test]
fn the_six_radio_two_person_flat_differs_from_the_four_radio_one_by_its_two_radios_alone() {
    // docs/fusion.md compares the two as the same room, clutter, people and walks.
    let four = load("two-people.toml");
    let mut six = load("two-people-six-devices.toml");
    assert_eq!(six.devices.len(), four.devices.len() + 2);
    six.devices.truncate(four.devices.len());
    assert_eq!(six, four);
}

#[test]
fn bad_scenes_name_the_key() {
    let base = "[room]\nsize = [4.0, 4.0]\n[[device]]\nid = 1\npos = [1.0, 1.0, 1.0]\n[[device]]\nid = 2\npos = [3.0, 1.0, 1.0]\n";
    // A typo is refused, not defaulted.
    let e = Scene::from_toml_str(&format!("sede = 3\n{base}"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("sede"), "{e}");
    let e = Scene::from_toml_str(&base.replace("[3.0, 1.0, 1.0]", "[9.0, 1.0, 1.0]"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("device[1].pos"), "{e}");
    let e = Scene::from_toml_str(&format!("{base}[radio]\npreamble_symbols = 100\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("radio.preamble_symbols"), "{e}");
    let e = Scene::from_toml_str(&format!("{base}[[person]]\nid = \"x\"\nkind = \"still\"\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("person[0].pos"), "{e}");
    // A hand-held tag needs a path of three control points, and an IMU rate.
    let tag = "[[tag]]\nid = 9\nmotion = \"hand-held\"\nwaypoints = [[1.0, 1.0], [2.0, 2.0], [3.0, 1.0]]\n";
    assert!(Scene::from_toml_str(&format!("{base}{tag}")).is_ok());
    let e = Scene::from_toml_str(&format!("{base}{}", tag.replace(", [3.0, 1.0]]", "]")))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("tag[0].waypoints") && e.contains("3 control points"),
        "{e}"
    );
    let e = Scene::from_toml_str(&format!("{base}{tag}imu_hz = 0.0\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("tag[0]") && e.contains("imu_hz"), "{e}");
    let e = Scene::from_toml_str(&format!("{base}{}", tag.replace("hand-held", "handheld")))
        .unwrap_err()
        .to_string();
    assert!(e.contains("handheld"), "{e}");
    // Raised and lowered: within the room, and only by hand.
    assert!(
        Scene::from_toml_str(&format!("{base}{tag}height = 1.0\nheight_swing_m = 0.5\n")).is_ok()
    );
    for swing in [
        "height = 1.0\nheight_swing_m = 1.6\n",
        "height = 0.3\nheight_swing_m = 0.3\n",
    ] {
        let e = Scene::from_toml_str(&format!("{base}{tag}{swing}"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tag[0].height_swing_m") && e.contains("ceiling"),
            "{e}"
        );
    }
    let robot = tag.replace("motion = \"hand-held\"\n", "");
    let e = Scene::from_toml_str(&format!("{base}{robot}height_swing_m = 0.2\n"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("tag[0].height_swing_m") && e.contains("hand-held"),
        "{e}"
    );
    // A flying tag tilts along its thrust, not by `tilt_rad`; it is checked as a hand-held one.
    let flying = tag.replace("hand-held", "flying");
    assert!(Scene::from_toml_str(&format!(
        "{base}{flying}height = 1.0
height_swing_m = 0.4
"
    ))
    .is_ok());
    let e = Scene::from_toml_str(&format!(
        "{base}{flying}tilt_rad = 0.2
"
    ))
    .unwrap_err()
    .to_string();
    assert!(e.contains("tag[0].tilt_rad") && e.contains("thrust"), "{e}");
    let e = Scene::from_toml_str(&format!(
        "{base}{flying}imu_hz = 0.0
"
    ))
    .unwrap_err()
    .to_string();
    assert!(e.contains("tag[0]") && e.contains("imu_hz"), "{e}");
}

#[test]
fn path_geometry() {
    let s = pair();
    let room = channel::Room::new(&s.room, s.radio.carrier_ghz());
    let (a, b) = ([0.5, 2.0, 1.2], [4.5, 2.0, 1.2]);
    let mut paths = Vec::new();
    room.static_paths(a, b, &mut paths);
    let delay = |m: f64| m / C_M_PER_NS;
    // Direct: 4 m.
    assert!((paths[0].delay_ns - delay(4.0)).abs() < 1e-9);
    assert_eq!(paths[0].kind, PathKind::Direct);
    // Floor image: the transmitter mirrored to z = −1.2: √(4² + 2.4²).
    assert!((paths[1].delay_ns - delay((16.0f64 + 2.4 * 2.4).sqrt())).abs() < 1e-9);
    // Ceiling (2.5 m): mirrored to z = 3.8, 2.6 above the receiver.
    assert!((paths[2].delay_ns - delay((16.0f64 + 2.6 * 2.6).sqrt())).abs() < 1e-9);
    // Walls y = 0 and y = 5 mirror to y = −2 and y = 8: √(4² + 4²) and √(4² + 6²); the walls
    // x = 0 and x = 5 (behind the radios) reflect along the baseline: 0.5 + 4.5 + ... = 5 m
    // and 0.5 + 0.5 + 4 = 5 m.
    let mut walls: Vec<f64> = paths[3..].iter().map(|p| p.delay_ns * C_M_PER_NS).collect();
    walls.sort_by(f64::total_cmp);
    let mut expected = [32f64.sqrt(), 52f64.sqrt(), 5.0, 5.0];
    expected.sort_by(f64::total_cmp);
    assert_eq!(walls.len(), 4);
    for (w, e) in walls.iter().zip(expected) {
        assert!((w - e).abs() < 1e-9, "{walls:?} vs {expected:?}");
    }
    // A scatterer: its excess delay is the ellipse of thesis eq. 5.1.
    let p = [2.5, 4.0, 1.2];
    let sp = room.scatter_path(a, b, p, 0.1, PathKind::Clutter);
    let excess = sp.delay_ns - paths[0].delay_ns;
    let ellipse = (2.0 * (4.0f64 + 4.0).sqrt() - 4.0) / C_M_PER_NS;
    assert!((excess - ellipse).abs() < 1e-9);
    // Amplitudes fall with distance: 1/d for the direct path, ρ/(d₁d₂) for the scatterer.
    assert!((paths[0].gain.norm() - 0.25).abs() < 1e-12);
    assert!((sp.gain.norm() - 0.1 / 8.0).abs() < 1e-12);
}

#[test]
fn body_on_the_line_of_sight_shadows_it() {
    let (a, b) = ([0.5, 2.0, 1.2], [4.5, 2.0, 1.2]);
    assert!((channel::shadowing(a, b, [2.5, 2.0], 0.22, 1.8) - 1.0).abs() < 1e-12);
    assert!(channel::shadowing(a, b, [2.5, 2.5], 0.22, 1.8) < 0.01);
    // Behind a radio, or lower than the line: no shadow.
    assert_eq!(channel::shadowing(a, b, [5.0, 2.0], 0.22, 1.8), 0.0);
    assert_eq!(channel::shadowing(a, b, [2.5, 2.0], 0.22, 1.0), 0.0);
}

fn with_person(mut s: Scene, p: PersonSpec) -> Scene {
    s.people.push(p);
    s
}

fn person(kind: PersonKind) -> PersonSpec {
    PersonSpec {
        id: "p".into(),
        kind,
        speed: 0.8,
        pause_s: [0.0, 0.0],
        start: None,
        waypoints: vec![],
        pos: None,
        posture: Posture::Standing,
        tag: None,
    }
}

/// Variance of the CIR magnitude across CIRs, in 0.25 ns bins of delay after the reported
/// first path. CIRs with a short accumulation (collisions) are left out, as the edge node's
/// outlier rule 1 would.
fn variance_profile(cirs: &[CirRecord]) -> Vec<f64> {
    let ts = cirrus_protocol::DW1000_SAMPLE_PERIOD_NS;
    let bins = 160;
    let (mut sum, mut sum2, mut n) = (vec![0.0; bins], vec![0.0; bins], vec![0.0; bins]);
    for c in cirs.iter().filter(|c| c.rxpacc >= 64) {
        let fp = c.fp_index.to_samples();
        for (k, z) in c.samples.iter().enumerate() {
            let tau = (f64::from(c.first_index) + k as f64 - fp) * ts;
            if (0.0..40.0).contains(&tau) {
                let m = f64::from(z.norm_sqr()).sqrt();
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let i = (tau / 0.25) as usize;
                sum[i] += m;
                sum2[i] += m * m;
                n[i] += 1.0;
            }
        }
    }
    (0..bins)
        .map(|i| {
            if n[i] > 1.0 {
                sum2[i] / n[i] - (sum[i] / n[i]).powi(2)
            } else {
                0.0
            }
        })
        .collect()
}

#[test]
fn a_walking_person_raises_variance_at_their_delay_a_standing_one_barely() {
    // Radios at (0.5, 2) and (4.5, 2); the person paces between (2.5, 4.0) and (2.5, 4.4):
    // excess delay (2·√(2² + d²) − 4)/c = 5.5 … 7.5 ns, seen 2σ of the pulse (1.6 ns) after
    // the first-path index, where the direct pulse peaks: 7.1 … 9.1 ns.
    let mut walker = person(PersonKind::Path);
    walker.waypoints = vec![[2.5, 4.0], [2.5, 4.4]];
    let mut still = person(PersonKind::Still);
    still.pos = Some([2.5, 4.2]);
    let profile = |s: Scene| {
        let mut sim = Simulator::new(s).unwrap();
        let ev = events(&mut sim, 6.0);
        variance_profile(&cirs(&ev, 2, 1))
    };
    let walking = profile(with_person(pair(), walker));
    let standing = profile(with_person(pair(), still));
    // The static room (direct pulse, wall and floor echoes sampled at random sub-sample
    // offsets) gives both the same variance; what walking adds peaks at the person's delay.
    let added: Vec<f64> = walking.iter().zip(&standing).map(|(w, s)| w - s).collect();
    let (peak_bin, _) = added
        .iter()
        .enumerate()
        .skip(16)
        .fold((0, f64::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
    let peak_ns = peak_bin as f64 * 0.25;
    assert!(
        (6.5..=10.0).contains(&peak_ns),
        "added variance peaks at {peak_ns} ns: {added:?}"
    );
    // In the person's band walking raises the variance well above standing.
    let band = |p: &[f64]| p[28..37].iter().sum::<f64>();
    assert!(
        band(&walking) > 3.0 * band(&standing),
        "walking {} vs standing {}",
        band(&walking),
        band(&standing)
    );
    // Far from every echo (30–38 ns) both are receiver noise alone.
    let tail = |p: &[f64]| p[120..152].iter().sum::<f64>() / 32.0;
    assert!((tail(&walking) / tail(&standing) - 1.0).abs() < 0.3);
}

#[test]
fn collision_rate_matches_the_aloha_formula() {
    // Pure ALOHA: a frame of air time T is hit when any of the other N − 1 devices starts within
    // ±T of it: P = 1 − exp(−2T·(N − 1)·λ). The receiver's own frames (half duplex) make it deaf
    // with P = 1 − exp(−2T·λ).
    let mut s = load("empty-room.toml");
    s.ranging.rate_hz = 0.0;
    let mut sim = Simulator::new(s.clone()).unwrap();
    events(&mut sim, 15.0);
    let st = sim.stats();
    let t = s.radio.frame_seconds();
    let lambda = s.radio.rate_hz;
    let n = s.devices.len() as f64;
    let expected = 1.0 - (-2.0 * t * (n - 1.0) * lambda).exp();
    let measured = st.overlapped as f64 / st.receptions as f64;
    assert!(
        (measured / expected - 1.0).abs() < 0.05,
        "overlap {measured:.4} vs ALOHA {expected:.4}"
    );
    let busy = st.lost_receiver_busy as f64 / st.receptions as f64;
    let busy_expected = 1.0 - (-2.0 * t * lambda).exp();
    assert!(
        (busy / busy_expected - 1.0).abs() < 0.08,
        "receiver busy {busy:.4} vs {busy_expected:.4}"
    );
    // Every reception is accounted for.
    assert_eq!(
        st.cirs + st.lost_collision + st.lost_receiver_busy,
        st.receptions
    );
    // With unequal rates each sender's frames see the others' total rate: device 1 at 400 Hz,
    // the others at 188 Hz.
    let mut uneven = s.clone();
    uneven.devices[0].rate_hz = Some(400.0);
    let mut sim = Simulator::new(uneven).unwrap();
    let ev = events(&mut sim, 10.0);
    let count = |tx: u16| {
        ev.iter()
            .filter(|e| matches!(e, Event::Cir(c) if c.tx == DeviceId(tx)))
            .count() as f64
    };
    let ratio = count(1) / count(2);
    assert!(
        (1.9..2.5).contains(&ratio),
        "device 1 heard {ratio:.2}× as often as device 2"
    );
    let overall = sim.stats().overlapped as f64 / sim.stats().receptions as f64;
    let w1 = 400.0 / (400.0 + 3.0 * lambda);
    let mix = w1 * (1.0 - (-2.0 * t * 3.0 * lambda).exp())
        + (1.0 - w1) * (1.0 - (-2.0 * t * (400.0 + 2.0 * lambda)).exp());
    assert!(
        (overall / mix - 1.0).abs() < 0.06,
        "overlap {overall:.4} vs {mix:.4}"
    );
    // Corrupted receptions are there and carry a short accumulation (outlier rule 1).
    let ev = events(&mut Simulator::new(s.clone()).unwrap(), 3.0);
    let short = ev.iter().filter(|e| matches!(e, Event::Cir(c) if f64::from(c.rxpacc) < 0.5 * f64::from(s.radio.preamble_symbols))).count();
    assert!(short > 0);
}

#[test]
fn ranges_have_the_configured_statistics() {
    // Antenna delays 0.4 + 0.6 ns bias every range by c·(0.4 + 0.6)/2 ns = 0.1499 m; clocks
    // 25 ppm apart must not matter (DS-TWR cancels drift); noise 3 cm.
    let mut s = pair();
    s.ranging.rate_hz = 20.0;
    s.ranging.std_m = 0.03;
    s.radio.rate_hz = 0.0;
    s.devices = vec![
        Device {
            id: 1,
            pos: [0.5, 2.0, 1.2],
            antenna_delay_ns: 0.4,
            clock_ppm: 15.0,
            surveyed: false,
            attitude_deg: None,
            rate_hz: None,
        },
        Device {
            id: 2,
            pos: [4.5, 2.0, 1.2],
            antenna_delay_ns: 0.6,
            clock_ppm: -10.0,
            surveyed: false,
            attitude_deg: None,
            rate_hz: None,
        },
    ];
    let r = ranges(&events(&mut Simulator::new(s).unwrap(), 30.0));
    assert!(r.len() > 550, "{}", r.len());
    let mean = r.iter().sum::<f64>() / r.len() as f64;
    let std = (r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (r.len() - 1) as f64).sqrt();
    let bias = 0.5 * C_M_PER_NS;
    assert!(
        (mean - (4.0 + bias)).abs() < 0.005,
        "mean {mean}, expected {}",
        4.0 + bias
    );
    assert!((std / 0.03 - 1.0).abs() < 0.15, "std {std}");
}

#[test]
fn a_directional_anchor_biases_its_ranges_by_the_direction_in_its_own_frame() {
    // Device 2 is 4 m along +x from device 1, at its height. Facing it (yaw 0) device 1's
    // antenna sees it on its boresight: 0.05·cos 0 = +5 cm. Turned by yaw 45°, it sees it at
    // azimuth −45°: 0.05·cos(−180°) + 0.03·sin(−90°) = −8 cm. Tipped down by 30° (pitch), 30°
    // above its boresight: 0.05 + 0.03·sin 90° = +8 cm.
    let mut s = pair();
    s.ranging.rate_hz = 20.0;
    s.ranging.std_m = 0.01;
    s.radio.rate_hz = 0.0;
    for d in &mut s.devices {
        d.antenna_delay_ns = 0.0;
        d.surveyed = true;
    }
    let mean = |s: Scene| {
        let r = ranges(&events(&mut Simulator::new(s).unwrap(), 20.0));
        r.iter().sum::<f64>() / r.len() as f64
    };
    let d = s.devices[1].pos[0] - s.devices[0].pos[0];
    assert!((mean(s.clone()) - d).abs() < 0.003);
    for (pitch, yaw, bias) in [(0.0, 0.0, 0.05), (0.0, 45.0, -0.08), (30.0, 0.0, 0.08)] {
        let mut turned = s.clone();
        turned.devices[0].attitude_deg = Some([0.0, pitch, yaw]);
        let got = mean(turned.clone()) - d;
        assert!(
            (got - bias).abs() < 0.003,
            "pitch {pitch}, yaw {yaw}: {got}"
        );
        // The header gives the surveyed attitude, in radians.
        let h = turned.capture_header().unwrap();
        assert_eq!(
            h.devices[0].attitude,
            Some([0.0, f64::to_radians(pitch), f64::to_radians(yaw)])
        );
        assert_eq!(h.devices[1].attitude, None);
    }
    let mut bad = s.clone();
    bad.devices[0].attitude_deg = Some([0.0, f64::NAN, 0.0]);
    assert!(Simulator::new(bad).is_err());
}

#[test]
fn a_body_on_the_line_of_sight_lengthens_the_range() {
    let mut s = pair();
    s.ranging.rate_hz = 20.0;
    s.radio.rate_hz = 0.0;
    let mean = |s: Scene| {
        let r = ranges(&events(&mut Simulator::new(s).unwrap(), 10.0));
        r.iter().sum::<f64>() / r.len() as f64
    };
    let mut blocker = person(PersonKind::Still);
    blocker.pos = Some([2.5, 2.0]);
    let clear = mean(s.clone());
    let blocked = mean(with_person(s.clone(), blocker));
    let extra = blocked - clear;
    assert!(
        (extra - s.ranging.body_extra_m).abs() < 0.02,
        "extra {extra}"
    );
}

#[test]
fn same_seed_same_events_whatever_the_time_slices() {
    let s = load("four-devices-walker.toml");
    let whole = events(&mut Simulator::new(s.clone()).unwrap(), 2.0);
    let mut sim = Simulator::new(s.clone()).unwrap();
    let mut sliced = Vec::new();
    for t in [0.3, 0.31, 1.1, 2.0] {
        sim.run_until(t, &mut |e| sliced.push(e));
    }
    assert!(whole.len() > 1000);
    assert_eq!(whole, sliced);
    let mut other = s.clone();
    other.seed += 1;
    assert_ne!(events(&mut Simulator::new(other).unwrap(), 2.0), whole);
    // Events come in time order.
    assert!(whole.windows(2).all(|w| w[0].t() <= w[1].t()));
}

#[test]
fn ground_truth_at_100_hz_and_cirs_as_the_chip_reports_them() {
    let s = load("two-people.toml");
    let ev = events(&mut Simulator::new(s).unwrap(), 2.0);
    for name in ["alice", "bob"] {
        let n = ev
            .iter()
            .filter(|e| matches!(e, Event::Person(p) if p.id == name))
            .count();
        assert_eq!(n, 200, "{name}");
    }
    for e in &ev {
        if let Event::Cir(c) = e {
            assert_eq!(c.samples.len(), 64);
            // The first-path sample is the 9th carried; the index sits near 745.
            assert_eq!(
                u32::from(c.first_index),
                u32::from(c.fp_index.raw() / 64) - 8
            );
            assert!((740.0..760.0).contains(&c.fp_index.to_samples()));
            assert!(c.rxpacc > 0 && c.rxpacc <= 128);
        }
    }
}

#[test]
fn late_first_paths_at_the_configured_rate() {
    let mut s = load("empty-room.toml");
    s.channel.late_fp_probability = 0.01;
    let mut sim = Simulator::new(s).unwrap();
    events(&mut sim, 10.0);
    let st = sim.stats();
    let rate = st.late_first_path as f64 / (st.cirs as f64);
    assert!((0.007..0.013).contains(&rate), "{rate}");
}

#[test]
fn tag_antenna_shapes_the_first_path_by_angle() {
    // The same angle gives the same shape; different angles differ; an angle and its mirror
    // about the forward axis are similar but not equal — the ambiguity P4's network must learn.
    let shape = |a: f64| channel::tag_antenna(a).map(|(_, g)| g);
    let dist = |x: [nalgebra::Complex<f64>; 3], y: [nalgebra::Complex<f64>; 3]| {
        x.iter().zip(&y).map(|(a, b)| (a - b).norm()).sum::<f64>()
    };
    let a = 40f64.to_radians();
    assert_eq!(shape(a), shape(a));
    let far = dist(shape(a), shape(a + PI / 2.0));
    let mirror = dist(shape(a), shape(-a));
    assert!(far > 0.2, "{far}");
    assert!(
        mirror > 0.0 && mirror < far / 3.0,
        "mirror {mirror} vs far {far}"
    );
    // Through the robot's body (from behind) the range bias grows.
    assert!(channel::tag_range_bias(PI) > channel::tag_range_bias(0.0) + 0.03);
}

#[test]
fn one_source_per_device_agrees_with_one_for_the_site() {
    use cirrus_edge::sim::SimRadio;
    let s = load("four-devices-walker.toml");
    let mut all = Vec::new();
    let mut site = SimRadio::new(s.clone(), None).unwrap();
    // Polled at a different rhythm than the per-device sources.
    for t in [0.5, 1.0, 1.5] {
        site.poll(t, &mut |e| all.push(e));
    }
    let mut per_device = Vec::new();
    for id in 1..=4 {
        let mut one = SimRadio::new(s.clone(), Some(DeviceId(id))).unwrap();
        for t in [0.2, 0.9, 1.5] {
            one.poll(t, &mut |e| per_device.push(e));
        }
    }
    assert!(all.len() > 2000);
    let key = |e: &Event| format!("{e:?}");
    let mut a: Vec<String> = all.iter().map(key).collect();
    let mut b: Vec<String> = per_device.iter().map(key).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
    assert!(SimRadio::new(s, Some(DeviceId(77))).is_err());
}

/// What a simulated tag did and sensed.
struct TagRun {
    /// Its true poses, (t, [x, y, heading]).
    truth: Vec<(f64, [f64; 3])>,
    /// Its antenna's true height, (t, z).
    heights: Vec<(f64, f64)>,
    /// Its IMU samples.
    imu: Vec<cirrus_protocol::capture::ImuRecord>,
    /// Whether any odometry came.
    odometry: bool,
}

/// `seconds` of scene `s`, its tag's truth and IMU samples.
fn tag_truth_and_imu(s: Scene, seconds: f64) -> TagRun {
    let mut sim = Simulator::new(s).unwrap();
    let ev = events(&mut sim, seconds);
    let truth = ev
        .iter()
        .filter_map(|e| match e {
            Event::Tag(p) => Some((p.t, [p.x, p.y, p.heading])),
            _ => None,
        })
        .collect();
    let heights = ev
        .iter()
        .filter_map(|e| match e {
            Event::Tag(p) => Some((p.t, p.z)),
            _ => None,
        })
        .collect();
    let imu = ev
        .iter()
        .filter_map(|e| match e {
            Event::Imu(i) => Some(*i),
            _ => None,
        })
        .collect();
    let odometry = ev.iter().any(|e| matches!(e, Event::Odometry(_)));
    TagRun {
        truth,
        heights,
        imu,
        odometry,
    }
}

#[test]
fn a_hand_held_tags_imu_reads_the_derivatives_of_its_true_pose() {
    // Noise off: the gyroscope minus its bias, integrated, follows the true heading; the
    // accelerometer minus its bias, rotated into the room, is the second difference of the
    // true positions; a level IMU reads gravity on z.
    let mut s = load("hand-held-tag.toml");
    s.tags[0].acc_noise = 0.0;
    s.tags[0].gyr_noise = 0.0;
    let (acc_bias, gyr_bias) = (s.tags[0].acc_bias, s.tags[0].gyr_bias);
    let TagRun {
        truth,
        heights,
        imu,
        odometry,
    } = tag_truth_and_imu(s, 20.0);
    assert!(heights.iter().all(|&(_, z)| z == 1.0), "held at its height");
    assert!(
        (imu.len() as f64 - 20.0 * 200.0).abs() <= 2.0,
        "{} samples",
        imu.len()
    );
    assert!(!odometry);
    let at = |t: f64| truth[truth.partition_point(|p| p.0 < t - 1e-9)].1;
    let wrap = |a: f64| (a + PI).rem_euclid(2.0 * PI) - PI;
    let mut heading = at(imu[0].t)[2];
    let mut worst_heading: f64 = 0.0;
    let mut worst_acc: f64 = 0.0;
    for w in imu.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        heading += 0.5 * (a.gyr[2] + b.gyr[2] - 2.0 * gyr_bias[2]) * (b.t - a.t);
        assert!((b.acc[2] - acc_bias[2] - cirrus_edge::sim::GRAVITY_M_S2).abs() < 1e-9);
        assert!((b.gyr[0] - gyr_bias[0]).abs() < 1e-12);
        let tt = (b.t * 100.0).round() / 100.0;
        if (b.t - tt).abs() < 1e-6 && tt > 1.0 && tt < 19.0 {
            worst_heading = worst_heading.max(wrap(heading - at(tt)[2]).abs());
            let (p0, p1, p2) = (at(tt - 0.01), at(tt), at(tt + 0.01));
            let world = [0, 1].map(|d| (p0[d] - 2.0 * p1[d] + p2[d]) / 1e-4);
            let (sn, cs) = p1[2].sin_cos();
            let body = [
                cs * world[0] + sn * world[1],
                -sn * world[0] + cs * world[1],
            ];
            for d in 0..2 {
                worst_acc = worst_acc.max((b.acc[d] - acc_bias[d] - body[d]).abs());
            }
        }
    }
    assert!(worst_heading < 0.01, "heading off by {worst_heading} rad");
    assert!(worst_acc < 0.02, "acceleration off by {worst_acc} m/s²");
}

/// How a tag's noise-free IMU agrees with its true motion over `seconds` of `s` (tag 0).
struct ImuCheck {
    /// Largest angle between the integrated and the true z axis, rad.
    worst_tilt: f64,
    /// Largest error of the specific force turned into the room's frame, m/s².
    worst_acc: f64,
    /// Largest tilt of the integrated frame, rad.
    max_tilt: f64,
    /// Largest specific force on the tag's x and y axes, m/s².
    max_side: f64,
}

impl ImuCheck {
    /// The integrated frame keeps the true tilt, and turns the specific force into the true
    /// accelerations.
    fn assert_follows_the_truth(&self) {
        assert!(
            self.worst_tilt < 0.005,
            "z axis off by {} rad",
            self.worst_tilt
        );
        assert!(
            self.worst_acc < 0.05,
            "specific force off by {} m/s²",
            self.worst_acc
        );
    }
}

/// The gyroscope minus its bias, integrated as a rotation from the true starting attitude,
/// against the true attitude; that frame turning the accelerometer (minus its bias) into the
/// room's, against gravity plus the second difference of the true positions and heights.
/// Nothing here uses the simulator's angles after the first sample.
fn imu_against_truth(mut s: Scene, seconds: f64) -> ImuCheck {
    s.tags[0].acc_noise = 0.0;
    s.tags[0].gyr_noise = 0.0;
    let (acc_bias, gyr_bias) = (s.tags[0].acc_bias, s.tags[0].gyr_bias);
    let robot = cirrus_edge::sim::motion::Robot::new(s.tags[0].clone());
    let TagRun {
        truth,
        heights,
        imu,
        ..
    } = tag_truth_and_imu(s, seconds);
    let at = |t: f64| truth[truth.partition_point(|p| p.0 < t - 1e-9)].1;
    let z_at = |t: f64| heights[heights.partition_point(|p| p.0 < t - 1e-9)].1;
    let mut r = robot.hand_state(imu[0].t).unwrap().rotation();
    let mut c = ImuCheck {
        worst_tilt: 0.0,
        worst_acc: 0.0,
        max_tilt: 0.0,
        max_side: 0.0,
    };
    for w in imu.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        // R ← R·exp([ω]×·dt), the midpoint rate, by Rodrigues' formula.
        let wv = [0, 1, 2].map(|i| 0.5 * (a.gyr[i] + b.gyr[i]) - gyr_bias[i]);
        let dt = b.t - a.t;
        let th = (wv[0] * wv[0] + wv[1] * wv[1] + wv[2] * wv[2]).sqrt() * dt;
        let k = wv.map(|x| x * dt / th.max(1e-300));
        let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
        let mut e = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                let kk: f64 = (0..3).map(|l| kx[i][l] * kx[l][j]).sum();
                e[i][j] = f64::from(u8::from(i == j)) + th.sin() * kx[i][j] + (1.0 - th.cos()) * kk;
            }
        }
        r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|l| r[i][l] * e[l][j]).sum()));
        c.max_tilt = c.max_tilt.max(r[2][2].clamp(-1.0, 1.0).acos());
        let tt = (b.t * 100.0).round() / 100.0;
        if (b.t - tt).abs() < 1e-6 && tt > 1.0 && tt < seconds - 1.0 {
            let truth_r = robot.hand_state(b.t).unwrap().rotation();
            let dot: f64 = (0..3).map(|i| r[i][2] * truth_r[i][2]).sum();
            c.worst_tilt = c.worst_tilt.max(dot.clamp(-1.0, 1.0).acos());
            let f = [0, 1, 2].map(|i| b.acc[i] - acc_bias[i]);
            let world = [0, 1, 2].map(|i| (0..3).map(|j| r[i][j] * f[j]).sum::<f64>());
            let (p0, p1, p2) = (at(tt - 0.01), at(tt), at(tt + 0.01));
            let expect = [
                (p0[0] - 2.0 * p1[0] + p2[0]) / 1e-4,
                (p0[1] - 2.0 * p1[1] + p2[1]) / 1e-4,
                cirrus_edge::sim::GRAVITY_M_S2
                    + (z_at(tt - 0.01) - 2.0 * z_at(tt) + z_at(tt + 0.01)) / 1e-4,
            ];
            for d in 0..3 {
                c.worst_acc = c.worst_acc.max((world[d] - expect[d]).abs());
            }
            c.max_side = c.max_side.max(f[0].hypot(f[1]));
        }
    }
    c
}

#[test]
fn a_tilting_hand_held_tags_imu_reads_its_rotation_and_specific_force() {
    // The tag rolling and pitching by up to 0.3 rad and raised and lowered by 0.3 m.
    let mut s = load("hand-held-tag.toml");
    s.tags[0].tilt_rad = 0.3;
    s.tags[0].height_swing_m = 0.3;
    let c = imu_against_truth(s, 20.0);
    assert!(c.max_tilt > 0.25, "the tag tilted only {} rad", c.max_tilt);
    assert!(
        c.max_side > 2.0,
        "gravity shows only {} m/s² on x, y",
        c.max_side
    );
    c.assert_follows_the_truth();
}

#[test]
fn a_flying_tags_accelerometer_reads_only_its_thrust_and_its_gyroscope_its_tilt() {
    // A multirotor tilts along p̈ + g, so its accelerometer's x and y read nothing (noise and
    // biases out) however it accelerates, while the frame its gyroscope keeps tilts and turns
    // the thrust into the room's accelerations.
    let s = load("flying-tag.toml");
    let c = imu_against_truth(s, 20.0);
    assert!(c.max_tilt > 0.1, "the tag tilted only {} rad", c.max_tilt);
    assert!(
        c.max_side < 1e-9,
        "{} m/s² on x, y besides the thrust",
        c.max_side
    );
    c.assert_follows_the_truth();
}

#[test]
fn a_raised_and_lowered_tags_ranges_follow_its_height() {
    // Anchors 0.9 m up, the tag between 0.8 and 1.8 m: what the height adds to a range,
    // δ = d(z) − d(1.3) with d the 3-D distance at height z, shows in the ranges one for one
    // (the least-squares slope of range − d(1.3) on δ is 1: the simulator's noise and
    // angle-dependent bias do not depend on the height).
    let mut s = load("hand-held-tag.toml");
    s.tags[0].height = 1.3;
    s.tags[0].height_swing_m = 0.5;
    let anchors: std::collections::BTreeMap<u16, [f64; 3]> =
        s.devices.iter().map(|d| (d.id, d.pos)).collect();
    let tag = s.tags[0].id;
    let ev = events(&mut Simulator::new(s).unwrap(), 30.0);
    let truth: Vec<(f64, [f64; 3])> = ev
        .iter()
        .filter_map(|e| match e {
            Event::Tag(p) => Some((p.t, [p.x, p.y, p.z])),
            _ => None,
        })
        .collect();
    let at = |t: f64| truth[truth.partition_point(|p| p.0 < t).min(truth.len() - 1)].1;
    let mut pairs = Vec::new();
    for e in &ev {
        let Event::Range(r) = e else { continue };
        if r.a.0 != tag && r.b.0 != tag {
            continue;
        }
        let other = if r.a.0 == tag { r.b.0 } else { r.a.0 };
        let Some(a) = anchors.get(&other) else {
            continue;
        };
        let p = at(r.t);
        let d =
            |z: f64| ((a[0] - p[0]).powi(2) + (a[1] - p[1]).powi(2) + (a[2] - z).powi(2)).sqrt();
        let delta = d(p[2]) - d(1.3);
        pairs.push((delta, r.range_m - d(1.3)));
    }
    let n = pairs.len() as f64;
    assert!(n > 1000.0, "{n} ranges");
    let swing = pairs.iter().map(|p| p.0.abs()).fold(0.0, f64::max);
    assert!(swing > 0.15, "the height moves ranges by {swing} m at most");
    // With an intercept: the ranges' mean bias is not the height's.
    let (mx, my) = (
        pairs.iter().map(|p| p.0).sum::<f64>() / n,
        pairs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = pairs.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pairs.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let slope = sxy / sxx;
    assert!((slope - 1.0).abs() < 0.15, "slope {slope}");
}

#[test]
fn a_carrier_walks_where_the_tag_they_carry_is() {
    // The hand-held tag's room with one person carrying its tag: the two truths agree at
    // every instant, and the person's echo comes from there.
    let mut s = load("hand-held-tag.toml");
    s.people.push(PersonSpec {
        tag: Some(s.tags[0].id),
        ..person(PersonKind::Carrier)
    });
    let mut people = Vec::new();
    let mut tags = Vec::new();
    Simulator::new(s)
        .unwrap()
        .run_until(20.0, &mut |e| match e {
            Event::Person(p) => people.push((p.t, p.x, p.y, p.moving)),
            Event::Tag(t) => tags.push((t.t, t.x, t.y)),
            _ => {}
        });
    assert!(people.len() > 100 && tags.len() > 100);
    let mut compared = 0;
    for &(t, x, y) in &tags {
        if let Some(&(_, px, py, moving)) = people.iter().find(|p| (p.0 - t).abs() < 1e-9) {
            assert!(
                (px - x).hypot(py - y) < 1e-9,
                "at {t} s: {px},{py} against {x},{y}"
            );
            assert!(moving);
            compared += 1;
        }
    }
    assert!(compared > 100, "{compared} instants in common");
    // The person covers the tag's loop: several metres from where they started.
    let (x0, y0) = (people[0].1, people[0].2);
    let far = people
        .iter()
        .map(|p| (p.1 - x0).hypot(p.2 - y0))
        .fold(0.0, f64::max);
    assert!(far > 2.0, "{far} m");
}

#[test]
fn a_carrier_needs_a_hand_held_tag_and_only_a_carrier_carries_one() {
    let mut s = load("hand-held-tag.toml");
    s.people.push(person(PersonKind::Carrier));
    let e = s.validate().unwrap_err().to_string();
    assert!(e.contains("person[0].tag"), "{e}");
    s.people[0].tag = Some(99);
    assert!(s.validate().is_err());
    s.people[0].tag = Some(s.tags[0].id);
    s.validate().unwrap();
    s.people[0].kind = PersonKind::Walker;
    let e = s.validate().unwrap_err().to_string();
    assert!(e.contains("person[0].tag"), "{e}");
    // A robot's tag is not carried.
    let mut v = load("vacuum-tag.toml");
    v.people.push(PersonSpec {
        tag: Some(v.tags[0].id),
        ..person(PersonKind::Carrier)
    });
    assert!(v.validate().is_err());
}
