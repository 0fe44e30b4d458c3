use super::*;

#[test]
fn a_set_is_a_list_or_an_even_range() {
    let a = parse_set("controller.gains.kp=10, 15.5,20").unwrap();
    assert_eq!(a.key, "controller.gains.kp");
    assert_eq!(
        a.values,
        vec![
            toml::Value::Integer(10),
            toml::Value::Float(15.5),
            toml::Value::Integer(20)
        ]
    );
    let r = parse_set("plant.f_s_nm=1:2:5").unwrap();
    assert_eq!(
        r.values,
        [1.0, 1.25, 1.5, 1.75, 2.0].map(toml::Value::Float).to_vec()
    );
    let s = parse_set("controller.design=CM-low,\"BM-high\"").unwrap();
    assert_eq!(
        s.values,
        vec![
            toml::Value::String("CM-low".into()),
            toml::Value::String("BM-high".into())
        ]
    );
}

#[test]
fn a_bad_set_names_what_is_wrong() {
    for (arg, says) in [
        ("controller.gains.kp", "KEY=LIST"),
        ("=1,2", "key is empty"),
        ("a..b=1", "empty part"),
        ("k=1,,2", "empty value"),
        ("k=1:x:3", "STOP"),
        ("k=1:2:1", "COUNT"),
    ] {
        let e = parse_set(arg).unwrap_err().to_string();
        assert!(e.contains(arg) && e.contains(says), "{arg}: {e}");
    }
}

/// A range over a key the config holds as an integer sets integers (a float would not
/// parse there); a step with a fraction is an error naming the key; other keys keep
/// their values as written.
#[test]
fn a_range_over_an_integer_key_gives_integers() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper-exp1.toml");
    let cfg = Config::from_text(&path, &std::fs::read_to_string(&path).unwrap()).unwrap();
    let axes = [
        parse_set("cycle.period_us=200:1600:8").unwrap(),
        parse_set("plant.f_s_nm=1:2:3").unwrap(),
    ];
    let typed = integers_where_the_config_has_them(&cfg, &axes).unwrap();
    assert_eq!(
        typed[0].values,
        [200, 400, 600, 800, 1000, 1200, 1400, 1600]
            .map(toml::Value::Integer)
            .to_vec()
    );
    assert_eq!(typed[1], axes[1]);
    let odd = [parse_set("cycle.period_us=200:1000:4").unwrap()];
    let e = integers_where_the_config_has_them(&cfg, &odd)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cycle.period_us takes integers") && e.contains("466.66"),
        "{e}"
    );
}

#[test]
fn the_grid_varies_the_first_key_slowest() {
    let axes = [
        parse_set("a=1,2").unwrap(),
        parse_set("b.c=10,20,30").unwrap(),
    ];
    let g = grid(&axes);
    assert_eq!(g.len(), 6);
    assert_eq!(describe(&g[0]), "a=1, b.c=10");
    assert_eq!(describe(&g[2]), "a=1, b.c=30");
    assert_eq!(describe(&g[3]), "a=2, b.c=10");
}

#[test]
fn keys_are_set_in_nested_tables_and_a_value_is_not_a_table() {
    let mut t: toml::Table = "[cycle]\nperiod_us = 1000\n".parse().unwrap();
    set_key(&mut t, "cycle.period_us", toml::Value::Integer(500)).unwrap();
    set_key(&mut t, "controller.gains.kp", toml::Value::Float(3.0)).unwrap();
    assert_eq!(t["cycle"]["period_us"].as_integer(), Some(500));
    assert_eq!(t["controller"]["gains"]["kp"].as_float(), Some(3.0));
    let e = set_key(&mut t, "cycle.period_us.x", toml::Value::Integer(1)).unwrap_err();
    assert!(e.contains("cycle.period_us is a value"), "{e}");
}

/// One job, 0.1 s runs, not kept, no progress bar, written to `out`.
fn short_runs_into(out: &Path) -> Options {
    Options {
        jobs: 1,
        out: out.to_owned(),
        duration_s: Some(0.1),
        keep_runs: false,
        band_fraction: 0.02,
        progress: false,
    }
}

