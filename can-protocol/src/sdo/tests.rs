//! Client and server against each other over an object dictionary, frames passed by hand.

use std::time::{Duration, Instant};

use proptest::prelude::*;

use super::*;
use crate::CanFrame;
use crate::cob::NodeId;
use crate::nmt::NmtState;
use crate::od::{Entry, ObjectDictionary, Value};
use crate::pdo::{self, CommParams, MapEntry, PdoKind, PdoMapping};

const T: Duration = Duration::from_millis(100);

fn node() -> NodeId {
    NodeId::new(2).expect("valid")
}

fn device() -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    od.add_write_check(pdo::check_parameter_write);
    od.insert(
        0x1000,
        0,
        Entry::constant("device type", Value::U32(0x0002_0192)),
    );
    od.insert(
        0x1008,
        0,
        Entry::constant(
            "device name",
            Value::VisibleString("hil-can emulated drive".into()),
        ),
    );
    od.insert(
        0x2001,
        0,
        Entry::rw("user string", Value::VisibleString(String::new())),
    );
    od.insert(0x2002, 0, Entry::wo("write only", Value::U16(0)));
    od.insert(
        0x6040,
        0,
        Entry::rw("controlword", Value::U16(0)).mappable(),
    );
    od.insert(
        0x6041,
        0,
        Entry::ro("statusword", Value::U16(0x0250)).mappable(),
    );
    od.insert(
        0x6072,
        0,
        Entry::rw("max torque", Value::U16(1000)).range(1, 3000),
    );
    od.insert(
        0x1017,
        0,
        Entry::rw("producer heartbeat time", Value::U16(0)).pre_operational_only(),
    );
    let m = PdoMapping::new(&[MapEntry::new(0x6040, 0, 16)]).expect("fits");
    pdo::insert_objects(
        &mut od,
        PdoKind::Receive,
        1,
        &CommParams::synchronous(0x202),
        &m,
    );
    od.set_nmt_state(NmtState::PreOperational);
    od
}

/// Runs one transfer to completion, shuttling frames between client and server.
fn run(
    client: &mut SdoClient,
    server: &mut SdoServer,
    od: &mut ObjectDictionary,
    first: CanFrame,
) -> (Result<Vec<u8>, SdoError>, usize) {
    let now = Instant::now();
    let mut to_server = Some(first);
    let mut frames = 1;
    for _ in 0..1000 {
        let req = to_server.take().expect("client has something to send");
        let Some(resp) = server.on_frame(&req, od, now) else {
            panic!("server did not answer {req}");
        };
        frames += 1;
        let step = client
            .on_frame(&resp, now)
            .expect("client handles the response");
        if let Some(done) = step.done {
            return (done, frames);
        }
        to_server = step.send;
        frames += 1;
    }
    panic!("transfer did not end");
}

fn upload(od: &mut ObjectDictionary, index: u16, sub: u8) -> Result<Vec<u8>, SdoError> {
    let (mut c, mut s) = (SdoClient::new(node(), T), SdoServer::new(node(), T));
    let first = c.upload(index, sub, Instant::now()).expect("idle");
    run(&mut c, &mut s, od, first).0
}

fn download(
    od: &mut ObjectDictionary,
    index: u16,
    sub: u8,
    data: &[u8],
) -> Result<Vec<u8>, SdoError> {
    let (mut c, mut s) = (SdoClient::new(node(), T), SdoServer::new(node(), T));
    let first = c.download(index, sub, data, Instant::now()).expect("idle");
    run(&mut c, &mut s, od, first).0
}

fn code(r: Result<Vec<u8>, SdoError>) -> SdoAbortCode {
    match r {
        Err(SdoError::Aborted { code, .. }) => code,
        other => panic!("expected an abort, got {other:?}"),
    }
}

