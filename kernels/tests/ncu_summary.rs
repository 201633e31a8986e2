//! `kernels/scripts/ncu_summary.py` (the table of `device-profile.sh`) on small Nsight Compute raw
//! logs: its figures are read on the device once, so a unit it misreads would cost a session.

use std::fs;
use std::process::Command;

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/ncu_summary.py");

/// A raw-page log with ncu's messages, its units row and two decode layers of two kernels.
fn log(time_unit: &str, byte_unit: &str, t: [&str; 4], b: [&str; 4]) -> String {
    let mut s = String::from("==PROF== Connected to process 1\n");
    s += "\"ID\",\"Kernel Name\",\"launch__grid_size\",\"gpu__time_duration.sum\",\"dram__bytes_read.sum\",\"dram__bytes_write.sum\"\n";
    s += &format!("\"\",\"\",\"\",\"{time_unit}\",\"{byte_unit}\",\"{byte_unit}\"\n");
    for (i, name) in ["gemv3_r1_rn(GemvParams)", "attn_decode_w128(AttnParams)"].iter().cycle().take(4).enumerate() {
        let grid = if i % 2 == 0 { "1,024" } else { "288" };
        s += &format!("\"{i}\",\"{name}\",\"{grid}\",\"{}\",\"{}\",\"0\"\n", t[i], b[i]);
    }
    s + "==PROF== Disconnected from process 1\n"
}

fn summarize(name: &str, text: &str) -> String {
    let path = std::env::temp_dir().join(format!("vla-ncu-{name}-{}.csv", std::process::id()));
    fs::write(&path, text).unwrap();
    let out = Command::new("python3").arg(SCRIPT).arg(&path).output().expect("python3 runs");
    fs::remove_file(&path).ok();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn both_unit_spellings_give_the_same_table() {
    // 40 µs and 100 MB per q|k|v launch, 10 µs and 9 MB per attention launch, in either spelling.
    let short =
        summarize("short", &log("ns", "MB", ["40,000", "10,000", "40,000", "10,000"], ["100", "9", "100", "9"]));
    let long =
        summarize("long", &log("usecond", "Kbyte", ["40", "10", "40", "10"], ["100,000", "9,000", "100,000", "9,000"]));
    for s in [&short, &long] {
        assert!(s.contains("| gemv3_r1_rn | 1,024 | 2 | 40.00 | 100.00 | 2500 |"), "{s}");
        assert!(s.contains("| attn_decode_w128 | 288 | 2 | 10.00 | 9.00 | 900 |"), "{s}");
        assert!(s.contains("4 launches, 0.100 ms, 0.22 GB"), "{s}");
        assert!(s.contains("2 decode attention launches: 50.0 µs and 109.0 MB per layer"), "{s}");
    }
    // A log without kernels says so instead of failing.
    assert!(summarize("empty", "==PROF== nothing\n").contains("no kernels recorded"));
}