#[test]
fn an_unknown_key_fails_before_anything_runs() {
    let dir = std::env::temp_dir().join(format!("hil-sweep-unit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("c.toml");
    std::fs::write(
        &cfg,
        "[cycle]\nperiod_us = 1000\n[controller]\ndesign = \"CM-low\"\n",
    )
    .unwrap();
    let o = short_runs_into(&dir.join("out"));
    let e = sweep(&cfg, &[parse_set("plant.no_such_key=1,2").unwrap()], &o).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("plant.no_such_key=1") && msg.contains("no_such_key"),
        "{msg}"
    );
    assert!(!dir.join("out").exists(), "nothing written");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs that are classified and not kept log no frames and no plant events, unless the
/// config says so, and leave the rest of `[logging]` alone; the config they give is one
/// `run` accepts.
#[test]
fn deleted_runs_log_for_the_classification_only() {
    let mut base: toml::Table = "[logging]\ncompression = \"lz4\"\n".parse().unwrap();
    log_for_classification(&mut base).unwrap();
    let logging = base["logging"].as_table().unwrap();
    assert_eq!(logging["frames"], toml::Value::Boolean(false));
    assert_eq!(logging["plant_events"], toml::Value::Boolean(false));
    assert_eq!(logging["compression"].as_str(), Some("lz4"));
    let mut bare = toml::Table::new();
    log_for_classification(&mut bare).unwrap();
    let logging: hil_daemon::config::LoggingConfig = bare["logging"].clone().try_into().unwrap();
    assert!(!logging.frames && !logging.plant_events);
    assert_eq!(bare["logging"].as_table().unwrap().len(), 2);
}

/// A point whose period the modeled bus cannot carry says so in its row: at 4 kHz every
/// SYNC after the first goes out late (a cycle's four frames take about 350 us at 1
/// Mbit/s) and the point is overbooked, at 2 kHz and slower none.
#[test]
fn a_row_counts_the_syncs_its_bus_could_not_carry_in_time() {
    let dir = std::env::temp_dir().join(format!("hil-sweep-late-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper-exp1.toml");
    let o = short_runs_into(&dir.join("out"));
    // A range: 250, 500, 750 and 1000 us, set as the integers the key takes.
    let out = sweep(
        &cfg,
        &[parse_set("cycle.period_us=250:1000:4").unwrap()],
        &o,
    )
    .unwrap();
    let late: Vec<Option<u64>> = out.rows.iter().map(|r| r.late_syncs).collect();
    assert_eq!(late, [Some(399), Some(0), Some(0), Some(0)]);
    let classes: Vec<&str> = out.rows.iter().map(|r| r.class.as_str()).collect();
    assert_eq!(classes[0], "overbooked");
    assert!(!classes[1..].contains(&"overbooked"), "{classes:?}");
    let csv = std::fs::read_to_string(dir.join("out/sweep.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "late_syncs").unwrap();
    let values: Vec<&str> = lines.map(|l| l.split(',').nth(col).unwrap()).collect();
    assert_eq!(values, ["399", "0", "0", "0"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two JSON values agree: numbers to a few parts in 1e12 (a log's JSON is parsed back to
/// within an ulp or so), everything else exactly.
fn agree(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value::{Array, Object};
    match (a, b) {
        (Array(x), Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(a, b)| agree(a, b)),
        (Object(x), Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, a)| y.get(k).is_some_and(|b| agree(a, b)))
        }
        _ => match (a.as_f64(), b.as_f64()) {
            (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * x.abs().max(1.0),
            _ => a == b,
        },
    }
}

/// Kept runs are written to `runs/` and classified from their MCAPs; runs not kept write
/// nothing and are classified from their records as they are made: the rows agree.
#[test]
fn kept_runs_are_written_and_give_the_rows_of_runs_not_kept() {
    let dir = std::env::temp_dir().join(format!("hil-sweep-kept-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper-exp2.toml");
    let axes = [parse_set("controller.gains.kv=4,20").unwrap()];
    let mut o = short_runs_into(&dir.join("tapped"));
    o.duration_s = Some(1.0);
    let tapped = sweep(&cfg, &axes, &o).unwrap();
    assert!(!dir.join("tapped/runs").exists());
    o.out = dir.join("kept");
    o.keep_runs = true;
    let kept = sweep(&cfg, &axes, &o).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(dir.join("kept/runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    files.sort();
    assert_eq!(
        files,
        [
            "00000-emulator.mcap",
            "00000.mcap",
            "00001-emulator.mcap",
            "00001.mcap"
        ]
    );
    for (t, k) in tapped.rows.iter().zip(&kept.rows) {
        let (t, k) = (
            serde_json::to_value(t).unwrap(),
            serde_json::to_value(k).unwrap(),
        );
        assert!(t["error"].is_null(), "{t}");
        assert!(agree(&t, &k), "not kept: {t}\nkept: {k}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