#[test]
fn server_returns_the_abort_code_of_each_failure() {
    let mut od = device();
    assert_eq!(code(upload(&mut od, 0x5000, 0)), SdoAbortCode::NoObject);
    assert_eq!(code(upload(&mut od, 0x6040, 7)), SdoAbortCode::NoSubindex);
    assert_eq!(
        code(download(&mut od, 0x6041, 0, &[0, 0])),
        SdoAbortCode::ReadOnly
    );
    assert_eq!(code(upload(&mut od, 0x2002, 0)), SdoAbortCode::WriteOnly);
    assert_eq!(
        code(download(&mut od, 0x6040, 0, &[1])),
        SdoAbortCode::LengthTooLow
    );
    assert_eq!(
        code(download(&mut od, 0x6040, 0, &[1, 2, 3])),
        SdoAbortCode::LengthTooHigh
    );
    // Segmented download of 5 bytes to a 16-bit object is refused at initiate.
    assert_eq!(
        code(download(&mut od, 0x6072, 0, &[1, 2, 3, 4, 5])),
        SdoAbortCode::LengthTooHigh
    );
    assert_eq!(
        code(download(&mut od, 0x6072, 0, &5000u16.to_le_bytes())),
        SdoAbortCode::ValueTooHigh
    );
    assert_eq!(
        code(download(&mut od, 0x6072, 0, &0u16.to_le_bytes())),
        SdoAbortCode::ValueTooLow
    );
    // Not mappable: 0x6072 into RPDO1 (after disabling the PDO and clearing its mapping).
    download(&mut od, 0x1400, 1, &0x8000_0202u32.to_le_bytes()).expect("invalidate");
    download(&mut od, 0x1600, 0, &[0]).expect("clear");
    assert_eq!(
        code(download(&mut od, 0x1600, 1, &0x6072_0010u32.to_le_bytes())),
        SdoAbortCode::NotMappable
    );
    od.set_nmt_state(NmtState::Operational);
    assert_eq!(
        code(download(&mut od, 0x1017, 0, &[100, 0])),
        SdoAbortCode::DeviceState
    );
    assert_eq!(
        code(download(&mut od, 0x1600, 0, &[1])),
        SdoAbortCode::DeviceState
    );
}

#[test]
fn segmented_upload_of_a_long_string() {
    let mut od = device();
    let (mut c, mut s) = (SdoClient::new(node(), T), SdoServer::new(node(), T));
    let first = c.upload(0x1008, 0, Instant::now()).expect("idle");
    let (result, frames) = run(&mut c, &mut s, &mut od, first);
    assert_eq!(result.expect("uploaded"), b"hil-can emulated drive");
    // 22 bytes: initiate pair + 4 segment pairs (7+7+7+1).
    assert_eq!(frames, 10);
}

#[test]
fn segmented_download_of_a_long_string() {
    let mut od = device();
    let text = b"a string of thirty-three bytes..!";
    assert_eq!(download(&mut od, 0x2001, 0, text), Ok(Vec::new()));
    assert_eq!(
        od.get(0x2001, 0),
        Some(&Value::VisibleString(
            String::from_utf8(text.to_vec()).expect("ascii")
        ))
    );
    assert_eq!(upload(&mut od, 0x2001, 0).expect("read back"), text);
    // Exactly 7 and 8 bytes: boundary segments.
    for len in [5usize, 7, 8, 14, 15] {
        let s: Vec<u8> = (0..len).map(|i| b'a' + i as u8).collect();
        assert_eq!(download(&mut od, 0x2001, 0, &s), Ok(Vec::new()));
        assert_eq!(upload(&mut od, 0x2001, 0).expect("read back"), s);
    }
}

#[test]
fn client_times_out_and_aborts() {
    let t0 = Instant::now();
    let mut c = SdoClient::new(node(), T);
    let _ = c.upload(0x1000, 0, t0).expect("idle");
    assert!(matches!(
        c.upload(0x1000, 0, t0),
        Err(SdoError::Busy { .. })
    ));
    assert_eq!(c.poll(t0 + T / 2), None);
    let step = c.poll(t0 + T).expect("timed out");
    assert_eq!(
        step.send.map(|f| f.to_string()),
        Some("602#8000100000000405".to_owned())
    );
    assert!(matches!(
        step.done,
        Some(Err(SdoError::Timeout { index: 0x1000, .. }))
    ));
    assert!(!c.is_busy());
}

