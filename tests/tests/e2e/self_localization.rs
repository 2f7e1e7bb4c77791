//! Self-localization on the simulated radio: the ranges the simulator derives from DS-TWR
//! timestamps (drifting 40-bit clocks, noise, bodies in the way) locate the anchors.

use cirrus_edge::sim::{Event, Simulator};
use cirrus_fusion::map::{MapParams, NetworkMap, Reference};
use cirrus_protocol::DeviceId;
use nalgebra::Vector3;

use cirrus_tests::pipeline::scene;

#[test]
fn simulated_anchors_are_located_within_a_few_centimetres() {
    // Five anchors at 0.9 m (one height: a planar map), 20 Hz ranging per pair, a robot among
    // them whose ranges are left out (it moves).
    let s = scene("vacuum-tag.toml");
    let truth: Vec<(DeviceId, Vector3<f64>)> = s
        .devices
        .iter()
        .map(|d| (DeviceId(d.id), Vector3::new(d.pos[0], d.pos[1], 0.0)))
        .collect();
    let surveyed = s
        .devices
        .iter()
        .take(3)
        .map(|d| (DeviceId(d.id), [d.pos[0], d.pos[1], 0.0]))
        .collect();
    let anchors: Vec<DeviceId> = truth.iter().map(|(d, _)| *d).collect();
    let mut map = NetworkMap::new(MapParams {
        reference: Reference::Surveyed(surveyed),
        ..MapParams::default()
    });
    let mut sim = Simulator::new(s).unwrap();
    sim.run_until(10.0, &mut |e| {
        if let Event::Range(r) = e {
            if anchors.contains(&r.a) && anchors.contains(&r.b) {
                map.add_range(r.a, r.b, r.range_m);
            }
        }
    });
    let sol = map.solve().unwrap();
    let worst = truth
        .iter()
        .map(|(d, p)| (sol.positions[d] - p).norm())
        .fold(0.0, f64::max);
    // The thesis' network located its devices to about 3 cm.
    assert!(worst < 0.03, "worst device error {worst:.3} m");
    assert!(sol.rms_residual_m < 0.02, "{}", sol.rms_residual_m);
}
