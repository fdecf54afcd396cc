//! Crashes and signals at every write boundary of a run (issue 13).
//!
//! * `CUQDS_FAULT_AFTER_WRITES=N` (see `cuqds::output::fault`) aborts the process right
//!   after its N-th durable write; the test runs a small matrix — two training groups
//!   (an analytic model and a trained `mlp` with its checkpoint cache), two
//!   calibrators, steps, summaries, tables and plots — once for every N until a run no
//!   longer aborts, and after each crash checks that every file under a final name is
//!   complete and that `--resume` ends with the uninterrupted `summary.json`.
//! * SIGTERM during a run: exit 143, the complete cells are kept, `--resume` finishes.
use crate::common::summary;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};

const MATRIX: &str = "\
name: faults
seed: 5
dataset: {name: synthetic, params: {train: 300, val: 200, test: 400}}
model: {name: constant_velocity, params: {modes: 2}}
estimator: constant
train: {epochs: 1, batch_size: 128, threads: 1}
matrix:
  model: [{name: constant_velocity, params: {modes: 2}}, {name: mlp, params: {hidden: [8]}}]
  calibrator: [split_cp, p_control]
";

fn run(cfg: &Path, out: &Path, resume: bool, fault: Option<usize>) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cuqds"));
    c.args([
        "run",
        cfg.to_str().unwrap(),
        "-q",
        "--out",
        out.to_str().unwrap(),
    ]);
    if resume {
        c.arg("--resume");
    }
    match fault {
        Some(n) => c.env("CUQDS_FAULT_AFTER_WRITES", n.to_string()),
        None => c.env_remove("CUQDS_FAULT_AFTER_WRITES"),
    };
    c.output().expect("run cuqds")
}

/// Every file below `dir` under a final name (not a `*.tmp*` temporary).
fn final_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else if !e.file_name().to_string_lossy().contains(".tmp") {
                // By file name: the test's own temporary directory is `.tmp…` too.
                out.push(p);
            }
        }
    }
    out
}

/// A file under a final name must be whole: parse it by its kind.
fn assert_complete(p: &Path) {
    let bytes = std::fs::read(p).unwrap();
    let name = p.to_string_lossy();
    let ok = match p.extension().and_then(|e| e.to_str()).unwrap_or("") {
        "json" => serde_json::from_slice::<serde_json::Value>(&bytes).is_ok(),
        "yaml" => serde_yaml::from_slice::<serde_yaml::Value>(&bytes).is_ok(),
        "parquet" => {
            let f = std::fs::File::open(p).unwrap();
            parquet::file::reader::SerializedFileReader::new(f).is_ok()
        }
        "safetensors" => bytes.len() > 8,
        "svg" => bytes.ends_with(b"</svg>\n") || bytes.ends_with(b"</svg>"),
        // The IEND chunk closes a PNG.
        "png" => bytes.len() > 12 && &bytes[bytes.len() - 8..bytes.len() - 4] == b"IEND",
        _ => !bytes.is_empty(),
    };
    assert!(ok, "{name} is not a complete file ({} bytes)", bytes.len());
}

#[test]
fn a_crash_after_any_write_resumes_to_the_uninterrupted_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("faults.yaml");
    std::fs::write(&cfg, MATRIX).unwrap();
    // Each run has its own parent directory, hence its own checkpoint cache.
    let full = tmp.path().join("full/out");
    let o = run(&cfg, &full, false, None);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = summary(&full);
    // The write boundaries are independent runs (each in its own directory), tried by
    // two workers: the first n at which a run no longer aborts is the end, and every
    // n below it is a boundary that was crashed and resumed.
    let next = AtomicUsize::new(1);
    let end = AtomicUsize::new(usize::MAX);
    let crashes = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| loop {
                let n = next.fetch_add(1, Ordering::SeqCst);
                if n >= 200 || n >= end.load(Ordering::SeqCst) {
                    return;
                }
                if crash_and_resume(&cfg, tmp.path(), n, &want) {
                    crashes.fetch_add(1, Ordering::SeqCst);
                } else {
                    end.fetch_min(n, Ordering::SeqCst);
                }
            });
        }
    });
    let end = end.into_inner();
    let crashes = crashes.into_inner();
    assert!(end < 200, "a run still aborted after 199 writes");
    // Boundaries above the end may have been tried by the other worker and not
    // aborted; every one below it must have.
    assert_eq!(crashes, end - 1, "a run below write {end} did not abort");
    // config, 4 × (steps, result), training logs and cache files, 4 summaries and
    // tables, 2 × 2 plots: a run has more than 20 write boundaries.
    assert!(crashes > 20, "only {crashes} write boundaries were found");
    eprintln!("fault injection: {crashes} write boundaries, each crashed and resumed");
}

/// The run that aborts after its `n`-th durable write: false if it does not abort
/// (fewer writes); otherwise checks the files it left and that `--resume` ends with
/// `want`, and returns true.
fn crash_and_resume(cfg: &Path, tmp: &Path, n: usize, want: &[u8]) -> bool {
    let out = tmp.join(format!("n{n}/out"));
    let o = run(cfg, &out, false, Some(n));
    if o.status.success() {
        return false;
    }
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("aborting after writing"),
        "run {n} failed otherwise: {err}"
    );
    let files = final_files(out.parent().unwrap());
    assert!(
        n < 2 || !files.is_empty(),
        "write {n}: no file on disk at all"
    );
    for f in files {
        assert_complete(&f);
    }
    let o = run(cfg, &out, true, None);
    assert!(
        o.status.success(),
        "resume after write {n}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let got = summary(&out);
    assert!(
        got == want,
        "resume after write {n} gives another summary.json"
    );
    true
}

