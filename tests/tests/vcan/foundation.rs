//! The SocketCAN backend on a real kernel interface, its filters, and interoperation with
//! can-utils in both directions.

use std::time::{Duration, Instant};

use can_protocol::bus::{Bus, CanFilter, SocketCanBus};
use can_protocol::text::{format_frame, parse_frame, parse_log_line};
use can_protocol::{CanFrame, CanId};
use hil_tests::{run_tool, vcan_iface};

use super::candump;

fn open() -> SocketCanBus {
    let iface = vcan_iface();
    SocketCanBus::open(&iface).unwrap_or_else(|e| panic!("{e}: is {iface} up?"))
}

fn read(bus: &SocketCanBus) -> Option<CanFrame> {
    bus.read_frame_deadline(Instant::now() + Duration::from_secs(2))
        .expect("read")
        .map(|r| r.frame)
}

fn assorted() -> Vec<CanFrame> {
    let mut v: Vec<CanFrame> = (0..=8u8)
        .map(|n| CanFrame::standard(0x100 + u16::from(n), &[0xA5; 8][..usize::from(n)]))
        .collect();
    v.push(CanFrame::new(CanId::Extended(0x1234_5678), &[1, 2, 3]).expect("valid"));
    v.push(CanFrame::remote(CanId::Standard(0x701), 1).expect("valid"));
    v.push(CanFrame::remote(CanId::Extended(0x1FFF_FFFF), 0).expect("valid"));
    v
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn frames_cross_between_two_sockets_and_never_echo() {
    let (a, b) = (open(), open());
    let frames = assorted();
    for f in &frames {
        a.write_frame(f).expect("write");
    }
    for f in &frames {
        assert_eq!(read(&b).as_ref(), Some(f));
    }
    // The sender does not receive its own frames (CAN_RAW_RECV_OWN_MSGS off).
    assert_eq!(a.read_frame_deadline(Instant::now()).expect("poll"), None);
    // A sibling on the same interface does.
    let c = a.open_sibling().expect("sibling");
    b.write_frame(&frames[0]).expect("write");
    let got = c
        .read_frame_deadline(Instant::now() + Duration::from_secs(2))
        .expect("read");
    assert_eq!(got.map(|r| r.frame), Some(frames[0]));
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn acceptance_filters_work_on_the_kernel_socket() {
    let (tx, rx) = (open(), open());
    rx.set_filters(&[
        CanFilter::standard(0x181),
        CanFilter::standard_masked(0x700, 0x780),
        CanFilter::extended_masked(0x1234_0000, 0x1FFF_0000),
    ])
    .expect("filters");
    let sent = [
        CanFrame::standard(0x181, &[1]),
        CanFrame::standard(0x182, &[2]),
        CanFrame::standard(0x705, &[3]),
        CanFrame::new(CanId::Extended(0x181), &[4]).expect("valid"),
        CanFrame::new(CanId::Extended(0x1234_5678), &[5]).expect("valid"),
        CanFrame::standard(0x080, &[]),
    ];
    for f in &sent {
        tx.write_frame(f).expect("write");
    }
    // Marker through a second, unfiltered socket tells us when everything has passed.
    let marker = CanFrame::standard(0x7FF, &[0xEE]);
    let watch = open();
    tx.write_frame(&marker).expect("write");
    while read(&watch) != Some(marker) {}
    let mut got = Vec::new();
    while let Some(r) = rx.read_frame_deadline(Instant::now()).expect("poll") {
        got.push(r.frame);
    }
    assert_eq!(got, [sent[0], sent[2], sent[4]]);
    rx.set_filters(&[]).expect("drop all");
    tx.write_frame(&sent[0]).expect("write");
    tx.write_frame(&marker).expect("write");
    while read(&watch) != Some(marker) {}
    assert_eq!(rx.read_frame_deadline(Instant::now()).expect("poll"), None);
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn cansend_frames_arrive_in_our_receiver() {
    let iface = vcan_iface();
    let rx = open();
    for text in [
        "123#DEADBEEF",
        "602#4000100000000000",
        "12345678#11.22.33",
        "701#R1",
        "080#",
    ] {
        run_tool("cansend", &[&iface, text]);
        let got = read(&rx).unwrap_or_else(|| panic!("{text} did not arrive"));
        assert_eq!(got, parse_frame(text).expect("valid text"), "{text}");
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn our_frames_show_up_in_candump() {
    let iface = vcan_iface();
    let tx = open();
    let dump = candump(&tx);
    let probe = CanFrame::standard(0x7FF, &[0x01]);
    let frames = assorted();
    for f in &frames {
        tx.write_frame(f).expect("write");
    }
    let end = CanFrame::standard(0x7FF, &[0xFF]);
    tx.write_frame(&end).expect("write");
    let mut seen = Vec::new();
    loop {
        let line = dump
            .next_line(Duration::from_secs(5))
            .expect("candump stopped printing");
        // Parse candump's own log line with our parser.
        let parsed = parse_log_line(&line).unwrap_or_else(|e| panic!("{line}: {e}"));
        assert_eq!(parsed.iface, iface);
        if parsed.frame == end {
            break;
        }
        if parsed.frame != probe {
            assert!(line.ends_with(&format_frame(&parsed.frame)), "{line}");
            seen.push(parsed.frame);
        }
    }
    assert_eq!(seen, frames);
}

/// A received frame carries the time the kernel received it (SO_TIMESTAMPING, software
/// receive stamps), not the time a thread got round to reading it: read 200 ms after it
/// was sent, it still says when it arrived.
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_frame_is_stamped_when_it_arrived_not_when_it_was_read() {
    let (a, b) = (open(), open());
    // The kernel turns its receive stamps on from a work queue after the first socket asks
    // for them; a frame that arrives before has no stamp. Probes, read at once, until one
    // comes with the kernel's stamp: from then on every frame to b has one.
    let probe = parse_frame("122#01").expect("frame");
    let stamped = (0..1000).any(|_| {
        let unstamped = b.stamped_on_read().get();
        a.write_frame(&probe).expect("write");
        assert_eq!(read(&b), Some(probe));
        b.stamped_on_read().get() == unstamped
    });
    assert!(stamped, "no frame of 1000 came with the kernel's stamp");
    let frame = parse_frame("123#C0FFEE").expect("frame");
    let before = Instant::now();
    a.write_frame(&frame).expect("write");
    let sent = Instant::now();
    // The frame waits in b's queue while nobody reads: what is tested is the stamp.
    std::thread::sleep(Duration::from_millis(200));
    let unstamped = b.stamped_on_read().get();
    let r = b
        .read_frame_deadline(Instant::now() + Duration::from_secs(2))
        .expect("read")
        .expect("the frame");
    assert_eq!(r.frame, frame);
    assert_eq!(
        b.stamped_on_read().get(),
        unstamped,
        "the kernel stamped it"
    );
    assert!(
        r.timestamp + Duration::from_millis(1) >= before
            && r.timestamp <= sent + Duration::from_millis(50),
        "stamped {:?} after the write began, read {:?} after it",
        r.timestamp.saturating_duration_since(before),
        Instant::now().saturating_duration_since(before)
    );
}