#[test]
fn server_times_out_a_stalled_segmented_upload() {
    let t0 = Instant::now();
    let mut od = device();
    let mut s = SdoServer::new(node(), T);
    let mut c = SdoClient::new(node(), T);
    let req = c.upload(0x1008, 0, t0).expect("idle");
    assert!(s.on_frame(&req, &mut od, t0).is_some());
    assert_eq!(s.next_deadline(), Some(t0 + T));
    let abort = s.poll(t0 + T).expect("abort");
    assert_eq!(
        SdoResponse::decode(&abort, 0x582),
        Ok(SdoResponse::Abort {
            index: 0x1008,
            sub: 0,
            code: SdoAbortCode::Timeout
        })
    );
}

#[test]
fn toggle_errors_and_stray_segments_abort() {
    let t0 = Instant::now();
    let mut od = device();
    let mut s = SdoServer::new(node(), T);
    let upload_req = SdoRequest::InitiateUpload {
        index: 0x1008,
        sub: 0,
    }
    .encode(0x602);
    s.on_frame(&upload_req, &mut od, t0)
        .expect("initiate response");
    // First segment must have toggle 0.
    let bad = SdoRequest::UploadSegment { toggle: true }.encode(0x602);
    let resp = s.on_frame(&bad, &mut od, t0).expect("abort");
    assert!(matches!(
        SdoResponse::decode(&resp, 0x582),
        Ok(SdoResponse::Abort {
            code: SdoAbortCode::ToggleBit,
            ..
        })
    ));
    // No transfer running: a segment request is an invalid command.
    let resp = s
        .on_frame(
            &SdoRequest::UploadSegment { toggle: false }.encode(0x602),
            &mut od,
            t0,
        )
        .expect("abort");
    assert!(matches!(
        SdoResponse::decode(&resp, 0x582),
        Ok(SdoResponse::Abort {
            code: SdoAbortCode::InvalidCommand,
            ..
        })
    ));
    // Block upload (ccs 5) is not supported.
    let block = CanFrame::standard(0x602, &[0xA4, 0x08, 0x10, 0, 0x7F, 0, 0, 0]);
    let resp = s.on_frame(&block, &mut od, t0).expect("abort");
    assert!(matches!(
        SdoResponse::decode(&resp, 0x582),
        Ok(SdoResponse::Abort {
            code: SdoAbortCode::InvalidCommand,
            ..
        })
    ));
    // Short frames on the request id are ignored.
    assert_eq!(
        s.on_frame(&CanFrame::standard(0x602, &[0x40]), &mut od, t0),
        None
    );
}

#[test]
fn client_ignores_other_ids_and_aborts_on_nonsense() {
    let t0 = Instant::now();
    let mut c = SdoClient::new(node(), T);
    let _ = c.upload(0x1000, 0, t0).expect("idle");
    assert_eq!(
        c.on_frame(
            &CanFrame::standard(0x583, &[0x43, 0, 0x10, 0, 1, 2, 3, 4]),
            t0
        ),
        None
    );
    assert!(c.is_busy());
    // A download response to an upload: protocol error, client aborts.
    let step = c
        .on_frame(
            &SdoResponse::InitiateDownload {
                index: 0x1000,
                sub: 0,
            }
            .encode(0x582),
            t0,
        )
        .expect("step");
    assert!(matches!(
        step.done,
        Some(Err(SdoError::Protocol {
            code: SdoAbortCode::InvalidCommand,
            ..
        }))
    ));
    assert!(step.send.is_some());
}

