//! Micro-benchmarks (criterion): the controller step, the frame codecs of the cycle and of
//! SDO, the in-process bus from send to receive, and one plant period.
//!
//!   cargo bench -p hil-daemon --bench micro

use std::hint::black_box;
use std::time::Instant;

use can_protocol::CanFrame;
use can_protocol::bus::{Bus, InProcBus};
use can_protocol::sdo::{SdoRequest, SdoResponse};
use criterion::{Criterion, criterion_group, criterion_main};
use hil_daemon::controller::{Controller, Measurement};
use hil_daemon::design::lq::Gains;
use plant_emulator::drive::objects::{default_tpdo1, default_tpdo2};
use plant_model::PlantParams;
use plant_model::physics::{IntegratorConfig, LoadFriction, Plant};

fn controller(c: &mut Criterion) {
    let gains = Gains {
        kp: 17.365,
        kv: 19.977,
        ki: 10.0,
        ku: 0.0,
    };
    let mut ctl = Controller::new(gains, 30.0);
    let mut k = 0u64;
    c.bench_function("controller step", |b| {
        b.iter(|| {
            k += 1;
            let m = Measurement {
                q_m: (k % 1000) as f64 * 1e-3,
                qdot_m: 0.1,
            };
            black_box(ctl.step(black_box(1.0), m, 1e-3))
        })
    });
}

fn pdo_codecs(c: &mut Criterion) {
    // The cycle's frames, packed and unpacked the way the cycle thread and the drive do.
    c.bench_function("encode RPDO1 (controlword, torque)", |b| {
        b.iter(|| {
            let [c0, c1] = black_box(0x000Fu16).to_le_bytes();
            let [t0, t1] = black_box(-123i16).to_le_bytes();
            black_box(CanFrame::standard(0x201, &[c0, c1, t0, t1]))
        })
    });
    let tpdo1 = CanFrame::standard(0x181, &[0x37, 0x02, 1, 2, 3, 4, 0x10, 0x00]);
    c.bench_function("decode TPDO1 (statusword, position, torque)", |b| {
        b.iter(|| {
            let d = black_box(&tpdo1).data();
            let sw = u16::from_le_bytes([d[0], d[1]]);
            let pos = i32::from_le_bytes([d[2], d[3], d[4], d[5]]);
            let tq = i16::from_le_bytes([d[6], d[7]]);
            black_box((sw, pos, tq))
        })
    });
    let (m1, m2) = (default_tpdo1(), default_tpdo2());
    c.bench_function("pack TPDO1 by its mapping", |b| {
        b.iter(|| black_box(m1.pack(black_box(&[0x0237, 0x0403_0201, 0x0010]))))
    });
    let mut out = [0u64; 1];
    c.bench_function("unpack TPDO2 by its mapping", |b| {
        b.iter(|| {
            m2.unpack_into(black_box(&[1, 2, 3, 4]), &mut out)
                .expect("unpack");
            black_box(out[0])
        })
    });
}

fn sdo_codecs(c: &mut Criterion) {
    let up = CanFrame::standard(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]);
    c.bench_function("decode SDO upload request", |b| {
        b.iter(|| black_box(SdoRequest::decode(black_box(&up), 0x601)))
    });
    let resp = CanFrame::standard(0x581, &[0x4B, 0x41, 0x60, 0, 0x37, 0x02, 0, 0]);
    c.bench_function("decode SDO expedited upload response", |b| {
        b.iter(|| black_box(SdoResponse::decode(black_box(&resp), 0x581)))
    });
}

fn bus(c: &mut Criterion) {
    let bus = InProcBus::new("bench");
    let (a, b_end) = (bus.endpoint(), bus.endpoint());
    let f = CanFrame::standard(0x080, &[]);
    c.bench_function("in-process bus send to receive", |b| {
        b.iter(|| {
            a.write_frame(&f).expect("write");
            black_box(b_end.read_frame_deadline(Instant::now()).expect("read"))
        })
    });
}

/// A frame's round trip between two threads, each on its own endpoint and spinning for
/// the other's frame as an `asap` run's cycle and drive do (`set_idle_spin`): the threaded
/// hand-over an `asap` cycle pays four times (SYNC and RPDO out, two TPDOs back).
fn bus_round_trip(c: &mut Criterion) {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let bus = InProcBus::new("bench");
    bus.set_idle_spin(std::time::Duration::from_micros(50));
    let (a, peer) = (bus.endpoint(), bus.endpoint());
    let done = Arc::new(AtomicBool::new(false));
    let stop = Arc::clone(&done);
    let echo = std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            let deadline = Instant::now() + std::time::Duration::from_millis(10);
            if let Ok(Some(r)) = peer.read_frame_deadline(deadline) {
                peer.write_frame(&r.frame).expect("echo");
            }
        }
    });
    let f = CanFrame::standard(0x080, &[]);
    c.bench_function(
        "in-process bus round trip between two spinning threads",
        |b| {
            b.iter(|| {
                a.write_frame(&f).expect("write");
                let deadline = Instant::now() + std::time::Duration::from_secs(1);
                black_box(a.read_frame_deadline(deadline).expect("read"))
            })
        },
    );
    done.store(true, Ordering::Relaxed);
    echo.join().expect("echo thread");
}

fn wire(c: &mut Criterion) {
    let f = CanFrame::standard(0x181, &[0x37, 0x12, 0x00, 0x00, 0x9C, 0xFF, 0xFF, 0xFF]);
    c.bench_function("exact frame length (CRC and stuffing), table-driven", |b| {
        b.iter(|| black_box(can_protocol::bus::wire::exact_bits(black_box(&f))))
    });
    c.bench_function("exact frame length, bit by bit (the reference)", |b| {
        b.iter(|| black_box(can_protocol::bus::wire::exact_bits_bitwise(black_box(&f))))
    });
}

fn plant(c: &mut Criterion) {
    let mut p = Plant::new(
        PlantParams::paper(),
        LoadFriction::default(),
        IntegratorConfig::default(),
    );
    p.set_torque(2.0);
    c.bench_function("plant advance_to over one 1 ms period", |b| {
        b.iter(|| {
            let t = p.time() + 1e-3;
            p.advance_to(black_box(t));
        })
    });
}

criterion_group!(
    benches,
    controller,
    pdo_codecs,
    sdo_codecs,
    bus,
    bus_round_trip,
    wire,
    plant
);
criterion_main!(benches);
