use super::*;

#[derive(Clone, Copy)]
struct Num(u64);

impl LogRecord for Num {
    fn channel(&self) -> usize {
        0
    }
    fn log_time_ns(&self) -> u64 {
        self.0
    }
    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        serde_json::to_writer(out, &serde_json::json!({ "n": self.0 }))
    }
}

#[test]
fn write_read_back_and_truncation() {
    let dir = std::env::temp_dir().join(format!("mcap-log-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("t.mcap");
    let log = McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n", "test.N")], 16).unwrap();
    log.metadata("config", BTreeMap::from([("k".to_owned(), "v".to_owned())]));
    let s = log.sender();
    for i in 0..10 {
        s.log(Num(i));
    }
    drop(s);
    let summary = log.finish().unwrap();
    assert_eq!(summary.messages, 10);
    let bytes = std::fs::read(&path).unwrap();
    let back = read_messages(&bytes).unwrap();
    assert!(!back.truncated);
    assert_eq!(back.messages.len(), 10);
    assert_eq!(
        back.messages[3],
        ("/n".to_owned(), 3, "{\"n\":3}".to_owned())
    );
    // Cut the file: the messages before the cut are still there, and it says so.
    let cut = &bytes[..bytes.len() / 2];
    let partial = read_messages(cut);
    assert!(partial.map(|p| p.truncated).unwrap_or(true));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A log at `path` of the numbers 0..`n` on one channel, compressed by `c`, with one
/// metadata record; its bytes.
fn numbers_log(path: &Path, c: Compression, n: u64) -> Vec<u8> {
    let ch = vec![Channel::of::<u64>("/n", "test.N")];
    let log = McapLog::<Num>::create_with(path, ch, 1 << 12, Rotation::default(), c).unwrap();
    log.metadata("config", BTreeMap::from([("k".to_owned(), "v".to_owned())]));
    let s = log.sender().lossless();
    for i in 0..n {
        s.log(Num(i));
    }
    drop(s);
    log.finish().unwrap();
    std::fs::read(path).unwrap()
}

/// What the mcap crate's reader of a whole file in memory finds in `bytes`: the messages
/// up to the first error, the top-level metadata records, and whether it was cut.
fn read_whole(bytes: &[u8]) -> Option<ReadBack> {
    if !bytes.starts_with(mcap::MAGIC) {
        return None;
    }
    let opts = mcap::read::Options::IgnoreEndMagic.into();
    let mut back = ReadBack {
        messages: vec![],
        metadata: vec![],
        truncated: !bytes.ends_with(mcap::MAGIC),
    };
    for m in mcap::MessageStream::new_with_options(bytes, opts).unwrap() {
        let Ok(m) = m else {
            back.truncated = true;
            break;
        };
        let text = String::from_utf8(m.data.to_vec()).unwrap();
        back.messages
            .push((m.channel.topic.clone(), m.log_time, text));
    }
    for r in mcap::read::LinearReader::new_with_options(bytes, opts).unwrap() {
        match r {
            Ok(mcap::records::Record::Metadata(m)) => back.metadata.push((m.name, m.metadata)),
            Ok(_) => {}
            Err(_) => break,
        }
    }
    Some(back)
}

/// A log read from its file as a stream finds what reading the whole file into memory
/// finds, whole and cut anywhere: the same messages, metadata and truncation.
#[test]
fn a_log_streamed_from_its_file_reads_as_the_whole_file_does() {
    let dir = scratch("stream");
    for c in [Compression::Zstd, Compression::None] {
        let path = dir.join("whole.mcap");
        let bytes = numbers_log(&path, c, 3_000);
        let whole = read_log(&path).unwrap();
        assert!(!whole.truncated);
        assert_eq!(whole.messages.len(), 3_000);
        assert_eq!(whole.metadata.len(), 1);
        let cut_path = dir.join("cut.mcap");
        let step = bytes.len() / 97;
        for cut in (0..=bytes.len())
            .step_by(step)
            .chain([bytes.len() - 1, bytes.len()])
        {
            let part = &bytes[..cut];
            std::fs::write(&cut_path, part).unwrap();
            let streamed = read_log(&cut_path);
            match read_whole(part) {
                None => assert!(
                    matches!(streamed, Err(ReadError::NotMcap { .. })),
                    "{c:?} cut at {cut}"
                ),
                Some(expected) => {
                    let got = streamed.unwrap();
                    assert_eq!(got.messages, expected.messages, "{c:?} cut at {cut}");
                    assert_eq!(got.metadata, expected.metadata, "{c:?} cut at {cut}");
                    assert_eq!(got.truncated, expected.truncated, "{c:?} cut at {cut}");
                    assert_eq!(got.truncated, cut < bytes.len(), "{c:?} cut at {cut}");
                }
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A record whose length field is corrupt (claiming more than the file holds, up to
/// 2^63 bytes) ends the reading there, as a cut does: the records before it are read,
/// the log is truncated, and nothing tries to allocate what the length claims.
#[test]
fn a_corrupt_record_length_reads_as_a_cut_not_as_an_allocation() {
    let dir = scratch("corrupt-length");
    let path = dir.join("whole.mcap");
    let bytes = numbers_log(&path, Compression::None, 20_000);
    // The top-level records: opcode, u64 length, body.
    let mut chunks = vec![];
    let mut at = 8;
    while at + 9 <= bytes.len() - 8 {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if bytes[at] == 0x06 {
            chunks.push(at);
        }
        at += 9 + len;
    }
    // The last chunk: those before it hold messages (the first may hold only the
    // schema and channel, closed by the metadata record).
    assert!(chunks.len() >= 3, "{} chunks", chunks.len());
    let last = chunks[chunks.len() - 1];
    let whole = read_log(&path).unwrap();
    let all = whole.messages.len();
    let cut = dir.join("corrupt.mcap");
    for claim in [bytes.len() as u64 + 1, 1 << 40, 1 << 63] {
        let mut b = bytes.clone();
        b[last + 1..last + 9].copy_from_slice(&claim.to_le_bytes());
        std::fs::write(&cut, &b).unwrap();
        let got = read_log(&cut).unwrap();
        assert!(got.truncated, "{claim}");
        assert!(
            !got.messages.is_empty() && got.messages.len() <= all,
            "{claim}: {}",
            got.messages.len()
        );
        assert_eq!(
            got.messages[..],
            whole.messages[..got.messages.len()],
            "{claim}"
        );
        // `recover` reads the same stream: the same messages, rewritten whole.
        let out = dir.join(format!("recovered-{claim}.mcap"));
        let r = recover(&cut, &out).unwrap();
        assert!(r.input_truncated, "{claim}");
        let after = read_log(&out).unwrap();
        assert!(!after.truncated, "{claim}");
        assert_eq!(after.messages, got.messages, "{claim}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Each `logging.compression` gives the chunks it names, and the same messages back.
#[test]
fn every_compression_reads_back_the_same_messages() {
    let dir = scratch("compression");
    let mut sizes = vec![];
    for (c, name) in [
        (Compression::Zstd, "zstd"),
        (Compression::Lz4, "lz4"),
        (Compression::None, ""),
    ] {
        let path = dir.join(format!("{c:?}.mcap"));
        let ch = vec![Channel::of::<u64>("/n", "test.N")];
        let log = McapLog::<Num>::create_with(&path, ch, 1 << 12, Rotation::default(), c).unwrap();
        let s = log.sender().lossless();
        for i in 0..5_000 {
            s.log(Num(i));
        }
        drop(s);
        assert_eq!(log.finish().unwrap().messages, 5_000);
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert!(!summary.chunk_indexes.is_empty());
        for chunk in &summary.chunk_indexes {
            assert_eq!(chunk.compression, name, "{c:?}");
        }
        let back = read_messages(&bytes).unwrap();
        assert_eq!(back.messages.len(), 5_000);
        assert_eq!(back.messages[4_321].2, "{\"n\":4321}");
        sizes.push(bytes.len());
    }
    // Compressed is smaller than not.
    assert!(sizes[0] < sizes[2] && sizes[1] < sizes[2], "{sizes:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_cut_file_is_recovered_whole_up_to_its_last_message() {
    let dir = scratch("recover");
    let path = dir.join("r.mcap");
    let bytes = numbers_log(&path, Compression::default(), 60_000);
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let before = read_messages(&std::fs::read(&cut).unwrap()).unwrap();
    assert!(before.truncated);
    // What the mcap crate's own reader finds in the cut file, to the message.
    let whole_reader = read_whole(&std::fs::read(&cut).unwrap()).unwrap();
    assert_eq!(before.messages, whole_reader.messages);
    assert!(before.messages.len() > 30_000, "{}", before.messages.len());
    let out = dir.join("whole.mcap");
    let r = recover(&cut, &out).unwrap();
    assert!(r.input_truncated);
    assert_eq!(r.messages, before.messages.len() as u64);
    assert_eq!(r.metadata, 1);
    let after = read_messages(&std::fs::read(&out).unwrap()).unwrap();
    assert!(!after.truncated);
    assert_eq!(after.messages, before.messages);
    assert_eq!(after.metadata, before.metadata);
    // A whole file is copied whole, and says it was not cut.
    let copy = dir.join("copy.mcap");
    let r = recover(&path, &copy).unwrap();
    assert!(!r.input_truncated);
    assert_eq!((r.messages, r.metadata), (60_000, 1));
    assert_eq!(
        read_log(&copy).unwrap().messages,
        read_log(&path).unwrap().messages
    );
    // The output is new: never written over.
    let e = recover(&cut, &out).unwrap_err().to_string();
    assert!(e.contains("whole.mcap"), "{e}");
    // Stopped (a signal's flag) partway: no output, and no `.partial` left.
    let asked = std::cell::Cell::new(0);
    let stopped = dir.join("stopped.mcap");
    let e = recover_until(&cut, &stopped, &|| {
        asked.set(asked.get() + 1);
        asked.get() > 1000
    })
    .unwrap_err();
    assert!(matches!(e, ReadError::Stopped { .. }), "{e}");
    assert_eq!(
        e.to_string(),
        format!("stopped before the end: {} not written", stopped.display())
    );
    assert!(!stopped.exists() && !dir.join("stopped.mcap.partial").exists());

    // Not an MCAP: named.
    std::fs::write(dir.join("junk.mcap"), b"junk").unwrap();
    let e = recover(&dir.join("junk.mcap"), &dir.join("o.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("junk.mcap") && e.contains("not an MCAP"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_parent_directories_are_created() {
    let dir = std::env::temp_dir().join(format!("mcap-dirs-{}", std::process::id()));
    let path = dir.join("a/b/run.mcap");
    let log = McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n", "test.N")], 4).unwrap();
    assert_eq!(log.finish().unwrap().messages, 0);
    assert!(path.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn rotation_keys_are_checked_by_name() {
    let r = Rotation::from_keys(Some(1.5), Some(600.0), Some(3)).unwrap();
    assert_eq!(r.max_bytes, Some(1_500_000));
    assert_eq!(r.max_duration, Some(Duration::from_secs(600)));
    assert!(Rotation::from_keys(None, None, None).unwrap() == Rotation::default());
    for (mb, s, keep, key) in [
        (Some(0.0), None, None, "logging.max_file_mb = 0"),
        (None, Some(f64::NAN), None, "logging.max_file_s = NaN"),
        (None, Some(-1.0), None, "logging.max_file_s = -1"),
        (Some(1.0), None, Some(0), "logging.keep_last = 0"),
        (None, None, Some(2), "logging.keep_last = 2: needs"),
    ] {
        let e = Rotation::from_keys(mb, s, keep).unwrap_err();
        assert!(e.starts_with(key), "{e}");
    }
}

/// A log rotated every 10 ms of log time with one record at each of `times_ns`, in
/// that order, its sender dropped.
fn every_10_ms(path: &Path, times_ns: impl IntoIterator<Item = u64>) -> McapLog<Num> {
    let rotation = Rotation {
        max_duration: Some(Duration::from_millis(10)),
        ..Rotation::default()
    };
    let log = rotating(path, rotation);
    let s = log.sender().lossless();
    for t in times_ns {
        s.log(Num(t));
    }
    log
}

/// A rotating log of [`Num`] records on one channel, its `config` metadata written.
fn rotating(path: &Path, rotation: Rotation) -> McapLog<Num> {
    let log = McapLog::<Num>::create_with(
        path,
        vec![Channel::of::<u64>("/n", "test.N")],
        1 << 12,
        rotation,
        Compression::default(),
    )
    .unwrap();
    log.metadata("config", BTreeMap::new());
    log
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mcap-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Every segment opens on its own, complete, with the metadata; together they hold
/// every message once, in order.
fn read_segments(files: &[PathBuf]) -> Vec<u64> {
    let mut times = Vec::new();
    for f in files {
        let back = read_messages(&std::fs::read(f).unwrap()).unwrap();
        assert!(!back.truncated, "{} is complete", f.display());
        assert_eq!(back.metadata[0].0, "config", "{}", f.display());
        times.extend(back.messages.iter().map(|m| m.1));
    }
    times
}

/// Records reach the writer out of time order (several producers): one stamped before
/// a segment's earliest must not stretch it past the bound either (a 3 s realtime run
/// once had a 0.5 s segment span 500.04 ms).
#[test]
fn a_segment_by_time_spans_less_than_the_bound_whatever_the_arrival_order() {
    let dir = scratch("rot-time-order");
    let path = dir.join("r.mcap");
    // 100 ms: 9.5 ms, then 0.6 ms earlier than the segment's first.
    let times = [100_000, 109_500, 99_400, 105_000, 120_000].map(|t_us| t_us * 1_000);
    let summary = every_10_ms(&path, times).finish().unwrap();
    assert_eq!(summary.messages, 5);
    for f in &summary.files {
        let back = read_messages(&std::fs::read(f).unwrap()).unwrap();
        let times: Vec<u64> = back.messages.iter().map(|m| m.1).collect();
        let span = times.iter().max().unwrap() - times.iter().min().unwrap();
        assert!(span < 10_000_000, "{}: {times:?}", f.display());
    }
    // 100 and 109.5 ms; 99.4 and 105 ms (99.4 would have made the first span 10.1 ms);
    // 120 ms.
    assert_eq!(summary.files.len(), 3);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_log_rotated_by_time_splits_at_the_bound_and_loses_nothing() {
    let dir = scratch("rot-time");
    let path = dir.join("r.mcap");
    // 100 ms of log time at 1 kHz: ten segments of 10 ms.
    let summary = every_10_ms(&path, (0..100).map(|i| i * 1_000_000))
        .finish()
        .unwrap();
    assert_eq!(summary.error, None);
    assert_eq!(summary.messages, 100);
    let expected: Vec<PathBuf> = (0..10).map(|n| segment_path(&path, n)).collect();
    assert_eq!(summary.files, expected);
    assert_eq!(segments_of(&path), expected);
    assert!(!path.exists(), "with rotation the base name is not a file");
    let times = read_segments(&summary.files);
    assert_eq!(times, (0..100).map(|i| i * 1_000_000).collect::<Vec<_>>());
    // Each segment spans less than the bound.
    let first = read_messages(&std::fs::read(&expected[0]).unwrap()).unwrap();
    assert_eq!(first.messages.len(), 10);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_lead_clock_is_its_log_clock_moved_on_by_the_lead_last_set() {
    let clock = LogClock::new();
    let lead = Lead::default();
    let wall = LeadClock::new(clock, lead.clone());
    let t = Instant::now() + Duration::from_millis(3);
    assert_eq!(wall.ns(t), clock.ns(t));
    lead.set(Duration::from_secs(59));
    assert_eq!(wall.ns(t), clock.ns(t) + 59_000_000_000);
    lead.set(Duration::from_micros(5));
    assert_eq!(wall.ns(t), clock.ns(t) + 5_000);
}

#[test]
fn a_rotated_log_reads_back_as_one() {
    let dir = scratch("read-log");
    let path = dir.join("r.mcap");
    let log = every_10_ms(&path, (0..50).map(|i| i * 1_000_000));
    // Written at the end: only the last segment has it.
    log.metadata(
        "stop",
        BTreeMap::from([("cause".into(), "duration".into())]),
    );
    assert_eq!(log.finish().unwrap().files.len(), 5);
    let back = read_log(&path).unwrap();
    assert!(!back.truncated);
    assert_eq!(back.messages.len(), 50);
    let names: Vec<&str> = back.metadata.iter().map(|m| m.0.as_str()).collect();
    assert_eq!(names, ["config", "stop"]);
    let e = read_log(&dir.join("none.mcap")).unwrap_err().to_string();
    assert!(
        e.contains("none.mcap") && e.contains("none.000.mcap"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_log_rotated_by_size_keeps_the_last_segments() {
    let dir = scratch("rot-size");
    let path = dir.join("s.mcap");
    let rotation = Rotation {
        max_bytes: Some(100_000),
        keep_last: Some(2),
        ..Rotation::default()
    };
    let log = rotating(&path, rotation);
    let s = log.sender().lossless();
    // About 1.7 MB of messages, compressed to about 0.9 MB: several segments.
    for i in 0..40_000 {
        s.log(Num(i));
    }
    drop(s);
    let summary = log.finish().unwrap();
    assert_eq!(summary.error, None);
    assert_eq!(summary.messages, 40_000);
    assert_eq!(summary.files.len(), 2, "{summary:?}");
    assert_eq!(segments_of(&path), summary.files);
    assert!(!segment_path(&path, 0).exists(), "the oldest was deleted");
    // A segment passes its bound by at most one chunk (256 KiB before compression).
    let first = std::fs::metadata(&summary.files[0]).unwrap().len();
    assert!(
        (100_000..100_000 + 256 * 1024).contains(&first),
        "{first} bytes"
    );
    let times = read_segments(&summary.files);
    // The kept segments are the run's end, without a gap.
    assert_eq!(times.last(), Some(&39_999));
    assert!(times.windows(2).all(|w| w[1] == w[0] + 1));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A log whose writer takes a batch a minute unless woken.
fn slow_batches(path: &Path, capacity: usize) -> McapLog<Num> {
    McapLog::<Num>::start(
        path,
        vec![Channel::of::<u64>("/n", "test.N")],
        capacity,
        Rotation::default(),
        Compression::default(),
        u64::MAX,
        Duration::from_secs(60),
    )
    .unwrap()
}

/// A record on the channel it names.
struct On(usize, u64);

impl LogRecord for On {
    fn channel(&self) -> usize {
        self.0
    }
    fn log_time_ns(&self) -> u64 {
        self.1
    }
    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        serde_json::to_writer(out, &self.1)
    }
}

#[test]
fn a_sender_leaves_out_the_channels_it_is_told_to() {
    let dir = scratch("leave-out");
    let path = dir.join("l.mcap");
    let channels = ["/a", "/b", "/c"].map(|t| Channel::of::<u64>(t, "test.N"));
    let log = McapLog::<On>::create(&path, channels.to_vec(), 64).unwrap();
    let all = log.sender();
    let some = log.sender().leave_out(1);
    for i in 0..3 {
        some.log(On(i, 10 + i as u64));
    }
    all.log(On(1, 20));
    drop((all, some));
    let summary = log.finish().unwrap();
    assert_eq!((summary.messages, summary.dropped), (3, 0));
    let back = read_messages(&std::fs::read(&path).unwrap()).unwrap();
    let got: Vec<(&str, u64)> = back
        .messages
        .iter()
        .map(|(t, at, _)| (t.as_str(), *at))
        .collect();
    // The other sender's record on /b is written: the filter is the sender's.
    assert_eq!(got, [("/a", 10), ("/c", 12), ("/b", 20)]);
}

/// A tap that keeps what it is handed.
struct Kept(Arc<std::sync::Mutex<Vec<String>>>);

impl Tap<On> for Kept {
    fn record(&mut self, r: &On) {
        self.0.lock().unwrap().push(format!("{} {}", r.0, r.1));
    }
    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) {
        self.0.lock().unwrap().push(format!("{name} {map:?}"));
    }
}

#[test]
fn a_tap_takes_the_records_and_metadata_in_order_and_writes_no_file() {
    let dir = scratch("tap");
    let path = dir.join("t.mcap");
    let kept = Arc::new(std::sync::Mutex::new(Vec::new()));
    let log = McapLog::<On>::tap(&path, 4, Box::new(Kept(Arc::clone(&kept)))).unwrap();
    log.metadata("config", BTreeMap::from([("k".to_owned(), "v".to_owned())]));
    let s = log.sender().lossless().leave_out(2);
    for i in 0..100 {
        s.log(On(i % 3, i as u64));
    }
    drop(s);
    let summary = log.finish().unwrap();
    let kept = kept.lock().unwrap();
    assert_eq!(kept[0], r#"config {"k": "v"}"#);
    let want: Vec<String> = (0..100)
        .filter(|i| i % 3 != 2)
        .map(|i| format!("{} {i}", i % 3))
        .collect();
    assert_eq!(kept[1..], want[..]);
    assert_eq!(
        (
            summary.messages,
            summary.dropped,
            summary.lost,
            summary.bytes
        ),
        (want.len() as u64, 0, 0, 0)
    );
    assert!(summary.files.is_empty() && !path.exists());
}

#[test]
fn finish_wakes_the_writer_instead_of_waiting_for_its_batch() {
    let dir = scratch("finish-wakes");
    let log = slow_batches(&dir.join("f.mcap"), 16);
    let s = log.sender();
    for i in 0..10 {
        s.log(Num(i));
    }
    drop(s);
    let t0 = Instant::now();
    let summary = log.finish().unwrap();
    assert_eq!(summary.messages, 10);
    // Not woken, the writer would sleep out its minute.
    assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
}

#[test]
fn a_lossless_sender_facing_a_full_channel_wakes_the_writer() {
    let dir = scratch("full-wakes");
    let log = slow_batches(&dir.join("f.mcap"), 4);
    let s = log.sender().lossless();
    let t0 = Instant::now();
    // 25 channels' worth: without a wake each refill would wait a minute.
    for i in 0..100 {
        s.log(Num(i));
    }
    assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
    drop(s);
    let summary = log.finish().unwrap();
    assert_eq!((summary.messages, summary.dropped), (100, 0));
}

#[test]
fn a_write_error_is_seen_by_the_health_and_named_in_the_summary() {
    let dir = scratch("full");
    let path = dir.join("f.mcap");
    // A file whose writes fail past 64 kB, as on a full disk.
    let log = McapLog::<Num>::start(
        &path,
        vec![Channel::of::<u64>("/n", "test.N")],
        1 << 12,
        Rotation::default(),
        Compression::default(),
        64 * 1024,
        BATCH_INTERVAL,
    )
    .unwrap();
    let health = log.health();
    let s = log.sender().lossless();
    let end = Instant::now() + Duration::from_secs(20);
    let mut i = 0;
    while !health.failed() {
        assert!(Instant::now() < end, "the write error was never seen");
        s.log(Num(i));
        i += 1;
    }
    let error = health.error().unwrap();
    assert!(
        error.contains("f.mcap") && error.contains("No space left on device"),
        "{error}"
    );
    // The writer goes on taking records after the error (a lossless producer never
    // waits on a dead writer), counting them lost.
    for _ in 0..10_000 {
        s.log(Num(i));
    }
    drop(s);
    let summary = log.finish().unwrap();
    assert_eq!(summary.error.as_deref(), Some(error.as_str()));
    assert!(summary.lost >= 10_000, "{summary:?}");
    // What reached the file before the error reads back, and says it was cut.
    let back = read_messages(&std::fs::read(&path).unwrap()).unwrap();
    assert!(back.truncated);
    assert!(!back.messages.is_empty());
    assert!(
        back.messages
            .iter()
            .enumerate()
            .all(|(k, m)| m.1 == k as u64)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn segments_of_ignores_other_files() {
    let dir = scratch("seg-names");
    for name in [
        "a.000.mcap",
        "a.002.mcap",
        "a.001.mcap",
        "a.mcap",
        "ab.003.mcap",
        "a.x01.mcap",
        "a.01.mcap",
    ] {
        std::fs::write(dir.join(name), b"").unwrap();
    }
    let found: Vec<String> = segments_of(&dir.join("a.mcap"))
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(found, ["a.000.mcap", "a.001.mcap", "a.002.mcap"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn full_channel_drops_and_counts() {
    let dir = std::env::temp_dir().join(format!("mcap-drop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("d.mcap");
    let log = McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n", "test.N")], 1).unwrap();
    let s = log.sender();
    for i in 0..100_000 {
        s.log(Num(i));
    }
    let dropped = s.dropped();
    drop(s);
    let summary = log.finish().unwrap();
    assert_eq!(summary.messages + dropped, 100_000);
    std::fs::remove_dir_all(&dir).unwrap();
}
