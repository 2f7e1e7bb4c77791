//! The filter allocates nothing per update, with every extension on, once its channel exists.
//! (A test binary of its own: the counting allocator is global.)

use cirrus_edge::bank::FilterBank;
use cirrus_edge::cir_filter::{Cir, Params, Radio};
use cirrus_protocol::link::{Complex16, FpIndex};
use cirrus_protocol::DeviceId;

#[test]
fn updates_do_not_allocate() {
    let mut p = Params {
        warmup: 50,
        ..Params::default()
    };
    p.extensions.still_person.enabled = true;
    p.extensions.cfar.enabled = true;
    p.extensions.rxpacc_relative.enabled = true;
    let mut bank = FilterBank::new(p, Radio::dw1000(128)).unwrap();
    // CIRs of varying shape, first-path position and length, built up front.
    let cirs: Vec<(FpIndex, Vec<Complex16>)> = (0..400u16)
        .map(|n| {
            let fp = FpIndex::from_raw(745 * 64 + (n * 7) % 64);
            let len = 40 + usize::from(n % 25);
            let s = (0..len)
                .map(|k| {
                    let v = if (5..9).contains(&k) {
                        3000
                    } else {
                        40 + i16::try_from((k * 31 + usize::from(n) * 17) % 50).unwrap()
                    };
                    Complex16::new(v, i16::try_from(n % 13).unwrap())
                })
                .collect();
            (fp, s)
        })
        .collect();
    let cir = |i: usize| Cir {
        fp_index: cirs[i].0,
        rxpacc: 120,
        first_index: 740,
        samples: &cirs[i].1,
    };
    // The first CIR of each channel creates its filter: that allocates, once.
    bank.update(DeviceId(1), &cir(0));
    bank.update(DeviceId(2), &cir(0));
    let info = allocation_counter::measure(|| {
        for i in 1..cirs.len() {
            let tx = if i % 2 == 0 { DeviceId(1) } else { DeviceId(2) };
            bank.update(tx, &cir(i));
        }
    });
    assert_eq!(info.count_total, 0, "{info:?}");
    // Both channels got past warm-up, so detection (and CFAR's median) ran too.
    assert_eq!(bank.stats().cirs, 401);
    for tx in [DeviceId(1), DeviceId(2)] {
        assert!(bank.channel(tx).unwrap().accepted() > 100);
    }
}