proptest! {
    #[test]
    fn arbitrary_frames_never_panic_client_or_server(frames in proptest::collection::vec(crate::arbitrary::frame(), 0..60), start_upload in any::<bool>()) {
        let t0 = Instant::now();
        let mut od = device();
        let mut s = SdoServer::new(node(), T);
        let mut c = SdoClient::new(node(), T);
        for (i, f) in frames.iter().enumerate() {
            let now = t0 + Duration::from_millis(i as u64);
            if !c.is_busy() {
                let _ = if start_upload { c.upload(0x1008, 0, now) } else { c.download(0x2001, 0, b"0123456789", now) };
            }
            let _ = s.on_frame(f, &mut od, now);
            let _ = c.on_frame(f, now);
            // Also feed them re-addressed to the SDO ids, so the payload parsers see them.
            let on_rx = CanFrame::standard(0x602, f.data());
            let on_tx = CanFrame::standard(0x582, f.data());
            let _ = s.on_frame(&on_rx, &mut od, now);
            let _ = c.on_frame(&on_tx, now);
            let _ = s.poll(now);
            let _ = c.poll(now);
        }
    }

    #[test]
    fn any_string_round_trips_through_segmented_transfer(text in "[ -~]{0,100}") {
        let mut od = device();
        // Empty strings go segmented with size 0 and one empty last segment.
        prop_assert_eq!(download(&mut od, 0x2001, 0, text.as_bytes()), Ok(Vec::new()));
        prop_assert_eq!(upload(&mut od, 0x2001, 0).expect("read"), text.as_bytes());
    }
}

#[test]
fn client_ignores_a_stale_answer_about_another_object() {
    let t0 = Instant::now();
    let mut c = SdoClient::new(node(), T);
    let _ = c.upload(0x1018, 1, t0).expect("idle");
    // The second answer of a slow server to an earlier read of 0x1000, an acknowledgement
    // of an earlier write, and an abort of another transfer: none is this transfer's.
    let stale = [
        SdoResponse::InitiateUpload {
            index: 0x1000,
            sub: 0,
            data: InitiateData::expedited(&0x0002_0192u32.to_le_bytes()).expect("4 bytes"),
        },
        SdoResponse::InitiateDownload {
            index: 0x1017,
            sub: 0,
        },
        SdoResponse::Abort {
            index: 0x1000,
            sub: 0,
            code: SdoAbortCode::Timeout,
        },
    ];
    for (r, object) in stale.iter().zip([(0x1000, 0), (0x1017, 0), (0x1000, 0)]) {
        assert_eq!(c.on_frame(&r.encode(0x582), t0), None, "{r:?}");
        assert!(c.is_busy());
        assert_eq!(c.take_stale(), Some(object), "{r:?}");
    }
    assert_eq!(c.take_stale(), None);
    // The deadline is the request's still: stale answers do not keep a transfer alive.
    assert!(
        c.poll(t0 + T)
            .is_some_and(|s| matches!(s.done, Some(Err(SdoError::Timeout { .. }))))
    );
    // Its own answer completes it.
    let _ = c.upload(0x1018, 1, t0).expect("idle");
    let own = SdoResponse::InitiateUpload {
        index: 0x1018,
        sub: 1,
        data: InitiateData::expedited(&0xFBu32.to_le_bytes()).expect("4 bytes"),
    };
    let step = c.on_frame(&own.encode(0x582), t0).expect("done");
    assert_eq!(step.done, Some(Ok(vec![0xFB, 0, 0, 0])));
    // An abort without an object (a request the server could not parse) ends it.
    let _ = c.upload(0x1018, 1, t0).expect("idle");
    let unparsed = SdoResponse::Abort {
        index: 0,
        sub: 0,
        code: SdoAbortCode::InvalidCommand,
    };
    let step = c.on_frame(&unparsed.encode(0x582), t0).expect("done");
    assert!(matches!(step.done, Some(Err(SdoError::Aborted { .. }))));
}
