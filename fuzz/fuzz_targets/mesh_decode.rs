//! Arbitrary bytes into every mesh decoder, postcard and JSON.
#![no_main]

use cirrus_protocol::mesh;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // Decoders accept non-minimal varints within a type's maximal length (postcard does), so
    // the check is on values: what decodes re-encodes to bytes that decode to the same value.
    if let Ok(m) = mesh::decode::<mesh::TargetPath>(data) {
        assert_eq!(mesh::decode::<mesh::TargetPath>(&mesh::encode(&m).unwrap()), Ok(m));
    }
    let _ = mesh::decode::<mesh::Range>(data);
    let _ = mesh::decode::<mesh::CirWindow>(data);
    let _ = mesh::decode::<mesh::Odometry>(data);
    let _ = mesh::decode::<mesh::Imu>(data);
    let _ = mesh::from_json::<mesh::NodeStatus>(data);
    let _ = mesh::from_json::<mesh::DevicePositions>(data);
    let _ = mesh::from_json::<mesh::Track>(data);
    let _ = mesh::from_json::<mesh::Occupancy>(data);
    let _ = mesh::from_json::<mesh::TagPose>(data);
});