/// Six cells, the spci ones slow: a run that can be interrupted between cells.
const SLOW: &str = include_str!("fixtures/resumable.yaml");

/// Runs SLOW to the end in `<tmp>/full`, then starts it in `<tmp>/part` and waits
/// until its first cell is complete: the interrupted run to be, and the reference.
fn full_and_started(tmp: &Path) -> (PathBuf, PathBuf, PathBuf, std::process::Child) {
    let cfg = tmp.join("slow.yaml");
    std::fs::write(&cfg, SLOW).unwrap();
    let (full, part) = (tmp.join("full"), tmp.join("part"));
    assert!(run(&cfg, &full, false, None).status.success());
    let child = Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args([
            "run",
            cfg.to_str().unwrap(),
            "-q",
            "--out",
            part.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let first = part.join("cells/000/result.json");
    let t0 = std::time::Instant::now();
    while !first.exists() && t0.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(
        first.exists(),
        "the first cell finished before the interruption"
    );
    (cfg, full, part, child)
}

/// After the interruption: no summary yet, every file under a final name complete,
/// and `--resume` finishes with the uninterrupted run's summary, byte for byte.
fn resumes_to_the_full_summary(cfg: &Path, full: &Path, part: &Path, why: &str) {
    assert!(
        !part.join("summary.json").exists(),
        "stopped before the end: {why}"
    );
    let files = final_files(part);
    assert!(
        files.iter().any(|f| f.ends_with("result.json")),
        "{files:?}"
    );
    for f in files {
        assert_complete(&f);
    }
    let o = run(cfg, part, true, None);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(summary(full), summary(part));
}

#[test]
fn sigterm_stops_between_cells_and_resume_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg, full, part, child) = full_and_started(tmp.path());
    // The launcher execs the engine: the pid is the engine's.
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(143), "{err}");
    assert!(
        err.contains("interrupted by signal 15") && err.contains("cell(s) complete"),
        "{err}"
    );
    resumes_to_the_full_summary(&cfg, &full, &part, &err);
}

/// SIGKILL gives the run no chance to stop cleanly: what was complete survives and
/// `--resume` finishes the rest.
#[test]
fn killed_run_resumes_to_the_same_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg, full, part, mut child) = full_and_started(tmp.path());
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    resumes_to_the_full_summary(&cfg, &full, &part, "killed (the spci cells are slow)");
}

/// A full disk: the run fails with exit 1 and an error that names the file it was
/// writing, and leaves no incomplete file under a final name. Needs a small tmpfs,
/// which only root can mount (CI runs as root); elsewhere the test says why it skips
/// (`write_atomic`'s unit tests cover a writer that fails part-way everywhere).
#[test]
fn a_full_disk_names_the_file_and_leaves_no_partial_file() {
    let tmp = tempfile::tempdir().unwrap();
    let mnt = tmp.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=640k", "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("SKIPPED: cannot mount a tmpfs here (needs root)");
        return;
    }
    let cfg = tmp.path().join("slow.yaml");
    std::fs::write(&cfg, SLOW).unwrap();
    let out = mnt.join("out");
    let o = run(&cfg, &out, false, None);
    let files = final_files(&out);
    for f in &files {
        assert_complete(f);
    }
    let _ = Command::new("umount").arg(&mnt).status();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("No space left on device") && err.contains(&*mnt.to_string_lossy()),
        "{err}"
    );
    assert!(
        files.iter().any(|f| f.ends_with("result.json")),
        "the disk filled up after some cells were complete: {files:?}: {err}"
    );
}

/// `cuqds merge` crashed after any of its writes: merging again gives the unsharded
/// `summary.json`, and no file under a final name is incomplete.
#[test]
fn a_crash_during_merge_merges_again_to_the_unsharded_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("faults.yaml");
    std::fs::write(&cfg, MATRIX.replace("[split_cp, p_control]", "[split_cp]")).unwrap();
    let full = tmp.path().join("full/out");
    assert!(run(&cfg, &full, false, None).status.success());
    let want = summary(&full);
    let shards: Vec<PathBuf> = (1..=2).map(|i| tmp.path().join(format!("s{i}"))).collect();
    for (i, dir) in shards.iter().enumerate() {
        let o = Command::new(env!("CARGO_BIN_EXE_cuqds"))
            .args([
                "run",
                cfg.to_str().unwrap(),
                "-q",
                "--shard",
                &format!("{}/2", i + 1),
            ])
            .arg("--out")
            .arg(dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let merge = |out: &Path, fault: Option<usize>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_cuqds"));
        c.arg("merge").args(&shards).arg("--out").arg(out);
        if let Some(n) = fault {
            c.env("CUQDS_FAULT_AFTER_WRITES", n.to_string());
        }
        c.output().unwrap()
    };
    let mut crashes = 0;
    for n in 1..100 {
        let out = tmp.path().join(format!("m{n}"));
        let o = merge(&out, Some(n));
        if o.status.success() {
            break;
        }
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("aborting after writing"), "merge {n}: {err}");
        crashes += 1;
        for f in final_files(&out) {
            assert_complete(&f);
        }
        let o = merge(&out, None);
        assert!(
            o.status.success(),
            "merge again after write {n}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(summary(&out) == want, "after write {n}");
    }
    // 2 cells × (steps, result), config.yaml, summaries and tables.
    assert!(crashes >= 8, "only {crashes} write boundaries in merge");
    eprintln!("fault injection: merge has {crashes} write boundaries, each crashed and redone");
}
