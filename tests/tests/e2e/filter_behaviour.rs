//! What the CIR filter finds on a synthetic channel, against the truth the channel was built
//! with: the detected delay follows a walking person, and each extension does what it is for.
//! (`cargo bench -p cirrus-tests --bench filter_accuracy` prints the same figures in full.)

use cirrus_edge::cir_filter::{ChannelFilter, Outcome, Params, Radio};
use cirrus_tests::synthetic::{script, Channel, Person};

fn run(params: Params, channel: &mut Channel, people: &[Person]) -> Vec<Outcome> {
    let mut f = ChannelFilter::new(params, Radio::dw1000(128)).unwrap();
    people
        .iter()
        .map(|&p| f.update(&channel.next(p).as_cir()))
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn with(f: impl FnOnce(&mut Params)) -> Params {
    let mut p = Params::default();
    f(&mut p);
    p
}

fn targets(out: &[Outcome]) -> usize {
    out.iter()
        .filter(|o| matches!(o, Outcome::Target(_)))
        .count()
}

/// Detection rate and delay errors (detected − true, ns) over the walking CIRs.
fn walking_errors(out: &[Outcome], people: &[Person]) -> (f64, Vec<f64>) {
    let mut walking = 0usize;
    let mut errors = Vec::new();
    for (o, p) in out.iter().zip(people) {
        if let Person::Walking(truth) = p {
            walking += 1;
            if let Outcome::Target(d) = o {
                errors.push(d.delay_ns - truth);
            }
        }
    }
    (errors.len() as f64 / walking as f64, errors)
}

#[test]
fn detected_delay_follows_a_walking_person() {
    // Warm-up in an empty room, then a person walking so that their echo sweeps 5 → 20 → 12 ns.
    let people = script(1200, 3000, 0);
    let out = run(Params::default(), &mut Channel::room(7), &people);
    let (rate, errors) = walking_errors(&out, &people);
    let med = median(errors.clone());
    let within = errors.iter().filter(|e| e.abs() < 1.5).count() as f64 / errors.len() as f64;
    assert!(
        rate > 0.9,
        "detected in {:.0}% of walking CIRs",
        rate * 100.0
    );
    // The leading edge of the person's echo comes before its peak, so the estimate is early by
    // a fraction of the pulse width: the thesis measured a 0.5–0.8 ns median offset.
    assert!((-1.0..0.0).contains(&med), "median error {med:.2} ns");
    assert!(
        within > 0.75,
        "only {:.0}% of detections within 1.5 ns",
        within * 100.0
    );
}

#[test]
fn still_person_stays_visible_with_the_extension() {
    // Walk for 1500 CIRs, then stand still at 12 ns for 3000 (≈ 16 s at 188 CIRs/s).
    let people = script(1200, 1500, 3000);
    let standing = 3200..people.len();
    let thesis = run(Params::default(), &mut Channel::room(11), &people);
    let extended = run(
        with(|p| p.extensions.still_person.enabled = true),
        &mut Channel::room(11),
        &people,
    );
    // The published method loses a person who stops (thesis §7.1) ...
    let lost = targets(&thesis[standing.clone()]) as f64 / standing.len() as f64;
    assert!(
        lost < 0.1,
        "the thesis method still sees the standing person in {:.0}%",
        lost * 100.0
    );
    // ... the background mean keeps them, at the right delay.
    let kept = targets(&extended[standing.clone()]) as f64 / standing.len() as f64;
    assert!(
        kept > 0.9,
        "the extension sees the standing person in only {:.0}%",
        kept * 100.0
    );
    let delays: Vec<f64> = extended[standing]
        .iter()
        .filter_map(|o| {
            if let Outcome::Target(d) = o {
                Some(d.delay_ns)
            } else {
                None
            }
        })
        .collect();
    let med = median(delays);
    assert!(
        (med - 12.0).abs() < 1.5,
        "standing person detected at {med:.2} ns, truly at 12 ns"
    );
    // Walking detection is unchanged: the extension only adds segments.
    assert!(walking_errors(&extended, &people).0 > 0.9);
}

#[test]
fn cfar_bounds_false_alarms() {
    // An empty room right after warm-up: the background variance metric, learnt with the
    // warm-up gain 0.1, is about as noisy as the current one, and the fixed β = 1.3 sees
    // clusters of noise as targets. The median-referenced threshold does not.
    // (Most of CFAR's rare false alarms sit on the steep rising edge of the direct path, where
    // the chip's first-path error makes the variance itself fluctuate.)
    let empty = vec![Person::Absent; 3000];
    let fixed = run(Params::default(), &mut Channel::room(7), &empty);
    let cfar = run(
        with(|p| p.extensions.cfar.enabled = true),
        &mut Channel::room(7),
        &empty,
    );
    let rate = |out: &[Outcome]| targets(&out[1000..]) as f64 / 2000.0;
    assert!(
        rate(&fixed) > 0.1,
        "fixed β: {:.1}% false alarms",
        rate(&fixed) * 100.0
    );
    assert!(
        rate(&cfar) < 0.01,
        "CFAR: {:.1}% false alarms",
        rate(&cfar) * 100.0
    );
}

#[test]
fn cfar_bounds_false_alarms_when_the_noise_level_jumps() {
    // An empty room whose receiver noise triples after warm-up (an interferer switched on).
    let go = |params: Params| {
        let mut ch = Channel::room(5);
        let mut f = ChannelFilter::new(params, Radio::dw1000(128)).unwrap();
        let mut alarms = 0;
        for n in 0..3500 {
            if n == 1500 {
                ch.noise_sigma *= 3.0;
            }
            let o = f.update(&ch.next(Person::Absent).as_cir());
            alarms += usize::from(n >= 1500 && matches!(o, Outcome::Target(_)));
        }
        alarms as f64 / 2000.0
    };
    let fixed = go(Params::default());
    let cfar = go(with(|p| p.extensions.cfar.enabled = true));
    assert!(
        fixed > 0.5,
        "the fixed β should be fooled by the jump: {:.1}%",
        fixed * 100.0
    );
    assert!(cfar < 0.02, "CFAR false-alarm rate {:.1}%", cfar * 100.0);
}

#[test]
fn cfar_still_tracks_a_walking_person() {
    let people = script(1200, 3000, 0);
    let out = run(
        with(|p| p.extensions.cfar.enabled = true),
        &mut Channel::room(7),
        &people,
    );
    let (rate, errors) = walking_errors(&out, &people);
    assert!(
        rate > 0.9,
        "CFAR detects the walker in {:.0}%",
        rate * 100.0
    );
    let med = median(errors.iter().map(|e| e.abs()).collect());
    assert!(med < 1.0, "median |error| {med:.2} ns");
}

#[test]
fn a_walker_leaving_where_they_stood_is_not_held_at_their_imprint() {
    // Empty room, then 3000 CIRs (≈ 16 s) standing at 12 ns, long enough for the still-person
    // mode's slow background mean to learn much of them, then walking away to 28 ns.
    let mut people = script(1200, 0, 0);
    people.extend(std::iter::repeat_n(Person::Still(12.0), 3000));
    let walk = 1500;
    people.extend((0..walk).map(|k| Person::Walking(12.0 + 16.0 * k as f64 / walk as f64)));
    // Where they stood the background mean still holds them: its test finds a leading edge
    // there, nearer the first path than the walker. Per walking CIR 4 ns or more past that
    // spot: the share of detections within 2 ns of it, and the median error against the walker.
    let score = |gap_ns: f64| {
        let p = with(|p| {
            p.extensions.still_person.enabled = true;
            p.extensions.still_person.change_gap_ns = gap_ns;
        });
        let out = run(p, &mut Channel::room(11), &people);
        let (mut scored, mut held, mut errors) = (0, 0, Vec::new());
        for (o, p) in out.iter().zip(&people) {
            if let (Outcome::Target(d), Person::Walking(truth)) = (o, p) {
                if *truth > 16.0 {
                    scored += 1;
                    held += usize::from((d.delay_ns - 12.0).abs() < 2.0);
                    errors.push(d.delay_ns - truth);
                }
            }
        }
        (held as f64 / scored as f64, median(errors))
    };
    let (without, with_gap) = (score(f64::INFINITY), score(3.0));
    assert!(
        without.0 > 0.5,
        "held at the imprint without the gap: {:.0}%",
        without.0 * 100.0
    );
    // 4 % in this room, 2–11 % in others.
    assert!(
        with_gap.0 < 0.2,
        "held at the imprint with the gap: {:.0}%",
        with_gap.0 * 100.0
    );
    // The walker's own leading edge, early by a fraction of the pulse as always.
    assert!(
        (-2.0..0.0).contains(&with_gap.1),
        "median error {:.2} ns",
        with_gap.1
    );
}
